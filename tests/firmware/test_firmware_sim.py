"""Hardware in the loop, emulated: the firmware's ELF in simavr, driven by ``serve --plant serial``.

The harness (``firmware/sim/pam_sim.c``, built here with the firmware) runs the image on an
emulated ATmega2560 in real time, bridges its UART to a pty, feeds ADC0 from an ARX plant (Table
I) and reads the valve outputs back from Timer1's compare registers. One server process drives it
at 200 Hz with the ``hardware`` preset, and the test walks through what issue 22 asks of the
link: the closed loop, faults of the line in both directions, the firmware's command timeout
read from the emulated pins (in the MCU's simulated time), and an MCU reset mid-run, with the run
record complete to the tick each time. The figures (tracking, round trip, busy time) are printed;
``benchmarks/bench_serial.py`` measures them properly, beside UDP.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.skipif(sys.platform != "linux", reason="ptys, POSIX signals"),
    pytest.mark.skipif(
        shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
        reason="needs gcc-avr, avr-libc, simavr and libsimavr-dev (.ci/run installs them)",
    ),
]

hil = pytest.importorskip("hil_support")


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    elf, sim, out = hil.build(tmp_path_factory.mktemp("fw"))
    print("\n" + out)
    return elf, sim


@pytest.fixture
def rigged(built: tuple[Path, Path], tmp_path: Path) -> Iterator[tuple[object, object]]:
    elf, sim = built
    rig = hil.SimRig(sim, elf)
    server = None
    try:
        # 20 ticks (100 ms) of watchdog: rides out a stall of this shared machine; the firmware's
        # own 50 ms command timeout is what the watchdog step measures.
        server = hil.Server(
            ["--plant", "serial", "--rig", rig.device, "--baud", "1000000"],
            tmp_path / "runs.db",
            {"PAM_RIG_WATCHDOG_TICKS": "20"},
        )
        yield rig, server
    finally:
        if server is not None:
            server.stop()
        rig.stop()


def _record_complete(server: object) -> dict:
    run, cols = hil.last_run_samples(server)
    k = cols["k"]
    assert len(k) == run["ticks"] > 0
    assert (k[1:] - k[:-1] == 1).all(), "ticks missing from the run record"
    return run


def test_firmware_in_simavr_closed_loop_faults_watchdog_and_reset(rigged: tuple) -> None:
    rig, server = rigged
    # 1. The closed loop: 4 s of the 0.5 Hz, 20 deg sine with the hardware preset.
    s0 = rig.status()
    res = hil.closed_loop(server, 4.0)
    s1 = rig.status()
    busy = 1.0 - (s1["slept_cycles"] - s0["slept_cycles"]) / (s1["cycle"] - s0["cycle"])
    link = res["link"]
    print(
        f"\n[hil] 4 s: RMSE {res['rmse_deg']:.3f} deg, saturated {res['saturated_fraction']:.1%},"
        f" mean |du| {res['mean_abs_du_v']:.4f} V, rtt p50 {link.get('rtt_p50_ms')} ms p99 "
        f"{link.get('rtt_p99_ms')} ms, alarms {res['alarms']}, MCU busy {busy:.1%}"
    )
    assert res["rows"] == res["ticks"] and res["k_contiguous"]
    assert link["transport"] == "serial" and link["frames"] > 700
    if not res["alarms"]:  # a stall of the machine may trip the run; then only the record counts
        assert res["rmse_deg"] < 2.0
    # 2. Faults of the line, both ways, during a run: counted, the run goes on.
    assert server.http.post("/api/start").status_code == 200
    time.sleep(0.5)
    before = server.status()["link"]
    for fault in ("garbage", "cut", "crc", "rxgarbage"):
        rig.send(fault)
        time.sleep(0.1)
    hil.wait_for(
        lambda: server.status()["link"]["frame_errors"] >= before["frame_errors"] + 3,
        10,
        "the faults of the line counted",
    )
    st = server.status()
    print(f"[hil] line faults: link {st['link']}")
    assert rig.status()["faults_applied"] >= 3
    if st["running"]:
        assert not st["alarms"] or all("stale" in a["reason"] for a in st["alarms"])
    # 3. The watchdog: the server stops sending (SIGSTOP) -> the firmware holds within 50 ms.
    hil.wait_for(lambda: rig.status()["safe"] == 0, 5, "valves off the safe state")
    pids = server.pause()
    try:
        hil.wait_for(lambda: rig.status()["safe"] == 1, 10, "the firmware's safe state")
        rs = rig.status()
    finally:
        server.resume(pids)
    gap_ms = 1e3 * (rs["safe_since_t_s"] - rs["last_rx_t_s"])
    print(
        f"[hil] watchdog: last byte at t={rs['last_rx_t_s']:.4f} s (MCU time), valves at "
        f"{rs['u1_v']:.3f} / {rs['u2_v']:.3f} V from t={rs['safe_since_t_s']:.4f} s: "
        f"{gap_ms:.1f} ms"
    )
    assert rs["u1_v"] == pytest.approx(2.0, abs=2e-3) and rs["u2_v"] == pytest.approx(2.0, abs=2e-3)
    # 50 ms of timeout, checked on the firmware's next 5 ms tick (the PWM write is seen at once).
    assert 50.0 <= gap_ms <= 50.0 + 5.0 + 1.0
    hil.wait_for(lambda: not server.status()["running"], 10, "the server's trip")
    server.http.post("/api/stop")
    _record_complete(server)
    # 4. The MCU resets mid-run: the boot measurements trip the run, the record is complete.
    hil.wait_for(lambda: server.status()["link"]["healthy"], 10, "a healthy link")
    assert server.http.post("/api/start").status_code == 200
    time.sleep(1.0)
    rig.send("reset")
    st = hil.wait_for(
        lambda: (s := server.status())["alarms"] and not s["running"] and s, 10, "the reset's trip"
    )
    reasons = [a["reason"] for a in st["alarms"]]
    print(f"[hil] MCU reset: alarms {reasons}")
    assert any("cmd_timeout" in r for r in reasons)
    server.http.post("/api/stop")
    run = _record_complete(server)
    assert run["ticks"] > 100
    assert server.http.get("/healthz").json() == {"ok": True}
