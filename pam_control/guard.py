"""The live guard: sustained saturation while the error grows and the joint does not follow.

Whatever the controller, a loop closed the wrong way round (the potentiometer or the valves
swapped), a stuck valve or a broken sensor shows the same signature: the command sits at its
limit in one direction, the tracking error keeps growing, and the measured angle does not move
the way the command pushes it -- it runs away against it (a swapped sign), or does not move at
all (a stuck valve, a dead sensor). :class:`SaturationGuard` is fed once per control tick with
Python floats and returns a reason the first tick it sees either for long enough; the caller
then puts the valves in the safe state.

Why not saturation alone, nor saturation and a growing error: the paper's law is saturated on
most ticks by design (bang-bang, |e| around a degree), and with a valve dead time its limit
cycle has the joint moving against a saturated command for a few ticks on every swing; a square
reference's edge grows |e| by its whole height in one tick; a big step saturates any law while
the joint is on its way. What none of them has is the joint *accelerating* away from a
saturated command, or not moving at all for a quarter of a second while the error grows. So:

The episode: consecutive ticks with ``|u| >= sat_fraction * u_max`` and the same sign d of u.
At its first tick the guard notes |e| and theta. On each tick of the episode, with ``against`` =
how far theta moved against the command (``-d * dtheta``, deg):

- **runaway**: the episode has lasted ``window_s``; over its last ``window_s`` theta moved
  against the command by at least ``against_deg``, faster in the recent half than in the earlier
  half (accelerating away: a limit cycle decelerates there, because the command is turning it);
  and |e| has grown by ``grow_deg`` since the episode began;
- **no response**: the episode has lasted ``stuck_s``, theta has moved less than ``follow_deg``
  in the commanded direction since it began, and |e| has grown by ``grow_deg``.

A tick off the limit, or at the other limit, ends the episode, so a law that chatters between
the limits never builds one up.
"""

from __future__ import annotations

import math

__all__ = ["SaturationGuard"]


