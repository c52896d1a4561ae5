"""Dashboard benchmark: frame rate and sample-to-screen latency in Chromium, two layouts in one run.

Measures, in one run of one server and one browser:

- **baseline**: the page as it always was -- the default layout's five charts, ``--baseline-window``
  (10 s) of live samples (2,000 points in each of the 9 drawn series);
- **custom**: a layout of ``--charts`` (8) charts and a ``--window`` (3600 s: 60 minutes, or
  ``run``) window, the window's part older than the page's 60 s ring drawn from a recorded run's
  min/max buckets (``GET /api/runs/{id}/envelope``), the ring's part decimated to the same
  bucket width in the page (``js/layout.js`` ``decimateMinMax``).

A 60-minute run takes 60 minutes at 200 Hz, so the recorded hour is made **offline** first: the
ARX plant under the ``hardware`` preset's law, ``--prefill-ticks`` (720,000 = 60 min) ticks,
written by the real run store (``server.runs.storage.RunStore``) into a temporary run database.
Then ``pam-control serve --autostart`` (the twin, 200 Hz, recording its own live run into the
same database) streams live samples, and the page is told (``__pam.layout.historySource``, a
benchmark hook) to take the long window's older part from the offline run, its ticks shifted to
end where the live ones are now: the page then fetches and draws exactly what it draws for a
real hour-long run (the same request, the same number of buckets and points), although the
hour's data are the offline run's, not the live loop's.

For each layout, for ``--duration`` seconds while the stream runs at 200 samples/s:

- frames/s from ``requestAnimationFrame`` timestamps (goal >= 55), beside a blank page in the
  same browser (the machine's own frame pacing);
- draws/s and the time one redraw of all charts takes (p50 / p95 / max);
- sample-to-screen latency: the server's ``sent_at`` stamp of each samples frame to the end of
  the draw that first shows it (``Date.now()`` in the last chart's draw hook), p50 / p95 / max
  (goal p95 <= 30 ms). Both clocks are this machine's wall clock;
- custom only: the envelope requests made while measuring and their time in the page.

Two phases of ``--duration`` each: ``stream``, the page as shipped (it redraws when samples
have arrived, ~40/s), and ``every-frame`` (``--every-frame``), which redraws all charts on every
animation frame, to show the margin left.

Usage::

    uv run python benchmarks/bench_dashboard.py [--duration 20] [--layout both|default|custom]
        [--charts 8] [--window 3600|run] [--baseline-window 10] [--prefill-ticks 720000]
        [--every-frame] [--json out.json]

Prints the figures; exits 0 whatever they are (a benchmark reports, it does not judge).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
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


#: The custom layout's charts, cycled to --charts: every trace column after k and t appears.
CUSTOM_CHARTS: list[list[str]] = [
    ["ref", "theta"],
    ["e"],
    ["s"],
    ["p_hat", "p_true"],
    ["u", "u1", "u2"],
    ["u_raw"],
    ["load_kg"],
    ["theta", "e"],
]


def prefill(db: Path, ticks: int) -> float:
    """A recorded run of ``ticks`` ticks made offline into ``db``; the seconds it took."""
    sys.path.insert(0, str(ROOT))
    from pam_control.controllers import PRESETS, make_controller
    from pam_control.loop import tick
    from pam_control.plants.arx import ArxPlant
    from pam_control.references import Reference
    from server.runs.storage import RunStore

    t0 = time.perf_counter()
    plant = ArxPlant(seed=1, noise_std_deg=0.05)
    cfg = PRESETS["hardware"].config
    ctrl = make_controller(cfg)
    ref = Reference("pure_sine", 20.0, 0.1)
    meta = {"plant": "arx", "controller": cfg.to_dict(), "reference": ref.to_dict(), "load_kg": 0.0}
    with RunStore(db) as store:
        store.begin_run(meta).result(30)
        store.on_event({"kind": "run", "k": 0, "action": "start"})
        batch = 20_000
        for a in range(0, ticks, batch):
            if a == ticks // 2:
                plant.set_load(5.0)  # a load step half way: something to see in the hour
            store.on_samples([tick(k, plant, ctrl, ref) for k in range(a, min(ticks, a + batch))])
            store.flush(60)  # the writer keeps up: no sample is dropped as "too slow"
        store.end_run("stopped")
    return time.perf_counter() - t0


def start_server(port: int, db: Path) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
    env["PAM_DB"] = str(db)
    cmd = [sys.executable, "-m", "pam_control.cli", "serve", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--autostart"]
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


MEASURE_JS = """() => { const s = __pam.stats; const u = __pam.charts.charts;
  const h = __pam.layout.history;
  return { raf: s.rafTimes, drawMs: s.drawMs, lat: s.latencies,
    draws: s.draws, framesIn: s.framesIn, samplesIn: s.samplesIn,
    points: u.map(c => c.data[0].length),
    series: u.reduce((n, c) => n + c.series.length - 1, 0),
    fetches: (h.fetchMs || []).slice(), historyPoints: h.n }; }"""


def measure(page: Any, duration: float, every_frame: bool) -> dict[str, dict[str, Any]]:
    """The raw figures of the ``stream`` phase (and ``every-frame`` when asked)."""
    runs = {}
    for mode, every in (("stream", False), ("every-frame", True)):
        if every and not every_frame:
            continue
        page.evaluate(f"() => {{ __pam.state.redrawEveryFrame = {str(every).lower()}; }}")
        page.evaluate("() => { __pam.stats.reset(); __pam.layout.history.fetchMs = []; }")
        page.wait_for_timeout(duration * 1000)
        runs[mode] = page.evaluate(MEASURE_JS)
    page.evaluate("() => { __pam.state.redrawEveryFrame = false; }")
    return runs


def report(name: str, what: str, raw: dict[str, Any], blank_fps: float) -> dict[str, float]:
    fig = figures_of(raw, blank_fps)
    print(
        f"[{name}] {what}: {fig['charts']:.0f} charts, {fig['series_drawn']:.0f} series x "
        f"{fig['points_per_series']:.0f} points, stream {fig['samples_per_s_in']:.0f} samples/s "
        f"in {fig['frames_per_s_in']:.0f} frames/s, measured {fig['measured_s']:.1f} s"
    )
    print(
        f"  frames/s (rAF)      {fig['fps']:6.1f}   (goal >= 55; blank page "
        f"{blank_fps:.1f}, ratio {fig['fps_ratio_to_blank']:.3f}); interval p50 "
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
        f"{fig['latency_p95_ms']:.1f} ms (goal <= 30), max {fig['latency_max_ms']:.1f} ms "
        f"over {fig['latency_n']:.0f} frames"
    )
    if raw.get("fetches"):
        f = raw["fetches"]
        fig["envelope_fetches"] = float(len(f))
        fig["envelope_fetch_max_ms"] = max(f)
        print(
            f"  envelope requests   {len(f)} while measuring, {min(f):.0f} .. {max(f):.0f} ms "
            f"each (off the frame: fetch, then one redraw); {raw['historyPoints']} points of "
            f"the record per series"
        )
    return fig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="measuring time per phase (s)")
    ap.add_argument(
        "--layout", choices=("both", "default", "custom"), default="both", help="what to measure"
    )
    ap.add_argument("--charts", type=int, default=8, help="charts of the custom layout [1, 12]")
    ap.add_argument(
        "--window", default="3600", help='the custom layout\'s window: seconds, or "run"'
    )
    ap.add_argument("--baseline-window", type=int, choices=(10, 30, 60), default=10)
    ap.add_argument(
        "--prefill-ticks", type=int, default=720_000, help="the offline recorded run (ticks)"
    )
    ap.add_argument("--every-frame", action="store_true", help="also redraw on every frame")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if not 1 <= args.charts <= 12:
        ap.error("--charts: 1 to 12")
    window: float | str = "run" if args.window == "run" else float(args.window)
    if window != "run" and not 1 <= float(window) <= 86_400:
        ap.error('--window: 1 to 86400 s, or "run"')

    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    db = tmp / "runs.db"
    print(f"recording {args.prefill_ticks} ticks offline into {db} ...", flush=True)
    fill_s = prefill(db, args.prefill_ticks)
    print(f"  made in {fill_s:.1f} s", flush=True)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = start_server(port, db)
    out: dict[str, Any] = {"prefill_ticks": args.prefill_ticks, "prefill_s": fill_s}
    try:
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
            out["baseline_blank_fps"] = blank["fps"]

            page.goto(base + "/")
            page.wait_for_function(
                "() => window.__pam && __pam.state.connected && __pam.layout", timeout=30000
            )
            page.evaluate("() => __pam.layout.ready")
            need = args.baseline_window * 200
            page.wait_for_function(f"() => __pam.ring.length >= {need}", timeout=120000)
            if args.layout in ("both", "default"):
                page.click("#btn-layout")
                page.click("#btn-layout-reset")
                page.click("#layout-close")
                page.select_option("#sel-window", str(args.baseline_window))
                page.wait_for_timeout(1000)  # settle after the window switch
                for mode, raw in measure(page, args.duration, args.every_frame).items():
                    what = f"default layout, {args.baseline_window} s window, {mode}"
                    out[f"default/{mode}"] = report("baseline", what, raw, blank["fps"])
            if args.layout in ("both", "custom"):
                runs = get_json(base + "/api/runs?limit=50")["runs"]
                rid = min(r["id"] for r in runs)  # the offline run: the first in the database
                k_now = int(page.evaluate("() => __pam.ring.lastK"))
                # the offline run's ticks [0, N) end where the live ones will be at the end
                k_shift = k_now + int(200 * (args.duration * (2 if args.every_frame else 1) + 30))
                k_shift -= args.prefill_ticks
                page.evaluate(
                    "(src) => __pam.layout.historySource(src)",
                    {"run_id": rid, "k_shift": k_shift, "k_first": 0},
                )
                charts = [
                    {"signals": CUSTOM_CHARTS[i % len(CUSTOM_CHARTS)], "y": "auto"}
                    for i in range(args.charts)
                ]
                lay = {"name": "bench", "window_s": window, "charts": charts, "readouts": True}
                page.evaluate("() => { __pam.layout.history.fetchMs = []; }")
                page.evaluate("(lay) => __pam.layout.use(lay, false)", lay)
                page.wait_for_function("() => __pam.layout.history.n > 0", timeout=120000)
                setup = page.evaluate(
                    "() => { const h = __pam.layout.history; return {ms: h.fetchMs.slice(),"
                    " n: h.n, buckets: h.env.k.length, ticks: h.env.k_to - h.env.k_from,"
                    " B: __pam.layout.long.B}; }"
                )
                print(
                    f"  the record: {setup['ticks']} ticks as {setup['buckets']} buckets of "
                    f"{setup['B']} ticks, one GET /api/runs/{rid}/envelope of "
                    f"{setup['ms'][0]:.0f} ms at the window's set-up (then live samples only)",
                    flush=True,
                )
                out["custom/setup"] = setup
                page.wait_for_timeout(2000)  # settle after the first envelope
                wlabel = "whole run" if window == "run" else f"{float(window):g} s window"
                for mode, raw in measure(page, args.duration, args.every_frame).items():
                    what = f"custom layout, {wlabel} (record + live), {mode}"
                    out[f"custom/{mode}"] = report("custom", what, raw, blank["fps"])
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    if errors:
        print(f"  console errors: {errors[:5]}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
