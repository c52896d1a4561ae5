"""The plant interface every rig implements: ``read`` then ``write``, once per tick.

A plant holds the rig's state. ``read()`` returns the measured angle theta_k (deg) at the start of
tick k; ``write(u)`` applies the command u_k (V) for the interval [k Ts, (k+1) Ts) and, for a
simulated plant, advances its state to tick k + 1. ``hold()`` applies the safe state instead:
u = 0, both muscles at P0, so a hanging load is held, not dropped.

Beyond that a plant has optional abilities (:data:`ABILITIES`), declared on :class:`Plant` and
given a default by :class:`PlantBase`, which a real rig overrides: a ``fault`` that trips the
loop, a watchdog switch ``arm``, a clock to lock onto (``phase_nudge_ns``), link figures
(``link_stats``), a noise-free angle (``theta_true``), and ``start`` / ``close`` hooks. Callers
use them as plain attributes; a plant that has nothing to say returns the default.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable
from typing import Protocol, TypedDict, runtime_checkable

__all__ = [
    "ABILITIES",
    "LOAD_MAX_KG",
    "SERIAL_LINK_KEYS",
    "LinkStats",
    "Plant",
    "PlantBase",
    "check_load",
]

#: The optional abilities of a plant: members of :class:`Plant` that :class:`PlantBase` gives a
#: default (``simulated`` True, ``fault`` None, ``theta_true`` NaN, ``arm`` returns ``fault``,
#: ``phase_nudge_ns`` 0, ``link_stats`` None, ``start`` and ``close`` do nothing). A plant
#: wrapper must forward every one of them.
ABILITIES: tuple[str, ...] = (
    "simulated",
    "fault",
    "theta_true",
    "arm",
    "phase_nudge_ns",
    "link_stats",
    "start",
    "close",
)


#: The keys of :class:`LinkStats` that only a serial line reports (a UDP link has all others).
SERIAL_LINK_KEYS = frozenset(
    {
        "baud",
        "rx_bytes",
        "tx_bytes",
        "frames",
        "frame_errors",
        "crc_errors",
        "cobs_errors",
        "short_frames",
        "overflows",
        "discarded_bytes",
    }
)


class LinkStats(TypedDict, total=False):
    """A rig link's figures (``/api/status`` ``link``, ``/metrics`` ``pam_link_*``).

    Every key is optional: a link reports what it measures. ``server.rig.udp_plant.UdpPlant``
    reports all but the serial ones (its ``link_stats`` says what each means);
    ``server.rig.serial_plant.SerialPlant`` adds the serial line's: ``transport`` (``"udp"`` or
    ``"serial"``), ``baud``, ``rx_bytes``, ``tx_bytes``, ``frames`` (valid frames), and the frames
    rejected by :class:`pam_control.serialframe.Deframer`: ``frame_errors`` (all of them),
    ``crc_errors``, ``cobs_errors``, ``short_frames``, ``overflows``, ``discarded_bytes``.
    """

    sent: int
    received: int
    lost: int
    late: int
    duplicate: int
    out_of_order: int
    stale: int
    malformed: int
    rx_errors: int
    send_errors: int
    stale_reads: int
    outages: int
    resyncs: int
    rtt_p50_ms: float | None
    rtt_p99_ms: float | None
    rtt_max_ms: float | None
    age_ticks: int
    wait_p50_ms: float | None
    wait_p99_ms: float | None
    healthy: bool
    fault: str | None
    armed: bool
    rig: str
    rig_status: list[str]
    watchdog_ticks: int
    rtt_clock: str
    transport: str
    baud: int
    rx_bytes: int
    tx_bytes: int
    frames: int
    frame_errors: int
    crc_errors: int
    cobs_errors: int
    short_frames: int
    overflows: int
    discarded_bytes: int


#: Largest load mass the API and the plants accept (kg).
LOAD_MAX_KG = 20.0


def check_load(mass_kg: float) -> float:
    """Validate a load mass in kg: finite and within [0, LOAD_MAX_KG].

    Raises
    ------
    ValueError
        Naming ``mass_kg`` and its bounds.
    """
    if isinstance(mass_kg, bool) or not isinstance(mass_kg, int | float):
        raise ValueError(f"mass_kg must be a number in [0, {LOAD_MAX_KG}] kg (got {mass_kg!r})")
    if not math.isfinite(mass_kg) or not 0.0 <= mass_kg <= LOAD_MAX_KG:
        raise ValueError(f"mass_kg must be in [0, {LOAD_MAX_KG}] kg (got {mass_kg!r})")
    return float(mass_kg)


@runtime_checkable
class Plant(Protocol):
    """What the tick function needs from a rig, simulated or real."""

    #: Sample time in seconds.
    Ts: float
    #: Short name: "arx", "twin" or "udp".
    name: str
    #: True for a simulation (the dashboard shows SIMULATED), False for hardware.
    simulated: bool

    def reset(self) -> None:
        """Return to the rest state at tick 0."""

    def read(self) -> float:
        """The measured angle theta_k in degrees."""
        ...

    def write(self, u: float) -> None:
        """Apply command u_k (V) until the next tick."""

    def hold(self) -> None:
        """Apply the safe state (u = 0: both muscles at P0) until the next tick."""

    @property
    def load_kg(self) -> float:
        """The load mass in force (kg)."""
        ...

    def set_load(self, mass_kg: float) -> None:
        """Change the load mass (kg) from the next write on."""

    @property
    def p_true(self) -> float:
        """True lumped disturbance p_k of eq. (3) in the last reading (deg); NaN if unknown."""
        ...

    # -- optional abilities (ABILITIES): PlantBase has the defaults ---------------------------

    @property
    def fault(self) -> str | None:
        """None while the plant is healthy, else why not; the guarded tick trips on it."""
        ...

    @property
    def theta_true(self) -> float:
        """The noise-free angle now (deg); NaN if unknown (hardware)."""
        ...

    def arm(self, running: bool) -> str | None:
        """Arm (True: a run is in progress) or disarm a watchdog; returns :attr:`fault` after."""
        ...

    def phase_nudge_ns(self) -> int:
        """Shift (ns) for the caller's next tick deadline, to lock onto the plant's own clock."""
        ...

    def link_stats(self) -> LinkStats | None:
        """The link's figures; None for a plant without a link."""
        ...

    def start(self) -> Awaitable[None] | None:
        """Called once before the first tick (plain, or a coroutine function)."""
        ...

    def close(self) -> Awaitable[None] | None:
        """Called once after the last tick (plain, or a coroutine function)."""
        ...