class SaturationGuard:
    """Trips on sustained saturation while |e| grows and theta does not follow (Python floats).

    Parameters
    ----------
    Ts : float
        Sample time (s), > 0.
    window_s : float
        The runaway test's window (s), at least 2 Ts; the shortest episode that can trip.
    against_deg : float
        How far theta must have moved against the command over the window (deg), > 0.
    grow_deg : float
        How much |e| must have grown since the episode began (deg), > 0.
    stuck_s : float
        How long an episode with no response must last to trip (s), >= ``window_s``.
    follow_deg : float
        Theta counts as responding once it has moved this far in the commanded direction since
        the episode began (deg), > 0.
    sat_fraction : float
        A tick is saturated when ``|u| >= sat_fraction * u_max`` (in (0, 1]).

    Examples
    --------
    >>> g = SaturationGuard(Ts=0.005)
    >>> trips = [g.update(-0.02 * k * k, 0.0, 2.0, 2.0) for k in range(20)]  # accelerating away
    >>> next(i for i, t in enumerate(trips) if t)
    13
    """

    __slots__ = (
        "Ts",
        "_dir",
        "_e0",
        "_i",
        "_n",
        "_ring",
        "_th0",
        "against_deg",
        "follow_deg",
        "grow_deg",
        "sat_fraction",
        "stuck_s",
        "stuck_ticks",
        "tripped",
        "window_s",
        "window_ticks",
    )

    def __init__(
        self,
        Ts: float = 0.005,
        window_s: float = 0.05,
        against_deg: float = 3.0,
        grow_deg: float = 3.0,
        stuck_s: float = 0.3,
        follow_deg: float = 1.0,
        sat_fraction: float = 0.98,
    ) -> None:
        if not (math.isfinite(Ts) and Ts > 0.0):
            raise ValueError(f"Ts must be > 0 s (got {Ts!r})")
        if not (math.isfinite(window_s) and 2.0 * Ts <= window_s <= 5.0):
            raise ValueError(f"window_s must be in [2 Ts, 5] s (got {window_s!r})")
        if not (math.isfinite(stuck_s) and window_s <= stuck_s <= 10.0):
            raise ValueError(f"stuck_s must be in [window_s, 10] s (got {stuck_s!r})")
        for name, v in (("against_deg", against_deg), ("grow_deg", grow_deg),
                        ("follow_deg", follow_deg)):  # fmt: skip
            if not (math.isfinite(v) and 0.0 < v <= 90.0):
                raise ValueError(f"{name} must be in (0, 90] deg (got {v!r})")
        if not (math.isfinite(sat_fraction) and 0.0 < sat_fraction <= 1.0):
            raise ValueError(f"sat_fraction must be in (0, 1] (got {sat_fraction!r})")
        self.Ts = float(Ts)
        self.window_s = float(window_s)
        n = max(2, round(window_s / Ts))
        self.window_ticks = n + (n % 2)  # even: two halves
        self.against_deg = float(against_deg)
        self.grow_deg = float(grow_deg)
        self.stuck_s = float(stuck_s)
        self.stuck_ticks = max(self.window_ticks, round(stuck_s / Ts))
        self.follow_deg = float(follow_deg)
        self.sat_fraction = float(sat_fraction)
        self._ring = [0.0] * (self.window_ticks + 1)
        self.reset()

    def reset(self) -> None:
        """Forget the episode and any trip (a new run, or control resumed after a hold)."""
        self._dir = 0.0
        self._n = 0
        self._i = 0
        self._e0 = 0.0
        self._th0 = 0.0
        self.tripped: str | None = None

    @property
    def saturated_ticks(self) -> int:
        """Ticks of the current episode (0 when the command is off its limits)."""
        return self._n

    def update(self, theta_deg: float, ref_deg: float, u_v: float, u_max_v: float) -> str | None:
        """Feed one control tick; the trip reason, or None.

        Parameters
        ----------
        theta_deg : float
            The measured angle this tick (deg).
        ref_deg : float
            The reference this tick (deg).
        u_v : float
            The command applied this tick (V, after the controller's limits).
        u_max_v : float
            The command limit in force (V, > 0).

        Returns
        -------
        str or None
            None while all is well; else what the guard saw, e.g. ``"saturated at +2.00 V for
            0.06 s while |e| grew 6.1 -> 12.3 deg: theta ran 5.9 deg against the command"``.
            Once tripped it returns the same reason until :meth:`reset`.
        """
        if self.tripped is not None:
            return self.tripped
        if not (math.isfinite(theta_deg) and math.isfinite(u_v) and u_max_v > 0.0):
            self._n = 0  # the loop's own checks handle non-finite values
            return None
        lim = self.sat_fraction * u_max_v
        if u_v >= lim:
            d = 1.0
        elif u_v <= -lim:
            d = -1.0
        else:
            self._n = 0
            return None
        ring = self._ring
        m = len(ring)
        ae = abs(ref_deg - theta_deg)
        if self._n == 0 or d != self._dir:
            self._dir = d
            self._n = 1
            self._e0 = ae
            self._th0 = theta_deg
            self._i = 0
            ring[0] = theta_deg
            return None
        n = self._n = self._n + 1
        i = self._i = (self._i + 1) % m
        ring[i] = theta_deg
        nw = self.window_ticks
        if n <= nw or ae - self._e0 < self.grow_deg:
            return None
        # ring[i] is now, ring[i - nw/2] the middle, ring[i - nw] (= ring[i + 1]) the window start
        th_mid = ring[(i - nw // 2) % m]
        th_old = ring[(i + 1) % m]
        early = -d * (th_mid - th_old)  # movement against the command, earlier half (deg)
        late = -d * (theta_deg - th_mid)  # and recent half
        if early + late >= self.against_deg and late >= early and late > 0.0:
            self.tripped = (
                f"saturated at {u_v:+.2f} V for {n * self.Ts:.2f} s while |e| grew "
                f"{self._e0:.1f} -> {ae:.1f} deg: theta ran {early + late:.1f} deg against the "
                f"command in {nw * self.Ts:.2f} s, accelerating (a sign the wrong way round: "
                "potentiometer or valves swapped?)"
            )
            return self.tripped
        follow = d * (theta_deg - self._th0)
        if n >= self.stuck_ticks and follow < self.follow_deg:
            self.tripped = (
                f"saturated at {u_v:+.2f} V for {n * self.Ts:.2f} s while |e| grew "
                f"{self._e0:.1f} -> {ae:.1f} deg: theta moved {follow:+.2f} deg in the "
                "commanded direction (no response: a stuck valve, no air, or a broken sensor?)"
            )
            return self.tripped
        return None
