"""Frequency responses: measured from sampled input and output, and of an ARX model.

The estimate is the empirical transfer function estimate (ETFE): the ratio of the output's
DFT to the input's over the whole record, ``H(f_k) = Y(f_k) / X(f_k)``, at the DFT bins
``f_k = k / (N Ts)`` inside the excited band only -- for a chirp its swept band, for any other
input the bins holding at least :data:`EXCITED_FRACTION` of the input's largest power there.

Why a ratio of whole-record DFTs rather than Welch's H1 (``S_xy / S_xx`` over segments): a
chirp is not stationary, each Welch segment sees only part of the sweep, and its windows do not
commute with a resonant plant; on a 40 s sweep of a second-order system (zeta 0.2) H1 is off by
1.5-2.6 dB at every segment length tried, the ETFE by at most 0.4 dB. What remains in the ETFE
is exact and known: the plant's state at the end of the record is not its state at the start,
so ``Y = G X + T`` with a transient ``T = C(q^-1) / A(q^-1)`` (a few per cent of ``G X``, less
as the record grows, nothing for a periodic input in steady state). A run's estimate therefore
fades both signals out over the last :data:`TAPER_FRACTION` of the record (a half cosine) and
keeps only the band the chirp swept before the fade: on that 40 s sweep the error falls from
0.39 dB / 2.9 deg to 0.04 dB / 0.2 deg (the fade does not commute with the plant either, but it
is slow against the plant's decay, and the frequencies swept under it are left out).

The coherence is local: over the :data:`COHERENCE_BINS` neighbouring bins, the share of the
output's power that the input explains through a response varying linearly across them,
``1 - sum |Y - (g0 + g1 r) X|^2 / sum |Y|^2`` with ``g0``, ``g1`` fitted by least squares (for
a response constant across the bins this is the usual ``|sum X* Y|^2 / (sum |X|^2 sum |Y|^2)``).
It is 1 where the output is the input through a linear system, lower where noise, a
nonlinearity or the transient take part. It is a quality figure; the estimate itself is not
smoothed (a smoothed ETFE flattens a resonance).

Pure numerics: arrays in, arrays out; the server reads the samples and calls it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .model import ArxModel
from .references import Reference

__all__ = [
    "COHERENCE_BINS",
    "EXCITED_FRACTION",
    "MIN_BINS",
    "TAPER_FRACTION",
    "FrequencyResponse",
    "FrequencyResponseError",
    "RunResponse",
    "chirp_band",
    "estimate",
    "model_response",
    "run_response",
]

#: Neighbouring DFT bins (odd) over which the coherence is formed.
COHERENCE_BINS = 5
#: Outside a chirp, a bin is excited when its input power is at least this share of the
#: largest in the band.
EXCITED_FRACTION = 1e-2
#: Share of a run's record faded out at its end (:func:`run_response`).
TAPER_FRACTION = 0.2
#: Fewest excited bins an estimate needs (a shorter record has too coarse a resolution).
MIN_BINS = 8


class FrequencyResponseError(ValueError):
    """The samples cannot give a frequency response; ``field`` names what is wrong."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)


