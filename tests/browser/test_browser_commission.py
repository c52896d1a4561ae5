"""The dashboard's Commission panel (issue 21): Chromium against a live twin.

The panel starts a commissioning job (``POST /api/commission``), follows it (``GET
/api/commission/{id}`` about twice a second and each stream event of kind ``commission``), lists
the seven stages with their figures and a chart of each stage's trace (θ and u, the window's
band on θ), cancels, shows the E-STOP's end of the job, the result (the polarity stage's fix for
an inverted rig) and applies the profile.

The server's job is being built on another branch. Until it lands here, :class:`FakeCommission`
plays it in the page (``page.route`` for ``/api/commission*``, and the job's stream events pushed
into the page's real WebSocket with ``page.route_web_socket``), from a real offline run of
:func:`pam_control.commissioning.sequence.run_commissioning` on the twin -- the same stages and
figures ``pam-control commission --plant twin --yes --no-save --json FILE`` writes (checked in
``test_fake_is_the_cli_result``) and the stage traces it returns, cut to at most 400 points.
Everything else the page does (E-STOP, runs, the controller, the status) goes to the real server.

When the server's job exists (``/api/commission`` in its ``/openapi.json``), :func:`job_for`
returns :class:`RealCommission` instead and the same tests run against the real job; set
``FAKE_COMMISSION = False`` to insist on that. Screenshots: ``artifacts/commission-<stage>.png``
for every stage, ``commission-result.png``, ``commission-polarity-fix.png``,
``commission-phone.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlparse

import numpy as np
import pytest
from conftest import LiveServer
from test_browser import Page, browser, call, get, kinds_of, recording_twin
from test_browser_estop import in_reach

from pam_control.commissioning.sequence import (
    SIGN_FIX,
    STAGES,
    CommissionSettings,
    run_commissioning,
)

__all__ = ["browser"]  # the fixture, imported for pytest

#: None: the fake while the server has no ``/api/commission`` (today), the real job once it has.
#: True / False: insist on the fake / on the real server.
FAKE_COMMISSION: bool | None = False
#: Shorter identification and verification runs (the job's own optional lengths, s) for the jobs
#: the tests start from outside the page: about 50 s each on the twin instead of 100.
SHORT = {"ident_s": 10.0, "small_s": 4.0, "verify_s": 5.0}

TRACE_POINTS = 400
#: A 404 of ``GET /api/commission/current`` means "no job yet": expected, not a problem.
NOT_A_PROBLEM = ("/api/commission/current", "status of 404")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    yield from recording_twin(tmp_path_factory, "commission-ui")


@pytest.fixture(scope="module")
def inverted_server(
    server: LiveServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LiveServer]:
    """A rig whose measured angle is inverted: for the real job, a twin served with
    ``--invert-theta``; the fake plays the inverted run on the same server."""
    if uses_fake(server):
        yield server
        return
    db = tmp_path_factory.mktemp("commission-inverted") / "runs.db"
    srv = LiveServer(args=["--plant", "twin", "--invert-theta"], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()


def problems(dash: Page) -> list[str]:
    """The page's problems, less the expected 404 of a server that has had no job yet."""
    return [p for p in dash.problems if not any(x in p for x in NOT_A_PROBLEM)]


# ------------------------------------------------------------ the offline runs (the fake's data)
def _clean(v: Any) -> Any:
    """As the CLI writes JSON: NaN and inf as null, tuples as lists, numpy scalars as numbers."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


def _trace(traces: dict[str, Any], names: list[str]) -> dict[str, list[float]] | None:
    """A stage's trace as the job view carries it: t from its first tick, <= 400 points."""
    parts = [traces[n] for n in names if n in traces and len(traces[n]) > 0]
    if not parts:
        return None
    k = np.concatenate([p["k"] for p in parts])
    theta = np.concatenate([p["theta"] for p in parts])
    u = np.concatenate([p["u"] for p in parts])
    ts = parts[0].Ts
    idx = np.unique(np.linspace(0, len(k) - 1, min(len(k), TRACE_POINTS)).round().astype(int))
    return {
        "t": _clean(((k[idx] - k[0]) * ts).tolist()),
        "theta": _clean(theta[idx].tolist()),
        "u": _clean(u[idx].tolist()),
    }


#: The stage runs a stage's trace is made of (the design stage moves nothing: no trace).
STAGE_TRACES = {
    "link": ["link"],
    "sensor": ["sensor"],
    "polarity": ["polarity"],
    "dead_time": ["dead_time"],
    "identification": ["identification"],
    "design": [],
    "verification": ["verification_small", "verification"],
}


