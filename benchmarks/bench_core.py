"""Core speed: one controller step, one tick, and a 1,000-run gain sweep, batch vs per-run.

Usage: ``uv run python benchmarks/bench_core.py [--grid 10] [--duration 40]``

Every controller kind of the registry is timed: its ``update`` (the protocol's tick, with the
reference preview; goal 5 us) and the whole tick on the ARX plant. Kinds the batch runner does
not vectorise are timed running one by one, as ``sweep`` runs them.

Prints figures; asserts nothing about time. The baseline for the sweep is the plain per-tick
Python path (``simulate`` with ``ArxPlant`` and ``SlidingModeController``, floats, one run after
the other) over exactly the same runs, measured in the same process; the two results are
checked equal before the ratio is printed.
"""

from __future__ import annotations

import argparse
import platform
import time
import timeit

import numpy as np

from pam_control.controllers import (
    KINDS,
    ControllerConfig,
    RefWindow,
    SlidingModeController,
    make_controller,
)
from pam_control.loop import tick
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.simulate import simulate, simulate_batch


def bench_step(n: int = 1_000_000) -> None:
    for mode in ("paper", "safe"):
        c = SlidingModeController(ControllerConfig(mode=mode))
        step = c.step
        t = min(timeit.repeat(lambda s=step: s(1.0, 1.01, 0.5), number=n, repeat=3)) / n
        print(f"controller step ({mode} mode): {t * 1e9:8.0f} ns")
    plant = ArxPlant()
    ctrl = SlidingModeController()
    ref = Reference()
    k = [0]

    def one() -> None:
        tick(k[0], plant, ctrl, ref)
        k[0] += 1

    n2 = n // 5
    t = min(timeit.repeat(one, number=n2, repeat=3)) / n2
    print(f"tick (read -> step -> write, ARX plant, Sample record): {t * 1e9:8.0f} ns")


def bench_kinds(n: int = 200_000) -> None:
    """``update`` and the whole tick of every kind (its default settings; asmc/smc safe mode)."""
    ref = Reference("pure_sine", 20.0, 0.5)
    print("per kind (goal: update <= 5 us):")
    for kind, spec in KINDS.items():
        cfg = spec.default_config()
        if kind in ("asmc", "smc"):
            cfg = cfg.with_changes(mode="safe", boundary_layer=0.5)
        c = make_controller(cfg)
        kk = [0]

        def upd(c: object = c, kk: list[int] = kk) -> None:
            k = kk[0]
            c.update(0.01 * (k % 100), RefWindow(ref, k, 0.005))  # type: ignore[attr-defined]
            kk[0] = k + 1

        t_u = min(timeit.repeat(upd, number=n, repeat=3)) / n
        plant = ArxPlant(noise_std_deg=0.05, seed=0)
        c2 = make_controller(cfg)
        k2 = [0]

        def one(c2: object = c2, k2: list[int] = k2, plant: ArxPlant = plant) -> None:
            tick(k2[0], plant, c2, ref)  # type: ignore[arg-type]
            k2[0] += 1

        t_t = min(timeit.repeat(one, number=n // 2, repeat=3)) / (n // 2)
        how = "batched (vectorised)" if spec.batched else "not batched: one by one"
        print(
            f"  {kind:<8} update {t_u * 1e6:6.2f} us   tick {t_t * 1e6:6.2f} us   "
            f"({1 / t_t / 1e3:6.1f} k ticks/s one run; sweep: {how})"
        )


def bench_sweep(grid: int, duration: float) -> None:
    ref = Reference("pure_sine", 20.0, 0.5)
    ks = np.linspace(0.05, 1.0, grid)
    al = np.linspace(0.05, 0.9, grid)
    ph = np.linspace(0.005, 0.1, grid)
    configs = [
        ControllerConfig(kind="asmc", k_sw=float(a), alpha=float(b), phi=float(c), mode="safe")
        for a in ks
        for b in al
        for c in ph
    ]
    n = len(configs)
    t0 = time.perf_counter()
    res = simulate_batch(configs, ref, duration, window_start_s=duration / 2)
    t_batch = time.perf_counter() - t0

    t0 = time.perf_counter()
    rm = np.empty(n)
    for i, cfg in enumerate(configs):
        tr = simulate(ArxPlant(), SlidingModeController(cfg), ref, duration)
        rm[i] = tr.metrics(duration / 2)["rmse_deg"]
    t_loop = time.perf_counter() - t0
    same = np.allclose(rm, res.rmse_deg, rtol=1e-9, atol=1e-12)
    ticks = n * round(duration / 0.005)
    print(f"sweep: {n} runs x {duration:g} s = {ticks:,} ticks")
    print(
        f"  batch (numpy across runs): {t_batch:8.2f} s  ({ticks / t_batch / 1e6:6.2f} M ticks/s)"
    )
    print(f"  per-run Python loop      : {t_loop:8.2f} s  ({ticks / t_loop / 1e6:6.2f} M ticks/s)")
    print(f"  speed-up: {t_loop / t_batch:6.1f}x   results equal run by run: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=10, help="values per gain (runs = grid^3)")
    ap.add_argument("--duration", type=float, default=40.0, help="s per run")
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    bench_step()
    bench_kinds()
    bench_sweep(args.grid, args.duration)


if __name__ == "__main__":
    main()
