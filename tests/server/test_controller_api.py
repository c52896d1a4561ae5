"""The controller API: every kind through REST, presets, generated schemas, paper-mode confirm.

In process with manual ticking (``timing="manual"``: ticks only on ``step(n)``), so every figure is
exact to the tick; the presets' round trip also runs on a real ``pam-control serve``. What is
checked:

- the default controller is the ``hardware`` preset; GET/PUT/PATCH of any kind; PATCH across
  kinds; every preset's body is accepted unchanged by PUT;
- the request models are generated from the registry's field records: the kinds endpoint and
  the OpenAPI schema carry every field with its bounds, and a bad value is a 422 naming the
  field and its bound;
- the paper's mode on a plant that is not simulated needs ``?confirm=paper`` (409 otherwise), and
  ``serve`` refuses to start with it on ``--plant udp`` without ``--confirm-paper``;
- every kind runs live exactly as :func:`pam_control.simulate.simulate` runs it offline;
- ``/api/status``, the WebSocket hello and ``/metrics`` carry the command health, equal to
  :mod:`pam_control.metrics` computed on the samples of ``/api/samples``.
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from pam_control.controllers import KINDS, PRESETS, make_controller, preset, spec
from pam_control.metrics import chattering_index, du_sign_flips_per_s, saturated_fraction
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.simulate import simulate

if TYPE_CHECKING:
    from conftest import AppClient, LiveServer

TS = 0.005
J = {"content-type": "application/json"}


def ok(r: Any) -> dict[str, Any]:
    assert r.status_code == 200, (r.status_code, r.text)
    body: dict[str, Any] = r.json()
    return body


def samples(ac: AppClient, last: int) -> dict[str, Any]:
    return ok(ac.client.get("/api/samples", params={"last": last}))


class RealArx(ArxPlant):
    """The ARX plant standing in for hardware: ``simulated`` is False."""

    simulated = False


# -- the default, GET/PUT/PATCH ----------------------------------------------------------------


def test_the_default_controller_is_the_hardware_preset(app_client: AppClient) -> None:
    c = app_client.client
    body = ok(c.get("/api/controller"))
    assert body == {**preset("hardware").body(), "k": None, "preset": "hardware"}
    st = ok(c.get("/api/status"))
    assert st["controller"] == preset("hardware").body() and st["preset"] == "hardware"
    assert st["controller_signals"] == dict(spec("asmc_hw").signals)
    assert ok(c.get("/api/controller/presets"))["default"] == "hardware"


def test_the_paper_law_settings_still_choose_the_initial_controller(
    app_client_factory: Any,
) -> None:
    # PAM_CONTROLLER / PAM_MODE / PAM_BOUNDARY_LAYER_DEG, given, select the paper's law as
    # before presets (Table II gains); no preset then.
    ac = app_client_factory(controller="smc", mode="paper")
    body = ok(ac.client.get("/api/controller"))
    assert body["type"] == "smc" and body["mode"] == "paper" and body["k_sw"] == 0.75
    assert body["boundary_layer"] is None and body["preset"] is None
    ac = app_client_factory(preset="baseline")
    assert ok(ac.client.get("/api/controller")) == {
        **preset("baseline").body(),
        "k": None,
        "preset": "baseline",
    }
    with pytest.raises(ValueError, match="preset and mode both given"):
        app_client_factory(preset="safe", mode="paper")


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_body_is_accepted_unchanged_and_by_name(
    app_client: AppClient, name: str
) -> None:
    c = app_client.client
    listed = {p["name"]: p for p in ok(c.get("/api/controller/presets"))["presets"]}
    assert set(listed) == set(PRESETS)
    body = listed[name]["body"]
    assert body == PRESETS[name].body() and listed[name]["description"]
    c.put("/api/controller", json={"preset": "baseline" if name != "baseline" else "safe"})
    got = ok(c.put("/api/controller", json=body))
    assert {k: v for k, v in got.items() if k not in ("k", "preset")} == body
    # a body equal to a preset's, PUT as a body, is not "set from the preset"
    assert got["preset"] is None
    got = ok(c.put("/api/controller", json={"preset": name}))
    assert got["preset"] == name and {k: got[k] for k in body} == body
    assert ok(c.get("/api/status"))["preset"] == name
    assert ok(c.get("/api/controller"))["preset"] == name


def test_every_preset_round_trips_on_the_live_server(live_server: LiveServer) -> None:
    with live_server.client() as c:
        presets = ok(c.get("/api/controller/presets"))
        assert presets["default"] == "hardware"
        assert [p["name"] for p in presets["presets"]] == list(PRESETS)
        for p in presets["presets"]:
            got = ok(c.put("/api/controller", json=p["body"]))
            assert {k: v for k, v in got.items() if k not in ("k", "preset")} == p["body"]
            assert isinstance(got["k"], int)
            again = ok(c.get("/api/controller"))
            assert {k: v for k, v in again.items() if k not in ("k", "preset")} == p["body"]
            named = ok(c.put("/api/controller", json={"preset": p["name"]}))
            assert named["preset"] == p["name"]
        ok(c.put("/api/controller", json={"preset": "hardware"}))


def test_a_patch_that_leaves_the_preset_clears_its_name(app_client: AppClient) -> None:
    c = app_client.client
    got = ok(c.patch("/api/controller", json={"lam": 10.0}))
    assert got["lam"] == 10.0 and got["preset"] is None and got["type"] == "asmc_hw"
    got = ok(c.patch("/api/controller", json={"lam": 12.0}))  # back to the preset's values
    assert got["preset"] is None  # "set from a preset" is PUT {"preset": ...} only
    ok(c.put("/api/controller", json={"preset": "hardware"}))
    got = ok(c.patch("/api/controller", json={"u_max": 2.0}))  # no change: still the preset
    assert got["preset"] == "hardware"


def test_patch_across_kinds(app_client: AppClient) -> None:
    ac = app_client
    c = ac.client
    events: list[dict[str, Any]] = []

    class Rec:
        def on_samples(self, batch: list[Any]) -> None:
            pass

        def on_event(self, ev: dict[str, Any]) -> None:
            events.append(ev)

    ac.service.add_listener(Rec())
    # another family: that kind's defaults plus the given fields
    got = ok(c.patch("/api/controller", json={"type": "pid2dof", "kp": 0.2}))
    assert got == {**spec("pid2dof").default_config().to_dict(), "kp": 0.2, "k": 0, "preset": None}
    # the kind in force: only its own fields
    got = ok(c.patch("/api/controller", json={"ki": 1.5, "slew_v_per_s": None}))
    assert got["kp"] == 0.2 and got["ki"] == 1.5 and got["slew_v_per_s"] is None
    r = c.patch("/api/controller", json={"k_sw": 0.6})
    assert r.status_code == 422
    msg = r.json()["message"]
    assert msg.startswith("k_sw: not a field of type 'pid2dof'")
    assert all(p.name in msg for p in spec("pid2dof").params)
    # to the paper's law: Table II's gains (asmc), then within the family the values stay
    got = ok(c.patch("/api/controller", json={"type": "asmc", "mode": "safe"}))
    assert got == {
        **spec("asmc").default_config().to_dict(),
        "mode": "safe",
        "k": 0,
        "preset": None,
    }
    got = ok(c.patch("/api/controller", json={"type": "smc", "k_sw": 0.8}))
    assert (got["type"], got["k_sw"], got["mode"], got["phi"]) == ("smc", 0.8, "safe", 0.04)
    assert isinstance(ac.service.controller, type(make_controller(spec("smc").default_config())))
    got = ok(c.patch("/api/controller", json={"p_max": 5.0}))
    assert ok(c.patch("/api/controller", json={"p_max": None}))["p_max"] is None
    ac.step(1)
    changes = [(e["controller"]["type"], sorted(e["changed"])) for e in events]
    # a change of kind names every field that differs, both kinds' ("delay_ticks", "u_max" and
    # "slew_v_per_s" are equal in both)
    hw, pid = preset("hardware").body(), {**spec("pid2dof").default_config().to_dict(), "kp": 0.2}
    differ = sorted(f for f in {*hw, *pid} if hw.get(f, "-") != pid.get(f, "-"))
    assert changes[0] == ("pid2dof", differ) and "lam" in differ and "kp" in differ
    assert "delay_ticks" not in differ
    assert changes[1] == ("pid2dof", ["ki", "slew_v_per_s"])
    assert ("smc", ["k_sw", "type"]) in changes


def test_switching_kind_while_running_is_bumpless(app_client_factory: Any) -> None:
    ac = app_client_factory(plant="twin")
    c = ac.client
    ok(c.put("/api/reference", json={"kind": "constant", "amplitude_deg": 10.0}))
    ok(c.post("/api/load", json={"mass_kg": 3.0}))
    ok(c.post("/api/start"))
    ac.step(600)
    u_before = samples(ac, 1)["u"][0]
    k = ok(c.put("/api/controller", json={"preset": "baseline"}))["k"]
    ac.step(40)
    d = samples(ac, 41)
    assert d["k"][1] == k
    du = np.abs(np.diff(d["u"]))
    slew = 20.0 * TS  # both laws' slew limit (V per tick)
    assert abs(u_before) > 0.3  # the load needs a command: a switch from rest would step
    assert float(du.max()) <= slew + 1e-12
    # back to the hardware law: the same
    k = ok(c.patch("/api/controller", json={"type": "asmc_hw"}))["k"]
    ac.step(40)
    d = samples(ac, 41)
    assert d["k"][1] == k and float(np.abs(np.diff(d["u"])).max()) <= slew + 1e-12


# -- generated schemas, bounds, 422s -------------------------------------------------------------


def test_the_kinds_endpoint_lists_every_field_with_its_bounds(app_client: AppClient) -> None:
    kinds = ok(app_client.client.get("/api/controller/kinds"))["kinds"]
    assert [k["type"] for k in kinds] == list(KINDS)
    for entry in kinds:
        s = spec(entry["type"])
        assert entry["fields"] == [p.describe() for p in s.params]
        assert entry["defaults"] == s.default_config().to_dict()
        assert entry["signals"] == dict(s.signals)
        for f, p in zip(entry["fields"], s.params, strict=True):
            assert f["bound"] == p.bound() and f["unit"] == p.unit
            if p.lo is not None:
                assert (f["min"], f["min_exclusive"]) == (p.lo, p.lo_open)
            if p.hi is not None:
                assert (f["max"], f["max_exclusive"]) == (p.hi, p.hi_open)


def test_openapi_documents_every_kind_from_the_registry(app_client: AppClient) -> None:
    doc = ok(app_client.client.get("/openapi.json"))
    schemas = doc["components"]["schemas"]
    put = doc["paths"]["/api/controller"]["put"]["requestBody"]["content"]["application/json"]
    refs = {r["$ref"].rsplit("/", 1)[1] for r in put["schema"]["oneOf"]}
    assert refs == {"ControllerAsmc", "ControllerSmc", "ControllerAsmcHw", "ControllerPid2dof"} | {
        "PresetIn"
    }
    patch = doc["paths"]["/api/controller"]["patch"]["requestBody"]["content"]
    assert len(patch["application/json"]["schema"]["anyOf"]) == len(KINDS)
    for name, kind in (
        ("ControllerAsmc", "asmc"),
        ("ControllerSmc", "smc"),
        ("ControllerAsmcHw", "asmc_hw"),
        ("ControllerPid2dof", "pid2dof"),
    ):
        sch = schemas[name]
        params = spec(kind).params
        assert sch["additionalProperties"] is False
        assert set(sch["properties"]) == {"type", *(p.name for p in params)}
        assert set(sch["required"]) == {"type", *(p.name for p in params if p.required)}
        for p in params:
            prop = sch["properties"][p.name]
            alts = prop.get("anyOf", [prop])
            num = next(a for a in alts if a.get("type") != "null")
            assert any(a.get("type") == "null" for a in alts) == p.nullable, p.name
            if p.type == "choice":
                assert set(num["enum"]) == set(p.choices)
                continue
            assert num["type"] == ("integer" if p.type == "int" else "number")
            if p.lo is not None:
                assert num["exclusiveMinimum" if p.lo_open else "minimum"] == p.lo
            if p.hi is not None:
                assert num["exclusiveMaximum" if p.hi_open else "maximum"] == p.hi
    # A preset is a built-in name or a user preset's (saved at run time): a bounded string whose
    # description lists the built-in ones.
    prop = schemas["PresetIn"]["properties"]["preset"]
    assert prop["type"] == "string" and prop["maxLength"] == 40
    assert all(name in prop["description"] for name in PRESETS)


BAD: list[tuple[str, Any, str, str]] = [
    # (method, body, the field the message names, the bound it states)
    ("PUT", {"type": "asmc", "k_sw": 0.5}, "alpha", "in (0, 1)"),
    ("PUT", {"type": "asmc_hw", "lam": 0.0}, "lam", "in (0, 200] rad/s"),
    ("PUT", {"type": "asmc_hw", "delay_ticks": 41}, "delay_ticks", "an integer in [0, 40] ticks"),
    ("PUT", {"type": "pid2dof", "delay_ticks": 4.5}, "delay_ticks", "an integer in [0, 40]"),
    ("PUT", {"type": "pid2dof", "tau_d": 0}, "tau_d", "in (0, 1] s"),
    ("PUT", {"type": "pid2dof", "kp": "0.1"}, "kp", "in [0, 10] V/deg"),
    ("PUT", {"type": "pid2dof", "k_sw": 0.5}, "k_sw", "its fields: kp, ki, kd"),
    ("PUT", {"type": "pid"}, "type", "'asmc', 'smc', 'asmc_hw', 'pid2dof'"),
    ("PUT", {"kp": 0.1}, "type", "'asmc', 'smc', 'asmc_hw', 'pid2dof'"),
    ("PUT", {"preset": "fast"}, "preset", "one of 'hardware', 'baseline'"),
    ("PUT", {"preset": "hardware", "kp": 1}, "kp", ""),
    ("PATCH", {"u_max": 3.0}, "u_max", "in (0, 2] V"),
    ("PATCH", {"slew_v_per_s": 0.0}, "slew_v_per_s", "in (0, 10000] V/s or null"),
    ("PATCH", {"lam": None}, "lam", "in (0, 200] rad/s"),
    ("PATCH", {"boundary_layer": 1e9}, "boundary_layer", "in (0, 1000] deg/s"),
    ("PATCH", {"type": "asmc", "boundary_layer": 100.0}, "boundary_layer", "in (0, 90] deg"),
    ("PATCH", {"type": "smc", "lam": 1.0}, "lam", "its fields: k_sw, alpha, phi"),
    ("PATCH", {"type": 3}, "type", "'asmc', 'smc', 'asmc_hw', 'pid2dof'"),
    ("PATCH", {"eta": math.inf}, "eta", "in [0, 1000] deg/s^2"),
    ("PATCH", {}, "body", "give at least one of"),
]


@pytest.mark.parametrize(
    ("method", "body", "field", "bound"), BAD, ids=[f"{m} {b!r}"[:60] for m, b, _, _ in BAD]
)
def test_a_bad_controller_body_is_a_422_naming_the_field_and_its_bound(
    app_client: AppClient, method: str, body: Any, field: str, bound: str
) -> None:
    c = app_client.client
    before = ok(c.get("/api/controller"))
    # json.dumps writes an infinity as the non-standard ``Infinity``, as a sloppy client would
    r = c.request(method, "/api/controller", content=json.dumps(body), headers=J)
    assert r.status_code == 422, r.text
    msg = r.json()["message"]
    assert msg.startswith(f"{field}: "), msg
    assert bound in msg, msg
    entry = next(d for d in r.json()["detail"] if d["field"] == field)
    if entry["type"] != "extra_forbidden" and field != "body":
        assert entry["allowed"]
    assert ok(c.get("/api/controller")) == before


def test_a_bad_confirm_flag_is_a_422(app_client: AppClient) -> None:
    r = app_client.client.put("/api/controller?confirm=yes", json={"preset": "safe"})
    assert r.status_code == 422 and r.json()["message"].startswith("confirm: ")


# -- the paper's mode on a real rig --------------------------------------------------------------


def test_paper_mode_on_a_real_plant_needs_the_confirm_flag(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=RealArx())
    c = ac.client
    st = ok(c.get("/api/status"))
    assert st["simulated"] is False and st["preset"] == "hardware"
    before = ok(c.get("/api/controller"))
    for method, body in (
        ("PUT", {"preset": "paper"}),
        ("PUT", {**preset("paper_smc").body()}),
        ("PATCH", {"type": "asmc", "mode": "paper"}),
        ("PATCH", {"type": "smc"}),  # Table II's SMC is the paper's mode
    ):
        r = c.request(method, "/api/controller", json=body)
        assert r.status_code == 409, (body, r.text)
        msg = r.json()["message"]
        assert "winds up" in msg and "saturat" in msg and "?confirm=paper" in msg
        assert "not simulated" in msg
        assert ok(c.get("/api/controller")) == before  # nothing changed
    # safe mode needs no confirmation; the paper's mode does, whenever the result is in it
    ok(c.patch("/api/controller", json={"type": "asmc", "mode": "safe"}))
    assert c.patch("/api/controller", json={"mode": "paper"}).status_code == 409
    got = ok(c.patch("/api/controller?confirm=paper", json={"mode": "paper"}))
    assert got["mode"] == "paper"
    assert c.patch("/api/controller", json={"k_sw": 0.6}).status_code == 409  # still paper
    ok(c.patch("/api/controller?confirm=paper", json={"k_sw": 0.6}))
    assert ok(c.put("/api/controller?confirm=paper", json={"preset": "paper"}))["preset"] == "paper"
    # a simulated plant needs no confirmation
    sim = app_client_factory()
    assert ok(sim.client.put("/api/controller", json={"preset": "paper"}))["mode"] == "paper"


def test_the_server_will_not_start_in_paper_mode_on_a_real_plant(
    app_client_factory: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.api.app import PaperStartError

    with pytest.raises(PaperStartError, match="--confirm-paper"):
        app_client_factory(plant=RealArx(), preset="paper")
    ac = app_client_factory(plant=RealArx(), preset="paper", confirm_paper=True)
    assert ok(ac.client.get("/api/controller"))["mode"] == "paper"

    from pam_control.cli import main

    # The UDP plant is made (a socket connected to 127.0.0.1:9, nothing sent) and closed again.
    argv = ["serve", "--plant", "udp", "--rig", "127.0.0.1:9", "--preset", "paper"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--confirm-paper" in err and "winds up" in err


# -- every kind live equals offline --------------------------------------------------------------


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_runs_live_exactly_as_offline(app_client_factory: Any, kind: str) -> None:
    """The live loop (guarded tick, REST, hub) gives exactly the samples of ``simulate``."""
    seed, n = 11, 600
    ac = app_client_factory(plant=ArxPlant(noise_std_deg=0.05, seed=seed), start_ramp_s=0.0)
    c = ac.client
    cfg = spec(kind).default_config()
    ok(c.put("/api/controller", json=cfg.to_dict()))
    ref_body = {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5}
    ok(c.put("/api/reference", json=ref_body))
    assert ok(c.post("/api/start"))["k"] == 0
    ac.step(n)
    live = samples(ac, n)
    offline = simulate(
        ArxPlant(noise_std_deg=0.05, seed=seed),
        make_controller(cfg),
        Reference("pure_sine", amplitude_deg=10.0, freq_hz=0.5),
        n * TS,
    )
    assert live["k"] == list(range(n))
    for col, values in offline.columns.items():
        want = [None if math.isnan(x) else x for x in values.tolist()]
        assert live[col] == want, (kind, col)
    assert float(np.std(offline.columns["u"])) > 0.05  # the law did something


# -- command health in status, hello and metrics ---------------------------------------------------


def _metric(text: str, name: str) -> float:
    line = next(ln for ln in text.splitlines() if ln.startswith(name + " "))
    return float(line.split()[1])


def test_status_hello_and_metrics_carry_the_command_health(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=ArxPlant(noise_std_deg=0.02, seed=5))
    c = ac.client
    ok(c.put("/api/controller", json={"preset": "paper"}))  # bang-bang: saturated, chattering
    k0 = ok(c.post("/api/start"))["k"]
    n = 1000
    ac.step(n)
    h = ok(c.get("/api/status"))["command_health"]
    d = samples(ac, n)
    assert d["k"][0] == k0
    u, u_raw = np.array(d["u"]), np.array(d["u_raw"])
    w = 400  # the window: 2 s
    assert h["window_s"] == pytest.approx(w * TS)
    assert h["saturated_fraction"] == pytest.approx(saturated_fraction(u_raw[-w:], 2.0))
    # mean |du| per tick over the window's w ticks: w differences, the first from the tick before
    assert h["mean_abs_du_v"] == pytest.approx(chattering_index(u[-w - 1 :]), rel=1e-9)

    # reversals in the window: the run's count minus that of the ticks before the window (the
    # valve's play carries over from before the window)
    def flips(x: np.ndarray) -> float:
        return du_sign_flips_per_s(x, TS) * (len(x) - 1) * TS

    in_window = round(flips(u) - flips(u[: n - w]))
    assert h["du_flips_per_s"] == pytest.approx(in_window / (w * TS), rel=1e-12)
    assert h["saturated_fraction"] > 0.25 and h["du_flips_per_s"] > 20.0 and h["level"] == "red"
    text = c.get("/metrics").text
    assert _metric(text, "pam_command_saturated_fraction") == pytest.approx(h["saturated_fraction"])
    assert _metric(text, "pam_command_mean_abs_du_v") == pytest.approx(h["mean_abs_du_v"])
    assert _metric(text, "pam_command_du_flips_per_s") == pytest.approx(h["du_flips_per_s"])
    assert _metric(text, "pam_command_health_level") == 2.0
    with c.websocket_connect("/ws") as ws:
        hello = ws.receive_json()
    st = hello["status"]
    assert st["command_health"] == h and st["preset"] == "paper"
    safety = ok(c.get("/api/safety"))
    assert safety.pop("k") is None and st["safety"] == safety
    assert st["controller_signals"] == dict(spec("asmc").signals)
    # the hardware preset on the same plant: ok
    ok(c.put("/api/controller", json={"preset": "hardware"}))
    ok(c.post("/api/stop"))
    ok(c.post("/api/start"))
    ac.step(n)
    h = ok(c.get("/api/status"))["command_health"]
    assert h["level"] == "ok" and h["saturated_fraction"] == 0.0
    assert _metric(c.get("/metrics").text, "pam_command_health_level") == 0.0