def offline_run(invert: bool) -> dict[str, Any]:
    """``pam-control commission --plant twin --yes --no-save`` in process: its result JSON and
    each stage's trace."""
    from pam_control.plants.registry import make_plant
    from pam_control.plants.rigfaults import InvertTheta

    plant: Any = make_plant("twin", seed=0, noise_std_deg=None)
    if invert:
        plant = InvertTheta(plant)
    plant.start()
    plant.arm(True)
    res = run_commissioning(plant, CommissionSettings(profile="rig", seed=0), confirm=None)
    plant.arm(False)
    traces = res.pop("traces")
    res["sign_setting"] = {"invert_theta": invert}
    result = _clean(res)
    stage_traces = {n: _trace(traces, STAGE_TRACES[n]) for n in STAGES}
    return {"result": result, "traces": stage_traces}


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, Any]]:
    return {"twin": offline_run(False), "inverted": offline_run(True)}


# ------------------------------------------------------------ the job: the fake, or the real one
class FakeCommission:
    """The server's commissioning job (the REST contract of issue 21), played in the page.

    ``advance()`` finishes the stage in progress (its figures, message and trace from the
    offline run) and starts the next, or ends the job after the last stage the run has (a run
    that failed stops there); every change is also a stream event of kind ``commission``, sent
    into the page's WebSocket. Cancel ends the job ``cancelled``; an E-STOP request the page
    sends (to the server, unchanged) ends it ``failed`` with an e-stop message; apply puts the
    result's model and controller on the real server (``PUT /api/model``, ``PUT
    /api/controller``), as the server's apply does. A run in progress on the real server, or a
    running job, refuses a new one with 409; the body is checked as the server checks it (422
    naming the field).
    """

    real = False

    def __init__(self, dash: Page, server: LiveServer, run: dict[str, Any]) -> None:
        self.dash = dash
        self.server = server
        self.run = run
        self.jobs: list[dict[str, Any]] = []
        self.ws: Any = None
        self.posts: list[dict[str, Any]] = []
        self.polls = 0
        page = dash.page
        page.route("**/api/commission**", self._route)
        page.route_web_socket("**/ws", self._ws)
        page.on("request", self._estop)

    # -- the stream: forwarded to the real server, plus the job's events
    def _ws(self, ws: Any) -> None:
        ws.connect_to_server()
        self.ws = ws

    def _event(self, job: dict[str, Any], action: str, stage: str | None, ok: bool | None) -> None:
        if self.ws is None:
            return
        ev = {"type": "event", "kind": "commission", "action": action, "id": job["id"]}
        ev |= {"stage": stage, "ok": ok, "state": job["state"]}
        self.ws.send(json.dumps(ev))

    # -- the job
    @property
    def current(self) -> dict[str, Any] | None:
        return self.jobs[-1] if self.jobs else None

    def _new_job(self, body: dict[str, Any]) -> dict[str, Any]:
        window = None
        job = {
            "id": f"c{len(self.jobs) + 1}",
            "state": "running",
            "stage": STAGES[0],
            "stages_planned": list(STAGES),
            "progress": 0.0,
            "stages": [],
            "window": window,
            "result": None,
            "error": None,
            "started_at": time.time(),
            "ended_at": None,
            "body": body,
        }
        self.jobs.append(job)
        self._event(job, "start", STAGES[0], None)
        return job

    def start_external(self, body: dict[str, Any] | None = None) -> dict[str, Any]:
        """A job started by another client (not through this page)."""
        return self._new_job(body or {})

    def _end(self, job: dict[str, Any], state: str, error: str | None) -> None:
        job["state"] = state
        job["error"] = error
        job["ended_at"] = time.time()
        done = [s["name"] for s in job["stages"]]
        res = dict(self.run["result"])
        if state == "done":
            job["stage"] = None
        else:  # a partial result: what had finished, failed at the stage in progress
            res["ok"] = False
            res["stages"] = [s for s in res["stages"] if s["name"] in done]
            res["failed_stage"] = job["stage"]
        job["result"] = res
        job["progress"] = len(job["stages"]) / len(STAGES)
        self._event(job, "end", job["stage"], state == "done" and bool(res["ok"]))

    def advance(self, job: dict[str, Any] | None = None) -> None:
        job = job or self.current
        assert job is not None and job["state"] == "running"
        stages = self.run["result"]["stages"]
        i = len(job["stages"])
        name = STAGES[i]
        got = next((s for s in stages if s["name"] == name), None)
        if got is None:  # the run has no such stage: it stopped before it
            self._end(job, "done", None)
            return
        job["stages"].append({**got, "trace": self.run["traces"][name]})
        # the window is known after the link stage (its centre: where the joint rests)
        job["window"] = self.run["result"]["window"]
        job["progress"] = (i + 1) / len(STAGES)
        self._event(job, "stage", name, bool(got["ok"]))
        if not got["ok"] or i + 1 == len(STAGES):
            job["stage"] = None if got["ok"] else name
            self._end(job, "done", None)
        else:
            job["stage"] = STAGES[i + 1]

    def finish(self, job: dict[str, Any] | None = None) -> None:
        job = job or self.current
        while job is not None and job["state"] == "running":
            self.advance(job)

    def _estop(self, request: Any) -> None:
        if request.method == "POST" and urlparse(request.url).path == "/api/estop":
            job = self.current
            if job is not None and job["state"] == "running":
                self._end(
                    job,
                    "failed",
                    f"E-STOP during stage {job['stage']}: the loop is in the safe state",
                )

    # -- REST
    @staticmethod
    def view(job: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in job.items() if k != "body"}

    def _check(self, body: Any) -> tuple[int, Any] | None:
        """The server's checks of a POST body: (status, body) of a refusal, or None."""
        from pydantic import ValidationError

        from server.api.schemas import ReferenceIn
        from server.user_presets import builtin_clash, check_name

        if not isinstance(body, dict):
            return 422, {"detail": [{"loc": ["body"], "msg": "must be a JSON object"}]}

        def bad(field: str, msg: str) -> tuple[int, Any]:
            return 422, {"detail": [{"loc": ["body", field], "msg": msg, "type": "value_error"}]}

        for f, lo, hi in (("window_deg", 0.5, 45.0), ("du_limit_v", 0.01, 2.0)):
            v = body.get(f, None)
            if v is not None and not (isinstance(v, int | float) and lo <= v <= hi):
                return bad(f, f"Input should be between {lo} and {hi}")
        name = body.get("profile", "rig")
        try:
            check_name(name)
        except ValueError as exc:
            return bad("profile", str(exc))
        if builtin_clash(name):
            return bad("profile", f"{name!r} is a built-in preset's name; choose another")
        if "reference" in body:
            try:
                ReferenceIn.model_validate(body["reference"])
            except ValidationError as exc:
                e = exc.errors()[0]
                return 422, {"detail": [{"loc": ["body", "reference", *e["loc"]], "msg": e["msg"]}]}
        job = self.current
        if job is not None and job["state"] == "running":
            return 409, {"detail": f"commissioning {job['id']} is running — cancel it first"}
        if get(self.server.base_url + "/api/status")["running"]:
            return 409, {"detail": "a run is in progress — stop first"}
        return None

    def _route(self, route: Any) -> None:
        req = route.request
        path = urlparse(req.url).path.rstrip("/")
        parts = path.split("/")[3:]  # after /api/commission
        method = req.method

        def reply(status: int, body: Any) -> None:
            route.fulfill(status=status, content_type="application/json", body=json.dumps(body))

        if method == "POST" and not parts:
            body = json.loads(req.post_data or "null")
            self.posts.append(body)
            refused = self._check(body)
            if refused:
                reply(*refused)
                return
            reply(202, self.view(self._new_job(body)))
            return
        if method == "GET" and len(parts) == 1:
            self.polls += 1
            job = (
                self.current
                if parts[0] == "current"
                else next((j for j in self.jobs if j["id"] == parts[0]), None)
            )
            if job is None:
                reply(
                    404,
                    {
                        "detail": "no commissioning job yet"
                        if parts[0] == "current"
                        else f"no job {parts[0]}"
                    },
                )
            else:
                reply(200, self.view(job))
            return
        job = next((j for j in self.jobs if parts and j["id"] == parts[0]), None)
        if job is None:
            reply(404, {"detail": f"no job {parts[0] if parts else ''}"})
            return
        if method == "POST" and parts[1:] == ["cancel"]:
            if job["state"] == "running":
                self._end(job, "cancelled", "cancelled by the operator")
            reply(200, self.view(job))
            return
        if method == "POST" and parts[1:] == ["apply"]:
            res = job["result"]
            if job["state"] != "done" or not res or not res["ok"]:
                reply(
                    409,
                    {"detail": f"commissioning {job['id']} is {job['state']}, not done and ready"},
                )
                return
            base = self.server.base_url
            m = res["model"]
            st, body = call(
                "PUT", base + "/api/model", {"a": m["a"], "b": m["b"], "source": "commissioning"}
            )
            assert st == 200, body
            st, body = call("PUT", base + "/api/controller", res["controller"])
            assert st == 200, body
            applied = {
                "invert_theta": res["sign_setting"]["invert_theta"],
                "model": m,
                "controller": res["controller"],
                "preset": res["profile"],
                "window": res["window"],
            }
            reply(200, {"profile": res["profile"], "applied": applied})
            return
        reply(405, {"detail": "method not allowed"})


