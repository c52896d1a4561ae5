"""The rules of a link to a real rig, whatever carries the packets (UDP datagrams, serial frames).

:class:`RigLinkPlant` implements :class:`pam_control.plants.base.Plant` on the rig protocol's
packets (:mod:`pam_control.rigproto`); a subclass supplies the transport: ``_drain()`` (the packets
received since the last call, with their arrival times), ``_transmit(pkt)`` and ``close()``.
:class:`server.rig.udp_plant.UdpPlant` carries them in UDP datagrams,
:class:`server.rig.serial_plant.SerialPlant` in COBS frames on a serial line
(:mod:`pam_control.serialframe`); the rules below are the same for both.

Per tick the live loop calls ``read()`` then ``write(u)`` (or ``hold()``):

* ``read()`` drains the transport (non-blocking) and returns the freshest valid theta. Duplicate,
  out-of-order, stale (implausibly far behind or ahead) and malformed datagrams are dropped and
  counted; several fresh ones in one drain keep the newest (the older ones were late for their
  tick), but the fault bits of every one of them count. With nothing fresh it returns the
  previous theta and the measurement ages by one tick.
* Sequence rule: a measurement up to :data:`JUMP_WINDOW` (50) ahead of the newest is fresh at
  once. One further ahead, or further behind than the 64-packet out-of-order window, is
  *implausible*: it is dropped (``stale``) and the old sequence goes on being accepted, unless
  :data:`JUMP_CONFIRM` (3) implausible packets in a row, each up to 50 ahead of the one before,
  agree on a new sequence; the third of them is then accepted and becomes the new baseline
  (``resyncs``). One stray datagram with a corrupt seq therefore costs nothing, and a rig whose
  counter really jumped (or restarted) is followed after two ticks. After more than
  ``watchdog_ticks`` ticks of silence the next valid measurement is a new baseline at once.
* ``write(u)`` sends a command with the valve voltages of eq. (2); ``hold()`` sends the safe state.
* ``fault`` is None while healthy and a reason once no fresh measurement has arrived for more than
  ``watchdog_ticks`` ticks, or the rig reports a fault bit; the server's guarded tick holds and
  raises an alarm on it, and a start is possible again once ``fault`` is None.
* ``arm(running)``: the watchdog (and the rig's CMD_TIMEOUT bit) counts as a fault only while
  armed, i.e. while a run is in progress, so an idle server that stalls (start-up, a collection)
  does not trip itself. Armed from construction: a caller that never disarms gets a watchdog that
  is always on.

Nothing here blocks or raises into the loop: transport errors are counted, never propagated.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

from pam_control.plants.base import LinkStats, PlantBase, check_load
from pam_control.rigproto import (
    CMD_HOLD,
    ECHO_AGE_NONE,
    STATUS_CMD_TIMEOUT,
    STATUS_FAULT_MASK,
    PacketError,
    decode_measurement,
    encode_command,
    seq_delta,
    seq_next,
    status_names,
)
from pam_control.valves import U0_V, valve_voltages

__all__ = [
    "DEFAULT_WATCHDOG_TICKS",
    "JUMP_CONFIRM",
    "JUMP_WINDOW",
    "PHASE_TARGET_MS",
    "RigLinkPlant",
    "phase_step_ns",
]

DEFAULT_WATCHDOG_TICKS = 3
# Out-of-order window (sequence numbers) over which duplicates are told from late arrivals.
_WINDOW = 64
_WINDOW_MASK = (1 << _WINDOW) - 1
#: A measurement at most this far ahead of the newest one is fresh at once (up to 49 lost).
JUMP_WINDOW = 50
#: Implausible measurements in a row that must agree before their sequence is taken as the new one.
JUMP_CONFIRM = 3
# What _classify says of a measurement's sequence number.
_FRESH, _FILLED, _DROPPED = 0, 1, 2
# Command send times kept for round-trip matching (a power of two).
_SENT_RING = 256
# Round-trip samples kept for the percentiles (about 5 s at 200 Hz).
_RTT_RING = 1024
#: Where the server's tick should fall in the rig's cycle: this long after a measurement arrives.
PHASE_TARGET_MS = 1.0
# Largest shift of the caller's next deadline per tick (ns), and the loop gain per tick.
_PHASE_MAX_STEP_NS = 20_000
_PHASE_GAIN = 0.1
# Fresh-measurement waits the phase estimate takes the median of.
_PHASE_WINDOW = 16


class RigLinkPlant(PlantBase):
    """The rig protocol's rules over some transport (a base class: see the subclasses).

    Parameters
    ----------
    rig : str
        Where the rig is, as the transport names it (``HOST:PORT``, a device path); reported.
    watchdog_ticks : int
        Ticks without a fresh measurement tolerated before :attr:`fault` is raised (>= 1).
    Ts : float
        Sample time (s); the rig's own period should match it.

    Raises
    ------
    ValueError
        If ``watchdog_ticks`` < 1 or ``Ts`` <= 0.
    """

    name = "rig"
    simulated = False
    Ts = 0.005

    def __init__(self, rig: str, watchdog_ticks: int = DEFAULT_WATCHDOG_TICKS, Ts: float = 0.005):
        super().__init__()
        if isinstance(watchdog_ticks, bool) or not isinstance(watchdog_ticks, int):
            raise ValueError(f"watchdog_ticks must be an integer >= 1 (got {watchdog_ticks!r})")
        if watchdog_ticks < 1:
            raise ValueError(f"watchdog_ticks must be an integer >= 1 (got {watchdog_ticks!r})")
        if not (math.isfinite(Ts) and Ts > 0.0):
            raise ValueError(f"Ts must be > 0 s (got {Ts!r})")
        self.rig = rig
        self.Ts = float(Ts)
        self.watchdog_ticks = watchdog_ticks
        self._closed = False
        self.phase_target_ms = PHASE_TARGET_MS

        # Link state.
        self._theta = math.nan
        self._status = 0  # status byte of the newest measurement
        self._fault_bits = 0  # fault bits of every measurement of the last drain with a new one
        self._last_seq: int | None = None
        self._seen = 0  # bit i: sequence number last_seq - i has arrived
        self._age_ticks = 0
        self._armed = True  # the watchdog counts (a run is in progress)
        self._down = False  # the watchdog has fired while armed; no fresh measurement came since
        self._cand_seq: int | None = None  # the newest of a run of implausible measurements
        self._cand_n = 0  # how many in a row agree with it
        self._rebase_next = False  # the next valid measurement is a new baseline
        self._rig_t_us = 0
        self._last_rx_ns = 0
        # Command state.
        self._seq = 0
        self._sent_seq = [-1] * _SENT_RING
        self._sent_ns = [0] * _SENT_RING
        self._rtt_ms = [0.0] * _RTT_RING
        self._rtt_n = 0
        self._age_ms = [0.0] * _RTT_RING
        self._age_n = 0
        # Counters (cumulative, never reset: Prometheus counters).
        self.sent = 0
        self.received = 0
        self.lost = 0
        self.late = 0
        self.duplicate = 0
        self.out_of_order = 0
        self.stale = 0
        self.malformed = 0
        self.rx_errors = 0
        self.send_errors = 0
        self.stale_reads = 0
        self.outages = 0
        self.resyncs = 0

    # -- Plant protocol ------------------------------------------------------------------------

    def reset(self) -> None:
        """Nothing to reset on hardware: the rig's state is physical; counters stay cumulative."""

    @property
    def load_kg(self) -> float:
        """The load the operator says hangs on the rig (kg); recorded, not applied."""
        return self._load_kg

    def set_load(self, mass_kg: float) -> None:
        """Record the load mass (kg) for the trace; a real load is hung by hand."""
        self._load_kg = check_load(mass_kg)

    @property
    def p_true(self) -> float:
        """Unknown on hardware: NaN."""
        return math.nan

    def read(self) -> float:
        """Drain the transport; return the freshest valid theta (deg), or the previous one.

        Returns NaN until the first measurement arrives. Never blocks, never raises.
        """
        fresh = None
        fresh_t = 0
        bits = 0  # fault bits of every measurement taken in this drain, superseded ones too
        # After silence past the watchdog the first valid measurement is a new baseline.
        self._rebase_next = self._down or self._age_ticks > self.watchdog_ticks
        for data, t_rx in self._drain():
            try:
                m = decode_measurement(data)
            except PacketError:
                self.malformed += 1
                continue
            self.received += 1
            verdict = self._classify(m.seq)
            if verdict == _DROPPED:
                continue
            bits |= m.status & STATUS_FAULT_MASK
            if verdict == _FILLED:
                continue  # a late one of the current sequence: its fault bits count, not theta
            if fresh is not None:
                self.late += 1  # superseded unread: it missed the tick it was meant for
            fresh = m
            fresh_t = t_rx
            if m.echo_seq and m.echo_age_us != ECHO_AGE_NONE:
                i = m.echo_seq % _SENT_RING
                if self._sent_seq[i] == m.echo_seq:
                    rtt_ns = t_rx - self._sent_ns[i] - 1000 * m.echo_age_us
                    self._rtt_ms[self._rtt_n % _RTT_RING] = rtt_ns * 1e-6
                    self._rtt_n += 1
        if fresh is not None:
            # How long the measurement waited for this tick (arrival to use): the phase of the
            # server's clock relative to the rig's, plus any network delay already in t_rx.
            self._age_ms[self._age_n % _RTT_RING] = (time.time_ns() - fresh_t) * 1e-6
            self._age_n += 1
            self._theta = fresh.theta_deg
            self._status = fresh.status
            self._fault_bits = bits
            self._rig_t_us = fresh.t_us
            self._last_rx_ns = fresh_t
            self._age_ticks = 0
            self._down = False
        else:
            self._fault_bits |= bits
            self._age_ticks += 1
            if self._last_seq is not None:
                self.stale_reads += 1
            if (
                self._armed
                and self._age_ticks > self.watchdog_ticks
                and not self._down
                and self._last_seq is not None
            ):
                self._down = True
                self.outages += 1
        return self._theta

    def write(self, u: float) -> None:
        """Send command u (V) as the valve voltages of eq. (2); a non-finite u sends the hold."""
        u1, u2 = valve_voltages(u)
        if not (math.isfinite(u1) and math.isfinite(u2)):
            self._send(CMD_HOLD, U0_V, U0_V)
            return
        self._send(0, u1, u2)

    def hold(self) -> None:
        """Send the safe state: HOLD flag, both valves at u0 = 2 V (P0)."""
        self._send(CMD_HOLD, U0_V, U0_V)

    # -- link health ---------------------------------------------------------------------------

    def arm(self, running: bool) -> str | None:
        """Arm the watchdog while a run is in progress, disarm it while the server holds.

        Armed, more than ``watchdog_ticks`` ticks without a fresh measurement are a fault (an
        outage, counted once) and so is the rig's CMD_TIMEOUT bit. Disarmed, neither is: an idle
        server that stalls for a moment (start-up, a garbage collection) and the rig that holds
        on its own meanwhile are both in the safe state already. SENSOR_FAULT, HW_ESTOP, a
        non-finite theta and an outage that began while armed stay faults either way. The
        watchdog is armed from construction.

        Parameters
        ----------
        running : bool
            True from just before a run starts (so a start on a dead link is refused) to the
            tick it ends; False otherwise.

        Returns
        -------
        str or None
            :attr:`fault` as it stands once the change is made.
        """
        self._armed = bool(running)
        return self.fault

    @property
    def armed(self) -> bool:
        """True while the watchdog counts (see :meth:`arm`)."""
        return self._armed

    @property
    def fault(self) -> str | None:
        """None while the link is healthy, else why not (for the server's guarded tick).

        The reason text stays the same for as long as the condition lasts, so a caller that
        raises an alarm when the reason changes raises one per outage, not one per tick.
        """
        return self._link_fault(self._armed)

    def _link_fault(self, armed: bool) -> str | None:
        if self._age_ticks > self.watchdog_ticks and (armed or self._down):
            limit = f"{self.watchdog_ticks} ticks ({self.watchdog_ticks * self.Ts * 1e3:g} ms)"
            if self._last_seq is None:
                return f"no measurement from the rig at {self.rig} for more than {limit}"
            return f"rig link stale: no fresh measurement for more than {limit}"
        if self._last_seq is None:
            return None  # the first ticks after start-up: the rig has not had time to answer
        bits = self._fault_bits if armed else self._fault_bits & ~STATUS_CMD_TIMEOUT
        if bits:
            return f"rig reports {', '.join(status_names(bits))}"
        if not math.isfinite(self._theta):
            return f"rig reports a non-finite theta ({self._theta})"
        return None

    def phase_nudge_ns(self) -> int:
        """How far (ns) the caller should move its next tick deadline to lock onto the rig's clock.

        The two clocks are independent, so by default the server's tick falls anywhere in the
        rig's 5 ms cycle. Falling just before a measurement arrives makes ticks alternate between
        no fresh measurement and two; falling late makes every measurement wait up to a tick, and
        on hardware that writes its valves on arrival (docs/rig-protocol.md section 5.1) the
        command then lands up to a whole sample late. The live loop adds this to its next
        deadline after every tick, which keeps its reads :data:`PHASE_TARGET_MS` after the
        measurements' arrival and follows a rig whose crystal drifts. 0 while the link is stale
        or too young to judge.
        """
        if self._age_ticks != 0 or self._age_n < _PHASE_WINDOW:
            return 0
        i = self._age_n
        recent = [self._age_ms[(i - j) % _RTT_RING] for j in range(1, _PHASE_WINDOW + 1)]
        return phase_step_ns(recent, self.phase_target_ms, self.Ts * 1e3)

    def link_stats(self) -> LinkStats:
        """Link counters and round-trip times, for ``/api/status`` (``link``) and ``/metrics``.

        Returns
        -------
        LinkStats
            Counters ``sent, received, lost, late, duplicate, out_of_order, stale, malformed,
            rx_errors, send_errors, stale_reads, outages, resyncs`` (cumulative); ``rtt_p50_ms``,
            ``rtt_p99_ms``, ``rtt_max_ms`` over the last 1024 round trips (None before any);
            ``age_ticks`` (ticks since the last fresh measurement); ``wait_p50_ms``,
            ``wait_p99_ms``: how long fresh measurements waited between arrival and the tick that
            used them (the phase of the two clocks); ``healthy``, ``fault``: the link's
            condition as the armed watchdog sees it, also while disarmed; ``armed``;
            ``rig``, ``rig_status`` (names of the rig's status bits), ``watchdog_ticks``,
            ``rtt_clock`` (``"kernel"`` receive timestamps or ``"user"``); and whatever the
            transport adds (:meth:`_transport_stats`).
        """
        n = min(self._rtt_n, _RTT_RING)
        rtts = sorted(self._rtt_ms[:n])
        ages = sorted(self._age_ms[: min(self._age_n, _RTT_RING)])
        fault = self._link_fault(True)
        return {
            "sent": self.sent,
            "received": self.received,
            "lost": max(self.lost, 0),
            "late": self.late,
            "duplicate": self.duplicate,
            "out_of_order": self.out_of_order,
            "stale": self.stale,
            "malformed": self.malformed,
            "rx_errors": self.rx_errors,
            "send_errors": self.send_errors,
            "stale_reads": self.stale_reads,
            "outages": self.outages,
            "resyncs": self.resyncs,
            "rtt_p50_ms": _pct(rtts, 0.50),
            "rtt_p99_ms": _pct(rtts, 0.99),
            "rtt_max_ms": rtts[-1] if rtts else None,
            "age_ticks": self._age_ticks,
            "wait_p50_ms": _pct(ages, 0.50),
            "wait_p99_ms": _pct(ages, 0.99),
            "healthy": fault is None,
            "fault": fault,
            "armed": self._armed,
            "rig": self.rig,
            "rig_status": status_names(self._status),
            "watchdog_ticks": self.watchdog_ticks,
            "rtt_clock": self._rtt_clock(),
            **self._transport_stats(),
        }

    # -- the transport (a subclass's) ----------------------------------------------------------

    def _drain(self) -> Iterable[tuple[bytes, int]]:
        """The packets received since the previous call, each with its arrival time (ns, epoch).

        At most a bounded number per call (a flood cannot stretch a tick); never blocks, never
        raises: transport errors are counted in ``rx_errors``.
        """
        raise NotImplementedError

    def _transmit(self, pkt: bytes) -> bool:
        """Send one packet without blocking; False (never an exception) if it could not go."""
        raise NotImplementedError

    def _rtt_clock(self) -> str:
        """What stamps arrivals: ``"kernel"`` or ``"user"``."""
        return "user"

    def _transport_stats(self) -> LinkStats:
        """Counters of the transport itself, merged into :meth:`link_stats`."""
        return {}

    def close(self) -> None:
        """Release the transport (idempotent)."""

    # -- internals -----------------------------------------------------------------------------

    def _classify(self, seq: int) -> int:
        """Sort a valid measurement by its sequence number (and count it).

        Returns ``_FRESH`` (the newest so far: use its theta), ``_FILLED`` (a late one of the
        current sequence, not seen before) or ``_DROPPED`` (duplicate or implausible).
        """
        last = self._last_seq
        if last is None or self._rebase_next:
            # First contact, or the first after silence past the watchdog (the rig may have
            # restarted): a new baseline, whatever its seq.
            self._rebase(seq)
            return _FRESH
        d = seq_delta(seq, last)
        if 0 < d <= JUMP_WINDOW:
            self.lost += d - 1
            self._seen = ((self._seen << d) | 1) & _WINDOW_MASK
            self._last_seq = seq
            self._cand_seq = None
            return _FRESH
        if -_WINDOW < d <= 0:
            self._cand_seq = None  # the current sequence is alive: no run of implausible ones
            bit = 1 << -d
            if self._seen & bit:
                self.duplicate += 1
                return _DROPPED
            self._seen |= bit
            self.out_of_order += 1
            self.lost -= 1  # it was counted lost when the gap opened
            return _FILLED
        # Implausible: far ahead, or behind the window. Believed only once JUMP_CONFIRM in a
        # row agree with each other; until then the current sequence is kept.
        cand = self._cand_seq
        if cand is not None and 0 < seq_delta(seq, cand) <= JUMP_WINDOW:
            self._cand_n += 1
        else:
            self._cand_n = 1
        self._cand_seq = seq
        if self._cand_n >= JUMP_CONFIRM:
            self.resyncs += 1
            self._rebase(seq)
            return _FRESH
        self.stale += 1
        return _DROPPED

    def _rebase(self, seq: int) -> None:
        self._last_seq = seq
        self._seen = 1
        self._cand_seq = None
        self._cand_n = 0
        self._rebase_next = False

    def _send(self, flags: int, u1: float, u2: float) -> None:
        seq = seq_next(self._seq)
        self._seq = seq
        try:
            pkt = encode_command(seq, u1, u2, flags)
        except PacketError:
            pkt = encode_command(seq, U0_V, U0_V, CMD_HOLD)
        i = seq % _SENT_RING
        self._sent_seq[i] = seq
        self._sent_ns[i] = time.time_ns()
        if self._transmit(pkt):
            self.sent += 1
        else:
            self.send_errors += 1


