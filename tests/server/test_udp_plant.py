"""UdpPlant against a scripted rig: real UDP sockets on 127.0.0.1, explicit ticks, no clock waits.

The "rig" here is a plain socket the test writes measurement packets from, so every sequence of
arrivals (fresh, duplicate, out of order, garbage, silence) is chosen exactly; each tick is one
``read()`` call.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections.abc import Iterator

import pytest

from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.loop import guarded_tick
from pam_control.plants.base import Plant
from pam_control.references import Reference
from pam_control.rigproto import (
    CMD_HOLD,
    STATUS_CMD_TIMEOUT,
    STATUS_EMULATED,
    STATUS_HOLDING,
    STATUS_HW_ESTOP,
    Command,
    decode_command,
    encode_measurement,
)
from server.rig.udp_plant import UdpPlant, parse_rig_address, phase_step_ns

LINK_KEYS = {
    "sent",
    "received",
    "lost",
    "late",
    "duplicate",
    "out_of_order",
    "malformed",
    "rtt_p50_ms",
    "rtt_p99_ms",
    "age_ticks",
}


class Rig:
    """A scripted rig: a bound socket that sends what the test says to the plant's address."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.plant = UdpPlant(f"127.0.0.1:{self.port}")
        self.dest = self.plant._sock.getsockname()

    def send(self, *packets: bytes) -> None:
        for p in packets:
            self.sock.sendto(p, self.dest)
        # Loopback delivers in order; waiting until the plant's socket is readable is a
        # synchronisation, not a timing assumption.
        select.select([self.plant._sock], [], [], 2.0)

    def meas(self, seq: int, theta: float, status: int = 0, echo: int = 0, age: int = 0) -> None:
        self.send(encode_measurement(seq, echo, age, 5000 * seq, theta, status))

    def commands(self) -> list[Command]:
        out = []
        while select.select([self.sock], [], [], 0.0)[0]:
            out.append(decode_command(self.sock.recv(256)))
        return out

    def close(self) -> None:
        self.plant.close()
        self.sock.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def test_is_a_plant_with_the_contract_attributes(rig: Rig) -> None:
    p = rig.plant
    assert isinstance(p, Plant)
    assert (p.name, p.simulated, p.Ts) == ("udp", False, 0.005)
    assert math.isnan(p.p_true)
    p.set_load(5.0)
    assert p.load_kg == 5.0
    with pytest.raises(ValueError, match=r"mass_kg must be in \[0, 20"):
        p.set_load(25.0)
    assert LINK_KEYS <= set(p.link_stats())


def test_before_any_measurement_theta_is_nan_and_the_watchdog_waits(rig: Rig) -> None:
    p = rig.plant
    for _ in range(3):
        assert math.isnan(p.read())
        assert p.fault is None  # start-up grace: watchdog_ticks ticks
    p.read()
    assert p.fault == (
        f"no measurement from the rig at 127.0.0.1:{rig.port} for more than 3 ticks (15 ms)"
    )


def test_a_fresh_measurement_is_returned(rig: Rig) -> None:
    rig.meas(1, 12.5)
    assert rig.plant.read() == 12.5
    s = rig.plant.link_stats()
    assert (s["received"], s["age_ticks"], s["lost"], s["late"]) == (1, 0, 0, 0)
    assert rig.plant.fault is None


def test_the_freshest_of_several_wins_and_the_rest_count_late(rig: Rig) -> None:
    rig.meas(1, 1.0)
    rig.meas(2, 2.0)
    rig.meas(3, 3.0)
    assert rig.plant.read() == 3.0
    s = rig.plant.link_stats()
    assert (s["received"], s["late"], s["lost"]) == (3, 2, 0)


def test_duplicates_are_dropped_and_counted(rig: Rig) -> None:
    rig.meas(5, 5.0)
    assert rig.plant.read() == 5.0
    rig.meas(5, 99.0)  # the same sequence number again
    assert rig.plant.read() == 5.0
    assert rig.plant.link_stats()["duplicate"] == 1
    assert rig.plant.link_stats()["age_ticks"] == 1  # a duplicate is not fresh


