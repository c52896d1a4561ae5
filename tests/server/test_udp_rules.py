"""The UDP link's rules (docs/rig-protocol.md section 5.2) on real sockets on 127.0.0.1.

Three rules, each driven packet by packet (no clock waits, no timing thresholds):

* a sequence jump is believed only when consistent: one stray datagram far ahead (or far
  behind) is dropped and the genuine sequence goes on; a real jump is followed after
  ``JUMP_CONFIRM`` packets in a row agree;
* the fault bits of every measurement of a drain count, not only the newest one's;
* the watchdog (and the rig's CMD_TIMEOUT bit) is a fault only while armed (a run in progress).

The "rig" is either a plain socket the test writes packets from, or the rig emulator driven with
a fake clock (its socket real, its threads not started).
"""

from __future__ import annotations

import json
import math
import select
import socket
from collections.abc import Iterator

import pytest

from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.experiments import make_plant
from pam_control.loop import guarded_tick, hold_tick
from pam_control.references import Reference
from pam_control.rigproto import (
    STATUS_CMD_TIMEOUT,
    STATUS_HOLDING,
    STATUS_HW_ESTOP,
    STATUS_SENSOR_FAULT,
    encode_measurement,
)
from server.rig.emulator import CONTROL_MAGIC, RigEmulator
from server.rig.udp_plant import JUMP_CONFIRM, JUMP_WINDOW, UdpPlant

MS = 1_000_000  # ns
STALE = "rig link stale: no fresh measurement for more than 3 ticks (15 ms)"


