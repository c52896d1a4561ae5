"""Core speed: one controller step, one tick, and a 1,000-run gain sweep, batch vs per-run.

Usage: ``uv run python benchmarks/bench_core.py [--grid 10] [--duration 40] [--sweep-only]
[--loop-runs N] [--save F.npz]``

Every controller kind of the registry is timed: its ``update`` (the protocol's tick, with the
reference preview; goal 5 us) and the whole tick on the ARX plant. Kinds the batch runner does
not vectorise are timed running one by one, as ``sweep`` runs them.

Prints figures; asserts nothing about time. The baseline for the sweep is the plain per-tick
Python path (``simulate`` with ``ArxPlant`` and ``SlidingModeController``, floats, one run after
the other) over exactly the same runs (or every k-th of them, ``--loop-runs``), measured in the
same process in CPU seconds; the two results are checked equal (bit for bit, and to 1e-12) and
the ratio batch / loop is printed (issue 20's goal: below 0.1, ideally 0.05).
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


def bench_sweep(grid: int, duration: float, loop_runs: int | None, save: str | None) -> None:
    """The 1,000-run sweep batched, against the plain per-tick loop over the same runs.

    Times are CPU seconds of this process (``time.process_time``: the machine is shared, and
    other processes' load does not count). ``loop_runs`` times the per-tick loop on every
    (n / loop_runs)-th run only and scales it to all n (its cost per run is the same for every
    run: same ticks, same arithmetic); the runs it did are checked equal to the batch's.
    """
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
    t0 = time.process_time()
    res = simulate_batch(configs, ref, duration, window_start_s=duration / 2)
    t_batch = time.process_time() - t0
    if save:
        figs = ("rmse_deg", "max_abs_e_deg", "diverged", "saturated_fraction", "chattering_v")
        np.savez(save, **{f: np.asarray(getattr(res, f)) for f in figs})
        print(f"  (batch figures saved to {save})")

    step = 1 if not loop_runs or loop_runs >= n else max(1, n // loop_runs)
    idx = list(range(0, n, step))
    t0 = time.process_time()
    rm = np.empty(len(idx))
    for j, i in enumerate(idx):
        tr = simulate(ArxPlant(), SlidingModeController(configs[i]), ref, duration)
        rm[j] = tr.metrics(duration / 2)["rmse_deg"]
    t_loop = (time.process_time() - t0) * n / len(idx)
    # The plainest per-tick loop: loop.tick on floats, nothing recorded, over the same runs.
    n_ticks = round(duration / 0.005)
    t0 = time.process_time()
    for i in idx:
        plant, ctrl = ArxPlant(), SlidingModeController(configs[i])
        for k in range(n_ticks):
            tick(k, plant, ctrl, ref)
    t_tick = (time.process_time() - t0) * n / len(idx)
    same = bool(np.array_equal(rm, np.asarray(res.rmse_deg)[idx]))
    close = bool(np.allclose(rm, np.asarray(res.rmse_deg)[idx], rtol=1e-12, atol=0.0))
    ticks = n * round(duration / 0.005)
    how = "" if step == 1 else f", timed on {len(idx)} of them and scaled to {n}"
    print(f"sweep: {n} runs x {duration:g} s = {ticks:,} ticks (CPU s of this process{how})")
    print(
        f"  batch (numpy across runs): {t_batch:8.2f} s  ({ticks / t_batch / 1e6:6.2f} M ticks/s)"
    )
    print(f"  per-run Python loop      : {t_loop:8.2f} s  ({ticks / t_loop / 1e6:6.2f} M ticks/s)")
    print(f"  plain loop.tick loop     : {t_tick:8.2f} s  ({ticks / t_tick / 1e6:6.2f} M ticks/s)")
    print(
        f"  batch / per-run loop: {t_batch / t_loop:6.3f}x   batch / plain tick loop: "
        f"{t_batch / t_tick:6.3f}x   RMSE equal run by run: bit for bit {same}, to 1e-12 {close}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=10, help="values per gain (runs = grid^3)")
    ap.add_argument("--duration", type=float, default=40.0, help="s per run")
    ap.add_argument(
        "--loop-runs", type=int, default=None, help="time the per-tick loop on this many runs"
    )
    ap.add_argument("--sweep-only", action="store_true", help="only the sweep")
    ap.add_argument("--save", default=None, help="save the batch's figures (.npz) to compare")
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    if not args.sweep_only:
        bench_step()
        bench_kinds()
    bench_sweep(args.grid, args.duration, args.loop_runs, args.save)


if __name__ == "__main__":
    main()
