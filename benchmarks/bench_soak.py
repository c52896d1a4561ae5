"""The soak: one run of a real ``pam-control serve`` for an hour under a lab's load (issue 24).

Starts ``pam-control serve`` on 127.0.0.1 (the twin under the ``hardware`` preset, the loop in
its own process, recording to a database in a temporary folder), starts a run, and for the whole
``--minutes`` (default 60) keeps on it:

- a load step every minute (``POST /api/load``: 2 kg, 0 kg, 2 kg, ...);
- a reference change every 5 minutes (``PUT /api/reference``: a 20 deg / 0.1 Hz sine and a
  15 deg / 0.2 Hz one in turn);
- 10 WebSocket viewers reading ``/ws`` all the time (every tick checked to arrive, in order);
- ``GET /api/status`` at 20 Hz;
- the dashboard open in headless Chromium (Playwright; Debian's ``/usr/bin/chromium``);
- beside it, a **bare sleeper**: a process of its own doing nothing but sleep to absolute 5 ms
  deadlines (the loop's clock, at the loop's SCHED_FIFO priority when it has one) and measure
  its own lateness -- the baseline that shows what the machine itself did in the same window.

Every ``--print-every-s`` (default 300) it prints a line: minutes elapsed; ticks expected
(elapsed wall time x 200) and recorded in the database for the run so far (the stored samples,
``sum(n)`` of the run's ``sample_chunks`` read-only: the record, not the loop's counter); the
ticks the loop skipped (``/api/status`` ``loop.ticks_skipped``); the loop's lateness p99 over that
window (the server's percentile window is set to the print interval, ``PAM_TIMING_WINDOW_S``)
beside the sleeper's over the same window; the RSS of the web process, the loop process
(``/api/loop``'s pid) and Chromium's renderers (/proc ``VmRSS``); the database's bytes (file +
``-wal``); the open file descriptors of both server processes (/proc ``fd``); what the viewers
and the poller saw. At the end it stops the run and prints: the run ended, the ticks missing
from the record (the ticks the loop ran in the run, stop k - start k, minus the samples stored;
and the record contiguous in k), the RSS growth of each process after the first 5 minutes, and
the p99 lateness of the last window against the first (loop and sleeper).

Usage::

    uv run python benchmarks/bench_soak.py [--minutes 60] [--print-every-s 300] [--json F]

Traffic only to 127.0.0.1; every loop is bounded by the duration. Ctrl-C, SIGTERM or a failure
ends every process it started (the server and its loop process, the sleeper, Chromium). Exits 0
when the run ended and no tick is missing from its record, 1 otherwise (the figures are printed
either way; nothing is asserted about speed).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server_common import ClientStats, Server, ws_client

Ts = 0.005
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
REFERENCES = (
    {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.1},
    {"kind": "pure_sine", "amplitude_deg": 15.0, "freq_hz": 0.2},
)
LOADS_KG = (2.0, 0.0)

#: The bare sleeper: absolute 5 ms deadlines on the monotonic clock, skipping (not bursting)
#: deadlines it overslept, as the loop's scheduler does. A line on stdin asks for the figures
#: since the last line (JSON on stdout); stdin closed (the benchmark gone) ends it.
SLEEPER = r"""
import json, os, signal, sys, threading, time
signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C ends the benchmark, which ends this
period = 5_000_000
rt = int(sys.argv[1])
lock = threading.Lock()
late = []
skipped = [0]

def answer():
    for _ in sys.stdin:
        with lock:
            got, late[:] = late[:], []
            sk, skipped[0] = skipped[0], 0
        got.sort()
        n = len(got)
        q = lambda p: got[min(n - 1, int(p * n))] / 1e6 if n else float("nan")
        print(json.dumps({"ticks": n, "p50_ms": q(0.5), "p99_ms": q(0.99),
                          "max_ms": got[-1] / 1e6 if n else float("nan"), "skipped": sk}),
              flush=True)
    os._exit(0)

threading.Thread(target=answer, daemon=True).start()
policy = "other"
if rt > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt))
        policy = f"fifo {rt}"
    except OSError as exc:
        policy = f"other (SCHED_FIFO {rt} refused: {exc.strerror})"
