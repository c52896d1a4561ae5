"""Excitation for identification: PRBS and multisine commands around P0, and the open-loop run.

The command sequences are small (a few tenths of a volt) so that the rig stays near the working
point the linear model describes; :func:`run_excitation` applies one to a plant, one value per
tick, and records it as a :class:`~pam_control.simulate.Trace`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import max_len_seq

from ..plants.base import Plant
from ..simulate import Trace
from ..valves import U_MAX_V, valve_voltages

__all__ = ["EXCITATIONS", "design_excitation", "run_excitation"]

EXCITATIONS = ("prbs", "multisine")

#: Feedback taps (1-based) of maximum-length LFSRs, by register length.
_LFSR_TAPS: dict[int, tuple[int, ...]] = {
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    8: (8, 6, 5, 4),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    12: (12, 11, 10, 4),
    13: (13, 12, 11, 8),
    14: (14, 13, 12, 2),
    15: (15, 14),
    16: (16, 15, 13, 4),
    17: (17, 14),
    18: (18, 11),
}


def design_excitation(
    kind: str,
    n: int,
    amplitude_v: float,
    seed: int | None = 0,
    Ts: float = 0.005,
    clock_s: float = 0.05,
    band_hz: tuple[float, float] = (0.05, 4.0),
) -> NDArray[np.float64]:
    """An input signal for identification around P0 (zero mean, ``|u| <= amplitude_v``).

    Parameters
    ----------
    kind : {"prbs", "multisine"}
        ``prbs``: a maximum-length pseudo-random binary sequence of +/- ``amplitude_v``, each bit
        held ``clock_s`` (rounded to whole ticks), its register started from a state drawn from
        ``seed``. ``multisine``: the sum of equal-amplitude sines on the harmonics of
        ``1 / (n Ts)`` within ``band_hz``, random phases from ``seed`` (best crest factor of 20
        draws), scaled to a peak of ``amplitude_v``.
    n : int
        Number of ticks (>= 16).
    amplitude_v : float
        Peak command (V), in (0, 2]; keep it small so the valves stay linear.
    seed : int or None
        Seed of the register state / phases.
    Ts : float
        Sample time (s).
    clock_s : float
        PRBS bit time (s), >= Ts. A bit time of several ticks puts the power where a slow joint
        responds (below ~0.44 / clock_s Hz).
    band_hz : tuple of float
        Multisine band (Hz).

    Returns
    -------
    ndarray
        ``n`` commands in volts.

    Raises
    ------
    ValueError
        For an unknown kind or an out-of-range argument (the message names it).
    """
    if kind not in EXCITATIONS:
        raise ValueError(f"excitation must be one of {', '.join(EXCITATIONS)} (got {kind!r})")
    if not (isinstance(n, int) and n >= 16):
        raise ValueError(f"n must be an integer >= 16 ticks (got {n!r})")
    if not (math.isfinite(amplitude_v) and 0.0 < amplitude_v <= U_MAX_V):
        raise ValueError(f"amplitude_v must be in (0, {U_MAX_V}] V (got {amplitude_v})")
    if not (math.isfinite(Ts) and Ts > 0.0):
        raise ValueError(f"Ts must be > 0 s (got {Ts})")
    rng = np.random.default_rng(seed)
    if kind == "prbs":
        if not (math.isfinite(clock_s) and clock_s >= Ts):
            raise ValueError(f"clock_s must be >= Ts = {Ts} s (got {clock_s})")
        clock = max(1, round(clock_s / Ts))
        n_bits = -(-n // clock)
        nreg = min(max(5, math.ceil(math.log2(n_bits + 1))), max(_LFSR_TAPS))
        bits = _mls(nreg, n_bits, int(rng.integers(1, 2**nreg)))
        u = np.repeat(2.0 * bits - 1.0, clock)[:n]
        return amplitude_v * u
    lo, hi = band_hz
    f0 = 1.0 / (n * Ts)
    if not (0.0 < lo < hi and hi < 0.5 / Ts):
        raise ValueError(f"band_hz must satisfy 0 < lo < hi < {0.5 / Ts} Hz (got {band_hz})")
    harmonics = np.arange(max(1, math.ceil(lo / f0)), math.floor(hi / f0) + 1)
    if harmonics.size == 0:
        raise ValueError(f"no harmonic of {f0:.4g} Hz within band_hz {band_hz}: run longer")
    t = np.arange(n) * Ts
    best: NDArray[np.float64] | None = None
    best_crest = math.inf
    for _ in range(20):
        ph = rng.uniform(0.0, 2.0 * math.pi, harmonics.size)
        x = np.sin(2.0 * math.pi * f0 * np.outer(t, harmonics) + ph).sum(axis=1)
        crest = float(np.max(np.abs(x)) / np.sqrt(np.mean(x * x)))
        if crest < best_crest:
            best, best_crest = x, crest
    assert best is not None
    return amplitude_v * best / float(np.max(np.abs(best)))


def _mls(nreg: int, length: int, state: int) -> NDArray[np.float64]:
    """``length`` bits (0/1) of the maximum-length sequence of an ``nreg``-bit Fibonacci LFSR.

    Bit ``i`` of the register is ``(state >> i) & 1``; each tick outputs bit 0, shifts right and
    puts the XOR of the taps ``t`` of :data:`_LFSR_TAPS` (bit ``nreg - t``) in at the top. That is
    :func:`scipy.signal.max_len_seq` with the taps given as offsets ``nreg - t`` from the output
    bit (tap ``nreg`` is the output bit itself, which scipy always includes).
    """
    offsets = [nreg - t for t in _LFSR_TAPS[nreg] if t != nreg]
    bits = [(state >> i) & 1 for i in range(nreg)]
    seq, _ = max_len_seq(nreg, state=bits, length=length, taps=offsets)
    return seq.astype(np.float64)


def run_excitation(plant: Plant, u: ArrayLike) -> Trace:
    """Apply the open-loop command sequence ``u`` (V) to ``plant``, one value per tick.

    The plant is not reset (reset it first for a run from rest). Returns a trace in the contract's
    columns: ``theta`` the reading, ``u`` and ``u_raw`` the command, ``u1, u2`` eq. (2);
    ``ref, e, s, p_hat`` are NaN (no controller).
    """
    ua = np.asarray(u, dtype=float)
    if ua.ndim != 1 or not np.all(np.isfinite(ua)):
        raise ValueError("u must be a 1-D array of finite volts")
    n = ua.size
    theta = np.empty(n)
    p_true = np.empty(n)
    load = np.empty(n)
    u1 = np.empty(n)
    u2 = np.empty(n)
    for k, uk in enumerate(ua.tolist()):
        theta[k] = plant.read()
        p_true[k] = plant.p_true
        load[k] = plant.load_kg
        plant.write(uk)
        u1[k], u2[k] = valve_voltages(uk)
    Ts = plant.Ts
    nan = np.full(n, np.nan)
    cols: dict[str, NDArray[Any]] = {
        "k": np.arange(n, dtype=np.int64),
        "t": np.arange(n) * Ts,
        "ref": nan,
        "theta": theta,
        "e": nan.copy(),
        "s": nan.copy(),
        "p_hat": nan.copy(),
        "u_raw": ua.copy(),
        "u": ua.copy(),
        "u1": u1,
        "u2": u2,
        "load_kg": load,
        "p_true": p_true,
    }
    return Trace(cols, Ts, {"plant": plant.name, "excitation": "open loop"})