class PlantBase:
    """Shared defaults: ``hold`` writes u = 0, the load is a validated float, and each of the
    optional abilities (:data:`ABILITIES`) has its default."""

    Ts: float = 0.005
    name: str = "base"
    simulated: bool = True

    def __init__(self) -> None:
        self._load_kg = 0.0

    @property
    def load_kg(self) -> float:
        """The load mass in force (kg)."""
        return self._load_kg

    def set_load(self, mass_kg: float) -> None:
        """Change the load mass (kg) from the next write on; validated."""
        self._load_kg = check_load(mass_kg)

    def write(self, u: float) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def hold(self) -> None:
        """Safe state: u = 0, both valves at u0 = 2 V (P0)."""
        self.write(0.0)

    @property
    def fault(self) -> str | None:
        """None: a plant without a link or a sensor check never reports a fault."""
        return None

    @property
    def theta_true(self) -> float:
        """Unknown by default: NaN (deg)."""
        return math.nan

    def arm(self, running: bool) -> str | None:
        """No watchdog to switch; returns :attr:`fault` as it stands.

        Parameters
        ----------
        running : bool
            True from just before a run starts to the tick it ends; False otherwise.

        Returns
        -------
        str or None
            :attr:`fault`.
        """
        return self.fault

    def phase_nudge_ns(self) -> int:
        """0 ns: a plant without a clock of its own follows the caller's deadlines."""
        return 0

    def link_stats(self) -> LinkStats | None:
        """None: no link."""
        return None

    def start(self) -> Awaitable[None] | None:
        """Nothing to start."""
        return None

    def close(self) -> Awaitable[None] | None:
        """Nothing to release."""
        return None