def test_gaps_count_lost_and_a_late_filler_counts_out_of_order(rig: Rig) -> None:
    rig.meas(10, 10.0)
    rig.plant.read()
    rig.meas(13, 13.0)  # 11 and 12 missing
    assert rig.plant.read() == 13.0
    assert rig.plant.link_stats()["lost"] == 2
    rig.meas(11, 11.0)  # 11 arrives after all: dropped, no longer lost
    assert rig.plant.read() == 13.0
    s = rig.plant.link_stats()
    assert (s["lost"], s["out_of_order"], s["duplicate"]) == (1, 1, 0)
    rig.meas(11, 11.0)  # and again: now a duplicate
    rig.plant.read()
    assert rig.plant.link_stats()["duplicate"] == 1


def test_implausible_jumps_and_ancient_packets_are_stale(rig: Rig) -> None:
    rig.meas(100, 1.0)
    rig.plant.read()
    rig.meas(100 + 5000, 2.0)  # 25 s ahead without an outage: not believed
    rig.meas((100 - 500) % 2**32, 3.0)  # far behind the out-of-order window
    assert rig.plant.read() == 1.0
    assert rig.plant.link_stats()["stale"] == 2


def test_sequence_numbers_wrap(rig: Rig) -> None:
    rig.meas(2**32 - 1, 1.0)
    rig.plant.read()
    rig.meas(0, 2.0)
    assert rig.plant.read() == 2.0
    assert rig.plant.link_stats()["lost"] == 0


@pytest.mark.parametrize(
    "junk",
    [b"", b"x", b"PAMM", b"PAMM\x01" + b"\x00" * 10, b"PAMM\x02" + b"\x00" * 35, b"\xff" * 40],
)
def test_garbage_and_truncated_packets_are_counted_not_raised(rig: Rig, junk: bytes) -> None:
    rig.meas(1, 4.0)
    rig.plant.read()
    rig.send(junk, encode_measurement(2, 0, 0, 0, 4.5)[:39], encode_measurement(2, 0, 0, 0, 5.0))
    assert rig.plant.read() == 5.0
    assert rig.plant.link_stats()["malformed"] == 2


