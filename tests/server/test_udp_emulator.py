"""The rig emulator's logic with a fake clock: its socket is real, its threads are not started.

Each test calls ``tick(now_ns)`` and ``handle_datagram(data, addr, now_ns)`` itself, so command
timeouts, delays and drops happen at chosen instants; a plain socket plays the server.
"""

from __future__ import annotations

import select
import socket
import subprocess
import sys
from collections.abc import Iterator

import pytest

from pam_control.plants.arx import ArxPlant
from pam_control.rigproto import (
    STATUS_CMD_TIMEOUT,
    STATUS_EMULATED,
    STATUS_HOLDING,
    STATUS_OVERRUN,
    Measurement,
    PacketError,
    decode_measurement,
    encode_command,
)
from pam_control.valves import valve_voltages
from server.rig.emulator import CONTROL_MAGIC, RigEmulator, control_request

MS = 1_000_000  # ns


class Server:
    """Plays the server: a socket that sends commands and collects measurements."""

    def __init__(self, emu: RigEmulator) -> None:
        self.emu = emu
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = self.sock.getsockname()
        self.seq = 0

    def command(self, u: float, now_ns: int, hold: bool = False, seq: int | None = None) -> None:
        self.seq = self.seq + 1 if seq is None else seq
        u1, u2 = valve_voltages(u)
        pkt = encode_command(self.seq, u1, u2, 1 if hold else 0)
        self.emu.handle_datagram(pkt, self.addr, now_ns)

    def received(self) -> list[bytes]:
        out = []
        while select.select([self.sock], [], [], 0.0)[0]:
            out.append(self.sock.recv(256))
        return out

    def measurements(self) -> list[Measurement]:
        return [decode_measurement(p) for p in self.received()]


@pytest.fixture
def emu() -> Iterator[RigEmulator]:
    e = RigEmulator(ArxPlant(), port=0, timeout_ms=50.0, seed=1)
    yield e
    e.stop()


def test_follows_commands_like_the_plant_it_wraps(emu: RigEmulator) -> None:
    srv = Server(emu)
    twin = ArxPlant()  # an independent copy stepped by hand
    us = [0.5, 1.0, -0.25, 2.0, -2.0, 0.0, 0.3]
    t = 0
    srv.command(us[0], t)
    emu.tick(t)  # tick 0: the rest state, no step yet
    got = [srv.measurements()[0]]
    for i in range(1, len(us)):
        t += 5 * MS
        srv.command(us[i], t - 2 * MS)  # arrives 2 ms before the next tick
        emu.tick(t)
        got.append(srv.measurements()[0])
    expected = [twin.read()]
    for u in us[1:]:
        twin.write(u)  # the command received during an interval is in force for all of it
        expected.append(twin.read())
    assert [m.theta_deg for m in got] == pytest.approx(expected, abs=1e-12)
    assert [m.seq for m in got] == list(range(1, len(us) + 1))
    assert [m.echo_seq for m in got] == list(range(1, len(us) + 1))
    assert got[1].echo_age_us == 2000  # held 2 ms before the tick that sampled theta
    assert all(m.status == STATUS_EMULATED for m in got)
    assert got[-1].t_us == 30_000


def test_a_rig_is_silent_until_a_controller_talks_to_it(emu: RigEmulator) -> None:
    srv = Server(emu)
    emu.tick(0)
    assert srv.received() == []
    assert emu.status()["state"] == "safe"
    srv.command(0.0, 1 * MS)
    emu.tick(5 * MS)
    (m,) = srv.measurements()
    assert m.status == STATUS_EMULATED


def test_hold_flag_puts_the_valves_at_p0(emu: RigEmulator) -> None:
    srv = Server(emu)
    srv.command(1.5, 0, hold=True)
    emu.tick(0)
    emu.tick(5 * MS)
    assert emu.status()["u_v"] == 0.0
    assert srv.measurements()[-1].status == STATUS_EMULATED | STATUS_HOLDING


def test_command_timeout_goes_to_its_own_safe_state_and_back(emu: RigEmulator) -> None:
    srv = Server(emu)
    srv.command(1.0, 0)
    for j in range(11):  # ticks 0..10: 50 ms of rig time since the command, not more
        emu.tick(j * 5 * MS)
    assert emu.status()["u_v"] == 1.0
    emu.tick(55 * MS)  # 55 ms > 50 ms: safe
    st = emu.status()
    assert (st["state"], st["safe"], st["u_v"], st["safe_entries"]) == ("safe", True, 0.0, 1)
    m = srv.measurements()[-1]
    assert m.status & STATUS_CMD_TIMEOUT and m.status & STATUS_HOLDING
    srv.command(0.5, 57 * MS)
    emu.tick(60 * MS)
    assert emu.status()["state"] == "running"
    assert srv.measurements()[-1].status == STATUS_EMULATED


