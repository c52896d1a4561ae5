"""Browser test of the analysis panel (issue 15) on a live twin server.

The page's phase-portrait and Lyapunov arrays (``window.__pam.analysis.last``, computed in
web/js/analysis/compute.js from the ring) are recomputed here in Python from the server's own
samples (``/api/samples``) for the same ticks, and must agree to 1e-9: ė = (e_k - e_{k-1}) / Ts,
Δs_k = s_{k+1} - s_k, the paper's V_k = s_k²/2 + p̃_k²/(2φ) (eq. 18, p̃ = p - p̂) and
ΔV_k = V_{k+1} - V_k, the share of ticks outside the boundary layer with ΔV < 0, and the ±Φ lines
at the controller's boundary layer. Screenshots go to artifacts/.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, call, dash, get, put_preset, server

from pam_control.stepmetrics import step_metrics

__all__ = ["browser", "dash", "server"]  # the fixtures, imported for pytest

TOL = 1e-9


# NaN is not JSON: the page hands null for it.
SNAPSHOT_JS = """() => {
  const a = __pam.analysis.last;
  const c = (x) => Array.from(x, (v) => (Number.isFinite(v) ? v : null));
  return {k: a.k, e: c(a.e), s: c(a.s), edot: c(a.edot), ds: c(a.ds), V: c(a.V), dV: c(a.dV),
          layer: a.layer, gamma: Number.isFinite(a.gamma) ? a.gamma : null, withP: a.withP,
          outside: a.outside, decreasing: a.decreasing, ts: a.ts, window_s: a.window_s,
          vlines: __pam.analysis.vlines,
          shown: document.getElementById("analysis-frac").textContent};
}"""


def expected_layer(ctl: dict[str, Any]) -> float:
    """The s band the page draws (main.js bandInfo): Φ outside paper mode, else ±K_sw."""
    bl = ctl.get("boundary_layer")
    if ctl.get("mode") != "paper" and isinstance(bl, (int, float)) and bl > 0:
        return float(bl)
    return float(ctl["k_sw"])


def close(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return abs(a - b) <= TOL


# The default preset (its own s and boundary layer; V = s²/2) and the paper's ASMC in safe mode
# (V with the estimate-error term of eq. 18: the twin streams the true disturbance).
@pytest.mark.parametrize(("preset", "with_p"), [("hardware", False), ("safe", True)])
def test_analysis_panel_matches_an_independent_computation(
    dash: Page, server: LiveServer, preset: str, with_p: bool
) -> None:
    base = server.base_url
    put_preset(server, preset)
    ctl = {k: v for k, v in get(base + "/api/controller").items() if k not in ("k", "preset")}
    ts = float(get(base + "/api/status")["model"]["Ts"])
    dash.page.click("#btn-analysis")
    # A full default window (5 s) of samples, drawn under this controller.
    n_full = round(5.0 / ts)
    dash.wait(
        "([n, layer, p]) => { const a = __pam.analysis.last;"
        " return a && a.k.length >= n && a.layer === layer && a.withP === p; }",
        [n_full, expected_layer(ctl), with_p],
    )
    a = dash.js(SNAPSHOT_JS)
    assert a["window_s"] == 5
    assert a["ts"] == ts
    k = a["k"]
    n = len(k)
    assert n >= n_full

    # The server's samples for the same ticks.
    body = get(base + f"/api/samples?last={n + 2000}")
    at = {kk: i for i, kk in enumerate(body["k"])}
    assert all(kk in at for kk in k)
    col = {c: [body[c][at[kk]] for kk in k] for c in ("e", "s", "p_hat", "p_true")}
    assert a["e"] == col["e"] and a["s"] == col["s"]  # the page holds exactly the server's samples

    consecutive = [k[j + 1] == k[j] + 1 for j in range(n - 1)]
    e, s = col["e"], col["s"]
    edot: list[float | None] = [None]
    edot += [(e[j] - e[j - 1]) / ts if consecutive[j - 1] else None for j in range(1, n)]
    ds: list[float | None] = [s[j + 1] - s[j] if consecutive[j] else None for j in range(n - 1)]
    ds.append(None)

    # eq. (18) with p̃ = p - p̂ (15), φ the ASMC's adaptation rate; the twin streams p_true.
    phi = float(ctl["phi"]) if ctl.get("type") == "asmc" else math.nan
    finite = all(isinstance(x, float) and math.isfinite(x) for x in col["p_true"] + col["p_hat"])
    assert a["withP"] == with_p == (phi > 0 and finite)
    V = [
        0.5 * s[j] ** 2 + ((col["p_true"][j] - col["p_hat"][j]) ** 2 / (2 * phi) if with_p else 0.0)
        for j in range(n)
    ]
    dV: list[float | None] = [V[j + 1] - V[j] if consecutive[j] else None for j in range(n - 1)]
    dV.append(None)
    for name, want in (("edot", edot), ("ds", ds), ("V", V), ("dV", dV)):
        bad = [j for j in range(n) if not close(a[name][j], want[j])]
        assert not bad, (name, bad[:5], [a[name][j] for j in bad[:5]], [want[j] for j in bad[:5]])

    layer = expected_layer(ctl)
    assert a["layer"] == layer
    assert a["vlines"] == [-layer, layer]
    out = [j for j in range(n) if abs(s[j]) > layer and dV[j] is not None]
    dec = [j for j in out if (dV[j] or 0.0) < 0]
    assert (a["outside"], a["decreasing"]) == (len(out), len(dec))
    shown = a["shown"]  # read with the arrays: the panel redraws at 10 Hz
    if out:
        assert f"{100 * len(dec) / len(out):.1f} %" in shown
    assert f"of {len(out)} ticks with |s| > {layer:g}" in shown

    if preset != "safe":
        assert dash.problems == []
        return
    ARTIFACTS.mkdir(exist_ok=True)
    dash.page.locator("#analysis").screenshot(path=str(ARTIFACTS / "dashboard-phase-portrait.png"))
    box_v = dash.page.locator("#cv-lyap-v").bounding_box()
    box_dv = dash.page.locator("#cv-lyap-dv").bounding_box()
    assert box_v and box_dv and box_v["width"] > 200 and box_v["height"] > 150
    clip = {
        "x": box_v["x"],
        "y": box_v["y"],
        "width": box_dv["x"] + box_dv["width"] - box_v["x"],
        "height": box_v["height"],
    }
    dash.page.screenshot(path=str(ARTIFACTS / "dashboard-lyapunov.png"), clip=clip)
    assert dash.problems == []


def test_window_choice_and_close(dash: Page) -> None:
    dash.page.click("#btn-analysis")
    dash.wait("() => __pam.analysis.last !== null")
    dash.page.select_option("#sel-analysis-window", "2")
    dash.wait("() => __pam.analysis.last.window_s === 2")
    a = dash.js("() => ({t: __pam.analysis.last.t, ts: __pam.analysis.last.ts})")
    assert a["t"][-1] - a["t"][0] <= 2.0 + 1e-9
    dash.page.click("#analysis button:has-text('Close')")
    assert dash.page.is_hidden("#analysis")
    assert dash.problems == []


def test_step_metrics_match_pam_control(dash: Page, server: LiveServer) -> None:
    base = server.base_url
    put_preset(server, "safe")
    st, body = call(
        "PUT",
        base + "/api/reference",
        {"kind": "step", "amplitude_deg": 20.0, "offset_deg": 0.0, "step_time_s": 2.0},
    )
    assert st == 200, body
    ts = float(get(base + "/api/status")["model"]["Ts"])
    dash.page.click("#btn-analysis")
    # 4 s of response after the step.
    dash.wait(
        "(n) => { const s = __pam.analysis.step;"
        " return s && s.rFinal === 20 && s.kTo - s.kFrom >= n; }",
        round(4.0 / ts),
    )
    a = dash.js(
        """() => { const s = __pam.analysis.step;
        const c = (v) => (Number.isFinite(v) ? v : String(v));
        const m = Object.fromEntries(Object.entries(s.metrics).map(([k, v]) => [k, c(v)]));
        return {...s, metrics: m, shown: document.getElementById("analysis-step").textContent}; }"""
    )
    samples = get(base + "/api/samples?last=12000")
    at = {kk: i for i, kk in enumerate(samples["k"])}
    i_from, i_to = at[a["kFrom"]], at[a["kTo"]]
    assert samples["k"][i_from : i_to + 1] == list(range(a["kFrom"], a["kTo"] + 1))
    # The page found the step the loop saw: r jumps at kFrom and holds to kTo.
    ref = samples["ref"]
    assert ref[i_from - 1] == a["rInitial"] != a["rFinal"] == ref[i_from]
    assert set(ref[i_from : i_to + 1]) == {a["rFinal"]}
    assert samples["t"][i_from] == a["tStep"]
    want = step_metrics(
        samples["t"][i_from : i_to + 1],
        samples["theta"][i_from : i_to + 1],
        r_final=a["rFinal"],
        r_initial=a["rInitial"],
        t_step=a["tStep"],
    )
    for name, w in dataclasses.asdict(want).items():
        got = a["metrics"][name]
        if isinstance(got, str):  # NaN, Infinity
            assert str(w).lower().replace("inf", "infinity") == got.lower(), (name, got, w)
        else:
            assert abs(got - w) <= TOL, (name, got, w)
    assert f"overshoot {want.overshoot_pct:.1f} %" in a["shown"]
    dash.page.locator("#analysis").screenshot(path=str(ARTIFACTS / "dashboard-step-metrics.png"))
    assert dash.problems == []
