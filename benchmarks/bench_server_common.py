"""Shared pieces of the server benchmarks: a server subprocess, WebSocket clients, a REST poller.

Traffic goes only to 127.0.0.1; every loop is bounded by its duration; the server is stopped
(SIGTERM, then kill) when the benchmark ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import websockets

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``pam-control serve`` (``python -c``) with ``PAM_*`` settings, on a free loopback port."""

    def __init__(
        self,
        env: dict[str, str],
        args: list[str] | None = None,
        prefix: list[str] | None = None,
        start_timeout_s: float = 30.0,
    ) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.ws = f"ws://127.0.0.1:{self.port}/ws"
        self.tmp = tempfile.TemporaryDirectory(prefix="pam-bench-")
        full = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        full.update({"PAM_DB": str(Path(self.tmp.name) / "runs.db"), "PAM_RECORD": "false"})
        full["PAM_ESTOP_PORT"] = "0"  # a free port: port + 1 may be another server's
        full.update(env)
        main = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"
        cmd = [*(prefix or []), sys.executable, "-c", main, "serve"]
        cmd += ["--port", str(self.port)]
        cmd += args or []
        self.log = open(Path(self.tmp.name) / "server.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=full, stdout=self.log, stderr=self.log)
        deadline = time.monotonic() + start_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited: " + self.read_log())
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.base + "/healthz", timeout=1).status_code == 200:
                    return
            time.sleep(0.05)
        log = self.read_log()
        self.stop()  # never leave a server behind that did not come up in time
        raise RuntimeError("server did not start: " + log)

    def read_log(self) -> str:
        self.log.flush()
        return (Path(self.tmp.name) / "server.log").read_text(errors="replace")[-2000:]

    def status(self) -> dict[str, Any]:
        r = httpx.get(self.base + "/api/status", timeout=10)
        r.raise_for_status()
        body: dict[str, Any] = r.json()
        return body

    def rss_mb(self, pid: int | None = None) -> float:
        """Resident set size (MB) of the server process, or of ``pid``, from /proc."""
        with contextlib.suppress(OSError):
            text = Path(f"/proc/{pid or self.proc.pid}/status").read_text()
            for line in text.splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
        return float("nan")

    def loop_pid(self) -> int | None:
        """The loop process's pid (``GET /api/loop``), or None when the loop runs in-process."""
        body = httpx.get(self.base + "/api/loop", timeout=10).json()
        return int(body["pid"]) if body.get("mode") == "process" else None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=15)
        self.log.close()
        self.tmp.cleanup()


@dataclass
class ClientStats:
    """What one WebSocket client saw."""

    ticks: int = 0
    frames: int = 0
    gaps: int = 0
    out_of_order: int = 0
    missing: int = 0
    last_k: int | None = None
    latency_ms: list[float] = field(default_factory=list)


async def ws_client(url: str, stop_at: float, stats: ClientStats) -> None:
    """Read frames until ``stop_at`` (monotonic), checking every tick arrives in order."""
    async with websockets.connect(url, max_size=2**22) as ws:
        await ws.recv()  # hello
        while time.monotonic() < stop_at:
            try:
                raw = await asyncio.wait_for(
                    ws.recv(), timeout=max(0.05, stop_at - time.monotonic())
                )
            except TimeoutError:
                break
            m = json.loads(raw)
            if m["type"] == "gap":
                stats.gaps += 1
                stats.last_k = m["to_k"]
                continue
            if m["type"] != "samples":
                continue
            stats.frames += 1
            ks = m["k"]
            if stats.last_k is not None:
                if ks[0] <= stats.last_k:
                    stats.out_of_order += 1
                elif ks[0] > stats.last_k + 1:
                    stats.missing += ks[0] - stats.last_k - 1
            stats.last_k = ks[-1]
            stats.ticks += len(ks)
            if len(stats.latency_ms) < 100_000:
                stats.latency_ms.append((time.time() - m["sent_at"]) * 1e3)


async def rest_poller(base: str, hz: float, stop_at: float) -> int:
    """GET /api/status at ``hz`` until ``stop_at``; returns the number of requests."""
    n = 0
    period = 1.0 / hz
    async with httpx.AsyncClient(base_url=base, timeout=10) as c:
        nxt = time.monotonic()
        while time.monotonic() < stop_at:
            r = await c.get("/api/status")
            r.raise_for_status()
            n += 1
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
    return n


def stalled_socket(port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
    s.connect(("127.0.0.1", port))
    s.sendall(
        b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    if not s.recv(12).startswith(b"HTTP/1.1 101"):
        raise RuntimeError("stalled client: handshake refused")
    return s