def phase_step_ns(waits_ms: list[float], target_ms: float, period_ms: float) -> int:
    """One step of the phase lock: the deadline shift (ns) toward ``target_ms`` of wait.

    Parameters
    ----------
    waits_ms : list of float
        Recent waits between a measurement's arrival and the tick that used it (ms).
    target_ms : float
        The wait to aim for (ms).
    period_ms : float
        The rig's period (ms): a wait of ``w`` and of ``w + period`` are the same phase.

    Returns
    -------
    int
        Positive: tick later (the reads come too soon after arrival, or just before it);
        negative: tick earlier. At most 20 us either way, 0.1 times the median phase error.
    """
    half = 0.5 * period_ms
    errs = sorted(((w - target_ms + half) % period_ms) - half for w in waits_ms)
    if not errs:
        return 0
    err_ms = errs[len(errs) // 2]
    step = -err_ms * _PHASE_GAIN * 1e6
    return int(max(-_PHASE_MAX_STEP_NS, min(_PHASE_MAX_STEP_NS, step)))


def _pct(sorted_vals: list[float], q: float) -> float | None:
    if not sorted_vals:
        return None
    i = min(len(sorted_vals) - 1, max(0, math.ceil(q * len(sorted_vals)) - 1))
    return round(sorted_vals[i], 4)