class RealCommission:
    """The server's own job: the stages come at the loop's pace; ``advance`` and ``finish`` wait
    on the server (``GET /api/commission/{id}``) for the next stage, or for the job's end."""

    real = True

    def __init__(self, dash: Page, server: LiveServer, run: dict[str, Any]) -> None:
        self.dash = dash
        self.server = server
        self.run = run

    def _view(self, job: dict[str, Any] | None) -> dict[str, Any]:
        path = "current" if job is None else job["id"]
        return dict(get(self.server.base_url + f"/api/commission/{path}"))

    def _until(
        self, job: dict[str, Any] | None, cond: Callable[[dict[str, Any]], bool], timeout_s: float
    ) -> dict[str, Any]:
        """The job's view once ``cond`` holds (or at the timeout)."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = self._view(job)
            if cond(v) or time.monotonic() > deadline:
                return v
            time.sleep(0.1)  # a condition poll on loopback, not a timed wait

    def advance(self, job: dict[str, Any] | None = None) -> None:
        """Until the job has one more stage finished than now, or has ended."""
        n = len(self._view(job)["stages"])

        def more(v: dict[str, Any]) -> bool:
            return len(v["stages"]) > n or v["state"] != "running"

        assert more(self._until(job, more, 180.0)), "no stage finished within 180 s"

    def finish(self, job: dict[str, Any] | None = None) -> None:
        """Until the job has ended."""

        def ended(v: dict[str, Any]) -> bool:
            return v["state"] != "running"

        assert ended(self._until(job, ended, 600.0)), "the job did not end within 600 s"

    def start_external(self, body: dict[str, Any] | None = None) -> dict[str, Any]:
        st, reply = call("POST", self.server.base_url + "/api/commission", body or {})
        assert st == 202, reply
        return dict(reply)


def server_has_commission(server: LiveServer) -> bool:
    return "/api/commission" in get(server.base_url + "/openapi.json").get("paths", {})


def uses_fake(server: LiveServer) -> bool:
    """Whether the tests play the job (:data:`FAKE_COMMISSION`; None: the server has none)."""
    return FAKE_COMMISSION if FAKE_COMMISSION is not None else not server_has_commission(server)


def job_for(dash: Page, server: LiveServer, run: dict[str, Any]) -> FakeCommission | RealCommission:
    """The job the page meets: the fake (installed before the page opens) or the real one."""
    if not uses_fake(server):
        assert server_has_commission(server), (
            "FAKE_COMMISSION is False but the server has no /api/commission"
        )
        return RealCommission(dash, server, run)
    return FakeCommission(dash, server, run)


# ------------------------------------------------------------------ the page
def open_dash(
    browser: Any, server: LiveServer, run: dict[str, Any], w: int = 1280, h: int = 800
) -> tuple[Any, Page, FakeCommission | RealCommission]:
    ctx = browser.new_context(viewport={"width": w, "height": h})
    dash = Page(ctx.new_page(), server.base_url)
    job = job_for(dash, server, run)  # its routes before the page's first request
    dash.open()
    dash.wait("() => document.querySelectorAll('#ctl-preset option').length > 0")
    return ctx, dash, job


def stop_loop(server: LiveServer) -> None:
    st, body = call("POST", server.base_url + "/api/stop")
    assert st == 200, body


def open_panel(dash: Page) -> None:
    dash.page.locator("#btn-commission").click()
    dash.wait("() => document.getElementById('dlg-commission')?.open === true")
    dash.wait("() => document.getElementById('cm-status').textContent !== ''")


def start(dash: Page) -> dict[str, Any]:
    """Start commissioning from the panel; the body the page posted."""
    posted = dash.page.expect_request(
        lambda r: r.method == "POST" and urlparse(r.url).path == "/api/commission"
    )
    with posted as req:
        dash.page.locator("#cm-start").click()
    dash.wait(
        "() => /^started: commissioning /.test(document.getElementById('cm-msg').textContent)"
    )
    return dict(req.value.post_data_json)


def stage_state(dash: Page, name: str) -> str:
    return str(
        dash.js(
            "(n) => document.querySelector(`#cm-stages li[data-stage='${n}']`)"
            "?.dataset.state ?? ''",
            name,
        )
    )


def wait_stage(dash: Page, name: str, states: tuple[str, ...]) -> None:
    dash.wait(
        "([n, s]) => s.includes("
        "document.querySelector(`#cm-stages li[data-stage='${n}']`)?.dataset.state)",
        [name, list(states)],
    )


def job_view(dash: Page) -> dict[str, Any]:
    """The job view the panel shows (as the server sent it)."""
    return dict(dash.js("() => __pam.commission.view"))


def flat(obj: Any, prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in obj.items():
        p = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out += flat(v, p)
        else:
            out.append((p, v))
    return out


#: Key figures each stage shows first, and a word of their text (the unit, mostly).
KEY_UNITS: dict[str, list[tuple[str, str]]] = {
    "link": [("rate_hz", "Hz"), ("loss_fraction", "%"), ("jitter_ms", "ms")],
    "sensor": [("noise_sigma_deg", "deg"), ("quant_step_deg", "deg"), ("drift_deg_per_s", "deg/s")],
    "polarity": [("sign", "normal"), ("static_gain_deg_per_v", "deg/V"), ("bias_v", "V")],
    "dead_time": [
        ("dead_time_ms", "ms"),
        ("dead_ticks", "ticks"),
        ("static_gain_deg_per_v", "deg/V"),
    ],
    "identification": [
        ("K", "± "),
        ("K", "deg/V"),
        ("wn", "rad/s"),
        ("zeta", "± "),
        ("fit_percent", "%"),
    ],
    "design": [
        ("controller.type", "asmc_hw"),
        ("designed.rmse_deg", "preset"),
    ],
    "verification": [
        ("rmse_deg", "deg (preset"),
        ("saturated_fraction", "% (preset"),
        ("mean_abs_du_v", "V (preset"),
    ],
}


def check_stage_shown(dash: Page, stage: dict[str, Any], window: dict[str, Any] | None) -> None:
    """Every figure of the stage in the panel (its value as sent), its message, its chart."""
    name = stage["name"]
    shown = dash.js(
        "(n) => { const li = document.querySelector(`#cm-stages li[data-stage='${n}']`);"
        " const rows = {}; for (const r of li.querySelectorAll('tr[data-fig]'))"
        " rows[r.dataset.fig] = {value: JSON.parse(r.dataset.value), text: r.textContent};"
        " const keys = {}; for (const r of li.querySelectorAll('tr[data-key]'))"
        " keys[r.dataset.key] = r.textContent;"
        " return {rows, keys, msg: li.querySelector('.cm-stage-msg')?.textContent,"
        " canvas: !!li.querySelector('.cm-chart canvas'),"
        " band: li.querySelector('.cm-chart')?.dataset.band ?? null,"
        " nochart: !!li.querySelector('.cm-nochart')}; }",
        name,
    )
    assert shown["msg"] == stage["message"], name
    for path, value in flat(stage["figures"]):
        assert path in shown["rows"], f"{name}: figure {path} not shown"
        assert shown["rows"][path]["value"] == value, (name, path)
    # the key figures first, with their units (and the preset's beside, where there is one)
    for path, unit in KEY_UNITS[name]:
        assert path in shown["keys"], f"{name}: key figure {path} not shown"
        assert unit in shown["keys"][path], (name, path, shown["keys"][path])
    trace = stage.get("trace")
    if trace and len(trace["t"]) > 1:
        assert shown["canvas"], f"{name}: no chart"
        data = dash.js(
            "(n) => { const u = __pam.commission.charts.get(n);"
            " return [Array.from(u.data[0]), Array.from(u.data[1]), Array.from(u.data[2])]; }",
            name,
        )
        assert data[0] == pytest.approx(trace["t"]) and len(data[0]) <= TRACE_POINTS
        assert data[1] == pytest.approx(
            [math.nan if v is None else v for v in trace["theta"]], nan_ok=True
        )
        assert data[2] == pytest.approx(
            [math.nan if v is None else v for v in trace["u"]], nan_ok=True
        )
        if window is not None:
            c, hw = window["center_deg"], window["half_width_deg"]
            assert json.loads(shown["band"]) == pytest.approx([c - hw, c + hw]), name
    else:
        assert shown["nochart"], f"{name}: no trace, and the panel does not say so"


def shot_stage(dash: Page, name: str, file: str) -> None:
    dash.js(
        "(n) => document.querySelector(`#cm-stages li[data-stage='${n}']`)"
        ".scrollIntoView({block: 'center'})",
        name,
    )
    dash.shot(file)


# ------------------------------------------------------------------ tests
def test_fake_is_the_cli_result(runs: dict[str, dict[str, Any]], tmp_path: Any) -> None:
    """The fake's figures are what ``pam-control commission ... --json FILE`` writes."""
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("pam-control"))
    for name, args in (("twin", []), ("inverted", ["--invert-theta"])):
        out = tmp_path / f"{name}.json"
        cmd = [
            exe,
            "commission",
            "--plant",
            "twin",
            "--yes",
            "--no-save",
            *args,
            "--json",
            str(out),
        ]
        done = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
        assert done.returncode == (0 if name == "twin" else 1), done.stderr
        cli = json.loads(out.read_text())
        assert cli == runs[name]["result"], name
    assert runs["twin"]["result"]["ok"] is True
    assert [s["name"] for s in runs["twin"]["result"]["stages"]] == list(STAGES)
    assert runs["inverted"]["result"]["failed_stage"] == "polarity"
    for name, tr in runs["twin"]["traces"].items():
        assert tr is None or 1 < len(tr["t"]) <= TRACE_POINTS, name


