"""The public contract, replayed: one scripted session against a server, its replies normalised.

Run it against two source trees (the old and the new design) and compare the outputs::

    uv run python benchmarks/contract_session.py --tree /path/to/old --out old.json
    uv run python benchmarks/contract_session.py --tree . --out new.json
    uv run python benchmarks/contract_session.py --compare old.json new.json

The session: status, start, a PATCH of a gain, a load step, a reference change, a declarative
experiment, E-STOP, reset, stop, the runs list, a run's CSV export, a WebSocket hello and its
first frames, and the errors a clumsy user makes (each a 4xx naming the field). Every reply is
kept with its status code; what depends on time is replaced by its type: the tick ``k`` and the
keys derived from it, clock times, timing figures, durations, sizes and process ids. Everything
else (keys, types, strings, status codes, field order of the CSV) must be equal.

The server runs from ``--tree`` with that tree's own virtual environment, on a free loopback
port, with a fresh database; it is stopped when the session ends.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import websockets

# Keys whose values are figures of time, load or size; their type is kept, not their value.
VOLATILE = re.compile(
    r"^(k|t|t_s|k0|k_start|k_end|applied_k|scheduled_k|at_k|from_k|to_k|next_k|last_k|ticks|"
    r"started_at|stopped_at|ended_at|created_at|sent_at|time|uptime_s|elapsed_s|age_s|pid|"
    r"events_applied|events_from|bytes|size_bytes|rss_mb|duration_s|run_s|ticks_skipped|"
    r"seq|generation|restarts|rows|samples|n|count|frames|theta|ref|e|s|p_hat|u|u_raw|u1|u2|"
    r"theta_deg|ref_deg|e_deg|load_kg_now|rmse_deg|max_abs_e_deg|saturated_fraction|"
    r"mean_abs_du_v|sign_flips|p_true|value|k_first|k_last|server_time|commits|ticks_recorded|"
    r"backlog|db_run_id)$"
    r"|_ms$|_ns$|_at$|_s$|_hz$|_k$|^k_|^(window|history)_ticks$|_rms_deg$|^band_deg$"
    r"|^peak_dev_deg$|_time$|^u_start$|commits|lateness|overrun|period|boundary|timing|jitter|latency|"
    r"dropped|queue|ring|figures|stats|health|summary|link"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def normalise(v: Any, key: str = "") -> Any:
    """``v`` with time-dependent values replaced by their type name."""
    if isinstance(v, str) and v.startswith("<") and v.endswith(">"):
        return v  # normalised already
    if key and VOLATILE.search(key):
        return f"<{type(v).__name__}>"
    if isinstance(v, dict):
        return {k: normalise(x, k) for k, x in v.items()}
    if isinstance(v, list):
        return [normalise(x, key) for x in v]
    if isinstance(v, str):
        v = re.sub(r"/tmp/pam-contract-[^/]+", "<tmp>", v)
        return re.sub(r"\b(k|tick) ?=? ?\d+", r"\1 <k>", v)
    return v


class TreeServer:
    """``pam-control serve`` from a source tree's own environment, on a free loopback port."""

    def __init__(self, tree: Path) -> None:
        self.tmp = tempfile.TemporaryDirectory(prefix="pam-contract-")
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PAM_", "VIRTUAL_ENV"))}
        env.update(
            {
                "PAM_DB": str(Path(self.tmp.name) / "runs.db"),
                "PAM_ESTOP_PORT": "0",
                "PAM_PRESETS": str(Path(self.tmp.name) / "presets.json"),
            }
        )
        py = tree / ".venv" / "bin" / "python"
        main = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"
        log = open(Path(self.tmp.name) / "log", "wb")  # noqa: SIM115
        self.log = log
        self.proc = subprocess.Popen(
            [str(py), "-c", main, "serve", "--port", str(self.port)],
            cwd=tree,
            env=env,
            stdout=log,
            stderr=log,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited: " + self._log())
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.base + "/healthz", timeout=1).status_code == 200:
                    return
            time.sleep(0.1)
        self.stop()
        raise RuntimeError("server did not start")

    def _log(self) -> str:
        self.log.flush()
        return (Path(self.tmp.name) / "log").read_text(errors="replace")[-2000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.log.close()
        self.tmp.cleanup()


def _settle(c: httpx.Client, ticks: int = 40) -> None:
    """Wait until the loop has advanced ``ticks`` ticks (so a change has been applied)."""
    k0 = c.get("/api/status").json().get("k", 0)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and c.get("/api/status").json().get("k", 0) < k0 + ticks:
        time.sleep(0.02)


def session(base: str) -> list[dict[str, Any]]:
    """The scripted session; a list of ``{step, method, path, status, body}``."""
    out: list[dict[str, Any]] = []
    c = httpx.Client(base_url=base, timeout=30)

    def call(step: str, method: str, path: str, body: Any = None, raw: bool = False) -> Any:
        r = c.request(method, path, json=body)
        try:
            payload: Any = r.text.splitlines()[:1] if raw else r.json()
        except ValueError:
            payload = r.text[:200]
        out.append(
            {
                "step": step,
                "method": method,
                "path": path,
                "status": r.status_code,
                "body": normalise(payload),
            }
        )
        return payload

    call("status", "GET", "/api/status")
    call("controller", "GET", "/api/controller")
    call("presets", "GET", "/api/controller/presets")
    call("reference", "GET", "/api/reference")
    call("model", "GET", "/api/model")
    call("load", "GET", "/api/load")
    call("start", "POST", "/api/start")
    _settle(c)
    call("patch lam", "PATCH", "/api/controller", {"lam": 10})
    call("patch unknown field", "PATCH", "/api/controller", {"k_sw": 0.3})
    call("patch out of bounds", "PATCH", "/api/controller", {"lam": -1})
    call("load step", "POST", "/api/load", {"mass_kg": 2.0})
    call("load out of bounds", "POST", "/api/load", {"mass_kg": -3})
    call(
        "reference",
        "PUT",
        "/api/reference",
        {"kind": "pure_sine", "amplitude_deg": 10, "freq_hz": 0.2, "offset_deg": 0},
    )
    call("reference bad kind", "PUT", "/api/reference", {"kind": "nope"})
    _settle(c)
    call("status running", "GET", "/api/status")
    call("stop", "POST", "/api/stop")
    exp = {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 5, "freq_hz": 0.5, "offset_deg": 0},
        "duration_s": 1.0,
        "events": [{"t": 0.3, "load": {"mass_kg": 1.0}}, {"t": 0.6, "controller": {"lam": 8}}],
    }
    call("experiment", "POST", "/api/experiments", exp)
    call("experiment bad event", "POST", "/api/experiments", {**exp, "events": [{"t": -1}]})
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        st = c.get("/api/status").json()
        if not st.get("running"):
            break
        time.sleep(0.05)
    call("experiment status", "GET", "/api/experiments/current")
    call("start again", "POST", "/api/start")
    _settle(c)
    call("estop", "POST", "/api/estop")
    _settle(c)  # the run's end reaches the recorder (its status is a snapshot, not the tick's)
    call("status safe", "GET", "/api/status")
    call("start in safe state", "POST", "/api/start")
    call("reset", "POST", "/api/reset")
    call("stop", "POST", "/api/stop")
    runs = call("runs", "GET", "/api/runs")
    items = runs.get("runs", runs) if isinstance(runs, dict) else runs
    if items:
        rid = items[-1]["id"] if isinstance(items[-1], dict) else items[-1]
        call("run", "GET", f"/api/runs/{rid}")
        call("run csv header", "GET", f"/api/runs/{rid}/samples.csv", raw=True)
    call("run missing", "GET", "/api/runs/999999")
    call("samples", "GET", "/api/samples?last=5")
    call("samples bad", "GET", "/api/samples?last=-5")
    out.append({"step": "websocket", "frames": asyncio.run(_ws(base))})
    c.close()
    return out


