"""One definition of the ARX plant and the sliding-mode law for both paths, or two? Measured.

Usage: ``uv run python benchmarks/bench_batch.py [--runs 1000] [--duration 10] [--loop-runs 20]``

The paper's law (kinds ``asmc``/``smc``, paper and safe mode, boundary layer) on the ARX plant,
run four ways:

(a)  the baseline batch loop: the law and the plant written a second time in numpy, as
     ``simulate_batch`` had them before issue 13 (frozen below, :func:`batch_two_definitions`);
(a') the library's batch form now: ``law_batch`` (the law's array form) and ``arx_step`` (the
     plant's one definition) on arrays;
(b)  the per-tick objects, one run after the other on floats: ``SlidingModeController.step`` and
     the plant's write as it was (inline arithmetic, frozen below as :class:`InlinePlant`), the
     per-tick baseline; (b') the same with today's ``ArxPlant`` (its write calls ``arx_step``);
(c)  the law written once, :func:`law_once`, over "float or ndarray" (branches and clipping through
     ``_where``/``_clip``/``_sign``, which dispatch on the argument's type), with ``arx_step`` for
     the plant: (c1) per tick on floats, (c2) batched on arrays.

Every run of every path is first checked equal to (a) (max |du|, goal 0). Then the figures, each
path against its baseline measured in the same process (batch against (a), per tick against (b);
best CPU time of ``--repeat``, the paths interleaved so that load on the machine hits them
alike), for the whole read -> step -> write cycle, for the law step and the plant write alone, and
for the live tick (``loop.tick``). Asserts nothing about time. The decision taken from these
figures is in pam_control/controllers/smc.py's module docstring.
"""

from __future__ import annotations

import argparse
import itertools
import math
import platform
import time
import timeit
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pam_control.controllers import ControllerConfig, SlidingModeController, default_p_max
from pam_control.controllers.smc import BatchGains, law_batch
from pam_control.loop import tick
from pam_control.model import PAPER_MODEL, ArxModel
from pam_control.plants.arx import LOAD_V_PER_KG, ArxPlant, arx_step, draw_mismatch
from pam_control.references import Reference

Arr = NDArray[np.float64]

# -- (c) one definition over "float or ndarray" --------------------------------------------------


def _where(c: Any, a: Any, b: Any) -> Any:
    if isinstance(c, np.ndarray):
        return np.where(c, a, b)
    return a if c else b