def test_the_timeout_runs_on_rig_time_not_on_the_host_clock(emu: RigEmulator) -> None:
    """A host stall of the emulator itself (one late wake-up) is not a missing controller."""
    srv = Server(emu)
    srv.command(1.0, 0)
    emu.tick(0)
    emu.tick(200 * MS, steps=40)  # woke 195 ms late
    st = emu.status()
    assert (st["state"], st["overruns"]) == ("running", 39)
    assert srv.measurements()[-1].status == STATUS_EMULATED | STATUS_OVERRUN


def test_a_second_controller_is_refused_while_the_first_is_live(emu: RigEmulator) -> None:
    a, b = Server(emu), Server(emu)
    a.command(0.5, 0)
    b.command(-0.5, 1 * MS)
    assert emu.stats["cmd_foreign"] == 1
    emu.tick(5 * MS)
    assert emu.status()["peer"] == f"127.0.0.1:{a.addr[1]}"
    # After the first falls silent past the timeout, the second may take over (a restarted
    # server has a new port and restarts its sequence numbers).
    for j in range(2, 14):
        emu.tick(j * 5 * MS)
    b.command(-0.5, 66 * MS, seq=1)
    emu.tick(70 * MS)
    assert emu.status()["peer"] == f"127.0.0.1:{b.addr[1]}"
    assert emu.status()["u_v"] == -0.5
    assert b.measurements()
    assert all(m.echo_seq == 1 for m in a.measurements())  # a heard only about its own


def test_old_or_repeated_command_sequence_numbers_are_refused(emu: RigEmulator) -> None:
    srv = Server(emu)
    srv.command(0.5, 0, seq=10)
    srv.command(1.0, 1 * MS, seq=9)
    srv.command(1.0, 2 * MS, seq=10)
    assert emu.stats["cmd_stale"] == 2
    emu.tick(5 * MS)
    assert emu.status()["u_v"] == 0.5


def test_malformed_commands_are_counted(emu: RigEmulator) -> None:
    srv = Server(emu)
    for junk in (b"", b"PAMC", encode_command(1, 2.0, 2.0)[:-1], b"\x00" * 32):
        emu.handle_datagram(junk, srv.addr, 0)
    assert emu.stats["cmd_malformed"] == 4
    assert emu.status()["peer"] is None


def test_pause_is_silence_both_ways_and_the_timeout_fires(emu: RigEmulator) -> None:
    srv = Server(emu)
    srv.command(1.0, 0)
    emu.tick(0)
    srv.received()
    emu.pause()
    for i in range(1, 20):
        srv.command(1.0, i * 5 * MS - 1 * MS)
        emu.tick(i * 5 * MS)
    assert srv.received() == []
    st = emu.status()
    assert st["state"] == "paused" and st["cmd_ignored_paused"] == 19
    assert st["safe_entries"] == 1  # no command for > 50 ms while paused
    emu.resume()
    srv.command(1.0, 101 * MS)
    emu.tick(105 * MS)
    assert srv.measurements()[-1].status == STATUS_EMULATED
    assert emu.status()["state"] == "running"


def test_delay_holds_commands_and_measurements_back(emu: RigEmulator) -> None:
    emu.set_faults(delay_ms=3.0)
    srv = Server(emu)
    srv.command(1.0, 0)
    emu.tick(1 * MS)
    assert emu.status()["peer"] is None  # the command is still "on the wire"
    assert emu.release_due(2 * MS) == 3 * MS
    assert emu.release_due(3 * MS) is None
    emu.tick(5 * MS)
    assert srv.received() == []  # the measurement is on the wire for 3 ms
    assert emu.release_due(8 * MS - 1) == 8 * MS
    emu.release_due(8 * MS)
    (m,) = srv.measurements()
    assert m.echo_age_us == 2000  # in force from t = 3 ms, sampled at t = 5 ms


def test_drop_is_seeded_and_counted(emu: RigEmulator) -> None:
    emu.set_faults(drop=0.2)
    srv = Server(emu)
    n = 2000
    with_peer = got = 0
    for i in range(n):
        srv.command(0.0, i * 5 * MS - 1)
        emu.tick(i * 5 * MS)
        with_peer += emu.status()["peer"] is not None
        got += len(srv.received())  # and keep the socket buffer empty
    st = emu.status()
    assert st["cmd_dropped"] + st["cmd_accepted"] == n
    assert st["meas_dropped"] + st["meas_sent"] == with_peer
    assert got == st["meas_sent"]
    # 20 % of 2000 per direction: 400 +/- 4.5 sigma (sigma ~ 18)
    assert 320 < st["cmd_dropped"] < 480
    assert 320 < st["meas_dropped"] < 480
    again = RigEmulator(ArxPlant(), port=0, drop=0.2, seed=1)
    srv2 = Server(again)
    for i in range(n):
        srv2.command(0.0, i * 5 * MS - 1)
        again.tick(i * 5 * MS)
        srv2.received()
    assert again.status()["cmd_dropped"] == st["cmd_dropped"]
    again.stop()


