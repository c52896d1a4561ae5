"""What the model-based laws share: their common fields, the feedforward and the command limits.

Per-tick helpers take and return Python floats (a call costs about 0.1 us).
"""

from __future__ import annotations

from ..valves import U_MAX_V
from .base import Param

__all__ = [
    "DELAY_MAX_TICKS",
    "SLEW_PARAM",
    "U_MAX_PARAM",
    "delay_param",
    "limit",
    "lumped_inverse",
]

#: Largest input delay a law compensates (ticks): 200 ms.
DELAY_MAX_TICKS = 40

SLEW_PARAM = Param(
    "slew_v_per_s",
    20.0,
    "slew-rate limit on u; null: off",
    "V/s",
    lo=0.0,
    hi=1.0e4,
    lo_open=True,
    nullable=True,
)
U_MAX_PARAM = Param("u_max", U_MAX_V, "command limit", "V", lo=0.0, hi=U_MAX_V, lo_open=True)


def delay_param(doc: str, default: int = 4) -> Param:
    """The ``delay_ticks`` field (0 to :data:`DELAY_MAX_TICKS` ticks)."""
    return Param("delay_ticks", default, doc, "ticks", type="int", lo=0, hi=DELAY_MAX_TICKS)


def lumped_inverse(
    at: object, i: float, Ts: float, inv_kw2: float, c1: float, wn2: float, u_max: float
) -> float:
    """The design model's inverse on the planned reference around ``at(i)``, within +/- u_max (V).

    ``(r'' + 2 zeta wn r' + wn^2 r) / (K wn^2)`` with r' and r'' by central differences over one
    tick; ``c1 = 2 zeta wn``, ``wn2 = wn^2``, ``inv_kw2 = 1 / (K wn^2)``. ``at`` is a
    :meth:`RefWindow.at <pam_control.controllers.base.RefWindow.at>`.
    """
    r = at(i)  # type: ignore[operator]
    rp = at(i + 1.0)  # type: ignore[operator]
    rm = at(i - 1.0)  # type: ignore[operator]
    u = ((rp - 2.0 * r + rm) / (Ts * Ts) + c1 * (rp - rm) * (0.5 / Ts) + wn2 * r) * inv_kw2
    return u_max if u > u_max else (-u_max if u < -u_max else u)


def limit(u_raw: float, u_prev: float, slew: float, u_max: float) -> float:
    """``u_raw`` within ``slew`` (V per tick) of ``u_prev``, then within +/- ``u_max`` (V)."""
    u = u_raw
    if u - u_prev > slew:
        u = u_prev + slew
    elif u_prev - u > slew:
        u = u_prev - slew
    return u_max if u > u_max else (-u_max if u < -u_max else u)
