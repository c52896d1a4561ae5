"""Reference trajectories r(t) in degrees.

Every kind is ``offset_deg + amplitude_deg * shape(t)``:

=========== ===================================================================================
kind        shape(t)
=========== ===================================================================================
pure_sine   sin(2 pi f t)                                              (eq. 24)
mixed_sine  sin(2 pi f t) + 0.64 sin(pi f t): 20 and 12.8 deg at A = 20 (eq. 25)
step        0 before ``step_time_s``, 1 from it on
square      +1 on the first half of each period 1/f, -1 on the second
triangle    (2/pi) asin(sin(2 pi f t)): peak 1, in phase with the sine
chirp       sin(phase), frequency rising linearly from f to ``freq_end_hz`` over
            ``chirp_duration_s``, then held
constant    1
table       ``table(t)`` (deg): the points ``((t0, r0), (t1, r1), ...)`` of ``table``, linearly
            interpolated, held before the first and after the last (a recorded or designed
            trajectory, e.g. from a CSV file: :func:`read_table_csv`); ``r = offset_deg +
            table(t)``: the table is in degrees, ``amplitude_deg`` is not used (as ``freq_hz``
            is not by a step)
=========== ===================================================================================

Names with a hyphen (``pure-sine``, the CLI's spelling) are accepted as well.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

if TYPE_CHECKING:  # numpy is imported where a batch of times is evaluated (values)
    import numpy as np
    from numpy.typing import NDArray

__all__ = [
    "FREQ_MAX_HZ",
    "FREQ_MIN_HZ",
    "KINDS",
    "TABLE_MAX_POINTS",
    "Blend",
    "RampIn",
    "Reference",
    "ReferenceError",
    "Trajectory",
    "read_table_csv",
]

RefKind = Literal[
    "pure_sine", "mixed_sine", "step", "square", "triangle", "chirp", "constant", "table"
]
KINDS: tuple[str, ...] = (
    "pure_sine",
    "mixed_sine",
    "step",
    "square",
    "triangle",
    "chirp",
    "constant",
    "table",
)
#: Most points a ``table`` reference holds: its JSON (about 25 bytes a point) fits the server's
#: 64 KB request bodies, and the loop process takes it in well under a tick (measured: 100,000
#: points stalled the loop ~50 ms and skipped 156 ticks). Linear interpolation between them:
#: 2000 points are 200 s at 10 points a second.
TABLE_MAX_POINTS = 2000
FREQ_MIN_HZ = 0.01
FREQ_MAX_HZ = 5.0
_TWO_PI = 2.0 * math.pi


class ReferenceError(ValueError):
    """A reference setting is out of bounds; ``field`` names it."""

    def __init__(self, field: str, value: object, bound: str) -> None:
        self.field = field
        self.value = value
        self.bound = bound
        super().__init__(f"{field} must be {bound} (got {value!r})")


def _finite(field: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ReferenceError(field, value, "a finite number")
    return float(value)


@dataclass(frozen=True)
class Reference:
    """A reference trajectory.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS` (hyphens accepted).
    amplitude_deg : float
        Amplitude A in degrees (>= 0).
    freq_hz : float
        Frequency f in Hz, within [0.01, 5]; the start frequency for a chirp.
    offset_deg : float
        Constant offset in degrees.
    step_time_s : float
        Time of the step for ``step`` (s, >= 0).
    freq_end_hz : float
        Final frequency of a ``chirp`` (Hz, within [0.01, 5]).
    chirp_duration_s : float
        Sweep time of a ``chirp`` (s, > 0).
    table : tuple of (float, float)
        The points ``(t (s), r (deg))`` of a ``table``, t strictly increasing, at most
        :data:`TABLE_MAX_POINTS`; empty for every other kind.

    Examples
    --------
    >>> Reference("mixed-sine", 20.0, 0.25).value(1.0)  # 20 sin(pi/2) + 12.8 sin(pi/4)
    29.050966799187808
    """

    kind: str = "pure_sine"
    amplitude_deg: float = 20.0
    freq_hz: float = 0.1
    offset_deg: float = 0.0
    step_time_s: float = 1.0
    freq_end_hz: float = 1.0
    chirp_duration_s: float = 20.0
    table: tuple[tuple[float, float], ...] = ()
    _tt: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)
    _ty: tuple[float, ...] = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        kind = str(self.kind).replace("-", "_")
        if kind not in KINDS:
            raise ReferenceError("kind", self.kind, "one of " + ", ".join(KINDS))
        object.__setattr__(self, "kind", kind)
        amp = _finite("amplitude_deg", self.amplitude_deg)
        if amp < 0.0:
            raise ReferenceError("amplitude_deg", amp, ">= 0")
        object.__setattr__(self, "amplitude_deg", amp)
        object.__setattr__(self, "offset_deg", _finite("offset_deg", self.offset_deg))
        for name in ("freq_hz", "freq_end_hz"):
            f = _finite(name, getattr(self, name))
            if not FREQ_MIN_HZ <= f <= FREQ_MAX_HZ:
                raise ReferenceError(name, f, f"in [{FREQ_MIN_HZ}, {FREQ_MAX_HZ}] Hz")
            object.__setattr__(self, name, f)
        st = _finite("step_time_s", self.step_time_s)
        if st < 0.0:
            raise ReferenceError("step_time_s", st, ">= 0 s")
        object.__setattr__(self, "step_time_s", st)
        cd = _finite("chirp_duration_s", self.chirp_duration_s)
        if cd <= 0.0:
            raise ReferenceError("chirp_duration_s", cd, "> 0 s")
        object.__setattr__(self, "chirp_duration_s", cd)
        self._check_table()

    def _check_table(self) -> None:
        pts = self.table
        if pts is None:  # a JSON null: none
            pts = ()
            object.__setattr__(self, "table", ())
        if self.kind != "table":
            if pts:
                raise ReferenceError("table", "(points)", f"absent for a {self.kind} reference")
            return
        if isinstance(pts, str | bytes) or not hasattr(pts, "__len__"):
            raise ReferenceError("table", pts, "a list of [t_s, deg] points")
        if not 1 <= len(pts) <= TABLE_MAX_POINTS:
            raise ReferenceError("table", f"{len(pts)} points", f"1 to {TABLE_MAX_POINTS} points")
        tt: list[float] = []
        ty: list[float] = []
        for i, p in enumerate(pts):
            if isinstance(p, str | bytes) or not hasattr(p, "__len__") or len(p) != 2:
                raise ReferenceError(f"table[{i}]", p, "a point [t_s, deg]")
            t = _finite(f"table[{i}][0]", p[0])
            r = _finite(f"table[{i}][1]", p[1])
            if t < 0.0 or (tt and t <= tt[-1]):
                bound = ">= 0 s" if not tt else f"> the previous point's t ({tt[-1]:g} s)"
                raise ReferenceError(f"table[{i}][0]", t, bound)
            tt.append(t)
            ty.append(r)
        object.__setattr__(self, "table", tuple(zip(tt, ty, strict=True)))
        object.__setattr__(self, "_tt", tuple(tt))
        object.__setattr__(self, "_ty", tuple(ty))

    def _table_value(self, t: float) -> float:
        tt, ty = self._tt, self._ty
        if t <= tt[0]:
            return ty[0]
        if t >= tt[-1]:
            return ty[-1]
        i = bisect.bisect_right(tt, t)  # tt[i - 1] <= t < tt[i]
        t0, t1 = tt[i - 1], tt[i]
        return ty[i - 1] + (ty[i] - ty[i - 1]) * (t - t0) / (t1 - t0)

    @property
    def peak_deg(self) -> float:
        """The largest |r(t)| the trajectory reaches (deg)."""
        if self.kind == "table":
            return max(abs(self.offset_deg + r) for r in self._ty)
        scale = 1.64 if self.kind == "mixed_sine" else 1.0
        return abs(self.offset_deg) + scale * self.amplitude_deg

    @property
    def period_s(self) -> float:
        """Period of the trajectory's fundamental (s); for mixed sine that of sin(pi f t)."""
        if self.kind == "mixed_sine":
            return 2.0 / self.freq_hz
        if self.kind == "table":  # the table's span (one sample time for a single point)
            return max(self._tt[-1] - self._tt[0], 0.005)
        return 1.0 / self.freq_hz

    def value(self, t: float) -> float:
        """r(t) in degrees at time ``t`` (s), with Python floats (per-tick use)."""
        k = self.kind
        f = self.freq_hz
        if k == "pure_sine":
            shape = math.sin(_TWO_PI * f * t)
        elif k == "mixed_sine":
            shape = math.sin(_TWO_PI * f * t) + 0.64 * math.sin(math.pi * f * t)
        elif k == "constant":
            shape = 1.0
        elif k == "step":
            shape = 1.0 if t >= self.step_time_s else 0.0
        elif k == "square":
            shape = 1.0 if (t * f) % 1.0 < 0.5 else -1.0
        elif k == "triangle":
            x = math.sin(_TWO_PI * f * t)
            shape = (2.0 / math.pi) * math.asin(max(-1.0, min(1.0, x)))
        elif k == "table":
            return self.offset_deg + self._table_value(t)
        else:  # chirp
            shape = math.sin(self._chirp_phase(t))
        return self.offset_deg + self.amplitude_deg * shape

    def _chirp_phase(self, t: float) -> float:
        f0, f1, T = self.freq_hz, self.freq_end_hz, self.chirp_duration_s
        if t <= T:
            return _TWO_PI * (f0 * t + 0.5 * (f1 - f0) * t * t / T)
        return _TWO_PI * (f0 * T + 0.5 * (f1 - f0) * T + f1 * (t - T))

    def values(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """r(t) for an array of times (s), vectorised; equals :meth:`value` element-wise."""
        import numpy as np

        t = np.asarray(t, dtype=float)
        k = self.kind
        f = self.freq_hz
        if k == "pure_sine":
            shape = np.sin(_TWO_PI * f * t)
        elif k == "mixed_sine":
            shape = np.sin(_TWO_PI * f * t) + 0.64 * np.sin(math.pi * f * t)
        elif k == "constant":
            shape = np.ones_like(t)
        elif k == "step":
            shape = (t >= self.step_time_s).astype(float)
        elif k == "square":
            shape = np.where(np.mod(t * f, 1.0) < 0.5, 1.0, -1.0)
        elif k == "triangle":
            shape = (2.0 / math.pi) * np.arcsin(np.clip(np.sin(_TWO_PI * f * t), -1.0, 1.0))
        elif k == "table":
            return self.offset_deg + np.interp(t, np.asarray(self._tt), np.asarray(self._ty))
        else:
            shape = np.sin(np.array([self._chirp_phase(float(x)) for x in t.ravel()])).reshape(
                t.shape
            )
        return self.offset_deg + self.amplitude_deg * shape

    def to_dict(self) -> dict[str, object]:
        """The contract's JSON form (``table`` only for a table reference)."""
        out: dict[str, object] = {
            "kind": self.kind,
            "amplitude_deg": self.amplitude_deg,
            "freq_hz": self.freq_hz,
            "offset_deg": self.offset_deg,
            "step_time_s": self.step_time_s,
            "freq_end_hz": self.freq_end_hz,
            "chirp_duration_s": self.chirp_duration_s,
        }
        if self.kind == "table":
            out["table"] = [list(p) for p in self.table]
        return out


def read_table_csv(source: str | Path) -> tuple[tuple[float, float], ...]:
    """The points of a ``table`` reference from a CSV file: two columns, t (s) and r (deg).

    A first row that is not numbers is a header: its columns may be named ``t`` / ``t_s`` and
    ``ref`` / ``deg`` / ``r`` (then any column order, others ignored, e.g. a trace CSV of ours);
    without names the first two columns are used. Blank lines and lines starting with ``#`` are
    skipped.

    Parameters
    ----------
    source : str or Path
        The file.

    Returns
    -------
    tuple of (float, float)

    Raises
    ------
    ReferenceError
        A cell that is not a number (named by its line), or no points; the points' order and
        count are checked by :class:`Reference`.
    OSError
        The file cannot be read.
    """
    text = Path(source).read_text(encoding="utf-8")
    rows = [
        r
        for r in csv.reader(io.StringIO(text))
        if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")
    ]
    if not rows:
        raise ReferenceError("table", str(source), "a CSV file with t_s, deg rows")
    it, ir, start = 0, 1, 0
    head = [c.strip().lower() for c in rows[0]]
    try:
        float(head[0])
    except ValueError:
        start = 1
        names_t = [i for i, c in enumerate(head) if c in ("t", "t_s", "time", "time_s")]
        names_r = [i for i, c in enumerate(head) if c in ("ref", "deg", "r", "ref_deg", "r_deg")]
        if names_t and names_r:
            it, ir = names_t[0], names_r[0]
    pts: list[tuple[float, float]] = []
    for n, row in enumerate(rows[start:], start + 1):
        try:
            pts.append((float(row[it]), float(row[ir])))
        except (ValueError, IndexError):
            raise ReferenceError(
                "table", f"{source} row {n}: {','.join(row)}", "numbers t_s, deg"
            ) from None
    if not pts:
        raise ReferenceError("table", str(source), "at least one t_s, deg row")
    return tuple(pts)


class Trajectory(Protocol):
    """Anything the tick can follow: r(t) in degrees at time t (s)."""

    def value(self, t: float) -> float:
        """r(t) (deg)."""
        ...


class RampIn:
    """A reference that ramps in from where the joint is: no step at a start.

    ``r(t) = start + (base(t) - start) w(t / ramp_s)`` with the quintic blend
    ``w(x) = 10 x^3 - 15 x^4 + 6 x^5`` (w, w' and w'' continuous, 0 at x = 0 and 1 - 0 - 0 at
    x = 1), then ``base(t)`` from ``ramp_s`` on. So r starts at ``start_deg`` with zero rate and
    acceleration, and a feedforward computed from r'' has no kick.

    Parameters
    ----------
    base : Trajectory
        The reference to ramp into.
    start_deg : float
        The angle at the start (deg), normally the measured one.
    ramp_s : float
        Ramp duration (s), >= 0 (0: no ramp).
    """

    __slots__ = ("base", "ramp_s", "start_deg")

    def __init__(self, base: Trajectory, start_deg: float, ramp_s: float) -> None:
        if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
            raise ReferenceError("ramp_s", ramp_s, ">= 0 s")
        if not math.isfinite(start_deg):
            raise ReferenceError("start_deg", start_deg, "finite")
        self.base = base
        self.start_deg = float(start_deg)
        self.ramp_s = float(ramp_s)

    def value(self, t: float) -> float:
        """r(t) (deg)."""
        r = self.base.value(t)
        T = self.ramp_s
        if t >= T:
            return r
        if t <= 0.0:
            return self.start_deg
        x = t / T
        w = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
        return self.start_deg + (r - self.start_deg) * w


class Blend:
    """A reference change without a step: ``old`` into ``new`` over ``[t0, t0 + T]`` (s).

    ``r(t) = old(t) + (new(t) - old(t)) w((t - t0) / T)``, ``w`` the quintic of :class:`RampIn`,
    both trajectories on the same (run) clock: r, r' and r'' are continuous at both ends (w, w'
    and w'' vanish at 0 and w', w'' at 1), so neither the reference nor a feedforward computed
    from it kicks. From ``t0 + T`` on it is ``new(t)``; ``T = 0`` switches at ``t0``.

    Why a blend on the run clock rather than a phase-continuous restart of the new reference:
    it works alike for every kind (a sine, a square, a chirp, a mixed sine), it depends on t
    alone (the law's planned reference can look ahead through it), and an amplitude change of
    the same sine keeps its phase exactly.

    Parameters
    ----------
    old, new : Trajectory
        From and to (deg).
    t0 : float
        Start of the blend (s, run time).
    T : float
        Its length (s), >= 0.
    """

    __slots__ = ("T", "new", "old", "t0")

    def __init__(self, old: Trajectory, new: Trajectory, t0: float, T: float) -> None:
        if not (math.isfinite(T) and T >= 0.0):
            raise ReferenceError("T", T, ">= 0 s")
        self.old = old
        self.new = new
        self.t0 = float(t0)
        self.T = float(T)

    def value(self, t: float) -> float:
        """r(t) (deg)."""
        x = (t - self.t0) / self.T if self.T > 0.0 else (1.0 if t >= self.t0 else 0.0)
        if x >= 1.0:
            return self.new.value(t)
        a = self.old.value(t)
        if x <= 0.0:
            return a
        w = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
        return a + (self.new.value(t) - a) * w
