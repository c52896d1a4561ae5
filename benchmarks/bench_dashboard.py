"""Dashboard benchmark: frame rate and sample-to-screen latency in Chromium at 60 s x 200 Hz.

Starts a real ``pam-control serve`` (simulated twin, 200 Hz, autostart) on a free loopback port,
waits until its history holds a full 60 s (12,000 ticks), opens the dashboard in Debian's
Chromium at 1280 x 800 with the 60 s window -- 12,000 points in each of the 9 drawn series
(r, theta, e, s, p_hat, p_true, u, u1, u2) -- and measures for ``--duration`` seconds while the
stream runs at 200 samples/s:

- frames/s from ``requestAnimationFrame`` timestamps (goal >= 55), with the same measure on a
  blank page in the same browser as the baseline (the machine's own frame pacing);
- draws/s and the time one redraw of all five charts takes (p50 / p95 / max);
- sample-to-screen latency: the server's ``sent_at`` stamp of each samples frame to the end of
  the draw that first shows it (``Date.now()`` in the last chart's draw hook), p50 / p95 / max
  (goal p95 <= 50 ms). Both clocks are this machine's wall clock.

Two phases of ``--duration`` each: ``stream``, the page as shipped (it redraws when samples
have arrived, i.e. at the stream's frame rate of ~40/s), and ``every-frame``, which makes it
redraw all five charts on every animation frame, to show the margin left.

Usage::

    uv run python benchmarks/bench_dashboard.py [--duration 20] [--window 60] [--json out.json]

Prints the figures; exits 0 whatever they are (a benchmark reports, it does not judge).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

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
ROOT = Path(__file__).resolve().parents[1]

RAF_JS = """(ms) => new Promise((done) => {
  const ts = [];
  const t0 = performance.now();
  function f(t) { ts.push(t); if (t - t0 < ms) requestAnimationFrame(f); else done(ts); }
  requestAnimationFrame(f);
})"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def pct(xs: list[float], q: float) -> float:
    """Nearest-rank percentile (q in [0, 100]) of xs; NaN when empty."""
    if not xs:
        return float("nan")
    s = sorted(xs)
    i = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return s[i]


def fps_of(ts: list[float]) -> dict[str, float]:
    """Frame rate of rAF timestamps (ms): frames / elapsed, and the interval percentiles."""
    if len(ts) < 2:
        return {
            "fps": float("nan"),
            "interval_p50_ms": float("nan"),
            "interval_p99_ms": float("nan"),
        }
    d = [b - a for a, b in itertools.pairwise(ts)]
    return {
        "fps": (len(ts) - 1) / ((ts[-1] - ts[0]) / 1000.0),
        "interval_p50_ms": pct(d, 50),
        "interval_p99_ms": pct(d, 99),
        "interval_max_ms": max(d),
        "frames": float(len(ts) - 1),
    }


def figures_of(raw: dict[str, Any], blank_fps: float) -> dict[str, float]:
    """The figures of one measuring phase (see the module docstring)."""
    dash = fps_of(raw["raf"])
    span_s = (raw["raf"][-1] - raw["raf"][0]) / 1000.0 if len(raw["raf"]) > 1 else float("nan")
    lat = raw["lat"]
    return {
        "points_per_series": float(max(raw["points"])),
        "series_drawn": float(raw["series"]),
        "charts": float(len(raw["points"])),
        "measured_s": span_s,
        "samples_per_s_in": raw["samplesIn"] / span_s,
        "frames_per_s_in": raw["framesIn"] / span_s,
        "fps": dash["fps"],
        "frame_interval_p50_ms": dash["interval_p50_ms"],
        "frame_interval_p99_ms": dash["interval_p99_ms"],
        "frame_interval_max_ms": dash["interval_max_ms"],
        "fps_ratio_to_blank": dash["fps"] / blank_fps,
        "draws_per_s": raw["draws"] / span_s,
        "draw_p50_ms": pct(raw["drawMs"], 50),
        "draw_p95_ms": pct(raw["drawMs"], 95),
        "draw_max_ms": max(raw["drawMs"]) if raw["drawMs"] else float("nan"),
        "latency_n": float(len(lat)),
        "latency_p50_ms": pct(lat, 50),
        "latency_p95_ms": pct(lat, 95),
        "latency_max_ms": max(lat) if lat else float("nan"),
    }