class Rig:
    """A scripted rig: a bound socket that sends measurement packets to the plant."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.plant = UdpPlant(f"127.0.0.1:{self.port}")
        self.dest = self.plant._sock.getsockname()

    def meas(self, *seqs: int, status: int = 0, theta: float | None = None) -> None:
        """Send one measurement per seq (theta = seq unless given), then wait until readable."""
        for seq in seqs:
            th = float(seq) if theta is None else theta
            pkt = encode_measurement(seq % 2**32, 0, 0, 5000 * seq, th, status)
            self.sock.sendto(pkt, self.dest)
        # Loopback delivers in order; readability is a synchronisation, not a timing assumption.
        select.select([self.plant._sock], [], [], 2.0)

    def close(self) -> None:
        self.plant.close()
        self.sock.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def stats(r: Rig) -> dict[str, object]:
    return r.plant.link_stats()


# -- sequence jumps ----------------------------------------------------------------------------
def test_one_stray_far_ahead_does_not_derail_the_genuine_sequence(rig: Rig) -> None:
    p = rig.plant
    rig.meas(100)
    assert p.read() == 100.0
    rig.meas(101 + 500)  # a stray: the genuine 101's seq with a corrupt high bit or so
    assert p.read() == 100.0  # dropped: the previous theta, ageing
    for seq in range(101, 121):  # the genuine sequence goes on, tick after tick
        rig.meas(seq)
        assert p.read() == float(seq)
        assert p.fault is None
    s = stats(rig)
    assert (s["stale"], s["resyncs"], s["lost"], s["outages"]) == (1, 0, 0, 0)


def test_one_stray_in_the_same_drain_as_the_genuine_packet_is_dropped(rig: Rig) -> None:
    p = rig.plant
    rig.meas(7)
    p.read()
    rig.meas(8, 8 + 10_000, 9)  # genuine, stray, genuine: one drain
    assert p.read() == 9.0
    rig.meas(10)
    assert p.read() == 10.0
    s = stats(rig)
    assert (s["stale"], s["resyncs"], s["late"]) == (1, 0, 1)


def test_a_stray_far_behind_is_dropped_too(rig: Rig) -> None:
    p = rig.plant
    rig.meas(5000)
    p.read()
    rig.meas(5001 - 700)
    assert p.read() == 5000.0
    rig.meas(5001)
    assert p.read() == 5001.0
    assert (stats(rig)["stale"], stats(rig)["resyncs"]) == (1, 0)


def test_a_jump_within_the_window_is_fresh_at_once_and_counts_lost(rig: Rig) -> None:
    p = rig.plant
    rig.meas(10)
    p.read()
    rig.meas(10 + JUMP_WINDOW)
    assert p.read() == float(10 + JUMP_WINDOW)
    s = stats(rig)
    assert (s["lost"], s["stale"], s["resyncs"]) == (JUMP_WINDOW - 1, 0, 0)


def test_a_real_jump_is_followed_once_three_in_a_row_agree(rig: Rig) -> None:
    p = rig.plant
    assert JUMP_CONFIRM == 3
    rig.meas(10)
    p.read()
    new = 10 + JUMP_WINDOW + 1_000
    rig.meas(new)
    assert p.read() == 10.0  # one: not believed
    rig.meas(new + 1)
    assert p.read() == 10.0  # two: not yet
    assert p.fault is None  # two stale reads are within the 3-tick watchdog
    rig.meas(new + 2)
    assert p.read() == float(new + 2)  # three in a row: the new sequence
    rig.meas(new + 3)
    assert p.read() == float(new + 3)
    s = stats(rig)
    assert (s["stale"], s["resyncs"], s["lost"], s["outages"]) == (2, 1, 0, 0)
    assert p.fault is None


def test_a_restarted_counter_without_silence_is_followed_too(rig: Rig) -> None:
    """A rig that restarts its sequence at 0 faster than the watchdog notices."""
    p = rig.plant
    rig.meas(90_000)
    p.read()
    rig.meas(0, 1, 2)  # one drain: far behind the window, but consistent
    assert p.read() == 2.0
    rig.meas(3)
    assert p.read() == 3.0
    assert (stats(rig)["resyncs"], stats(rig)["stale"]) == (1, 2)


def test_the_agreement_must_be_consecutive(rig: Rig) -> None:
    """Strays interleaved with the genuine sequence never take over, however many."""
    p = rig.plant
    rig.meas(1)
    p.read()
    for seq in range(2, 40):
        rig.meas(seq + 500, seq)  # a stray stream, each followed by a genuine packet
        assert p.read() == float(seq)
    s = stats(rig)
    assert (s["stale"], s["resyncs"], s["outages"]) == (38, 0, 0)
    assert p.fault is None


def test_implausible_packets_that_disagree_with_each_other_never_take_over(rig: Rig) -> None:
    p = rig.plant
    rig.meas(1)
    p.read()
    rig.meas(1000, 5000, 9000, 2000, 80_000)  # five strays in a row, no two consistent
    assert p.read() == 1.0
    rig.meas(2)
    assert p.read() == 2.0
    assert (stats(rig)["stale"], stats(rig)["resyncs"]) == (5, 0)


def test_after_silence_past_the_watchdog_the_first_packet_is_a_new_baseline(rig: Rig) -> None:
    p = rig.plant
    rig.meas(50)
    p.read()
    for _ in range(4):
        p.read()
    assert p.fault == STALE
    rig.meas(7_000_000, 7_000_001)  # a rig restarted on another count, in one drain
    assert p.read() == 7_000_001.0
    assert p.fault is None
    s = stats(rig)
    assert (s["stale"], s["resyncs"], s["lost"], s["late"]) == (0, 0, 0, 1)


def test_the_emulators_stray_does_not_trip_a_guarded_run() -> None:
    """The other end for real: the rig emulator sends a stray next to a genuine packet."""
    emu = RigEmulator(make_plant("arx", seed=0), port=0, seed=0)
    plant = UdpPlant(f"127.0.0.1:{emu.address[1]}")
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    ref = Reference("pure_sine", 10.0, 0.5)
    try:
        pump_commands(emu, plant, 0)
        for k in range(40):
            if k == 10:
                emu.send_stray(500)
            emu.tick(k * 5 * MS)
            wait_readable(plant)
            _, reason = guarded_tick(k, plant, ctrl, ref)
            assert reason is None, (k, reason)
            pump_commands(emu, plant, k * 5 * MS + MS)
        s = plant.link_stats()
        assert emu.stats["strays_sent"] == 1
        assert (s["stale"], s["resyncs"], s["outages"], s["stale_reads"]) == (1, 0, 0, 0)
    finally:
        plant.close()
        emu.stop()


# -- fault bits --------------------------------------------------------------------------------
def test_a_fault_bit_followed_at_once_by_a_clean_packet_still_trips(rig: Rig) -> None:
    p = rig.plant
    rig.meas(1)
    p.read()
    rig.meas(2, status=STATUS_SENSOR_FAULT, theta=math.nan)
    rig.meas(3, theta=1.5)  # clean, in the same drain
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    _, reason = guarded_tick(0, p, ctrl, Reference("constant", 0.0))
    assert reason == "rig reports sensor_fault"
    assert p.link_stats()["rig_status"] == []  # the newest packet's own bits
    rig.meas(4)  # a drain of clean packets only: the fault is gone
    p.read()
    assert p.fault is None


def test_the_fault_of_the_last_drain_stays_while_nothing_new_comes(rig: Rig) -> None:
    p = rig.plant
    rig.meas(1, status=STATUS_HW_ESTOP)
    rig.meas(2)
    p.read()
    assert p.fault == "rig reports hw_estop"
    p.read()  # nothing new: the last word on the rig's state still holds
    assert p.fault == "rig reports hw_estop"


def test_a_late_packet_with_a_fault_bit_counts(rig: Rig) -> None:
    p = rig.plant
    rig.meas(1)
    p.read()
    rig.meas(3)  # 2 missing
    p.read()
    assert p.fault is None
    rig.meas(2, status=STATUS_SENSOR_FAULT)  # 2 arrives late, alone in its drain
    assert p.read() == 3.0  # theta stays the newest one's
    assert p.fault == "rig reports sensor_fault"
    assert stats(rig)["out_of_order"] == 1


def test_fault_bits_of_dropped_packets_do_not_count(rig: Rig) -> None:
    """A duplicate was seen already; a stray's seq is corrupt, so is the rest of it."""
    p = rig.plant
    rig.meas(1)
    rig.meas(2)
    p.read()
    rig.meas(2, 2 + 900, status=STATUS_SENSOR_FAULT)
    rig.meas(3)
    p.read()
    assert p.fault is None
    assert (stats(rig)["duplicate"], stats(rig)["stale"]) == (1, 1)


