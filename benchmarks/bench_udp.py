"""The UDP rig link: codec and per-tick cost, then a live emulator + server run.

Usage: ``uv run python benchmarks/bench_udp.py [--seconds 10] [--drop 0] [--no-live]``

Prints figures; asserts nothing about time.

1. Codec: encode a command, decode a measurement (us per call), against a bare ``struct``
   pack / unpack of the same layout measured in the same process (the codec's checks cost the
   difference).
2. Per-tick plant cost: ``UdpPlant.read() + write()`` with one measurement waiting each tick
   (real loopback sockets), against ``ArxPlant.read() + write()``, in the same process.
3. Live: ``pam-control rig --plant twin --noise-deg 0`` and ``pam-control serve --plant udp`` as
   processes, a WebSocket client collecting samples, one run of ``--seconds`` from rest on the
   0.5 Hz, 20 deg sine: samples per second over the WebSocket, ticks per second, the tracking
   RMSE over the wall-clock link against the baseline measured in the same run (the same law on
   the noise-free twin directly, no network: ``simulate``), the link's counters, round trip,
   phase-lock wait, the server's lateness, the rig's own late wake-ups. These are the figures
   tests/e2e/test_udp_e2e.py used to assert and no longer does: a busy machine moves them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

from pam_control.controllers import ControllerConfig, SlidingModeController
from pam_control.plants.arx import ArxPlant
from pam_control.plants.registry import make_plant
from pam_control.references import Reference
from pam_control.rigproto import decode_measurement, encode_command, encode_measurement
from pam_control.simulate import simulate
from server.rig.udp_plant import UdpPlant

ROOT = Path(__file__).resolve().parent.parent


def bench_codec(n: int = 200_000) -> None:
    meas = encode_measurement(7, 6, 1000, 123456, 12.5, 0x80)
    raw_cmd = struct.Struct(">4sBBHIIdd")
    raw_meas = struct.Struct(">4sBBHIIIIQd")
    rows = [
        (
            "encode_command",
            lambda: encode_command(42, 2.5, 1.5),
            lambda: raw_cmd.pack(b"PAMC", 1, 0, 0, 42, 0, 2.5, 1.5),
        ),
        ("decode_measurement", lambda: decode_measurement(meas), lambda: raw_meas.unpack(meas)),
    ]
    for name, fn, base in rows:
        t = min(timeit.repeat(fn, number=n, repeat=3)) / n
        b = min(timeit.repeat(base, number=n, repeat=3)) / n
        print(f"{name:20s} {t * 1e6:6.2f} us  (bare struct {b * 1e6:5.2f} us, x{t / b:4.1f})")


def bench_tick(n: int = 20_000) -> None:
    rig = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rig.bind(("127.0.0.1", 0))
    plant = UdpPlant(f"127.0.0.1:{rig.getsockname()[1]}")
    dest = plant._sock.getsockname()
    pkts = [encode_measurement(i + 1, i, 100, i * 5000, 0.01 * i, 0x80) for i in range(n)]
    t_udp = 0.0
    for i in range(n):
        rig.sendto(pkts[i], dest)
        select.select([plant._sock], [], [], 1.0)  # it has arrived: time the tick alone
        t0 = time.perf_counter()
        plant.read()
        plant.write(0.5)
        t_udp += time.perf_counter() - t0
        if i % 256 == 0:  # keep the rig's receive buffer from filling
            while select.select([rig], [], [], 0.0)[0]:
                rig.recv(256)
    arx = ArxPlant()

    def arx_tick() -> None:
        arx.read()
        arx.write(0.5)

    t_arx = min(timeit.repeat(arx_tick, number=n, repeat=3)) / n
    per = t_udp / n
    # On loopback, send() also runs the receiver's side of the kernel path: most of the cost.
    print(
        f"UdpPlant read+write  {per * 1e6:6.2f} us per tick  (ArxPlant {t_arx * 1e6:5.2f} us, "
        f"x{per / t_arx:4.0f}; {100 * per / 0.005:.2f} % of the 5 ms budget)"
    )
    s = plant.link_stats()
    assert s["received"] == n and s["lost"] == 0, s
    plant.close()
    rig.close()


REF = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.5, "offset_deg": 0.0}
STEADY_S = 0.5  # the RMSE is taken from here on (the start from rest excluded)


def direct_rmse(config: dict[str, Any], n_ticks: int, steady_ticks: int) -> float:
    """The baseline: the same law on the noise-free twin directly (no network), RMSE in deg."""
    c = dict(config)
    kind = c.pop("type", c.pop("kind", "asmc"))
    fields = set(ControllerConfig.__dataclass_fields__)
    ctrl = SlidingModeController(
        ControllerConfig(kind=kind, **{k: v for k, v in c.items() if k in fields})
    )
    ref = Reference(REF["kind"], REF["amplitude_deg"], REF["freq_hz"], REF["offset_deg"])
    plant = make_plant("twin", seed=0, noise_std_deg=0.0)
    tr = simulate(plant, ctrl, ref, n_ticks * plant.Ts)
    e = tr.columns["e"][steady_ticks:]
    return float(np.sqrt(np.mean(e * e)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench_live(seconds: float, drop: float) -> None:
    import httpx
    from websockets.sync.client import connect

    from server.rig.emulator import control_request

    py = [sys.executable, "-m", "pam_control.cli"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
    rig = subprocess.Popen(
        [*py, "rig", "--plant", "twin", "--port", "0", "--drop", str(drop), "--noise-deg", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    server = None
    try:
        assert rig.stdout is not None
        first = rig.stdout.readline()
        rig_port = int(first.split("udp://127.0.0.1:")[1].split(":")[0])
        threading.Thread(target=lambda: [None for _ in rig.stdout or []], daemon=True).start()
        port = _free_port()
        db = Path(tempfile.mkdtemp()) / "runs.db"
        server = subprocess.Popen(
            [*py, "serve", "--port", str(port), "--plant", "udp", "--rig", f"127.0.0.1:{rig_port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**env, "PAM_DB": str(db)},
            cwd=ROOT,
        )
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("the server did not come up")
            time.sleep(0.05)
        http = httpx.Client(base_url=base, timeout=10)
        http.put("/api/reference", json=REF)
        config = http.get("/api/controller").json()
        time.sleep(1.0)  # let the phase lock settle
        control_request(("127.0.0.1", rig_port), "reset")  # the run starts from rest
        st0 = http.get("/api/status").json()
        rs0 = control_request(("127.0.0.1", rig_port), "status")["status"]
        n = 0
        alarms: list[str] = []
        ks: list[int] = []
        es: list[float | None] = []
        with connect(base.replace("http", "ws") + "/ws") as ws:
            k_start = http.post("/api/start").json()["k"]
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                msg = json.loads(ws.recv(timeout=5))
                if msg["type"] == "samples":
                    n += len(msg["k"])
                    ks.extend(msg["k"])
                    es.extend(msg["e"])
                elif msg["type"] == "event" and msg.get("action") == "raise":
                    alarms.append(msg["reason"])
            elapsed = time.monotonic() - t0
        st = http.get("/api/status").json()
        rs = control_request(("127.0.0.1", rig_port), "status")["status"]
        http.post("/api/stop")
        http.close()
    finally:
        for p in (server, rig):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    link, loop = st["link"], st["loop"]
    ticks = st["k"] - st0["k"]

    def d(key: str, a: dict[str, Any] = link, b: dict[str, Any] = st0["link"]) -> int:
        return int(a[key]) - int(b[key])

    k_arr = np.array(ks)
    e_arr = np.array([np.nan if v is None else v for v in es], dtype=float)
    steady = round(STEADY_S / 0.005)
    sel = (k_arr >= k_start + steady) & np.isfinite(e_arr)
    n_run = int(k_arr.max() - k_start + 1) if ks else 0
    rmse_udp = float(np.sqrt(np.mean(e_arr[sel] ** 2))) if sel.any() else float("nan")
    rmse_direct = direct_rmse(config, n_run, steady) if n_run > steady else float("nan")

    print(f"live, {seconds:g} s, rig --drop {drop:g} --noise-deg 0:")
    print(f"  WebSocket samples     {n / elapsed:7.1f} /s  ({n} in {elapsed:.2f} s)")
    print(f"  server ticks          {ticks / elapsed:7.1f} /s  (k advanced {ticks})")
    print(
        f"  tracking RMSE         {rmse_udp:7.3f} deg over UDP  (baseline, the twin directly "
        f"in this run: {rmse_direct:.3f} deg; ratio {rmse_udp / rmse_direct:.3f}; "
        f"{int(sel.sum())} ticks from {STEADY_S:g} s)"
    )
    print(
        f"  link                  sent {d('sent')}, received {d('received')}, lost {d('lost')}, "
        f"late {d('late')}, stale reads {d('stale_reads')}, malformed {d('malformed')}, "
        f"outages {d('outages')}"
    )
    print(
        f"  round trip            p50 {link['rtt_p50_ms']} ms, p99 {link['rtt_p99_ms']} ms, "
        f"max {link['rtt_max_ms']:.3f} ms"
    )
    print(f"  wait (phase lock)     p50 {link['wait_p50_ms']} ms, p99 {link['wait_p99_ms']} ms")
    print(
        f"  server lateness       p50 {loop['lateness_p50_ms']:.3f} ms, "
        f"p99 {loop['lateness_p99_ms']:.3f} ms, max {loop['lateness_max_ms']:.3f} ms, "
        f"overruns {loop['overruns'] - st0['loop']['overruns']}"
    )
    print(
        f"  rig                   late > 1 ms {rs['late_over_1ms'] - rs0['late_over_1ms']}, "
        f"> 10 ms {rs['late_over_10ms'] - rs0['late_over_10ms']}, "
        f"own safe-state entries {rs['safe_entries'] - rs0['safe_entries']}"
    )
    print(f"  alarms                {alarms or 'none'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--drop", type=float, default=0.0)
    ap.add_argument("--no-live", action="store_true")
    args = ap.parse_args()
    print(f"python {platform.python_version()} on {platform.machine()}, {os.cpu_count()} cpus")
    bench_codec()
    bench_tick()
    if not args.no_live:
        bench_live(args.seconds, args.drop)


if __name__ == "__main__":
    main()