def start_server(port: int) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
    cmd = [sys.executable, "-m", "pam_control.cli", "serve", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--autostart", "--no-record"]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode() if proc.stderr else ""
            raise SystemExit(f"server exited ({proc.returncode}): {err.strip()[-500:]}")
        try:
            if get_json(f"http://127.0.0.1:{port}/healthz").get("ok"):
                return proc
        except OSError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise SystemExit("server did not come up within 30 s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="measuring time (s)")
    ap.add_argument("--window", type=int, choices=(10, 30, 60), default=60, help="chart window (s)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--no-fill", action="store_true", help="do not wait for 60 s of history")
    ap.add_argument(
        "--skip-every-frame", action="store_true", help="skip the redraw-every-frame phase"
    )
    args = ap.parse_args(argv)

    from playwright.sync_api import sync_playwright

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = start_server(port)
    try:
        need = args.window * 200
        if not args.no_fill:
            print(f"waiting for {need} ticks of server history ({args.window} s) ...", flush=True)
            while get_json(base + "/api/status")["stream"]["history_ticks"] < need:
                time.sleep(0.5)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            errors: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))

            # Baseline: the browser's own frame pacing on a blank page, same process, same run.
            page.set_content("<!doctype html><title>blank</title><p>baseline</p>")
            blank = fps_of(page.evaluate(RAF_JS, min(5000.0, args.duration * 1000 / 2)))

            page.goto(base + "/")
            page.wait_for_function("() => window.__pam && __pam.state.connected", timeout=30000)
            page.select_option("#sel-window", str(args.window))
            page.wait_for_function(f"() => __pam.ring.length >= {need}", timeout=120000)
            page.wait_for_timeout(1000)  # settle after the backfill and the window switch
            runs = {}
            for mode, every in (("stream", False), ("every-frame", True)):
                if every and args.skip_every_frame:
                    continue
                page.evaluate(f"() => {{ __pam.state.redrawEveryFrame = {str(every).lower()}; }}")
                page.evaluate("() => __pam.stats.reset()")
                page.wait_for_timeout(args.duration * 1000)
                runs[mode] = page.evaluate(
                    """() => { const s = __pam.stats; const u = __pam.charts.charts;
                      return { raf: s.rafTimes, drawMs: s.drawMs, lat: s.latencies,
                        draws: s.draws, framesIn: s.framesIn, samplesIn: s.samplesIn,
                        points: u.map(c => c.data[0].length),
                        series: u.reduce((n, c) => n + c.series.length - 1, 0) }; }"""
                )
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()

    out: dict[str, Any] = {"baseline_blank_fps": blank["fps"], "window_s": args.window}
    for mode, raw in runs.items():
        fig = figures_of(raw, blank["fps"])
        out[mode] = fig
        what = (
            "redraw when samples arrive (the page as shipped)"
            if mode == "stream"
            else "redraw on every animation frame (margin)"
        )
        print(
            f"[{mode}] {what}: {fig['charts']:.0f} charts, {fig['series_drawn']:.0f} series x "
            f"{fig['points_per_series']:.0f} points ({args.window} s window), stream "
            f"{fig['samples_per_s_in']:.0f} samples/s in {fig['frames_per_s_in']:.0f} frames/s, "
            f"measured {fig['measured_s']:.1f} s"
        )
        print(
            f"  frames/s (rAF)      {fig['fps']:6.1f}   (goal >= 55; blank page "
            f"{blank['fps']:.1f}, ratio {fig['fps_ratio_to_blank']:.3f}); interval p50 "
            f"{fig['frame_interval_p50_ms']:.1f} ms, p99 {fig['frame_interval_p99_ms']:.1f} ms, "
            f"max {fig['frame_interval_max_ms']:.1f} ms"
        )
        print(
            f"  redraws/s           {fig['draws_per_s']:6.1f}   one redraw of all charts: p50 "
            f"{fig['draw_p50_ms']:.2f} ms, p95 {fig['draw_p95_ms']:.2f} ms, max "
            f"{fig['draw_max_ms']:.2f} ms"
        )
        print(
            f"  sample-to-screen    p50 {fig['latency_p50_ms']:.1f} ms, p95 "
            f"{fig['latency_p95_ms']:.1f} ms (goal <= 50), max {fig['latency_max_ms']:.1f} ms "
            f"over {fig['latency_n']:.0f} frames"
        )
    if errors:
        print(f"  console errors: {errors[:5]}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
