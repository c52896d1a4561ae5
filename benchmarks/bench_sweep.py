"""How fast does ``sweep`` run a gain grid: in process against Dask with 1 and 2 workers.

Usage: ``uv run python benchmarks/bench_sweep.py [--twin-points 48] [--arx-points 2000]
[--duration 60]``

Two grids through :func:`pam_control.studies.sweep`, chunked as ``pam-control sweep --dask``
chunks them:

- the hardware ASMC on the twin (``lam x k_s``): no vectorised path, each grid point is one run
  through the tick function, one Dask task per point;
- the paper's ASMC on the ARX plant (``k_sw x alpha``): the vectorised batch runner, one chunk
  per worker (in process: the whole grid in one batch).

Each three ways: in process (:class:`~pam_control.executors.LocalExecutor`), on a Dask
``LocalCluster`` of 1 worker process and of 2 (loopback). Printed: the cluster's start-up, the
sweep's wall time and grid points per second, after a warm-up sweep of a small grid so that
imports on the workers are not counted. The records are checked equal to the in-process ones.
Asserts nothing about time; the figures are in docs/tuning.md.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from typing import Any

import numpy as np

from pam_control.controllers import preset
from pam_control.executors import DaskExecutor, LocalExecutor
from pam_control.references import Reference
from pam_control.studies import sweep

REF = Reference("pure_sine", 20.0, 0.5)


def _grids(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    nt = max(1, round(math.sqrt(args.twin_points)))
    na = max(1, round(math.sqrt(args.arx_points)))
    return {
        "twin, asmc_hw (one run a task)": {
            "kind": "asmc_hw",
            "plant": "twin",
            "base": preset("hardware").config,
            "grid": {
                "lam": [float(x) for x in np.geomspace(6.0, 24.0, nt)],
                "k_s": [float(x) for x in np.geomspace(6.0, 24.0, -(-args.twin_points // nt))],
            },
            "batched": False,
        },
        "arx, asmc (vectorised)": {
            "kind": "asmc",
            "plant": "arx",
            "base": None,
            "grid": {
                "k_sw": [float(x) for x in np.linspace(0.05, 1.0, na)],
                "alpha": [float(x) for x in np.linspace(0.1, 0.9, -(-args.arx_points // na))],
            },
            "batched": True,
        },
    }


def _sweep(g: dict[str, Any], ex: Any, duration: float, grid: Any = None) -> Any:
    grid = g["grid"] if grid is None else grid
    n = math.prod(len(v) for v in grid.values())
    chunk = None
    if not isinstance(ex, LocalExecutor):
        chunk = -(-n // ex.n_workers) if g["batched"] else 1
    return sweep(
        g["kind"],
        REF,
        duration_s=duration,
        plant=g["plant"],
        base=g["base"],
        grid=grid,
        seed=0,
        executor=ex,
        chunk_size=chunk,
    )


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--twin-points", type=int, default=48, help="grid points on the twin")
    ap.add_argument("--arx-points", type=int, default=2000, help="grid points on the ARX plant")
    ap.add_argument("--duration", type=float, default=60.0, help="s per run")
    args = ap.parse_args()
    grids = _grids(args)
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, load {os.getloadavg()[0]:.1f}; runs of {args.duration:g} s"
    )
    print(f"{'grid':<34}{'executor':<18}{'points':>7}{'start s':>9}{'sweep s':>9}{'points/s':>10}")
    refs: dict[str, Any] = {}
    for label, workers in (("in process", 0), ("dask, 1 worker", 1), ("dask, 2 workers", 2)):
        t0 = time.perf_counter()
        ex: Any = LocalExecutor() if workers == 0 else DaskExecutor("local", workers)
        start = time.perf_counter() - t0
        with ex:
            for name, g in grids.items():
                warm = {k: v[:1] for k, v in g["grid"].items()}
                _sweep(g, ex, 1.0, warm)
                t0 = time.perf_counter()
                got = _sweep(g, ex, args.duration)
                dt = time.perf_counter() - t0
                refs.setdefault(name, got)
                same = "" if got == refs[name] else "  (DIFFERENT from in process)"
                print(
                    f"{name:<34}{label:<18}{len(got):>7}{start:>9.2f}{dt:>9.2f}"
                    f"{len(got) / dt:>10.2f}{same}"
                )


if __name__ == "__main__":
    main()