def test_the_emulators_one_packet_fault_trips_even_when_superseded() -> None:
    """The rig emulator reports SENSOR_FAULT in one packet; a clean one follows at once."""
    emu = RigEmulator(make_plant("arx", seed=0), port=0, seed=0)
    plant = UdpPlant(f"127.0.0.1:{emu.address[1]}")
    ctrl = SlidingModeController(TABLE2_GAINS["smc"])
    ref = Reference("constant", 0.0)
    try:
        pump_commands(emu, plant, 0)
        emu.tick(0)
        wait_readable(plant)
        assert guarded_tick(0, plant, ctrl, ref)[1] is None
        pump_commands(emu, plant, 1 * MS)
        emu.inject_status(STATUS_SENSOR_FAULT, 1)  # one packet only (a rig should hold it 3)
        emu.tick(5 * MS)
        emu.tick(10 * MS)  # clean; both wait for the server's next tick (loopback is in order)
        wait_readable(plant)
        _, reason = guarded_tick(1, plant, ctrl, ref)
        assert reason == "rig reports sensor_fault"
        s = plant.link_stats()
        assert (s["late"], s["rig_status"]) == (1, ["emulated"])
    finally:
        plant.close()
        emu.stop()


# -- watchdog arming ---------------------------------------------------------------------------
def test_disarmed_silence_is_no_fault_and_no_outage(rig: Rig) -> None:
    p = rig.plant
    assert p.armed  # armed from construction
    assert p.arm(False) is None
    rig.meas(1)
    p.read()
    for _ in range(50):
        p.read()  # an idle server's stall: 250 ms without a fresh measurement
    assert p.fault is None
    s = stats(rig)
    assert (s["outages"], s["armed"]) == (0, False)
    # The link's own state is still shown as it is.
    assert (s["healthy"], s["fault"]) == (False, STALE)
    # Arming before a start: the stale link is a fault at once (the start is refused).
    assert p.arm(True) == STALE
    assert p.fault == STALE
    rig.meas(2)
    p.read()
    assert p.fault is None