async def _ws(base: str) -> list[Any]:
    """The hello and the keys of the first samples frame."""
    url = base.replace("http://", "ws://") + "/ws"
    frames: list[Any] = []
    async with websockets.connect(url, max_size=2**22) as ws:
        hello = json.loads(await ws.recv())
        frames.append(normalise(hello))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            m = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if m.get("type") == "samples":
                frames.append({"type": "samples", "keys": sorted(m)})
                break
    return frames


def _paths(x: Any, y: Any, at: str = "") -> list[str]:
    """Where two JSON values differ, as ``a.b[2]`` paths with both values."""
    if isinstance(x, dict) and isinstance(y, dict):
        out: list[str] = []
        for k in sorted(set(x) | set(y)):
            if k not in x or k not in y:
                out.append(f"{at}.{k}: only in {'new' if k in y else 'old'}")
            else:
                out += _paths(x[k], y[k], f"{at}.{k}")
        return out
    if isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        return [
            p for i, (a, b) in enumerate(zip(x, y, strict=True)) for p in _paths(a, b, f"{at}[{i}]")
        ]
    return [] if x == y else [f"{at}: {json.dumps(x)[:120]} -> {json.dumps(y)[:120]}"]


def compare(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> int:
    """Print the steps whose normalised replies differ; the number of differing steps."""
    diffs = 0
    for x, y in zip(a, b, strict=False):
        if x != y:
            diffs += 1
            print(f"DIFF {x.get('step')}:")
            for line in _paths(x, y):
                print("   ", line)
    if len(a) != len(b):
        diffs += 1
        print(f"DIFF: {len(a)} steps vs {len(b)}")
    same = sum(1 for x, y in zip(a, b, strict=False) if x == y)
    print(f"{same} of {max(len(a), len(b))} steps equal, {diffs} differ")
    return diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", type=Path, help="the source tree whose server to run")
    p.add_argument("--out", type=Path, help="where to write the normalised session (JSON)")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"))
    args = p.parse_args(argv)
    if args.compare:
        a, b = (normalise(json.loads(f.read_text())) for f in args.compare)
        return 1 if compare(a, b) else 0
    if not args.tree or not args.out:
        p.error("--tree and --out (or --compare OLD NEW)")
    srv = TreeServer(args.tree.resolve())
    try:
        result = session(srv.base)
    finally:
        srv.stop()
    args.out.write_text(json.dumps(result, indent=1))
    print(f"{len(result)} steps written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