@dataclass(frozen=True)
class FrequencyResponse:
    """A frequency response on a grid of frequencies.

    Attributes
    ----------
    freq_hz : ndarray
        Frequencies (Hz), ascending.
    response : ndarray of complex
        The complex response (output unit per input unit).
    coherence : ndarray or None
        Magnitude-squared coherence in [0, 1] (None for a model).
    """

    freq_hz: NDArray[np.float64]
    response: NDArray[np.complex128]
    coherence: NDArray[np.float64] | None = None

    @property
    def magnitude_db(self) -> NDArray[np.float64]:
        """``20 log10 |H|`` (dB)."""
        with np.errstate(divide="ignore"):
            return np.asarray(20.0 * np.log10(np.abs(self.response)), dtype=np.float64)

    @property
    def phase_deg(self) -> NDArray[np.float64]:
        """The phase of ``H``, unwrapped along the frequencies (deg)."""
        return np.asarray(np.degrees(np.unwrap(np.angle(self.response))), dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """``{"freq_hz", "magnitude_db", "phase_deg", "coherence"}`` as lists (JSON)."""
        return {
            "freq_hz": self.freq_hz.tolist(),
            "magnitude_db": self.magnitude_db.tolist(),
            "phase_deg": self.phase_deg.tolist(),
            "coherence": None if self.coherence is None else self.coherence.tolist(),
        }


def chirp_band(reference: Reference, duration_s: float) -> tuple[float, float]:
    """The band a chirp sweeps over a record of ``duration_s`` from its t = 0 (Hz).

    Parameters
    ----------
    reference : Reference
        A ``chirp``: its frequency goes linearly from ``freq_hz`` to ``freq_end_hz`` over
        ``chirp_duration_s``, then stays at ``freq_end_hz``.
    duration_s : float
        Length of the record (s).

    Returns
    -------
    tuple of float
        ``(lo, hi)``, ascending (a chirp may sweep down).
    """
    if reference.kind != "chirp":
        raise FrequencyResponseError("reference", f"a {reference.kind} reference is not a chirp")
    f0, f1, T = reference.freq_hz, reference.freq_end_hz, reference.chirp_duration_s
    f_end = f0 + (f1 - f0) * min(max(duration_s, 0.0), T) / T
    return (min(f0, f_end), max(f0, f_end))


def _local_coherence(
    X: NDArray[np.complex128], Y: NDArray[np.complex128], width: int
) -> NDArray[np.float64]:
    """Per bin, the share of ``sum |Y|^2`` over ``width`` bins that ``(g0 + g1 r) X`` explains.

    ``r`` is the offset from the centre bin and ``g0``, ``g1`` are fitted by least squares in
    each window (sliding sums, no loop): an ordinary coherence over neighbouring bins would
    count the response's own change across them (at a resonance) as incoherence.
    """
    h = width // 2
    r = np.arange(-h, h + 1, dtype=np.float64)

    def ssum(v: NDArray[Any], wgt: NDArray[np.float64]) -> NDArray[Any]:
        # sum over j of v[k + j] wgt[j], j = -h..h (a correlation; "same" keeps the bins)
        return np.convolve(v, wgt[::-1], mode="same")

    pxx = np.abs(X) ** 2
    s0, s1, s2 = ssum(pxx, np.ones_like(r)), ssum(pxx, r), ssum(pxx, r * r)
    c0, c1 = ssum(np.conj(X) * Y, np.ones_like(r)), ssum(np.conj(X) * Y, r)
    syy = ssum(np.abs(Y) ** 2, np.ones_like(r))
    det = s0 * s2 - s1 * s1
    with np.errstate(divide="ignore", invalid="ignore"):
        g0 = (s2 * c0 - s1 * c1) / det
        g1 = (s0 * c1 - s1 * c0) / det
        # explained power of the least-squares fit: Re(conj(g) . c) summed over both terms
        explained = np.real(np.conj(g0) * c0 + np.conj(g1) * c1)
        coh = explained / syy
    return np.asarray(np.clip(np.nan_to_num(coh, nan=0.0), 0.0, 1.0), dtype=np.float64)


def estimate(
    x: ArrayLike,
    y: ArrayLike,
    Ts: float,
    band_hz: tuple[float, float] | None = None,
    taper_s: float = 0.0,
) -> FrequencyResponse:
    """The ETFE ``Y / X`` of a record at the excited DFT bins (module docstring).

    Parameters
    ----------
    x, y : array_like
        Input and output, one value per tick, the same length, finite.
    Ts : float
        Sample time (s).
    band_hz : tuple of float, optional
        ``(lo, hi)`` (Hz): keep the bins inside it (a chirp's band, :func:`chirp_band`). Without
        it, the bins between 0 (excluded) and Nyquist whose input power is at least
        :data:`EXCITED_FRACTION` of the largest.
    taper_s : float
        Fade both signals out over the record's last ``taper_s`` seconds, ``(1 + cos) / 2``
        (0: none), which takes most of the end-of-record transient away. Each signal's
        first value is subtracted first (module docstring).

    Returns
    -------
    FrequencyResponse
        At the kept bins, with the coherence over :data:`COHERENCE_BINS` bins.

    Raises
    ------
    FrequencyResponseError
        Mismatched or non-finite samples, a bad band, or fewer than :data:`MIN_BINS` bins (the
        record is too short for the band).

    Examples
    --------
    >>> x = np.random.default_rng(0).normal(size=400)        # 2 s of white noise
    >>> fr = estimate(x, 0.5 * x, 0.005, band_hz=(1.0, 10.0))  # y = x / 2
    >>> fr.freq_hz[:3].tolist(), round(float(fr.magnitude_db.max()), 3)
    ([1.0, 1.5, 2.0], -6.021)
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if xa.ndim != 1 or xa.shape != ya.shape:
        raise FrequencyResponseError(
            "samples", f"input and output must be 1-D of one length (got {xa.shape}, {ya.shape})"
        )
    if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        raise FrequencyResponseError("samples", "the samples hold a non-finite value")
    if not (math.isfinite(Ts) and Ts > 0.0):
        raise FrequencyResponseError("Ts", f"Ts must be > 0 s (got {Ts})")
    n = xa.size
    if not (math.isfinite(taper_s) and 0.0 <= taper_s < n * Ts):
        raise FrequencyResponseError(
            "taper_s", f"taper_s must be in [0, {n * Ts:.6g}) s, the record (got {taper_s})"
        )
    # The operating point the record starts at (an offset of the angle, the command holding it)
    # goes first: a constant touches only the 0 Hz bin, never kept, but under the fade it would
    # leak into the low bins. The first values, not the means: a record that starts at rest
    # then starts from zero, with no step put in (the mean would add one, and its transient).
    xa = xa - xa[0]
    ya = ya - ya[0]
    nt = round(taper_s / Ts)
    if nt > 0:
        fade = np.ones(n)
        fade[n - nt :] = 0.5 * (1.0 + np.cos(math.pi * np.arange(nt) / nt))
        xa = xa * fade
        ya = ya * fade
    X = np.fft.rfft(xa)
    Y = np.fft.rfft(ya)
    X[0] = Y[0] = 0.0  # the offsets: out of the coherence's sums as well
    f = np.fft.rfftfreq(n, Ts)
    pxx = np.abs(X) ** 2
    if band_hz is not None:
        lo, hi = (float(v) for v in band_hz)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
            raise FrequencyResponseError("band_hz", f"band_hz must be 0 <= lo < hi (got {band_hz})")
        keep = (f >= lo) & (f <= hi) & (f > 0.0)
    else:
        inner = f > 0.0
        peak = float(pxx[inner].max()) if np.any(inner) else 0.0
        keep = inner & (pxx >= EXCITED_FRACTION * peak) & (peak > 0.0)
    keep &= pxx > 0.0
    if int(keep.sum()) < MIN_BINS:
        raise FrequencyResponseError(
            "samples",
            f"{n} samples ({n * Ts:.3g} s) resolve {int(keep.sum())} frequencies in the excited "
            f"band at {1.0 / (n * Ts):.3g} Hz apart; at least {MIN_BINS} are needed: record longer",
        )
    coh = _local_coherence(X, Y, COHERENCE_BINS)
    return FrequencyResponse(
        freq_hz=f[keep].astype(np.float64),
        response=(Y[keep] / X[keep]).astype(np.complex128),
        coherence=coh[keep].astype(np.float64),
    )


def model_response(model: ArxModel, freq_hz: ArrayLike) -> FrequencyResponse:
    """The response of an ARX model at ``freq_hz``: ``B(z^-1) / A(z^-1)`` at ``z = e^{j w Ts}``.

    ``y_{k+1} = -a1 y_k - ... + b1 u_k + b2 u_{k-1} + ...`` is
    ``G(z) = (b1 z^-1 + b2 z^-2 + ...) / (1 + a1 z^-1 + a2 z^-2 + ...)``.

    Parameters
    ----------
    model : ArxModel
        The model (deg/V for the plant's).
    freq_hz : array_like
        Frequencies (Hz), below Nyquist ``1 / (2 Ts)``.

    Returns
    -------
    FrequencyResponse
        Without a coherence.

    Examples
    --------
    >>> m = ArxModel(a=(-0.5,), b=(0.5,), Ts=0.005)   # static gain 1
    >>> round(float(model_response(m, [0.0]).magnitude_db[0]), 12)
    0.0
    """
    f = np.asarray(freq_hz, dtype=np.float64).ravel()
    zinv = np.exp(-2j * math.pi * f * model.Ts)
    num = sum(bi * zinv ** (i + 1) for i, bi in enumerate(model.b))
    den = 1.0 + sum(ai * zinv ** (i + 1) for i, ai in enumerate(model.a))
    return FrequencyResponse(f, np.asarray(num / den, dtype=np.complex128), None)


@dataclass(frozen=True)
class RunResponse:
    """A closed-loop run's responses over its chirp's band.

    Attributes
    ----------
    band_hz : tuple of float
        The band swept before the fade at the record's end (Hz).
    n : int
        Samples used (from the run's first tick).
    taper_s : float
        Length of the fade (s), :data:`TAPER_FRACTION` of the record.
    closed_loop : FrequencyResponse
        Reference to angle, r -> theta (deg/deg).
    plant : FrequencyResponse
        Command to angle, u -> theta (deg/V).
    """

    band_hz: tuple[float, float]
    n: int
    taper_s: float
    closed_loop: FrequencyResponse
    plant: FrequencyResponse


def run_response(
    columns: Mapping[str, ArrayLike], Ts: float, reference: Reference, n: int | None = None
) -> RunResponse:
    """The closed loop r -> theta and the plant u -> theta of a run that followed a chirp.

    Parameters
    ----------
    columns : mapping
        Trace columns ``ref`` (deg), ``theta`` (deg) and ``u`` (V) from the run's first tick,
        where the chirp's t = 0 is.
    Ts : float
        Sample time (s).
    reference : Reference
        The chirp the run followed (its band, :func:`chirp_band`).
    n : int, optional
        Use only the first ``n`` samples (e.g. up to a reference change).

    Returns
    -------
    RunResponse
        Both estimates on the DFT bins of the record inside the band swept before the last
        :data:`TAPER_FRACTION` of it, where both signals are faded out.

    Raises
    ------
    FrequencyResponseError
        Not a chirp, too short a record, non-finite samples.
    """
    cols = {c: np.asarray(columns[c], dtype=np.float64) for c in ("ref", "theta", "u")}
    m = len(cols["ref"]) if n is None else min(int(n), len(cols["ref"]))
    cols = {c: v[:m] for c, v in cols.items()}
    taper = round(TAPER_FRACTION * m) * Ts
    band = chirp_band(reference, m * Ts - taper)
    return RunResponse(
        band_hz=band,
        n=m,
        taper_s=taper,
        closed_loop=estimate(cols["ref"], cols["theta"], Ts, band, taper),
        plant=estimate(cols["u"], cols["theta"], Ts, band, taper),
    )
