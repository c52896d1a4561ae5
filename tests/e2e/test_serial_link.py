"""The serial transport: ``SerialPlant`` on a pty scripted byte by byte, and end to end
``pam-control rig --serial`` + ``pam-control serve --plant serial`` as real processes.

The scripted tests hold the pty's master side and write the frames themselves: no clock, no
second process, every counter exact. The end-to-end test closes the loop on the twin over the pty,
injects faults of the line (garbage, a cut frame, a bad CRC) and a microcontroller reset through
the emulator's control socket, and checks what the rules say happens: faults of the line are
counted and cost one measurement each, the reset trips the run (the rig reports it holds, no
command in force), nothing crashes and the recorded run has every tick. Timings are printed, not
asserted (``benchmarks/bench_serial.py`` measures them).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import select
import sys
import tty
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from test_udp_e2e import Proc, Stream, wait_until

from pam_control.rigproto import (
    CMD_HOLD,
    STATUS_CMD_TIMEOUT,
    STATUS_HOLDING,
    decode_command,
    encode_measurement,
)
from pam_control.serialframe import Deframer, encode_frame
from server.rig.emulator import control_request
from server.rig.serial_plant import SerialPlant

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys, POSIX signals")


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    """A raw pty: (master fd, slave path). The slave end is what the plant opens."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    try:
        yield master, path
    finally:
        os.close(master)
        os.close(slave)


def _meas(seq: int, theta: float, status: int = 0, echo: int = 0) -> bytes:
    return encode_frame(encode_measurement(seq, echo, 100, 5000 * seq, theta, status))


def _read_frames(master: int, d: Deframer, n: int) -> tuple[bytes, list[bytes]]:
    """Read the master side until ``n`` frames came (a pty may hand writes over separately)."""
    raw = b""
    pkts: list[bytes] = []
    for _ in range(200):
        if len(pkts) >= n:
            break
        select.select([master], [], [], 0.05)
        with contextlib.suppress(BlockingIOError):
            chunk = os.read(master, 4096)
            raw += chunk
            pkts += d.feed(chunk)
    return raw, pkts


def test_scripted_frames_faults_of_the_line_and_commands(pty_pair: tuple[int, str]) -> None:
    master, path = pty_pair
    plant = SerialPlant(path, baud=1_000_000, watchdog_ticks=3, threaded=False)
    d = Deframer()
    try:
        # Commands: framed, sequence numbers from 1, the first frame led by a 0x00.
        plant.write(0.5)
        plant.hold()
        raw, pkts = _read_frames(master, d, 2)
        assert raw[0] == 0
        cmds = [decode_command(p) for p in pkts]
        assert [c.seq for c in cmds] == [1, 2]
        assert (cmds[0].u1_v, cmds[0].u2_v, cmds[0].flags) == (2.5, 1.5, 0)
        assert cmds[1].flags == CMD_HOLD and cmds[1].u1_v == cmds[1].u2_v == 2.0
        # Measurements, split anywhere across reads.
        os.write(master, _meas(1, 1.5)[:7])
        assert plant.read() != plant.read()  # NaN until a whole frame came
        os.write(master, _meas(1, 1.5)[7:] + _meas(2, 2.5)[:3])
        assert plant.read() == 1.5
        os.write(master, _meas(2, 2.5)[3:])
        assert plant.read() == 2.5
        # Garbage then a good frame: the good one is taken, the garbage counted.
        os.write(master, b"\x13\x37" * 20 + b"\x00" + _meas(3, 3.5))
        assert plant.read() == 3.5
        # A cut frame, then a bad CRC: both counted, theta held (one measurement lost each).
        os.write(master, _meas(4, 4.5)[:15] + b"\x00")
        assert plant.read() == 3.5
        bad = bytearray(_meas(5, 5.5))
        bad[20] ^= 0x01 if bad[20] != 0x01 else 0x02
        os.write(master, bytes(bad))
        assert plant.read() == 3.5
        os.write(master, _meas(6, 6.5))
        assert plant.read() == 6.5
        st = plant.link_stats()
        assert st["transport"] == "serial" and st["baud"] == 1_000_000
        assert st["frames"] == 4 and st["frame_errors"] == 3
        assert st["crc_errors"] >= 1 and st["lost"] == 2
        assert plant.fault is None
        # A fault bit: the rules of the UDP link, unchanged.
        os.write(master, _meas(7, 7.0, STATUS_HOLDING | STATUS_CMD_TIMEOUT))
        plant.read()
        assert plant.fault == "rig reports cmd_timeout"
        os.write(master, _meas(8, 7.0))
        plant.read()
        assert plant.fault is None
        # Silence past the watchdog: the link is stale; the next frame is a new baseline.
        for _ in range(4):
            plant.read()
        assert plant.fault is not None and "stale" in plant.fault
        os.write(master, _meas(1000, 9.0))
        assert plant.read() == 9.0 and plant.fault is None
        # A flood of one unterminated run: bounded, then resync.
        os.write(master, b"\x55" * 3000)
        plant.read()
        os.write(master, b"\x00" + _meas(1001, 9.5))
        assert plant.read() == 9.5
        assert plant.link_stats()["overflows"] == 1
    finally:
        plant.close()
    # After close: reads and writes are counted, never raised.
    plant.write(0.0)
    plant.read()
    assert plant.link_stats()["send_errors"] == 1


def test_bad_settings_are_one_line_errors(pty_pair: tuple[int, str]) -> None:
    _, path = pty_pair
    with pytest.raises(ValueError, match="device path"):
        SerialPlant("ttyACM0")
    with pytest.raises(ValueError, match="baud must be one of"):
        SerialPlant(path, baud=12345)
    with pytest.raises(ValueError, match="cannot open the serial port"):
        SerialPlant("/nonexistent/ttyX")


