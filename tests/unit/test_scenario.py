"""Declarative experiments: validation, events at exact ticks, offline runs through the tick."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pam_control.controllers import HardwareConfig, preset
from pam_control.experiments import make_plant
from pam_control.references import Reference
from pam_control.scenario import Blend, Experiment, ExperimentError, run_offline

BODY: dict[str, Any] = {
    "controller": {"preset": "hardware"},
    "reference": {"kind": "pure_sine", "amplitude_deg": 20.0, "freq_hz": 0.1},
    "duration_s": 10.0,
    "events": [
        {"t": 8.0, "controller": {"lam": 10.0}},
        {"t": 5.0, "load": {"mass_kg": 5.0}},
    ],
}


def test_events_land_at_their_exact_ticks_and_repeat() -> None:
    exp = Experiment.from_dict(BODY)
    assert [(e.k, e.kind) for e in exp.events] == [(1000, "load"), (1600, "controller")]
    runs = []
    for _ in range(3):
        tr, applied = run_offline(exp, make_plant("twin", seed=4))
        assert [(a["k"], a["kind"]) for a in applied] == [(1000, "load"), (1600, "controller")]
        assert tr.load_kg[999] == 0.0 and tr.load_kg[1000] == 5.0
        runs.append(tr)
    assert np.array_equal(runs[0].theta, runs[1].theta)
    assert np.array_equal(runs[1].u, runs[2].u)
    assert len(runs[0]) == 2000 and runs[0].k[0] == 0 and runs[0].t[0] == 0.0


def test_gain_change_applies_from_its_tick() -> None:
    exp = Experiment.from_dict(BODY)
    base = Experiment.from_dict({**BODY, "events": [BODY["events"][1]]})
    tr, _ = run_offline(exp, make_plant("twin", seed=4))
    tr0, _ = run_offline(base, make_plant("twin", seed=4))
    assert np.array_equal(tr.u[:1600], tr0.u[:1600])
    assert not np.array_equal(tr.u[1600:1610], tr0.u[1600:1610])


def test_the_run_starts_at_the_joint_and_ramps_in() -> None:
    body = {**BODY, "reference": {"kind": "constant", "amplitude_deg": 0.0, "offset_deg": 10.0}}
    tr, _ = run_offline(Experiment.from_dict(body), make_plant("twin", seed=0))
    assert tr.ref[0] == pytest.approx(0.0) and tr.ref[200] == pytest.approx(10.0)
    assert np.max(np.abs(np.diff(tr.ref))) < 10.0 * 1.875 / 200 + 1e-9  # quintic peak rate
    assert np.max(np.abs(np.diff(tr.u))) <= HardwareConfig().slew_v_per_s * 0.005 + 1e-12


def test_reference_change_is_blended_not_stepped() -> None:
    body = {
        **BODY,
        "events": [
            {"k": 1000, "reference": {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.3}}
        ],
    }
    tr, applied = run_offline(Experiment.from_dict(body), make_plant("twin", seed=0))
    assert applied[0]["k"] == 1000 and applied[0]["freq_hz"] == 0.3
    step = np.abs(np.diff(tr.ref))
    assert step[995:1100].max() < 3 * step[900:995].max() + 0.05  # no jump at the change
    new = Reference("pure_sine", 10.0, 0.3)
    assert tr.ref[1200] == pytest.approx(new.value(1200 * 0.005))  # blended in after 0.5 s
    b = Blend(Reference("constant", 0.0), Reference("constant", 0.0, offset_deg=4.0), 1.0, 2.0)
    assert (b.value(0.5), b.value(2.0), b.value(3.5)) == (0.0, 2.0, 4.0)


@pytest.mark.parametrize("seed", range(20))
def test_estop_hold_keeps_the_load_within_1_deg_on_any_seed(seed: int) -> None:
    """Issue acceptance: E-STOP under 5 kg at 15 deg with hold, theta within 1 deg for 5 s --
    on 20 noise seeds (holding the last tick's command instead of the 0.1 s mean failed 2)."""
    body = {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "constant", "amplitude_deg": 0.0, "offset_deg": 15.0},
        "duration_s": 9.0,
        "events": [{"t": 0.0, "load": {"mass_kg": 5.0}}, {"t": 4.0, "estop": True}],
    }
    tr, _ = run_offline(Experiment.from_dict(body), make_plant("twin", seed=seed))
    theta = tr.theta
    assert abs(theta[799] - 15.0) < 0.5
    assert np.max(np.abs(theta[800:] - theta[799])) < 1.0


def test_estop_event_holds_the_load() -> None:
    body = {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "constant", "amplitude_deg": 0.0, "offset_deg": 15.0},
        "duration_s": 10.0,
        "events": [{"t": 0.0, "load": {"mass_kg": 5.0}}, {"t": 4.0, "estop": True}],
    }
    tr, applied = run_offline(Experiment.from_dict(body), make_plant("twin", seed=2))
    assert [a["kind"] for a in applied] == ["load", "estop"]
    held = tr.u[800:]
    assert np.all(held == held[0])
    theta = tr.theta
    assert np.max(np.abs(theta[800:] - theta[799])) < 1.0  # within 1 deg for the next 6 s