print(json.dumps({"policy": policy}), flush=True)
nxt = time.monotonic_ns() + period
while True:
    d = nxt - time.monotonic_ns()
    if d > 0:
        time.sleep(d / 1e9)
    now = time.monotonic_ns()
    lt = now - nxt
    if lt >= period:
        s = lt // period
        nxt += s * period
        with lock:
            skipped[0] += s
    with lock:
        late.append(lt)
    nxt += period
"""


def rss_mb(pid: int | None) -> float:
    """VmRSS of ``pid`` (MB), NaN when it is gone."""
    if pid is None:
        return float("nan")
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def fds(pid: int | None) -> int:
    """Open file descriptors of ``pid`` (-1 when it is gone)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, TypeError):
        return -1


def descendants(root: int) -> list[int]:
    """Every live process under ``root`` (from /proc's parent links)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError, ValueError):
            stat = Path(f"/proc/{d}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def renderer_pids() -> list[int]:
    """Chromium's renderer processes started by this benchmark."""
    out = []
    for pid in descendants(os.getpid()):
        with contextlib.suppress(OSError):
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            if b"chrom" in cmd and b"--type=renderer" in cmd:
                out.append(pid)
    return out


def start_time(pid: int) -> str | None:
    """The process's start time (/proc stat field 22), to tell it from a reused pid."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def recorded_ticks(db: Path, run_id: int) -> int:
    """Samples stored for the run (the record), read-only: ``sum(n)`` of its chunks."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        row = con.execute(
            "SELECT coalesce(sum(n), 0) FROM sample_chunks WHERE run_id = ?", (run_id,)
        ).fetchone()
        return int(row[0])
    finally:
        con.close()


def db_bytes(db: Path) -> int:
    """The database's bytes on disk: the file and its write-ahead log."""
    return sum(p.stat().st_size for p in (db, Path(f"{db}-wal")) if p.exists())


@dataclass
class Poller:
    """``GET /api/status`` at a fixed rate on absolute deadlines."""

    polls: int = 0
    errors: int = 0
    slowest_ms: float = 0.0
    last: dict[str, Any] = field(default_factory=dict)


@dataclass
class Window:
    """One printed line."""

    minutes: float
    expected_ticks: int
    recorded_ticks: int
    ticks_skipped: int
    loop_p99_ms: float
    loop_max_ms: float
    sleeper_p99_ms: float
    sleeper_max_ms: float
    sleeper_skipped: int
    rss_web_mb: float
    rss_loop_mb: float
    rss_renderer_mb: float
    db_bytes: int
    fds_web: int
    fds_loop: int
    ws_ticks: int
    ws_missing: int
    ws_gaps: int
    ws_errors: int
    status_polls: int
    status_errors: int
    status_slowest_ms: float
    page_connected: bool | None
    load_steps: int
    reference_changes: int


async def poll_status(base: str, hz: float, stop_at: float, out: Poller) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=10) as c:
        period = 1.0 / hz
        nxt = time.monotonic()
        while nxt < stop_at:
            t0 = time.monotonic()
            try:
                r = await c.get("/api/status")
                r.raise_for_status()
                out.last = r.json()
            except (httpx.HTTPError, ValueError):
                out.errors += 1
            out.polls += 1
            out.slowest_ms = max(out.slowest_ms, (time.monotonic() - t0) * 1e3)
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))


async def viewer(url: str, stop_at: float, stats: ClientStats, errors: list[str]) -> None:
    """A WebSocket viewer for the whole soak; a dropped connection is counted and reopened."""
    while time.monotonic() < stop_at:
        try:
            await ws_client(url, stop_at, stats)
        except Exception as exc:
            errors.append(f"{type(exc).__name__}: {exc}")
            stats.last_k = None  # a new connection starts a new sequence
            await asyncio.sleep(1.0)