def test_commission_walks_every_stage_and_applies(
    browser: Any, server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(server)
    st, body = call("PUT", server.base_url + "/api/controller", {"preset": "hardware"})
    assert st == 200, body
    designed = runs["twin"]["result"]["controller"]
    assert body["delay_ticks"] != designed["delay_ticks"]  # so that Apply shows on the page
    ctx, dash, job = open_dash(browser, server, runs["twin"])
    try:
        open_panel(dash)
        # the form's defaults
        vals = dash.js(
            "() => ({w: document.getElementById('cm-window_deg').value,"
            " du: document.getElementById('cm-du_limit_v').value,"
            " p: document.getElementById('cm-profile').value,"
            " save: document.getElementById('cm-save').checked,"
            " apply: document.getElementById('cm-apply').disabled})"
        )
        assert vals == {"w": "10", "du": "0.3", "p": "rig", "save": True, "apply": True}
        body = start(dash)
        assert body["window_deg"] == 10 and body["du_limit_v"] == 0.3
        assert body["profile"] == "rig" and body["save"] is True
        # the verification reference from the page's Reference form
        ref = get(server.base_url + "/api/reference")
        ref = ref.get("reference", ref)
        assert body["reference"] == {k: ref[k] for k in ("kind", "amplitude_deg", "freq_hz")}
        wait_stage(dash, "link", ("running", "pass"))
        assert dash.js("() => document.getElementById('cm-cancel').disabled") is False
        for i, name in enumerate(STAGES):
            if i + 1 < len(STAGES):
                assert stage_state(dash, STAGES[i + 1]) in ("pending", "running", "pass")
            job.advance()
            wait_stage(dash, name, ("pass",))
            view = job_view(dash)
            stage = next(s for s in view["stages"] if s["name"] == name)
            check_stage_shown(dash, stage, view["window"])
            # drawn again from the next view (the list is rebuilt, the charts kept): the same
            rendered = dash.js("() => __pam.commission.renders")
            dash.js("() => __pam.commission.open()")
            dash.wait("(n) => __pam.commission.renders > n", rendered)
            check_stage_shown(dash, stage, view["window"])
            if i + 1 < len(STAGES) and view["state"] == "running":
                # the next stage is running, the later ones pending; Apply stays off meanwhile
                assert stage_state(dash, STAGES[i + 1]) in ("running", "pass")
                assert dash.js("() => document.getElementById('cm-apply').disabled") is True
            if name == "design":
                # the law's fields with their kind's units (GET /api/controller/kinds)
                c = stage["figures"]["controller"]
                units = {f["name"]: f["unit"] for f in kinds_of(server)[c["type"]]["fields"]}
                texts = dash.js(
                    "() => Object.fromEntries(Array.from(document.querySelectorAll("
                    "\"li[data-stage='design'] tr[data-fig^='controller.']\"),"
                    " r => [r.dataset.fig.slice(11), r.cells[1].textContent]))"
                )
                for f, v in c.items():
                    if isinstance(v, float | int) and not isinstance(v, bool):
                        want = units[f]
                        assert texts[f].endswith(f" {want}") if want else " " not in texts[f], f
            shot_stage(dash, name, f"commission-{name}.png")
        dash.wait("() => __pam.commission.view.state === 'done'")
        # polled and told by the stream
        assert dash.js("() => __pam.commission.polls") > 0
        assert dash.js("() => __pam.commission.events") >= len(STAGES)
        res = job_view(dash)["result"]
        assert res["ok"] is True
        text = dash.page.locator("#cm-result").inner_text()
        assert text.startswith("Ready: profile “rig”") and "Verification RMSE" in text
        assert dash.js("() => document.getElementById('cm-fix').hidden") is True
        dash.wait("() => !document.getElementById('cm-apply').disabled")
        dash.js("() => document.getElementById('cm-result').scrollIntoView()")
        dash.shot("commission-result.png")
        # Apply profile: what was applied, and the page's controller display follows
        dash.page.locator("#cm-apply").click()
        dash.wait(
            "() => /^applied profile “rig”/.test(document.getElementById('cm-applied').textContent)"
        )
        applied = dash.page.locator("#cm-applied").inner_text()
        ctl = res["controller"]
        assert (
            f"controller {ctl['type']}" in applied and "model K" in applied and "window" in applied
        )
        now = get(server.base_url + "/api/controller")
        assert now["type"] == ctl["type"] and now["delay_ticks"] == ctl["delay_ticks"]
        # the page's controller panel follows (its normal status and settings refresh)
        dash.wait(
            "(c) => document.getElementById('ctl-type').value === c.type"
            " && Number(document.getElementById('ctl-f-delay_ticks').value) === c.delay_ticks"
            " && Math.abs(Number(document.getElementById('ctl-f-noise_deg').value)"
            " - c.noise_deg) < 1e-6",
            ctl,
        )
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_inverted_rig_shows_the_fix_and_no_apply(
    browser: Any, inverted_server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(inverted_server)
    ctx, dash, job = open_dash(browser, inverted_server, runs["inverted"])
    try:
        open_panel(dash)
        start(dash)
        job.finish()
        dash.wait("() => __pam.commission.view?.state === 'done'")
        wait_stage(dash, "polarity", ("FAIL",))
        assert stage_state(dash, "link") == "pass" and stage_state(dash, "sensor") == "pass"
        for name in STAGES[3:]:
            assert stage_state(dash, name) == "not reported", name
        fix = dash.page.locator("#cm-fix")
        assert fix.is_visible()
        assert SIGN_FIX in fix.inner_text()
        result = dash.page.locator("#cm-result").inner_text()
        assert result.startswith("Not ready: stopped at stage polarity")
        # the sign figure says inverted
        sign = dash.js(
            "() => document.querySelector("
            "\"li[data-stage='polarity'] tr[data-key='sign']\").textContent"
        )
        assert "inverted" in sign
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.page.locator("#cm-apply").is_hidden()
        fix.scroll_into_view_if_needed()
        dash.shot("commission-polarity-fix.png")
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_cancel_and_estop(
    browser: Any, server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(server)
    ctx, dash, job = open_dash(browser, server, runs["twin"])
    try:
        open_panel(dash)
        start(dash)
        job.advance()
        job.advance()
        wait_stage(dash, "sensor", ("pass",))
        dash.page.locator("#cm-cancel").click()
        dash.wait("() => __pam.commission.view.state === 'cancelled'")
        status = dash.page.locator("#cm-status").inner_text()
        assert "cancelled" in status
        assert dash.page.locator("#cm-result").inner_text().startswith("Cancelled")
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.js("() => document.getElementById('cm-cancel').disabled") is True
        assert dash.js("() => document.getElementById('cm-start').disabled") is False
        # E-STOP, the page's own button, during a job: the job ends failed with the e-stop message
        start(dash)
        job.advance()
        wait_stage(dash, "link", ("pass",))
        first = job_view(dash)["id"]
        dash.page.locator("#btn-estop").click()
        dash.wait("() => __pam.commission.view.state === 'failed'")
        assert job_view(dash)["id"] == first
        status = dash.page.locator("#cm-status").inner_text()
        assert "failed" in status and "e-stop" in status.lower()
        assert get(server.base_url + "/api/status")["safe_state"] is True
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert "e-stop" in dash.page.locator("#cm-result").inner_text().lower()
        assert problems(dash) == []
    finally:
        ctx.close()
        call("POST", server.base_url + "/api/reset")


def test_commission_refusals(
    browser: Any, server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(server)
    ctx, dash, job = open_dash(browser, server, runs["twin"])
    posts: list[Any] = []
    dash.page.on(
        "request",
        lambda r: (
            posts.append(r)
            if r.method == "POST" and urlparse(r.url).path == "/api/commission"
            else None
        ),
    )
    try:
        open_panel(dash)
        # the page's checks: the field and its bounds, nothing sent
        for fid, value, msg in (
            ("cm-window_deg", "50", "Window ± must be in [0.5, 45]"),
            ("cm-du_limit_v", "0", "|u − bias| limit must be in [0.01, 2]"),
            ("cm-ref-freq_hz", "9", "Verification frequency must be in [0.01, 5]"),
            ("cm-profile", "no spaces", "Profile must be 1-40 characters"),
        ):
            before = dash.js("(id) => document.getElementById(id).value", fid)
            dash.page.locator(f"#{fid}").fill(value)
            dash.page.locator("#cm-start").click()
            dash.wait("(id) => document.getElementById(id + '-err').textContent !== ''", fid)
            err = dash.js("(id) => document.getElementById(id + '-err').textContent", fid)
            assert err.startswith(msg), (fid, err)
            assert (
                dash.js("(id) => document.getElementById(id).getAttribute('aria-invalid')", fid)
                == "true"
            )
            assert dash.page.locator("#cm-msg").inner_text() == "not sent: fix the marked fields"
            dash.page.locator(f"#{fid}").fill(before)
        assert posts == []
        # the server's 422, verbatim: a built-in preset's name for the profile
        dash.page.locator("#cm-profile").fill("hardware")
        with dash.page.expect_response(lambda r: urlparse(r.url).path == "/api/commission") as got:
            dash.page.locator("#cm-start").click()
        resp = got.value
        assert resp.status == 422
        dash.wait("() => /^422: /.test(document.getElementById('cm-msg').textContent)")
        msg = dash.page.locator("#cm-msg").inner_text()
        detail = resp.json()["detail"]
        words = detail if isinstance(detail, str) else detail[0]["msg"]
        assert words in msg
        assert dash.page.locator("#cm-profile-err").inner_text() != ""
        dash.page.locator("#cm-profile").fill("rig")
        # 409 while a run is in progress, verbatim
        st, body = call("POST", server.base_url + "/api/start")
        assert st == 200, body
        with dash.page.expect_response(lambda r: urlparse(r.url).path == "/api/commission") as got:
            dash.page.locator("#cm-start").click()
        resp = got.value
        assert resp.status == 409
        want = f"409: {resp.json()['detail']}"
        dash.wait("(w) => document.getElementById('cm-msg').textContent === w", want)
        if not job.real:
            assert want == "409: a run is in progress — stop first"
        # the refusals are the only problems the page met
        assert [
            p for p in problems(dash) if not any(x in p for x in ("409", "422", "status of 4"))
        ] == []
    finally:
        ctx.close()
        stop_loop(server)


def test_commission_reopen_shows_the_current_job(
    browser: Any, server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(server)
    ctx, dash, job = open_dash(browser, server, runs["twin"])
    try:
        # none yet (404): nothing to act on (a real server has had the other tests' jobs)
        if call("GET", server.base_url + "/api/commission/current")[0] == 404:
            open_panel(dash)
            assert dash.page.locator("#cm-status").inner_text() == "no commissioning job yet"
            assert dash.js("() => document.getElementById('cm-apply').disabled") is True
            dash.page.locator("#cm-close").click()
        # a job run to its end by another client: reopening shows it, ready to apply
        a = job.start_external({"profile": "rig", **SHORT})
        job.finish(a)
        open_panel(dash)
        dash.wait(
            "(id) => __pam.commission.view?.id === id && __pam.commission.view.state === 'done'",
            a["id"],
        )
        dash.wait("() => !document.getElementById('cm-apply').disabled")
        traced = [x["name"] for x in job_view(dash)["stages"] if (x.get("trace") or {}).get("t")]
        assert sorted(dash.js("() => Array.from(__pam.commission.charts.keys())")) == sorted(traced)
        assert len(traced) == 6
        dash.page.locator("#cm-close").click()
        # then another job starts: reopening shows that one, running, no result and no Apply
        b = job.start_external({"profile": "rig", **SHORT})
        open_panel(dash)
        dash.wait("(id) => __pam.commission.view?.id === id", b["id"])
        assert job_view(dash)["state"] == "running"
        assert dash.js("() => document.getElementById('cm-apply').disabled") is True
        assert dash.js("() => document.getElementById('cm-result').hidden") is True
        # only this job's charts (none yet on the fake; the stages it has finished on the server)
        charts = dash.js("() => Array.from(__pam.commission.charts.keys())")
        traced = [x["name"] for x in job_view(dash)["stages"] if (x.get("trace") or {}).get("t")]
        assert sorted(charts) == sorted(traced)
        if not job.real:
            assert charts == []
        assert (
            dash.page.locator("#cm-status")
            .inner_text()
            .startswith(f"commissioning {b['id']}: running")
        )
        # it follows the new job to its end
        job.finish(b)
        dash.wait("() => __pam.commission.view.state === 'done'")
        assert problems(dash) == []
    finally:
        ctx.close()


def test_commission_panel_on_a_phone(
    browser: Any, server: LiveServer, runs: dict[str, dict[str, Any]]
) -> None:
    stop_loop(server)
    w, h = 390, 844
    ctx, dash, job = open_dash(browser, server, runs["twin"], w, h)
    try:
        dash.page.locator("#btn-commission").evaluate("e => e.click()")
        dash.wait("() => document.getElementById('dlg-commission')?.open === true")
        dash.page.locator("#cm-start").evaluate("e => e.click()")
        dash.wait("() => /^started/.test(document.getElementById('cm-msg').textContent)")
        for _ in range(4):
            job.advance()
        wait_stage(dash, "dead_time", ("pass",))
        box = dash.js(
            "() => { const d = document.getElementById('dlg-commission');"
            " const r = d.getBoundingClientRect();"
            " return {left: r.left, right: r.right, top: r.top, bottom: r.bottom,"
            " sw: d.scrollWidth,"
            " cw: d.clientWidth, sh: d.scrollHeight, ch: d.clientHeight,"
            " oy: getComputedStyle(d).overflowY}; }"
        )
        assert box["left"] >= 0 and box["right"] <= w, box
        assert box["bottom"] <= h, box
        assert box["sw"] <= box["cw"], "the panel scrolls sideways"
        assert box["oy"] == "auto" and box["sh"] > box["ch"], box
        # it scrolls vertically, and E-STOP stays in reach at every scroll position
        for where in ("0", "d.scrollHeight / 2", "d.scrollHeight"):
            dash.js(
                "() => { const d = document.getElementById('dlg-commission');"
                f" d.scrollTop = {where}; }}"
            )
            misses, _, _ = in_reach(dash, w, h)
            assert misses == [], (where, misses)
        assert dash.js("() => document.getElementById('dlg-commission').scrollTop") > 0
        # the charts fit the panel's width
        widths = dash.js(
            "() => Array.from(document.querySelectorAll('#dlg-commission .cm-chart .uplot'),"
            " u => u.getBoundingClientRect().right)"
        )
        assert widths and max(widths) <= w
        dash.js("() => { document.getElementById('dlg-commission').scrollTop = 0; }")
        dash.shot("commission-phone.png")
        assert problems(dash) == []
    finally:
        ctx.close()
