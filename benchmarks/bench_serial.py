"""The serial link and the firmware, measured: emulated hardware in the loop beside UDP.

Usage: ``uv run python benchmarks/bench_serial.py [--seconds 20] [--watchdog-ticks 20]``

Prints figures; asserts nothing about time.

1. Builds the firmware and the simavr harness (``make avr sim`` into a temporary directory) and
   prints avr-size (flash, RAM).
2. **Serial, emulated MCU**: the ELF in simavr (an ATmega2560 at 16 MHz in real time; its UART
   on a pty; ADC0 fed by the Table I ARX plant with 0.05 deg of potentiometer noise; the valve
   outputs read from Timer1), driven by ``serve --plant serial --baud 1000000`` with the
   ``hardware`` preset: one run of ``--seconds`` on the 0.5 Hz, +-20 deg sine. RMSE, saturated
   fraction, mean |du| per tick from the recorded run; the round trip p50 / p99 from the link.
3. **UDP, Python emulator**: ``pam-control rig --plant arx`` (the same model, the same noise)
   driven by ``serve --plant udp``, the same run.
4. **Watchdog**: the server is stopped (SIGSTOP of the server and its loop process) during a
   run; the time from the last byte the MCU received to both valve outputs at the safe 2 V, in
   the MCU's simulated time, read from the emulated PWM.
5. **MCU busy time** from simavr's cycle count: the fraction of cycles not asleep over the run,
   and the cycles of the busy pin (D13, high while the core handles a command or a tick) per
   pulse; the headroom at 200 Hz, and at 1 kHz extrapolated (the per-tick and per-command work
   five times as often; the fixed interrupt load as measured).

The figures depend on how this machine schedules three processes; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import hil_support as hil

F_CPU = 16_000_000


def _fmt(res: dict[str, Any]) -> str:
    link = res["link"]
    return (
        f"RMSE {res['rmse_deg']:.3f} deg (after 2 s: {res['rmse_after_2s_deg']:.3f}), saturated "
        f"{res['saturated_fraction']:.1%}, mean |du| {res['mean_abs_du_v']:.4f} V, "
        f"rtt p50 {link.get('rtt_p50_ms')} ms p99 {link.get('rtt_p99_ms')} ms, "
        f"wait p50 {link.get('wait_p50_ms')} ms, lost {link.get('lost')}, stale reads "
        f"{link.get('stale_reads')}, ticks {res['ticks']} (rows {res['rows']}), alarms "
        f"{res['alarms'] or 'none'}"
    )


def run_serial(elf: Path, sim: Path, seconds: float, wd: int, db: Path) -> dict[str, Any]:
    rig = hil.SimRig(sim, elf)
    server = None
    try:
        server = hil.Server(
            ["--plant", "serial", "--rig", rig.device, "--baud", "1000000"],
            db,
            {"PAM_RIG_WATCHDOG_TICKS": str(wd)},
        )
        # idle load first: the MCU ticking and answering HOLD commands (the server holds)
        time.sleep(1.0)
        i0 = rig.status()
        time.sleep(2.0)
        i1 = rig.status()
        s0 = rig.status()
        res = hil.closed_loop(server, seconds)
        s1 = rig.status()
        # the watchdog
        assert server.http.post("/api/start").status_code == 200
        hil.wait_for(lambda: rig.status()["safe"] == 0, 5, "valves off the safe state")
        time.sleep(0.5)
        pids = server.pause()
        try:
            hil.wait_for(lambda: rig.status()["safe"] == 1, 10, "the firmware's safe state")
            rs = rig.status()
        finally:
            server.resume(pids)
        res["watchdog_ms"] = 1e3 * (rs["safe_since_t_s"] - rs["last_rx_t_s"])
        res["idle"] = (i0, i1)
        res["run"] = (s0, s1)
        return res
    finally:
        if server is not None:
            server.stop()
        rig.stop()


def run_udp(seconds: float, wd: int, db: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "pam_control.cli", "rig", "--plant", "arx", "--port", "0"]
    rig = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    server = None
    try:
        assert rig.stdout is not None
        line = rig.stdout.readline()
        m = re.search(r"udp://127\.0\.0\.1:(\d+)", line)
        if not m:
            raise RuntimeError(f"rig emulator: {line}")
        server = hil.Server(
            ["--plant", "udp", "--rig", f"127.0.0.1:{m.group(1)}"],
            db,
            {"PAM_RIG_WATCHDOG_TICKS": str(wd)},
        )
        return hil.closed_loop(server, seconds)
    finally:
        if server is not None:
            server.stop()
        rig.terminate()
        try:
            rig.wait(10)
        except subprocess.TimeoutExpired:
            rig.kill()
            rig.wait(5)


def _busy(a: dict[str, Any], b: dict[str, Any]) -> tuple[float, float, int, float]:
    dc = b["cycle"] - a["cycle"]
    busy = 1.0 - (b["slept_cycles"] - a["slept_cycles"]) / dc
    pin = b["busy_pin_cycles"] - a["busy_pin_cycles"]
    pulses = b["busy_pin_pulses"] - a["busy_pin_pulses"]
    return busy, dc / F_CPU, pulses, pin / max(pulses, 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--watchdog-ticks", type=int, default=20)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-serial-"))
    t0 = time.monotonic()
    elf, sim, out = hil.build(tmp / "build")
    flash = re.search(r"Program:\s+(\d+) bytes \(([\d.]+)% Full\)", out)
    ram = re.search(r"Data:\s+(\d+) bytes \(([\d.]+)% Full\)", out)
    print(f"build: {time.monotonic() - t0:.1f} s")
    if flash and ram:
        print(
            f"avr-size (atmega2560): flash {flash.group(1)} bytes ({flash.group(2)} %), "
            f"RAM {ram.group(1)} bytes ({ram.group(2)} %)"
        )
    print(
        f"\nrun: {args.seconds:g} s of the 0.5 Hz +-20 deg sine, preset hardware, 200 Hz, "
        f"server watchdog {args.watchdog_ticks} ticks"
    )
    ser = run_serial(elf, sim, args.seconds, args.watchdog_ticks, tmp / "serial.db")
    print(f"serial (firmware in simavr, 1 Mbaud pty): {_fmt(ser)}")
    udp = run_udp(args.seconds, args.watchdog_ticks, tmp / "udp.db")
    print(f"udp (Python emulator, arx):              {_fmt(udp)}")
    print(
        f"\nwatchdog: the server stopped -> both valves at 2.0 V {ser['watchdog_ms']:.1f} ms after "
        "the last byte reached the MCU (timeout 50 ms, checked on the 5 ms tick; MCU time)"
    )
    busy_i = _busy(*ser["idle"])[0]
    busy_r, secs_r, pulses_r, per_r = _busy(*ser["run"])
    period_cycles = F_CPU * hil.TS
    per_period = busy_r * period_cycles  # cycles awake per 5 ms period, interrupts included
    load_1k = per_period * 1000.0 / F_CPU  # all of it five times as often: an upper bound
    line_1k = 1000.0 * (36 + 44) * 10 / 1_000_000  # both frames, 10 bits a byte, at 1 Mbaud
    print(
        f"\nMCU (ATmega2560, 16 MHz), from simavr's cycle count:\n"
        f"  server holding (HOLD commands and ticks at 200 Hz): busy {busy_i:.1%} of cycles;\n"
        f"  closed loop: busy {busy_r:.1%} of {secs_r:.1f} s = {per_period:.0f} cycles = "
        f"{per_period / 16:.0f} us per 5 ms period (tick, command, their interrupts); headroom "
        f"at 200 Hz {1 - busy_r:.1%};\n"
        f"  busy pin (D13 high while the core handles a frame or a tick): {pulses_r / secs_r:.0f} "
        f"pulses/s, {per_r:.0f} cycles = {per_r / 16:.0f} us each (interrupts taken meanwhile "
        f"included);\n"
        f"  at 1 kHz (the same work five times as often): {load_1k:.0%} busy, headroom "
        f"{1 - load_1k:.0%}{' -- does not fit' if load_1k >= 1 else ''}; the line at 1 Mbaud "
        f"would be {line_1k:.0%} full"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
