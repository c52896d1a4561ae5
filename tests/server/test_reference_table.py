"""A ``table`` reference: points (t, deg) linearly interpolated and held at the ends, from REST,
from an experiment file's CSV, offline and live, checked against numpy's interp."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pam_control.plants.registry import make_plant
from pam_control.references import TABLE_MAX_POINTS, Reference, ReferenceError, read_table_csv
from pam_control.scenario import Experiment, ExperimentError, run_offline
from pam_control.simulate import Trace

POINTS = [[0.0, 0.0], [0.5, 10.0], [1.2, 10.0], [2.0, -6.0], [2.5, 4.0]]


def test_a_table_interpolates_linearly_and_holds_its_ends() -> None:
    ref = Reference("table", offset_deg=2.0, table=POINTS)
    t = np.linspace(-1.0, 4.0, 2001)
    tt, yy = np.array(POINTS).T
    expected = 2.0 + np.interp(t, tt, yy)
    got = np.array([ref.value(float(x)) for x in t])
    assert np.allclose(got, expected, rtol=0, atol=1e-12)
    assert np.allclose(ref.values(t), expected, rtol=0, atol=1e-12)
    assert ref.peak_deg == pytest.approx(12.0) and ref.period_s == pytest.approx(2.5)
    assert Reference(**ref.to_dict()) == ref  # the contract's form round-trips
    assert "table" not in Reference("pure_sine").to_dict()


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ([], "table"),
        ([[0.0, 1.0], [0.0, 2.0]], "table[1][0]"),
        ([[0.0, 1.0], [1.0, math.nan]], "table[1][1]"),
        ([[-1.0, 1.0]], "table[0][0]"),
        ([[0.0, 1.0, 2.0]], "table[0]"),
    ],
)
def test_a_bad_table_is_refused_naming_the_point(table: Any, field: str) -> None:
    with pytest.raises(ReferenceError) as exc:
        Reference("table", table=table)
    assert exc.value.field == field
    with pytest.raises(ReferenceError, match="absent"):
        Reference("step", table=[[0.0, 1.0]])


def test_read_table_csv_takes_a_header_or_none(tmp_path: Path) -> None:
    a = tmp_path / "a.csv"
    a.write_text("# designed by hand\n0,0\n1.5,12.5\n\n3,0\n")
    assert read_table_csv(a) == ((0.0, 0.0), (1.5, 12.5), (3.0, 0.0))
    b = tmp_path / "b.csv"  # a trace CSV of ours: k,t,ref,theta,...
    b.write_text("k,t,ref,theta\n0,0.0,1.0,0.5\n1,0.005,1.5,0.7\n")
    assert read_table_csv(b) == ((0.0, 1.0), (0.005, 1.5))
    c = tmp_path / "c.csv"
    c.write_text("t,ref\n0,1\n0.5,x\n")
    with pytest.raises(ReferenceError, match="row 3"):
        read_table_csv(c)


def _write_experiment(tmp_path: Path, csv_name: str = "ref.csv") -> Path:
    (tmp_path / "ref.csv").write_text("t,ref\n" + "".join(f"{t},{r}\n" for t, r in POINTS))
    f = tmp_path / "exp.toml"
    f.write_text(
        f"""name = "table"
duration_s = 3.0
start_ramp_s = 0.0
plant = "arx"

[controller]
preset = "hardware"

[reference]
csv = "{csv_name}"
offset_deg = 1.0
"""
    )
    return f


def test_an_experiment_file_plays_a_csv_table_offline(tmp_path: Path) -> None:
    exp = Experiment.from_file(_write_experiment(tmp_path))
    assert exp.reference.kind == "table" and len(exp.reference.table) == len(POINTS)
    trace, _ = run_offline(exp, make_plant("arx", noise_std_deg=0.0))
    assert isinstance(trace, Trace)
    tt, yy = np.array(POINTS).T
    assert np.allclose(trace.ref, 1.0 + np.interp(trace.t, tt, yy), rtol=0, atol=1e-9)
    # the controller follows it: the tracking error is small against the table's 16 deg swing
    assert float(np.sqrt(np.mean(trace.e[100:] ** 2))) < 1.0
    with pytest.raises(ExperimentError) as exc:
        Experiment.from_file(_write_experiment(tmp_path, "missing.csv"))
    assert exc.value.field == "reference.csv"


def test_rest_takes_a_table_and_names_what_is_wrong(app_client: Any) -> None:
    c = app_client.client
    r = c.put("/api/reference", json={"kind": "table", "table": POINTS})
    assert r.status_code == 200, r.text
    assert r.json()["table"] == POINTS and c.get("/api/reference").json()["table"] == POINTS
    r = c.put("/api/reference", json={"kind": "table", "table": [[0, 0], [1, 80]]})
    assert r.status_code == 422 and "table" in r.text and "theta_limit_deg" in r.text
    r = c.put("/api/reference", json={"kind": "table", "table": [[0, 0], [0, 1]]})
    assert r.status_code == 422 and "table[1][0]" in r.text
    r = c.put("/api/reference", json={"kind": "table"})
    assert r.status_code == 422 and "table" in r.text
    big = [[0.1 * i, 1.0] for i in range(TABLE_MAX_POINTS + 1)]  # within 64 KB, over the cap
    r = c.put("/api/reference", json={"kind": "table", "table": big})
    assert r.status_code == 422 and "table" in r.text and str(TABLE_MAX_POINTS) in r.text
    with pytest.raises(ReferenceError, match=str(TABLE_MAX_POINTS)):
        Reference("table", table=big)
    body = {
        "controller": {"preset": "hardware"},
        "reference": {"csv": "/etc/passwd"},
        "duration_s": 1.0,
        "events": [],
    }
    r = c.post("/api/experiments", json=body)
    assert r.status_code == 422 and "reference.csv" in r.text, r.text
