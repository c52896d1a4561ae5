"""Twin speed: one plant tick (read + write) and one closed-loop tick, against the ARX plant
measured in the same run, and Table III on the twin end to end in both modes.

Usage: ``uv run python benchmarks/bench_twin.py [--skip-table3]``

Prints figures and ratios; asserts nothing about time. Goals (issue 3): one twin tick <= 200 us
(it runs inside the live 5 ms loop), ``table3 --plant twin`` <= 30 s.
"""

from __future__ import annotations

import argparse
import platform
import time
import timeit

from pam_control.controllers import SlidingModeController
from pam_control.loop import tick
from pam_control.plants.arx import ArxPlant
from pam_control.plants.base import Plant
from pam_control.plants.registry import make_plant
from pam_control.plants.twin import TwinPlant
from pam_control.references import Reference
from pam_control.studies import run_table3


def _plant_tick_s(plant: Plant, n: int) -> float:
    u = [0.3, -0.3]
    k = [0]

    def one() -> None:
        plant.read()
        plant.write(u[(k[0] // 40) & 1])
        k[0] += 1

    return min(timeit.repeat(one, number=n, repeat=5)) / n


def _loop_tick_s(plant: Plant, n: int) -> float:
    ctrl = SlidingModeController()
    ref = Reference("pure_sine", 20.0, 0.5)
    k = [0]

    def one() -> None:
        tick(k[0], plant, ctrl, ref)
        k[0] += 1

    return min(timeit.repeat(one, number=n, repeat=5)) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--skip-table3", action="store_true")
    ap.add_argument("--n", type=int, default=20_000, help="ticks per timing repeat")
    args = ap.parse_args()
    print(f"python {platform.python_version()} on {platform.machine()}")

    arx = _plant_tick_s(ArxPlant(noise_std_deg=0.05, seed=0), args.n)
    twin = _plant_tick_s(TwinPlant(seed=0), args.n)
    twin_fine = _plant_tick_s(TwinPlant(seed=0, n_sub=20), args.n // 4)
    print(f"plant tick, ARX plant (baseline):        {arx * 1e6:8.2f} us")
    print(
        f"plant tick, twin at 1 kHz (n_sub=5):     {twin * 1e6:8.2f} us  "
        f"({twin / arx:.1f}x ARX; goal <= 200 us: {200e-6 / twin:.0f}x margin)"
    )
    print(f"plant tick, twin at 4 kHz (n_sub=20):    {twin_fine * 1e6:8.2f} us")
    itv = _plant_tick_s(make_plant("twin-itv", seed=0), args.n)  # type: ignore[arg-type]
    print(f"plant tick, twin-itv (datasheet valves): {itv * 1e6:8.2f} us  ({itv / arx:.1f}x ARX)")
    la = _loop_tick_s(ArxPlant(noise_std_deg=0.05, seed=0), args.n)
    lt = _loop_tick_s(TwinPlant(seed=0), args.n)
    print(f"closed-loop tick (loop.tick), ARX:       {la * 1e6:8.2f} us")
    print(f"closed-loop tick (loop.tick), twin:      {lt * 1e6:8.2f} us  ({lt / la:.1f}x ARX)")

    if args.skip_table3:
        return
    for mode in ("safe", "paper"):
        t0 = time.perf_counter()
        run_table3(plant="arx", mode=mode)
        t_arx = time.perf_counter() - t0
        t0 = time.perf_counter()
        recs = run_table3(plant="twin", mode=mode)
        t_twin = time.perf_counter() - t0
        ticks = sum(round(r["duration_s"] / 0.005) for r in recs)
        print(
            f"table3 --mode {mode}: twin {t_twin:6.2f} s ({ticks} ticks, "
            f"{t_twin / ticks * 1e6:.1f} us/tick; goal <= 30 s), ARX {t_arx:6.2f} s "
            f"({t_twin / t_arx:.1f}x)"
        )


if __name__ == "__main__":
    main()