def _clip(x: Any, lo: Any, hi: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np.clip(x, lo, hi)
    return hi if x > hi else (lo if x < lo else x)


def _sign(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return np.sign(x)
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _any(c: Any) -> bool:
    return bool(c.any()) if isinstance(c, np.ndarray) else bool(c)


def law_once(
    r_k: Any,
    r_next: Any,
    y_k: Any,
    y_prev: Any,
    e_prev: Any,
    p_prev: Any,
    u_prev: Any,
    g: tuple[Any, ...],
) -> tuple[Any, Any, Any, Any, Any]:
    """Eq. (4), (5), (11), (12) with the safe-mode additions; floats or arrays across runs."""
    a1, a2, b1, b2, k_sw, alpha, phi, adaptive, safe_ad, bl, p_max, u_max = g
    e = r_k - y_k
    s = e + alpha * e_prev
    p_hat = _where(adaptive, p_prev - phi * s, 0.0)
    has_bl = bl > 0.0
    sw = _where(has_bl, _clip(s / _where(has_bl, bl, 1.0), -1.0, 1.0), _sign(s))
    base = r_next + a1 * y_k + a2 * y_prev - b2 * u_prev + alpha * e - s + k_sw * sw
    if _any(safe_ad):
        p_hat = _where(safe_ad, _clip(p_hat, -p_max, p_max), p_hat)
        u_raw = (base - p_hat) / b1
        freeze = (
            safe_ad
            & ((u_raw > u_max) | (u_raw < -u_max))
            & ((u_raw > 0.0) == ((p_prev - p_hat) / b1 > 0.0))
            & (p_hat != p_prev)
        )
        p_hat = _where(freeze, _clip(p_prev, -p_max, p_max), p_hat)
    u_raw = (base - p_hat) / b1
    return e, s, p_hat, u_raw, _clip(u_raw, -u_max, u_max)


def gains_of(c: ControllerConfig, model: ArxModel = PAPER_MODEL) -> tuple[Any, ...]:
    """The ``g`` of :func:`law_once` for one run (floats)."""
    adaptive = c.kind == "asmc"
    safe = c.mode == "safe"
    bl = float(c.boundary_layer) if (c.boundary_layer and safe) else 0.0
    p_max = float(c.p_max) if c.p_max is not None else default_p_max(model, c.u_max)
    (a1, a2), (b1, b2) = model.a, model.b
    return (a1, a2, b1, b2, c.k_sw, c.alpha, c.phi, adaptive, safe and adaptive, bl, p_max, c.u_max)


def stack(gs: Sequence[tuple[Any, ...]]) -> tuple[Any, ...]:
    """Per-run gains as arrays across runs (design model shared: a, b stay floats)."""
    cols = list(zip(*gs, strict=True))
    return tuple(cols[i][0] for i in range(4)) + tuple(np.array(c) for c in cols[4:])


class OnceController:
    """(c1): :func:`law_once` behind the controller's step, state on the object."""

    def __init__(self, c: ControllerConfig) -> None:
        self.g = gains_of(c)
        self.e = self.p_hat = self.u = self.y_prev = 0.0
        self.s = self.u_raw = 0.0
        self.init = False

    def step(self, r_k: float, r_next: float, y_k: float) -> float:
        if not self.init:
            self.y_prev = y_k
            self.init = True
        self.e, self.s, self.p_hat, self.u_raw, self.u = law_once(
            r_k, r_next, y_k, self.y_prev, self.e, self.p_hat, self.u, self.g
        )
        self.y_prev = y_k
        return self.u


class InlinePlant(ArxPlant):
    """(b): ``ArxPlant`` with its write as it was before issue 13, eq. (3) inline."""

    def write(self, u: float) -> None:
        a1, a2 = self.model.a
        b1, b2 = self.model.b
        d = -LOAD_V_PER_KG * self._load_kg
        p = b1 * d + b2 * self._d_prev
        y_next = -a1 * self._y - a2 * self._y_prev + b1 * u + b2 * self._u_prev + p
        self._y_prev = self._y
        self._y = y_next
        self._u_prev = u
        self._d_prev = d
        self._p = p


# -- (a) the batch loop with the law and the plant written a second time (baseline) ----------------


def batch_two_definitions(
    configs: Sequence[ControllerConfig], r_all: Arr, models: Sequence[ArxModel], load_kg: float
) -> Arr:
    """The vectorised loop as ``simulate_batch`` had it; returns u, (n_runs, n_ticks)."""
    n, n_ticks = len(configs), len(r_all) - 1
    pa1 = np.array([m.a[0] for m in models])
    pa2 = np.array([m.a[1] for m in models])
    pb1 = np.array([m.b[0] for m in models])
    pb2 = np.array([m.b[1] for m in models])
    da1, da2 = PAPER_MODEL.a
    db1, db2 = PAPER_MODEL.b
    k_sw = np.array([c.k_sw for c in configs], dtype=float)
    alpha = np.array([c.alpha for c in configs], dtype=float)
    phi = np.array([c.phi for c in configs], dtype=float)
    adaptive = np.array([c.kind == "asmc" for c in configs])
    safe_ad = np.array([c.mode == "safe" for c in configs]) & adaptive
    bl = np.array([float(c.boundary_layer or 0.0) if c.mode == "safe" else 0.0 for c in configs])
    has_bl = bl > 0.0
    bl_div = np.where(has_bl, bl, 1.0)
    u_max = np.array([c.u_max for c in configs], dtype=float)
    p_max = np.array(
        [c.p_max if c.p_max is not None else default_p_max(PAPER_MODEL, c.u_max) for c in configs]
    )
    d_load = -LOAD_V_PER_KG * load_kg
    y, y_prev, u_prev_plant = np.zeros(n), np.zeros(n), np.zeros(n)
    e_prev, p_prev, u_prev = np.zeros(n), np.zeros(n), np.zeros(n)
    ym_prev = np.zeros(n)
    d_prev = d_load
    out = np.empty((n, n_ticks))
    with np.errstate(all="ignore"):
        for k in range(n_ticks):
            ym = y.copy()
            if k == 0:
                ym_prev = ym.copy()
            e = r_all[k] - ym
            s = e + alpha * e_prev
            p_hat = np.where(adaptive, p_prev - phi * s, 0.0)
            sw = np.where(has_bl, np.clip(s / bl_div, -1.0, 1.0), np.sign(s))
            base = (
                r_all[k + 1] + da1 * ym + da2 * ym_prev - db2 * u_prev + alpha * e - s + k_sw * sw
            )
            if safe_ad.any():
                p_hat = np.where(safe_ad, np.clip(p_hat, -p_max, p_max), p_hat)
                u_raw = (base - p_hat) / db1
                freeze = (
                    safe_ad
                    & ((u_raw > u_max) | (u_raw < -u_max))
                    & ((u_raw > 0.0) == ((p_prev - p_hat) / db1 > 0.0))
                    & (p_hat != p_prev)
                )
                p_hat = np.where(freeze, np.clip(p_prev, -p_max, p_max), p_hat)
            u_raw = (base - p_hat) / db1
            u = np.clip(u_raw, -u_max, u_max)
            out[:, k] = u
            d = d_load
            p = pb1 * d + pb2 * d_prev
            y_next = -pa1 * y - pa2 * y_prev + pb1 * u + pb2 * u_prev_plant + p
            y_prev, y, u_prev_plant, d_prev = y, y_next, u, d
            e_prev, p_prev, u_prev, ym_prev = e, p_hat, u, ym
    return out


# -- (c2) the same batch loop through the one definition -----------------------------------------


def batch_once(
    configs: Sequence[ControllerConfig], r_all: Arr, models: Sequence[ArxModel], load_kg: float
) -> Arr:
    """(c2): :func:`law_once` and ``arx_step`` on arrays across runs; returns u."""
    n, n_ticks = len(configs), len(r_all) - 1
    g = stack([gains_of(c) for c in configs])
    pa1, pa2, pb1, pb2 = (
        np.array(col) for col in zip(*[(*md.a, *md.b) for md in models], strict=True)
    )
    d_load = -LOAD_V_PER_KG * load_kg
    y, y_prev, u_prev_plant = np.zeros(n), np.zeros(n), np.zeros(n)
    e, p_hat, u = np.zeros(n), np.zeros(n), np.zeros(n)
    d_prev = d_load
    out = np.empty((n, n_ticks))
    with np.errstate(all="ignore"):
        ym_prev = y
        for k in range(n_ticks):
            ym = y
            e, _s, p_hat, _u_raw, u = law_once(r_all[k], r_all[k + 1], ym, ym_prev, e, p_hat, u, g)
            out[:, k] = u
            y_next, _p = arx_step(y, y_prev, u, u_prev_plant, d_load, d_prev, pa1, pa2, pb1, pb2)
            y_prev, y, u_prev_plant, d_prev = y, y_next, u, d_load
            ym_prev = ym
    return out


def batch_library(
    configs: Sequence[ControllerConfig], r_all: Arr, models: Sequence[ArxModel], load_kg: float
) -> Arr:
    """(a'): ``law_batch`` and ``arx_step``, the forms ``simulate_batch`` now runs; returns u."""
    n, n_ticks = len(configs), len(r_all) - 1
    g = BatchGains.from_configs(configs, PAPER_MODEL)
    pa1, pa2, pb1, pb2 = (
        np.array(col) for col in zip(*[(*md.a, *md.b) for md in models], strict=True)
    )
    d_load = -LOAD_V_PER_KG * load_kg
    y, y_prev, u_prev_plant = np.zeros(n), np.zeros(n), np.zeros(n)
    e, p_hat, u = np.zeros(n), np.zeros(n), np.zeros(n)
    d_prev = d_load
    out = np.empty((n, n_ticks))
    with np.errstate(all="ignore"):
        ym_prev = y
        for k in range(n_ticks):
            ym = y
            e, _s, p_hat, _u_raw, u = law_batch(g, r_all[k], r_all[k + 1], ym, ym_prev, e, p_hat, u)
            out[:, k] = u
            y_next, _p = arx_step(y, y_prev, u, u_prev_plant, d_load, d_prev, pa1, pa2, pb1, pb2)
            y_prev, y, u_prev_plant, d_prev = y, y_next, u, d_load
            ym_prev = ym
    return out


# -- (b) and (c1): runs one after the other on floats --------------------------------------------


PER_TICK: dict[str, tuple[Any, Any]] = {
    "b": (SlidingModeController, InlinePlant),
    "b'": (SlidingModeController, ArxPlant),
    "c1": (OnceController, ArxPlant),
}


def per_tick(
    configs: Sequence[ControllerConfig],
    r_all: Arr,
    models: Sequence[ArxModel],
    load_kg: float,
    path: str,
) -> Arr:
    """(b), (b') or (c1): the runs one after the other on floats; returns u."""
    ctrl_cls, plant_cls = PER_TICK[path]
    n_ticks = len(r_all) - 1
    r = r_all.tolist()
    out = np.empty((len(configs), n_ticks))
    for i, (c, md) in enumerate(zip(configs, models, strict=True)):
        plant = plant_cls(md, load_kg=load_kg)
        step = ctrl_cls(c).step
        read, write = plant.read, plant.write
        row = [0.0] * n_ticks
        for k in range(n_ticks):
            u = step(r[k], r[k + 1], read())
            write(u)
            row[k] = u
        out[i] = row
    return out


def configs_for(n: int, seed: int = 0) -> list[ControllerConfig]:
    """A mix of kinds and modes, a quarter with a boundary layer, random gains."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        safe = i % 4 >= 2
        out.append(
            ControllerConfig(
                kind="asmc" if i % 2 == 0 else "smc",
                mode="safe" if safe else "paper",
                k_sw=float(rng.uniform(0.05, 1.0)),
                alpha=float(rng.uniform(0.05, 0.9)),
                phi=float(rng.uniform(0.005, 0.1)),
                boundary_layer=float(rng.uniform(0.05, 1.0)) if (safe and i % 8 >= 4) else None,
            )
        )
    return out


def interleaved(fns: dict[str, Any], repeat: int) -> dict[str, float]:
    """Best CPU time (s) of each function, the functions run in turn ``repeat`` times.

    CPU time of this process, not wall time: on a shared machine a preempted run would
    otherwise count the other processes' time.
    """
    best = dict.fromkeys(fns, math.inf)
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.process_time()
            fn()
            best[name] = min(best[name], time.process_time() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs in the batch")
    ap.add_argument("--duration", type=float, default=10.0, help="s per run (Ts = 5 ms)")
    ap.add_argument("--loop-runs", type=int, default=20, help="runs for the per-tick paths")
    ap.add_argument("--calls", type=int, default=200_000, help="calls for the step timings")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")

    ref = Reference("pure_sine", 20.0, 0.5)
    n_ticks = round(args.duration / PAPER_MODEL.Ts)
    r_all = np.array([ref.value(k * PAPER_MODEL.Ts) for k in range(n_ticks + 1)])
    configs = configs_for(args.runs)
    models = [PAPER_MODEL if i % 2 == 0 else draw_mismatch(i) for i in range(args.runs)]
    load, nl = 5.0, args.loop_runs
    batch = {
        "a": lambda: batch_two_definitions(configs, r_all, models, load),
        "a'": lambda: batch_library(configs, r_all, models, load),
        "c2": lambda: batch_once(configs, r_all, models, load),
    }
    loops = {p: (lambda p=p: per_tick(configs[:nl], r_all, models[:nl], load, p)) for p in PER_TICK}

    print("equal to (a), run by run:")
    u_a = batch["a"]()
    for name, fn in {**batch, **loops}.items():
        if name == "a":
            continue
        got = fn()
        err = float(np.max(np.abs(got - u_a[: len(got)])))
        print(f"  ({name}) max |du| = {err:.1e} V" + ("" if err <= 1e-12 else "  DIFFERS"))

    ticks = args.runs * n_ticks
    t = interleaved(batch, args.repeat)
    print(f"batch: {args.runs} runs x {args.duration:g} s = {ticks:,} ticks, best of {args.repeat}")
    for name, label in (
        ("a", "two definitions (baseline)"),
        ("a'", "law_batch + arx_step (now)"),
        ("c2", "law written once + arx_step"),
    ):
        print(
            f"  ({name:<2}) {label:<28}: {t[name]:7.3f} s  ({ticks / t[name] / 1e6:6.2f} M ticks/s)"
            f"  / (a) = {t[name] / t['a']:4.2f}"
        )
    print("  goal for one definition: / (a) <= 1.5")

    lt = nl * n_ticks
    t = interleaved(loops, args.repeat)
    print(f"per tick: {nl} runs one after the other, read -> step -> write, {lt:,} ticks")
    for name, label in (
        ("b", "step + inline plant (baseline)"),
        ("b'", "step + ArxPlant/arx_step (now)"),
        ("c1", "law written once + arx_step"),
    ):
        print(
            f"  ({name:<2}) {label:<30}: {t[name] / lt * 1e9:6.0f} ns/tick"
            f"  / (b) = {t[name] / t['b']:4.2f}"
        )
    print("  goal for one definition: / (b) <= 1.2")

    nc = args.calls
    print(f"alone, {nc:,} calls (best of {args.repeat}):")
    for label, cfg in (
        ("paper", ControllerConfig()),
        ("safe", ControllerConfig(mode="safe")),
        ("safe+Phi", ControllerConfig(mode="safe", boundary_layer=0.5)),
    ):
        sb, sc = SlidingModeController(cfg).step, OnceController(cfg).step
        t = interleaved(
            {
                "b": lambda s=sb: timeit.timeit(
                    timer=time.process_time, stmt=lambda: s(1.0, 1.01, 0.5), number=nc
                ),
                "c1": lambda s=sc: timeit.timeit(
                    timer=time.process_time, stmt=lambda: s(1.0, 1.01, 0.5), number=nc
                ),
            },
            args.repeat,
        )
        print(
            f"  law step {label:<9} (b) {t['b'] / nc * 1e9:5.0f} ns   "
            f"(c1) {t['c1'] / nc * 1e9:5.0f} ns   (c1) / (b) = {t['c1'] / t['b']:4.2f}"
        )
    pb, pc = InlinePlant(load_kg=load), ArxPlant(load_kg=load)
    t = interleaved(
        {
            "b": lambda: timeit.timeit(
                timer=time.process_time, stmt=lambda: pb.write(0.1), number=nc
            ),
            "b'": lambda: timeit.timeit(
                timer=time.process_time, stmt=lambda: pc.write(0.1), number=nc
            ),
        },
        args.repeat,
    )
    tb, tn = t["b"], t["b'"]
    print(
        f"  plant write: inline (b) {tb / nc * 1e9:5.0f} ns   ArxPlant/arx_step (b') "
        f"{tn / nc * 1e9:5.0f} ns   (b') / (b) = {tn / tb:4.2f}"
    )
    # Each plant with its own controller (the loop stays closed and finite), k advancing.
    cb, cc = (SlidingModeController(ControllerConfig(mode="safe")) for _ in range(2))
    kb, kc = itertools.count(), itertools.count()
    t = interleaved(
        {
            "b": lambda: timeit.timeit(
                timer=time.process_time, stmt=lambda: tick(next(kb), pb, cb, ref), number=nc
            ),
            "b'": lambda: timeit.timeit(
                timer=time.process_time, stmt=lambda: tick(next(kc), pc, cc, ref), number=nc
            ),
        },
        args.repeat,
    )
    assert math.isfinite(pb.theta_true) and pb.theta_true == pc.theta_true
    tb, tn = t["b"], t["b'"]
    print(
        f"  live tick (loop.tick): inline plant (b) {tb / nc * 1e9:5.0f} ns   ArxPlant/arx_step "
        f"(b') {tn / nc * 1e9:5.0f} ns   (b') / (b) = {tn / tb:4.2f}"
    )


if __name__ == "__main__":
    main()