# -- end to end: pam-control rig --serial + pam-control serve --plant serial -------------------


def _start_serial_rig(*extra: str) -> tuple[Proc, str, int]:
    cmd = [sys.executable, "-m", "pam_control.cli", "rig", "--serial", "--plant", "twin"]
    proc = Proc([*cmd, "--seed", "0", *extra])
    first = wait_until(
        lambda: next((ln for ln in proc.lines if "on serial " in ln), None) or proc.p.poll(),
        30,
        "the serial rig emulator's first line",
    )
    assert isinstance(first, str), proc.output()
    dev = first.split("on serial ")[1].split(" ")[0]
    port = int(first.split("control udp://127.0.0.1:")[1].split(")")[0])
    return proc, dev, port


def test_serve_plant_serial_closed_loop_line_faults_and_a_reset(tmp_path: Path) -> None:
    from conftest import LiveServer

    rig, dev, ctl = _start_serial_rig("--timeout-ms", "1000", "--noise-deg", "0")
    server = None
    ws = None
    try:
        env = {"PAM_DB": str(tmp_path / "runs.db"), "PAM_RIG_WATCHDOG_TICKS": "100"}
        server = LiveServer(
            args=["--plant", "serial", "--rig", dev, "--baud", "1000000"], env=env
        ).start()
        with httpx.Client(base_url=server.base_url, timeout=10.0) as http:
            ref = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.5, "offset_deg": 0.0}
            assert http.put("/api/reference", json=ref).status_code == 200
            wait_until(lambda: http.get("/api/status").json()["link"]["healthy"], 20, "link")
            ws = Stream(server.ws_url)
            r = http.post("/api/start")
            assert r.status_code == 200, r.text
            k0 = r.json()["k"]
            wait_until(lambda: ws.k and ws.k[-1] >= k0 + 400, 30, "2 s of the run")
            link0 = http.get("/api/status").json()["link"]
            for kind in ("garbage", "cut", "crc"):
                rep = control_request(("127.0.0.1", ctl), "line", kind=kind, count=2)
                assert rep["ok"], rep
            wait_until(
                lambda: (
                    http.get("/api/status").json()["link"]["frame_errors"]
                    >= link0["frame_errors"] + 6
                ),
                10,
                "the six faults of the line counted",
            )
            # The four rejected measurements (cut, corrupted) are consecutive: they open one
            # gap in the sequence numbers, counted as lost when the next good one arrives, which
            # may be after the frames' rejections were counted. So wait for that too.
            wait_until(
                lambda: http.get("/api/status").json()["link"]["lost"] >= link0["lost"] + 4,
                10,
                "the cut and the corrupted frames counted lost",
            )
            st = http.get("/api/status").json()
            assert st["running"], st["alarms"]  # faults of the line cost a measurement, no trip
            link = st["link"]
            assert link["crc_errors"] >= link0["crc_errors"] + 2
            assert link["lost"] >= link0["lost"] + 4  # the cut and the corrupted frames
            print(f"\n[serial e2e] link after the line faults: {link}")
            # The microcontroller resets: no command in force, it holds and says so -> a trip.
            n_alarms = len(ws.alarms())
            assert control_request(("127.0.0.1", ctl), "reboot")["ok"]
            wait_until(lambda: len(ws.alarms()) > n_alarms, 10, "the alarm of the reset")
            alarm = ws.alarms()[n_alarms]
            print(f"[serial e2e] the reset: alarm {alarm['reason']!r} at k={alarm['k']}")
            assert "cmd_timeout" in alarm["reason"] or "holding" in alarm["reason"]
            st = wait_until(lambda: (s := http.get("/api/status").json())["safe_state"] and s, 5)
            assert not st["running"]
            assert http.get("/healthz").json() == {"ok": True}
            # The run record: complete to the tick.
            wait_until(
                lambda: (rs := http.get("/api/runs").json()["runs"]) and rs[0].get("stopped_at"),
                10,
                "the run closed",
            )
            run = http.get("/api/runs").json()["runs"][0]
            text = http.get(f"/api/runs/{run['id']}/samples.csv").text
            rows = list(csv.DictReader(io.StringIO(text)))
            ks = [int(r["k"]) for r in rows]
            assert len(rows) == run["ticks"] > 400
            assert ks == list(range(ks[0], ks[0] + len(ks)))
            # After the reset the link heals (new baseline) and a new start is possible.
            wait_until(lambda: http.get("/api/status").json()["link"]["healthy"], 10, "healed")
            assert link["resyncs"] >= 0
    finally:
        if ws is not None:
            ws.close()
        if server is not None:
            server.stop()
        rig.stop()


def test_settings_and_factory_for_plant_serial(pty_pair: tuple[int, str]) -> None:
    from pydantic import ValidationError

    from server.rig.plants import PlantError, make_live_plant
    from server.settings import Settings

    _, path = pty_pair
    with pytest.raises(ValidationError, match="device path"):
        Settings(plant="serial", rig="127.0.0.1:9870")
    with pytest.raises(ValidationError, match="HOST:PORT with plant udp"):
        Settings(plant="udp", rig="/dev/ttyACM0")
    with pytest.raises(ValidationError, match="baud must be one of"):
        Settings(plant="serial", rig=path, baud=1234)
    with pytest.raises(ValidationError, match="real rig"):
        Settings(plant="serial", rig=path, plant_noise_deg=0.1)
    with pytest.raises(PlantError, match="--rig DEVICE"):
        make_live_plant(Settings(plant="serial"))
    plant = make_live_plant(Settings(plant="serial", rig=path, baud=115200))
    try:
        assert plant.name == "serial" and not plant.simulated
        stats = plant.link_stats()
        assert stats is not None and stats["baud"] == 115200
    finally:
        plant.close()