def test_no_rig_at_all_is_no_fault_while_disarmed(rig: Rig) -> None:
    p = rig.plant
    p.arm(False)
    for _ in range(10):
        p.read()
    assert p.fault is None
    assert stats(rig)["fault"] == (
        f"no measurement from the rig at 127.0.0.1:{rig.port} for more than 3 ticks (15 ms)"
    )
    assert p.arm(True) == stats(rig)["fault"]


def test_cmd_timeout_counts_only_while_armed(rig: Rig) -> None:
    p = rig.plant
    p.arm(False)
    rig.meas(1, status=STATUS_CMD_TIMEOUT | STATUS_HOLDING)  # the rig held on its own
    p.read()
    assert p.fault is None
    assert p.arm(True) == "rig reports cmd_timeout"


@pytest.mark.parametrize(("bit", "name"), [(STATUS_SENSOR_FAULT, "sensor_fault"), (8, "hw_estop")])
def test_real_rig_faults_count_while_disarmed(rig: Rig, bit: int, name: str) -> None:
    p = rig.plant
    p.arm(False)
    rig.meas(1, status=bit)
    p.read()
    assert p.fault == f"rig reports {name}"


def test_an_outage_that_began_armed_stays_a_fault_when_disarmed(rig: Rig) -> None:
    """The run trips on it and ends; the stale link is still why a start is refused."""
    p = rig.plant
    rig.meas(1)
    p.read()
    for _ in range(4):
        p.read()
    assert p.fault == STALE and stats(rig)["outages"] == 1
    p.arm(False)  # the run has ended
    p.read()
    assert p.fault == STALE
    rig.meas(2)
    p.read()
    assert p.fault is None
    assert stats(rig)["outages"] == 1


def test_an_idle_loop_on_a_disarmed_plant_never_alarms_on_a_stall(rig: Rig) -> None:
    """What the loop service sees on its hold ticks: no fault through a long stall."""
    p = rig.plant
    p.arm(False)
    ref = Reference("constant", 0.0)
    for k in range(5):
        rig.meas(k + 1)
        hold_tick(k, p, ref)
        assert p.fault is None
    for k in range(5, 100):  # 475 ms without a measurement while holding
        hold_tick(k, p, ref)
        assert p.fault is None
    rig.meas(300)  # the rig's count went on meanwhile: > 50 ahead, after silence: a baseline
    hold_tick(100, p, ref)
    assert p.fault is None
    assert stats(rig)["outages"] == 0


# -- the emulator's control datagrams for these faults --------------------------------------
def _control(emu: RigEmulator, **req: object) -> dict[str, object]:
    reply = emu.handle_datagram(CONTROL_MAGIC + json.dumps(req).encode(), ("127.0.0.1", 1), 0)
    assert reply is not None and reply[:4] == CONTROL_MAGIC
    out: dict[str, object] = json.loads(reply[4:])
    return out


def test_control_ops_fault_and_stray() -> None:
    emu = RigEmulator(make_plant("arx", seed=0), port=0, seed=0)
    try:
        assert _control(emu, op="fault", bits=["sensor_fault"], packets=3)["ok"]
        assert (emu._inject_bits, emu._inject_left) == (STATUS_SENSOR_FAULT, 3)
        assert _control(emu, op="stray", offset=-700)["ok"]
        assert emu._strays == [-700]
        for bad in (
            {"op": "fault", "bits": ["holding"]},
            {"op": "fault", "bits": "sensor_fault"},
            {"op": "fault", "bits": ["hw_estop"], "packets": 0},
            {"op": "stray", "offset": 0},
            {"op": "stray", "offset": "5"},
        ):
            rep = _control(emu, **bad)
            assert rep["ok"] is False and rep["error"], bad
    finally:
        emu.stop()


# -- helpers for the emulator-driven tests ----------------------------------------------------
def wait_readable(plant: UdpPlant) -> None:
    assert select.select([plant._sock], [], [], 2.0)[0]


def pump_commands(emu: RigEmulator, plant: UdpPlant, now_ns: int) -> None:
    """Hand the commands the plant has sent (hold one first, if none) to the emulator."""
    if plant.sent == 0:
        plant.hold()
    sock = emu._sock
    assert select.select([sock], [], [], 2.0)[0]
    while select.select([sock], [], [], 0.0)[0]:
        data, addr = sock.recvfrom(256)
        emu.handle_datagram(data, addr, now_ns)