def test_garbage_is_an_extra_malformed_datagram(emu: RigEmulator) -> None:
    emu.set_faults(garbage=1.0)
    srv = Server(emu)
    for i in range(40):
        srv.command(0.0, i * 5 * MS - 1)
        emu.tick(i * 5 * MS)
    pkts = srv.received()
    good, bad = [], 0
    for p in pkts:
        try:
            good.append(decode_measurement(p))
        except PacketError:
            bad += 1
    assert len(good) == 40 and bad == 40 == emu.stats["garbage_sent"]


@pytest.mark.parametrize("catch_up", [False, True])
def test_a_late_wakeup_pauses_or_catches_up_the_physics(catch_up: bool) -> None:
    e = RigEmulator(ArxPlant(), port=0, catch_up=catch_up)
    try:
        srv = Server(e)
        twin = ArxPlant()
        srv.command(1.0, 0)
        e.tick(0)
        srv.command(1.0, 1 * MS)
        e.tick(15 * MS, steps=3)  # woke 10 ms late
        for _ in range(3 if catch_up else 1):
            twin.write(1.0)
        m = srv.measurements()[-1]
        assert m.theta_deg == pytest.approx(twin.read(), abs=1e-12)
        assert m.status & STATUS_OVERRUN
        assert e.stats["overruns"] == 2
        assert e.status()["k"] == (4 if catch_up else 2)
    finally:
        e.stop()


def test_control_datagrams(emu: RigEmulator) -> None:
    lo = ("127.0.0.1", 5555)
    reply = emu.handle_datagram(CONTROL_MAGIC + b'{"op": "set", "drop": 0.5}', lo, 0)
    assert reply is not None and b'"ok": true' in reply and emu.drop == 0.5
    reply = emu.handle_datagram(CONTROL_MAGIC + b'{"op": "set", "drop": 1.0}', lo, 0)
    assert reply is not None and b"drop must be in [0, 1)" in reply and emu.drop == 0.5
    reply = emu.handle_datagram(CONTROL_MAGIC + b'{"op": "load", "kg": 5}', lo, 0)
    assert reply is not None and emu.plant.load_kg == 5.0
    emu.plant.write(1.0)
    assert emu.plant.read() != 0.0
    reply = emu.handle_datagram(CONTROL_MAGIC + b'{"op": "reset"}', lo, 0)
    assert reply is not None and emu.plant.read() == 0.0 and emu.plant.load_kg == 0.0
    reply = emu.handle_datagram(CONTROL_MAGIC + b'{"op": "fly"}', lo, 0)
    assert reply is not None and b"op must be" in reply
    reply = emu.handle_datagram(CONTROL_MAGIC + b"\xff{", lo, 0)
    assert reply is not None and b'"ok": false' in reply
    # Only from this machine.
    assert emu.handle_datagram(CONTROL_MAGIC + b'{"op": "pause"}', ("10.1.2.3", 5555), 0) is None
    assert emu.status()["state"] != "paused"


def test_threads_and_control_request_on_a_real_clock() -> None:
    e = RigEmulator(ArxPlant(), port=0)
    e.start()
    try:
        st = control_request(e.address, "status")
        assert st["ok"] and st["status"]["plant"] == "arx"
        assert control_request(e.address, "pause")["status"]["state"] == "paused"
        assert control_request(e.address, "resume")["status"]["state"] == "safe"
    finally:
        e.stop()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--drop", "1"], "--drop: 1 is not a number in [0.0, 1.0)"),
        (["--delay-ms", "-1"], "--delay-ms: -1 is not a number in [0.0, 1000.0]"),
        (["--port", "70000"], "--port: 70000 is not an integer in [0, 65535]"),
        (["--plant", "udp"], "--plant: invalid choice: 'udp'"),
        (["--timeout-ms", "nan"], "--timeout-ms: nan is not a number in [1.0, 60000.0]"),
    ],
)
def test_cli_rejects_bad_arguments(args: list[str], message: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pam_control.cli", "rig", *args],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_runs_and_prints_its_address() -> None:
    cmd = [sys.executable, "-m", "pam_control.cli", "rig", "--plant", "arx", "--port", "0"]
    r = subprocess.run(
        [*cmd, "--duration", "0.3"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert first.startswith("rig emulator (arx plant) on udp://127.0.0.1:")
    assert "pam-control serve --plant udp --rig 127.0.0.1:" in first
    assert "rig emulator stopped:" in r.stdout
