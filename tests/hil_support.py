"""Hardware in the loop, emulated: the firmware in simavr driven by ``serve --plant serial``.

Used by ``tests/test_firmware_sim.py`` and ``benchmarks/bench_serial.py``. Builds the firmware and
the simavr harness (``firmware/sim/pam_sim.c``) into a directory, starts the harness (the ELF on
an emulated ATmega2560, its UART on a pty, an ARX plant on its ADC and PWM), starts servers as
processes, runs closed-loop runs over REST and computes their figures from the recorded run.
Every process started here is stopped by the same object; traffic goes only to 127.0.0.1 and ptys.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from pam_control.metrics import rmse, saturated_fraction
from pam_control.model import PAPER_MODEL
from pam_control.valves import U_MAX_V

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
SERVE_MAIN = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"
REFERENCE = {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.5, "offset_deg": 0.0}
TS = 0.005


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Poll ``pred`` until it returns something truthy; raise TimeoutError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def build(build_dir: Path) -> tuple[Path, Path, str]:
    """``make avr sim`` into ``build_dir``: (the ELF, the harness, make's output with avr-size)."""
    r = subprocess.run(
        ["make", "-C", str(FIRMWARE), "-s", "avr", "sim", f"BUILD={build_dir}"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if r.returncode != 0:
        raise RuntimeError(f"firmware build failed:\n{r.stdout}\n{r.stderr}")
    return build_dir / "pam_rig.elf", build_dir / "pam_sim", r.stdout


class SimRig:
    """The harness process: the firmware in simavr, with a pty and an ARX plant.

    Parameters
    ----------
    sim, elf : Path
        The harness and the firmware image.
    noise_deg : float
        Potentiometer noise (deg, 1 sigma), as the Python ARX plant's.
    """

    def __init__(self, sim: Path, elf: Path, noise_deg: float = 0.05, seed: int = 0) -> None:
        a, b = PAPER_MODEL.a, PAPER_MODEL.b
        args = [str(sim), str(elf), "--a1", repr(a[0]), "--a2", repr(a[1])]
        args += ["--b1", repr(b[0]), "--b2", repr(b[1]), "--noise-deg", repr(noise_deg)]
        args += ["--seed", str(seed)]
        self.p = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self._lines: list[str] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()
        line = self._next(lambda ln: ln.startswith("pty "), 30.0)
        self.device = line.split(" ", 1)[1].strip()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            with self._cv:
                self._lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def _next(self, pred: Callable[[str], bool], timeout_s: float, start: int = 0) -> str:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            i = start
            while True:
                while i < len(self._lines):
                    if pred(self._lines[i]):
                        return self._lines[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self.p.poll() is not None:
                    raise RuntimeError(f"pam_sim: no answer; output so far: {self._lines[-20:]}")
                self._cv.wait(left)

    def send(self, line: str) -> None:
        """One command line to the harness (``reset``, ``garbage``, ``cut``, ``crc``, ...)."""
        assert self.p.stdin is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def status(self) -> dict[str, Any]:
        """The harness's status line, parsed."""
        with self._cv:
            n = len(self._lines)
        self.send("status")
        line = self._next(lambda ln: ln.startswith('{"cycle"'), 10.0, start=n)
        out: dict[str, Any] = json.loads(line)
        return out

    def stop(self) -> None:
        """End the harness (quit, then SIGTERM, then SIGKILL)."""
        if self.p.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.send("quit")
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.terminate()
                try:
                    self.p.wait(5)
                except subprocess.TimeoutExpired:
                    self.p.kill()
                    self.p.wait(5)
        self._t.join(2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Server:
    """``pam-control serve`` on 127.0.0.1 with ``args`` (``--plant serial --rig DEV``, ...)."""

    def __init__(self, args: list[str], db: Path, env: dict[str, str] | None = None) -> None:
        self.port = _free_port()
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        full_env.update({"PAM_ESTOP_PORT": "0", "PAM_DB": str(db), **(env or {})})
        cmd = [sys.executable, "-c", SERVE_MAIN, "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), *args]
        fd, name = tempfile.mkstemp(prefix="pam-hil-server-", suffix=".log")
        os.close(fd)
        self.log = Path(name)
        with self.log.open("ab") as log:
            self.p = subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=log, stderr=log)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=10.0)

        def up() -> bool:
            if self.p.poll() is not None:
                raise RuntimeError(f"serve exited: {self.log.read_text()[-2000:]}")
            try:
                return self.http.get("/healthz").status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 120.0, "the server's /healthz")

    def status(self) -> dict[str, Any]:
        """``GET /api/status``."""
        out: dict[str, Any] = self.http.get("/api/status").json()
        return out

    def pids(self) -> list[int]:
        """The server's pid and its children's (the loop process)."""
        out = [self.p.pid]
        with contextlib.suppress(OSError):
            for task in Path(f"/proc/{self.p.pid}/task").iterdir():
                kids = (task / "children").read_text().split()
                out += [int(k) for k in kids]
        return out

    def pause(self) -> list[int]:
        """SIGSTOP the server and its loop process: nothing is sent any more."""
        pids = self.pids()
        for pid in reversed(pids):
            os.kill(pid, signal.SIGSTOP)
        return pids

    @staticmethod
    def resume(pids: list[int]) -> None:
        """SIGCONT what :meth:`pause` stopped."""
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)

    def stop(self) -> None:
        """SIGTERM (then SIGKILL) the server; its loop process ends with it."""
        self.http.close()
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)


def last_run_samples(server: Server) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The newest recorded run and its samples (trace columns as float arrays)."""
    run: dict[str, Any] = server.http.get("/api/runs").json()["runs"][0]
    text = server.http.get(f"/api/runs/{run['id']}/samples.csv").text
    rows = list(csv.DictReader(io.StringIO(text)))
    cols = {
        name: np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])
        for name in ("k", "t", "ref", "theta", "e", "u_raw", "u")
    }
    return run, cols


def closed_loop(server: Server, seconds: float) -> dict[str, Any]:
    """One run of ``seconds`` on the 0.5 Hz, 20 deg sine; its figures and the link's.

    Returns
    -------
    dict
        ``ticks``, ``rows``, ``rmse_deg``, ``rmse_after_2s_deg``, ``saturated_fraction``,
        ``mean_abs_du_v``, ``alarms``, and ``link`` (``/api/status`` at the end of the run).
    """
    assert server.http.put("/api/reference", json=REFERENCE).status_code == 200
    wait_for(lambda: server.status().get("link", {}).get("healthy"), 30.0, "a healthy link")
    r = server.http.post("/api/start")
    if r.status_code != 200:
        raise RuntimeError(f"start refused: {r.text}")
    k0 = int(r.json()["k"])
    n = round(seconds / TS)
    wait_for(
        lambda: (s := server.status())["k"] >= k0 + n or not s["running"],
        seconds * 3 + 30,
        "the run's ticks",
    )
    st = server.status()
    server.http.post("/api/stop")
    wait_for(lambda: server.http.get("/api/runs").json()["runs"][0].get("stopped_at"), 10, "run")
    run, c = last_run_samples(server)
    e, u = c["e"], c["u"]
    t = c["t"] - c["t"][0]
    late = t >= 2.0
    return {
        "ticks": int(run["ticks"]),
        "rows": len(e),
        "k_first": int(c["k"][0]),
        "k_contiguous": bool(np.all(np.diff(c["k"]) == 1)),
        "rmse_deg": rmse(e),
        "rmse_after_2s_deg": rmse(e[late]) if late.any() else float("nan"),
        "saturated_fraction": saturated_fraction(c["u_raw"], U_MAX_V),
        "mean_abs_du_v": float(np.mean(np.abs(np.diff(u)))) if len(u) > 1 else 0.0,
        "alarms": [a.get("reason") for a in st.get("alarms", [])],
        "link": st.get("link", {}),
        "loop": st.get("loop", {}),
        "running_at_end": bool(st["running"]),
    }