def test_a_flood_cannot_stretch_a_tick(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    import server.rig.udp_plant

    assert server.rig.udp_plant._MAX_DRAIN == 256
    monkeypatch.setattr(server.rig.udp_plant, "_MAX_DRAIN", 50)  # the kernel buffer holds ~256
    for _ in range(80):
        rig.sock.sendto(b"junk", rig.dest)
    rig.meas(1, 3.0)
    rig.plant.read()
    assert rig.plant.link_stats()["malformed"] == 50  # at most _MAX_DRAIN datagrams per read
    assert rig.plant.read() == 3.0  # the rest, then the measurement behind the flood
    assert rig.plant.link_stats()["malformed"] == 80


def test_watchdog_trips_after_more_than_three_silent_ticks_and_recovers(rig: Rig) -> None:
    p = rig.plant
    rig.meas(1, 7.0)
    p.read()
    for i in range(1, 4):
        assert p.read() == 7.0  # the previous theta, ageing
        assert p.fault is None, i
    p.read()  # the 4th silent tick: 20 ms > 15 ms
    assert p.fault == "rig link stale: no fresh measurement for more than 3 ticks (15 ms)"
    p.read()
    assert p.fault == "rig link stale: no fresh measurement for more than 3 ticks (15 ms)"
    assert p.link_stats()["outages"] == 1
    # The rig comes back (even restarted, its sequence from 0): a new baseline, no "lost".
    rig.meas(0, 8.0)
    assert p.read() == 8.0
    assert p.fault is None
    s = p.link_stats()
    assert (s["lost"], s["stale"], s["outages"], s["healthy"]) == (0, 0, 1, True)


def test_watchdog_ticks_is_configurable() -> None:
    r = Rig()
    try:
        p = UdpPlant(f"127.0.0.1:{r.port}", watchdog_ticks=1)
        r.dest = p._sock.getsockname()
        r.plant.close()
        r.plant = p
        r.meas(1, 0.0)
        p.read()
        p.read()
        assert p.fault is None
        p.read()
        assert p.fault is not None and "more than 1 ticks (5 ms)" in p.fault
    finally:
        r.close()


@pytest.mark.parametrize(
    ("status", "reason"),
    [
        (STATUS_CMD_TIMEOUT | STATUS_HOLDING, "rig reports cmd_timeout"),
        (STATUS_HW_ESTOP, "rig reports hw_estop"),
        (STATUS_HOLDING | STATUS_EMULATED, None),  # holding because asked to: not a fault
    ],
)
def test_rig_status_bits(rig: Rig, status: int, reason: str | None) -> None:
    rig.meas(1, 0.0, status)
    rig.plant.read()
    assert rig.plant.fault == reason


def test_write_sends_eq2_voltages_and_hold_sends_the_safe_state(rig: Rig) -> None:
    p = rig.plant
    p.write(0.75)
    p.write(-3.0)  # beyond the valves' range: clamped to 0-5 V by eq. (2)'s limits
    p.hold()
    p.write(math.nan)  # never sent as NaN: the hold instead
    cmds = rig.commands()
    assert [c.seq for c in cmds] == [1, 2, 3, 4]
    assert (cmds[0].u1_v, cmds[0].u2_v, cmds[0].flags) == (2.75, 1.25, 0)
    assert (cmds[1].u1_v, cmds[1].u2_v) == (0.0, 5.0)
    assert (cmds[2].u1_v, cmds[2].u2_v, cmds[2].flags) == (2.0, 2.0, CMD_HOLD)
    assert cmds[3].hold and cmds[3].u1_v == 2.0
    assert p.link_stats()["sent"] == 4


def test_round_trip_time_subtracts_the_rigs_hold_time(rig: Rig) -> None:
    p = rig.plant
    t0 = time.time_ns()
    p.write(0.0)
    (cmd,) = rig.commands()
    held_us = 700  # the rig says it held the command 0.7 ms before answering
    rig.meas(1, 0.0, echo=cmd.seq, age=held_us)
    p.read()
    elapsed_ms = (time.time_ns() - t0) * 1e-6
    rtt = p.link_stats()["rtt_p50_ms"]
    assert rtt is not None
    # The round trip is what remains of the elapsed time once the declared hold is removed.
    assert rtt <= elapsed_ms - held_us * 1e-3 + 1e-3
    assert p.link_stats()["rtt_p99_ms"] == rtt


def test_unknown_echo_gives_no_rtt(rig: Rig) -> None:
    rig.meas(1, 0.0, echo=12345, age=10)
    rig.plant.read()
    assert rig.plant.link_stats()["rtt_p50_ms"] is None


def test_no_rig_listening_is_counted_not_raised() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody on that port: sends draw ICMP port-unreachable
    p = UdpPlant(f"127.0.0.1:{port}")
    try:
        for _ in range(10):
            p.read()
            p.write(0.5)
        st = p.link_stats()
        assert st["rx_errors"] + st["send_errors"] >= 1
        assert p.fault is not None
    finally:
        p.close()
    p.read()  # closed: still nothing raised
    p.write(0.0)


def test_guarded_tick_holds_on_a_stale_link(rig: Rig) -> None:
    p = rig.plant
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    ref = Reference("pure_sine", 20.0, 0.5)
    for k in range(3):
        rig.meas(k + 1, 0.0)
        _, reason = guarded_tick(k, p, ctrl, ref)
        assert reason is None
    rig.commands()
    reasons = [guarded_tick(k, p, ctrl, ref)[1] for k in range(3, 7)]
    assert reasons[:3] == [None, None, None]
    assert reasons[3] == "rig link stale: no fresh measurement for more than 3 ticks (15 ms)"
    cmds = rig.commands()
    assert not any(c.hold for c in cmds[:3])
    # The tripping tick already applies the safe state: a stale link holds the last command.
    assert not cmds[3].hold and (cmds[3].u1_v, cmds[3].u2_v) == (cmds[2].u1_v, cmds[2].u2_v)


def test_guarded_tick_trips_on_non_finite_and_out_of_range_theta(rig: Rig) -> None:
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    ref = Reference("constant", 0.0)
    rig.meas(1, math.nan)
    _, reason = guarded_tick(0, rig.plant, ctrl, ref)
    assert reason == "non-finite measurement nan"
    # And a fault, so a start is refused (409) until theta is finite again.
    assert rig.plant.fault == "rig reports a non-finite theta (nan)"
    rig.meas(2, 0.0)
    _, reason = guarded_tick(1, rig.plant, ctrl, ref)  # still the fault of the last reading
    assert reason == "rig reports a non-finite theta (nan)"
    assert rig.plant.fault is None
    rig.meas(3, 123.0)
    _, reason = guarded_tick(2, rig.plant, ctrl, ref)
    assert reason == "theta 123.00 deg beyond the limit 90 deg"
    assert all(c.hold for c in rig.commands())


@pytest.mark.parametrize(
    "bad", ["127.0.0.1", "127.0.0.1:", ":9870", "host:0", "host:65536", "host:x", "", 9870]
)
def test_bad_rig_addresses_name_the_field(bad: object) -> None:
    with pytest.raises(
        ValueError, match=r"rig must be HOST:PORT with PORT an integer in \[1, 65535\]"
    ):
        parse_rig_address(bad)  # type: ignore[arg-type]


def test_ipv6_and_unresolvable_hosts() -> None:
    assert parse_rig_address("[::1]:9870") == ("::1", 9870)
    with pytest.raises(ValueError, match="cannot be resolved"):
        UdpPlant("no-such-host.invalid:9870")
    with pytest.raises(ValueError, match="watchdog_ticks must be an integer >= 1"):
        UdpPlant("127.0.0.1:9870", watchdog_ticks=0)


@pytest.mark.parametrize(
    ("waits", "expected_ns"),
    [
        ([1.0] * 16, 0),  # on target
        ([1.1] * 16, -10_000),  # 0.1 ms too late after arrival: tick 10 us earlier
        ([0.9] * 16, 10_000),
        ([0.2] * 16, 20_000),  # far: the step is capped at 20 us
        (
            [4.9] * 16,
            20_000,
        ),  # just before the arrival (seen a tick late): later, not 3.9 ms earlier
        ([3.4] * 16, -20_000),  # 2.4 ms late: earlier is the short way round
        ([1.05] * 9 + [250.0] * 7, -5_000),  # the median ignores a freeze's outliers
        ([], 0),
    ],
)
def test_phase_step(waits: list[float], expected_ns: int) -> None:
    assert phase_step_ns(waits, 1.0, 5.0) == pytest.approx(expected_ns, abs=1)


def test_phase_nudge_waits_for_enough_fresh_measurements(rig: Rig) -> None:
    p = rig.plant
    assert p.phase_nudge_ns() == 0
    for seq in range(1, 17):
        rig.meas(seq, 0.0)
        p.read()
        if seq < 16:
            assert p.phase_nudge_ns() == 0
    # Read as soon as it arrived: far less than the 1 ms target, so tick later, capped.
    assert p.phase_nudge_ns() == 20_000
    p.read()  # nothing fresh: no opinion
    assert p.phase_nudge_ns() == 0
    assert 0.0 <= p.link_stats()["wait_p50_ms"] < 1.0
