"""How fast does the tuner score candidates: in process against Dask with 1 and 2 workers.

Usage: ``uv run python benchmarks/bench_tune.py [--candidates 4] [--variants 4] [--cells
pure:0.8,mixed:0.4] [--duration 20]``

One batch of ``candidates x (2 + variants) x cells`` runs (the tuner's tasks,
:func:`pam_control.tune.evaluate_cell`; the candidates are the hardware preset with ``lam``
spread) goes through :func:`pam_control.tune.candidate_figures` three ways: in process
(:class:`~pam_control.tune.LocalExecutor`), on a Dask ``LocalCluster`` of 1 worker process and of
2 (:class:`~pam_control.tune.DaskExecutor`, loopback). Printed: wall time of the batch, runs
(simulations) per second and simulated seconds per second; the cluster's start-up apart, and a
warm-up batch first so that imports on the workers are not counted. The three results are
checked equal. Asserts nothing about time. The figures and the scaling plan are in
docs/tuning.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

from pam_control.controllers import preset
from pam_control.tune import (
    DaskExecutor,
    Executor,
    LocalExecutor,
    candidate_figures,
    draw_variants,
    parse_cells,
)


def _batch(ex: Executor, bodies: list[dict[str, Any]], args: argparse.Namespace) -> Any:
    variants = draw_variants("twin-itv", args.variants, seed=1)
    cells = parse_cells(args.cells)
    return candidate_figures(bodies, "twin-itv", variants, cells, ex, args.duration)


def main() -> None:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--variants", type=int, default=4)
    ap.add_argument("--cells", default="pure:0.8,mixed:0.4")
    ap.add_argument("--duration", type=float, default=20.0, help="s per run")
    args = ap.parse_args()
    base = preset("hardware").config
    bodies = [base.with_changes(lam=10.0 + i).to_dict() for i in range(args.candidates)]
    n_runs = args.candidates * (2 + args.variants) * len(parse_cells(args.cells))
    sim_s = n_runs * args.duration
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}; one batch = {n_runs} runs of {args.duration:g} s "
        f"(twin-itv, asmc_hw)"
    )
    print(f"{'executor':<26}{'start s':>9}{'batch s':>9}{'runs/s':>9}{'sim s/s':>9}")
    ref = None
    for label, workers in (("in process", 0), ("dask, 1 worker", 1), ("dask, 2 workers", 2)):
        t0 = time.perf_counter()
        ex: Any = LocalExecutor() if workers == 0 else DaskExecutor("local", workers)
        start = time.perf_counter() - t0
        with ex:
            _batch(ex, bodies[:1], argparse.Namespace(**{**vars(args), "variants": 0}))  # warm-up
            t0 = time.perf_counter()
            got = _batch(ex, bodies, args)
            dt = time.perf_counter() - t0
        if ref is None:
            ref = got
        same = "" if got == ref else "  (DIFFERENT from in process)"
        print(f"{label:<26}{start:>9.2f}{dt:>9.2f}{n_runs / dt:>9.2f}{sim_s / dt:>9.0f}{same}")


if __name__ == "__main__":
    main()