@pytest.mark.parametrize(
    ("change", "field", "match"),
    [
        ({"duration_s": 0.0}, "duration_s", r"in \[0.005, 86400\]"),
        ({"controller": {"preset": "nope"}}, "controller.preset", "one of"),
        ({"controller": {"type": "asmc_hw", "lam": -1}}, "controller.lam", "in \\(0, 200\\]"),
        ({"controller": {"preset": "hardware", "lam": 3}}, "controller.lam", "beside preset"),
        ({"reference": {"kind": "sine"}}, "reference.kind", "one of"),
        ({"reference": {"kind": "step", "gain": 1}}, "reference.gain", "a reference field"),
        ({"events": [{"t": 11.0, "load": {"mass_kg": 1}}]}, "events[0].t", r"in \[0, 9.995\]"),
        ({"events": [{"k": 2000, "estop": True}]}, "events[0].k", r"\[0, 1999\]"),
        ({"events": [{"t": 1.0, "k": 2, "estop": True}]}, "events[0]", "exactly one of t"),
        ({"events": [{"t": 1.0, "load": {"mass_kg": 30}}]}, "events[0].load.mass_kg", "20"),
        ({"events": [{"t": 1.0, "launch": {}}]}, "events[0]", "exactly one of load"),
        (
            {"events": [{"t": 1.0, "controller": {"k_sw": 1}}]},
            "events[0].controller.k_sw",
            "a field of type 'asmc_hw'",
        ),
        ({"speed": 3}, "speed", "one of"),
    ],
)
def test_bad_experiments_name_the_entry(change: dict[str, Any], field: str, match: str) -> None:
    with pytest.raises(ExperimentError, match=match) as info:
        Experiment.from_dict({**BODY, **change})
    assert info.value.field == field


def test_toml_file_and_the_example(tmp_path: Path) -> None:
    example = Path(__file__).resolve().parents[2] / "examples" / "load-and-gain.toml"
    exp = Experiment.from_toml(example)
    assert exp.preset == "hardware" and exp.controller == preset("hardware").config
    assert [(e.k, e.kind) for e in exp.events] == [(1000, "load"), (1600, "controller")]
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = = 3\n")
    with pytest.raises(ExperimentError, match="valid TOML") as info:
        Experiment.from_toml(bad)
    assert info.value.field == "file"


def test_a_json_file_offline_and_an_unreachable_server(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import socket

    from pam_control.cli import main as cli_main

    path = tmp_path / "exp.json"
    path.write_text(json.dumps(BODY))
    assert Experiment.from_file(path).events == Experiment.from_dict(BODY).events
    assert cli_main(["experiment", str(path), "--plant", "arx"]) == 0
    out = capsys.readouterr().out
    assert "k=   1000  t=    5.000 s  load {'mass_kg': 5.0}" in out
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert cli_main(["experiment", str(path), "--server", f"http://127.0.0.1:{port}"]) == 1
    assert "cannot reach the server" in capsys.readouterr().err
    path.write_text("{not json")
    assert cli_main(["experiment", str(path), "--plant", "arx"]) == 1
    assert "readable JSON" in capsys.readouterr().err


def test_more_events_at_one_tick_than_a_boundary_applies_are_refused_naming_events() -> None:
    ok = {**BODY, "events": [{"k": 10, "controller": {"lam": 10.0}}] * 16}
    assert len(Experiment.from_dict(ok).events) == 16
    # The body: 1900 gain changes at run tick 10 (valid otherwise, under 64 KB).
    bad = {**BODY, "events": [{"k": 10, "controller": {"lam": 10}}] * 1900}
    with pytest.raises(ExperimentError, match=r"at most 16 at one tick") as err:
        Experiment.from_dict(bad)
    assert err.value.field == "events" and err.value.value == "1900 events at run tick 10"
    spread = {
        **BODY,
        "events": [{"k": 10 + i // 16, "load": {"mass_kg": 1.0}} for i in range(1900)],
    }
    assert len(Experiment.from_dict(spread).events) == 1900  # 16 a tick is fine
    seventeen = {**BODY, "events": [*BODY["events"], *[{"t": 2.0, "estop": True}] * 17]}
    with pytest.raises(ExperimentError, match=r"events must be at most 16 at one tick"):
        Experiment.from_dict(seventeen)


@pytest.mark.parametrize(
    "label",
    ["x" * 81, "two\nlines", "tab\there", "nul\x00", "del\x7f"],
)
def test_a_label_follows_the_one_line_80_character_rule_of_start(label: str) -> None:
    with pytest.raises(ExperimentError, match=r"one line of at most 80 characters") as err:
        Experiment.from_dict({**BODY, "label": label})
    assert err.value.field == "label"


def test_a_label_of_80_characters_on_one_line_is_kept() -> None:
    assert Experiment.from_dict({**BODY, "label": "é" * 80}).label == "é" * 80
    assert Experiment.from_dict({**BODY, "notes": "line 1\nline 2"}).source["notes"]


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"label": "a\ud800"}, "label"),
        ({"name": "\udfff"}, "name"),
        ({"notes": "n\ud800n"}, "notes"),
        ({"controller": {"preset": "x\ud800"}}, "controller.preset"),
        ({"reference": {"kind": "pure_sine\ud800"}}, "reference.kind"),
        (
            {"events": [{"t": 1.0, "controller": {"lam\ud800": 1.0}}]},
            "events[0].controller.lam\\ud800",
        ),
        ({"plant": "twin\ud800"}, "plant"),
    ],
)
def test_a_lone_surrogate_is_refused_naming_its_entry(change: dict[str, Any], field: str) -> None:
    with pytest.raises(ExperimentError, match=r"valid Unicode text") as err:
        Experiment.from_dict({**BODY, **change})
    assert err.value.field == field
    str(err.value).encode("utf-8")  # the message itself is text