class Sleeper:
    """The bare sleeper process (:data:`SLEEPER`)."""

    def __init__(self, rt_priority: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SLEEPER, str(rt_priority)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        self.policy = json.loads(self.proc.stdout.readline())["policy"]

    def window(self) -> dict[str, Any]:
        """The figures since the last call (blocking: call it in a thread)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()
        got: dict[str, Any] = json.loads(self.proc.stdout.readline())
        return got

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


def _fmt_line(w: Window) -> str:
    """Two lines: the record and the timing; then the processes and the clients."""
    return (
        f"{w.minutes:6.1f} min  ticks expected {w.expected_ticks} recorded {w.recorded_ticks} "
        f"({w.recorded_ticks - w.expected_ticks:+d}); skipped by the loop {w.ticks_skipped} "
        f"(sleeper {w.sleeper_skipped} this window); lateness p99 loop {w.loop_p99_ms:.3f} ms, "
        f"sleeper {w.sleeper_p99_ms:.3f} ms (max {w.loop_max_ms:.2f} / {w.sleeper_max_ms:.2f})\n"
        f"{'':12}RSS web {w.rss_web_mb:.1f} loop {w.rss_loop_mb:.1f} renderer "
        f"{w.rss_renderer_mb:.1f} MB; db {w.db_bytes / 1e6:.2f} MB; fds web {w.fds_web} loop "
        f"{w.fds_loop}; ws {w.ws_ticks} ticks, {w.ws_missing} missing, {w.ws_gaps} gaps, "
        f"{w.ws_errors} drops; status {w.status_polls} polls, {w.status_errors} errors, slowest "
        f"{w.status_slowest_ms:.0f} ms; page {'connected' if w.page_connected else 'NOT connected'}"
        f"; {w.load_steps} load steps, {w.reference_changes} reference changes"
    )


async def soak(srv: Server, args: argparse.Namespace, db: Path, sleeper_box: list[Any]) -> dict:
    from playwright.async_api import async_playwright

    duration = args.minutes * 60.0
    loop_pid = srv.loop_pid()
    clock = httpx.get(srv.base + "/api/loop", timeout=10).json().get("clock") or {}
    rt = int(clock.get("rt_priority") or 0)
    sleeper = await asyncio.to_thread(Sleeper, rt)
    sleeper_box.append(sleeper)
    print(
        f"server pid {srv.proc.pid}, loop process pid {loop_pid} (clock {clock.get('clock')}, "
        f"SCHED_FIFO {rt or 'off'}); sleeper pid {sleeper.proc.pid} ({sleeper.policy}); "
        f"database {db}",
        flush=True,
    )
    result: dict[str, Any] = {"windows": [], "sleeper_policy": sleeper.policy}
    async with async_playwright() as pw, httpx.AsyncClient(base_url=srv.base, timeout=10) as c:
        browser = await pw.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            page = await browser.new_page(viewport={"width": 1280, "height": 800})
            page_errors: list[str] = []
            page.on("pageerror", lambda e: page_errors.append(str(e)))
            await page.goto(srv.base + "/")
            await page.wait_for_function(
                "() => window.__pam && __pam.state.connected", timeout=60000
            )
            r = await c.post("/api/start")
            r.raise_for_status()
            start = r.json()
            t0 = time.monotonic()
            stop_at = t0 + duration + 60.0  # the clients outlive the last line (then cancelled)
            run_id = int(start["run_id"])
            k_start = int(start["k"])
            print(f"run {run_id} started at k {k_start}; soaking {args.minutes:g} min", flush=True)
            sleeper.window()  # the sleeper's first window starts with the run
            poller = Poller()
            views = [ClientStats() for _ in range(10)]
            ws_errors: list[str] = []
            tasks = [asyncio.create_task(poll_status(srv.base, 20.0, stop_at, poller))]
            tasks += [asyncio.create_task(viewer(srv.ws, stop_at, v, ws_errors)) for v in views]
            loads = refs = 0
            nxt_load, nxt_ref, nxt_print = 60.0, 300.0, float(args.print_every_s)

            async def window(
                c: httpx.AsyncClient,
                page: Any,
                sleeper: Sleeper,
                views: list[ClientStats],
                poller: Poller,
                ws_errors: list[str],
                loads: int,
                refs: int,
            ) -> Window:
                st = (await c.get("/api/status")).json()
                sl = await asyncio.to_thread(sleeper.window)
                elapsed = time.monotonic() - t0
                connected = None
                with contextlib.suppress(Exception):
                    connected = bool(await page.evaluate("() => __pam.state.connected"))
                loop = st.get("loop") or {}
                return Window(
                    minutes=elapsed / 60.0,
                    expected_ticks=round(elapsed / Ts),
                    recorded_ticks=await asyncio.to_thread(recorded_ticks, db, run_id),
                    ticks_skipped=int(loop.get("ticks_skipped") or 0),
                    loop_p99_ms=float(loop.get("lateness_p99_ms") or float("nan")),
                    loop_max_ms=float(loop.get("lateness_max_ms") or float("nan")),
                    sleeper_p99_ms=float(sl["p99_ms"]),
                    sleeper_max_ms=float(sl["max_ms"]),
                    sleeper_skipped=int(sl["skipped"]),
                    rss_web_mb=rss_mb(srv.proc.pid),
                    rss_loop_mb=rss_mb(loop_pid),
                    rss_renderer_mb=sum(rss_mb(p) for p in renderer_pids()),
                    db_bytes=db_bytes(db),
                    fds_web=fds(srv.proc.pid),
                    fds_loop=fds(loop_pid),
                    ws_ticks=sum(v.ticks for v in views),
                    ws_missing=sum(v.missing for v in views),
                    ws_gaps=sum(v.gaps for v in views),
                    ws_errors=len(ws_errors),
                    status_polls=poller.polls,
                    status_errors=poller.errors,
                    status_slowest_ms=poller.slowest_ms,
                    page_connected=connected,
                    load_steps=loads,
                    reference_changes=refs,
                )

            try:
                while True:
                    now = time.monotonic() - t0
                    if now >= nxt_load and nxt_load < duration:
                        mass = LOADS_KG[loads % 2]
                        (await c.post("/api/load", json={"mass_kg": mass})).raise_for_status()
                        loads += 1
                        nxt_load += 60.0
                    if now >= nxt_ref and nxt_ref < duration:
                        ref = REFERENCES[(refs + 1) % 2]
                        (await c.put("/api/reference", json=ref)).raise_for_status()
                        refs += 1
                        nxt_ref += 300.0
                    if now >= min(nxt_print, duration):
                        nxt_print += float(args.print_every_s)
                        w = await window(c, page, sleeper, views, poller, ws_errors, loads, refs)
                        result["windows"].append(asdict(w))
                        print(_fmt_line(w), flush=True)
                    if now >= duration:
                        break
                    due = min(
                        [t for t in (nxt_load, nxt_ref) if t < duration] + [nxt_print, duration]
                    )
                    await asyncio.sleep(min(1.0, max(0.0, due - (time.monotonic() - t0))))
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
            r = await c.post("/api/stop")
            r.raise_for_status()
            stop = r.json()
            wall_s = time.monotonic() - t0

            async def ended() -> dict[str, Any]:
                for _ in range(600):  # up to 60 s for the recorder to store the end
                    body: dict[str, Any] = (await c.get(f"/api/runs/{run_id}")).json()
                    if body.get("ended") not in (None, "recording") and not body.get("recording"):
                        return body
                    await asyncio.sleep(0.1)
                return body

            run = await ended()
            result.update(
                run_id=run_id,
                ended=run.get("ended"),
                incomplete=run.get("incomplete"),
                incomplete_reason=run.get("incomplete_reason"),
                samples_dropped=run.get("samples_dropped"),
                ticks_skipped=run.get("ticks_skipped"),
                run_ticks=run.get("ticks"),
                k_start=k_start,
                k_stop=int(stop["k"]),
                wall_s=wall_s,
                page_errors=page_errors[:20],
                ws_errors=ws_errors[:20],
            )
        finally:
            with contextlib.suppress(Exception):
                await browser.close()
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        n, k0, k1 = con.execute(
            "SELECT count(*), min(k), max(k) FROM samples WHERE run_id = ?", (run_id,)
        ).fetchone()
    finally:
        con.close()
    result.update(recorded=int(n), k_first=k0, k_last=k1)
    return result


def report(result: dict[str, Any], args: argparse.Namespace) -> bool:
    """Print the end figures; True when the run ended with no tick missing from its record."""
    ran = result["k_stop"] - result["k_start"]
    missing = ran - result["recorded"]
    contiguous = result["k_last"] is not None and (
        result["k_last"] - result["k_first"] + 1 == result["recorded"]
    )
    wall_expected = round(result["wall_s"] / Ts)
    print(
        f"run {result['run_id']} ended: {result['ended']} (incomplete "
        f"{result['incomplete']}{': ' + str(result['incomplete_reason']) if result['incomplete'] else ''})"  # noqa: E501
    )
    print(
        f"ticks: the loop ran {ran} (stop k {result['k_stop']} - start k {result['k_start']}), "
        f"recorded {result['recorded']}: {missing} missing from the record; contiguous in k "
        f"{contiguous}; the run's row says {result['run_ticks']} ticks, samples_dropped "
        f"{result['samples_dropped']}, ticks_skipped {result['ticks_skipped']}; wall time "
        f"{result['wall_s']:.1f} s = {wall_expected} ticks at 200 Hz"
    )
    ws = result["windows"]
    if ws:
        base = next((w for w in ws if w["minutes"] >= 5.0 - 1e-6), ws[0])
        last = ws[-1]
        for name in ("rss_web_mb", "rss_loop_mb", "rss_renderer_mb"):
            print(
                f"{name[4:-3]:>8} RSS {base[name]:.1f} MB at {base['minutes']:.1f} min -> "
                f"{last[name]:.1f} MB at {last['minutes']:.1f} min ({last[name] - base[name]:+.1f})"
            )
        first = ws[0]
        print(
            f"lateness p99: loop {first['loop_p99_ms']:.3f} ms (first window) -> "
            f"{last['loop_p99_ms']:.3f} ms (last); sleeper {first['sleeper_p99_ms']:.3f} -> "
            f"{last['sleeper_p99_ms']:.3f} ms"
        )
        print(
            f"fds: web {first['fds_web']} -> {last['fds_web']}, loop {first['fds_loop']} -> "
            f"{last['fds_loop']}; db {first['db_bytes'] / 1e6:.2f} -> {last['db_bytes'] / 1e6:.2f}"
            f" MB; WebSocket viewers: {last['ws_missing']} ticks missing, {last['ws_gaps']} gaps,"
            f" {last['ws_errors']} dropped connections; page errors {len(result['page_errors'])}"
        )
    ok = bool(result["ended"] == "stopped" and missing == 0 and contiguous)
    result.update(missing=missing, contiguous=contiguous, ok=ok)
    return ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="soak length (min; default 60)")
    ap.add_argument(
        "--print-every-s", type=float, default=300.0, help="seconds between lines (default 300)"
    )
    ap.add_argument("--json", type=Path, help="also write every window and the end figures here")
    args = ap.parse_args(argv)
    if not 0 < args.minutes <= 24 * 60:
        ap.error(f"--minutes must be in (0, 1440], not {args.minutes:g}")
    if not 1.0 <= args.print_every_s <= 3600.0:
        ap.error(f"--print-every-s must be in [1, 3600] (the server's timing window), not "
                 f"{args.print_every_s:g}")  # fmt: skip

    interrupted: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        # Ctrl-C reaches the whole process group (the server, its loop process, Chromium end
        # too); SIGTERM only this process: either way the clean-up below ends them all
        interrupted.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    srv: Server | None = None
    loop_pid: int | None = None
    loop_started: str | None = None
    sleeper_box: list[Any] = []
    rc = 1
    try:
        srv = Server(
            {
                "PAM_RECORD": "true",
                "PAM_PRESET": "hardware",
                "PAM_TIMING_WINDOW_S": f"{args.print_every_s:g}",
            },
            ["--plant", "twin"],
            start_timeout_s=180.0,
        )
        loop_pid = srv.loop_pid()
        loop_started = start_time(loop_pid) if loop_pid is not None else None
        db = Path(srv.tmp.name) / "runs.db"
        result = asyncio.run(soak(srv, args, db, sleeper_box))
        rc = 0 if report(result, args) else 1
        if args.json:
            args.json.write_text(json.dumps(result, indent=1, default=str))
            print(f"wrote {args.json}")
    except KeyboardInterrupt:
        print("interrupted: ending every process this benchmark started", flush=True)
        rc = 130
    except Exception as exc:  # a failure: one line, then the same clean-up
        what = "interrupted" if interrupted else "soak failed"
        print(f"{what}: {type(exc).__name__}: {exc}; ending every process it started", flush=True)
        rc = 130 if interrupted else 1
    finally:
        # no second Ctrl-C (uv run forwards the first one again) cuts the clean-up short
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for s in sleeper_box:
            s.stop()
        if srv is not None:
            srv.stop()
        # whatever is left under this process (Chromium, Playwright's driver, a loop process
        # its server did not end), and the loop process by its pid
        left = descendants(os.getpid())
        if loop_pid is not None and loop_pid not in left and start_time(loop_pid) == loop_started:
            left.append(loop_pid)  # the same process (not a reused pid), orphaned
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
