"""Rig profiles: commissioning saves what it learned, ``serve --profile`` starts from it.

``pam-control commission --plant twin --yes`` (offline, the twin simulated) saves the profile
beside the run database and its controller as a user preset; a real ``serve --profile rig`` on
the same database starts with that controller, that design model and the sign setting. Bad
profiles are refused in one line naming the field or the profiles there.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer

from pam_control.cli import main
from server.rig.profiles import (
    FILE_FORMAT,
    ProfileError,
    load_profile,
    profiles_path,
    read_profiles,
    save_profile,
)


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("profile")
    db = tmp / "runs.db"
    out = tmp / "result.json"
    rc = main(["commission", "--plant", "twin", "--yes", "--db", str(db), "--json", str(out)])
    assert rc == 0
    return {"db": db, "result": json.loads(out.read_text())}


def test_a_ready_rig_leaves_a_profile_and_a_preset(commissioned: dict[str, Any]) -> None:
    db, result = commissioned["db"], commissioned["result"]
    prof = load_profile(profiles_path(db), "rig")
    assert prof.controller == result["controller"]  # the designed controller, unchanged
    assert prof.model["a"] == result["profile_data"]["model"]["a"]
    assert prof.dead_time_ms == result["dead_time_ms"]
    assert prof.invert_theta is False and prof.created_at
    presets = json.loads((db.parent / "runs.presets.json").read_text())["presets"]
    assert [p["name"] for p in presets] == ["rig"]
    assert presets[0]["body"] == result["controller"]


def test_serve_starts_from_the_profile(commissioned: dict[str, Any], tmp_path: Path) -> None:
    db, result = commissioned["db"], commissioned["result"]
    srv = LiveServer(args=["--profile", "rig"], env={"PAM_DB": str(db)}).start()
    try:
        with srv.client() as c:
            body = c.get("/api/controller").json()
            assert body.pop("preset") == "rig" and body.pop("k", None) is None
            assert body == result["controller"]
            model = c.get("/api/model").json()
            assert model["a"] == result["profile_data"]["model"]["a"]
            assert model["b"] == result["profile_data"]["model"]["b"]
            assert model["source"] == "profile rig"
            st = c.get("/api/status").json()
            assert st["preset"] == "rig"
    finally:
        srv.stop()


def test_a_missing_profile_is_one_line_naming_the_ones_there(
    commissioned: dict[str, Any], capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    for name in [k for k in os.environ if k.startswith("PAM_")]:
        monkeypatch.delenv(name)
    rc = main(["serve", "--db", str(commissioned["db"]), "--profile", "bench2"])
    err = capsys.readouterr().err
    assert rc == 2 and "no profile 'bench2'" in err and "'rig'" in err
    assert len(err.strip().splitlines()) == 1


def _valid() -> dict[str, Any]:
    return {
        "name": "bench",
        "invert_theta": True,
        "dead_time_ms": 35.0,
        "model": {"a": [-1.9567, 0.9576], "b": [0.0126, 0.0124], "Ts": 0.005},
        "controller": {"type": "asmc_hw", "lam": 12.0, "delay_ticks": 7},
        "window": {"center_deg": -3.0, "half_width_deg": 10.0},
    }


def test_save_replaces_by_name_and_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "runs.profiles.json"
    save_profile(path, _valid())
    save_profile(path, {**_valid(), "dead_time_ms": 40.0})
    save_profile(path, {**_valid(), "name": "other"})
    got = read_profiles(path)
    assert [p.name for p in got] == ["bench", "other"]
    assert got[0].dead_time_ms == 40.0 and got[0].invert_theta
    assert json.loads(path.read_text())["format"] == FILE_FORMAT
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write left nothing behind


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"name": "no spaces"}, "name"),
        ({"invert_theta": "yes"}, "invert_theta"),
        ({"dead_time_ms": -1}, "dead_time_ms"),
        ({"model": {"a": [1.0], "b": [], "Ts": 0.005}}, "model"),
        ({"model": {"a": [-1.9, 0.9], "b": [0.01, 0.01], "Ts": 0.01}}, "model.Ts"),
        ({"controller": {"type": "nope"}}, "controller"),
        ({"controller": {"type": "asmc_hw", "lam": -5}}, "controller"),
    ],
)
def test_a_profile_that_does_not_hold_together_names_the_field(
    tmp_path: Path, change: dict[str, Any], field: str
) -> None:
    with pytest.raises(ProfileError, match=field):
        save_profile(tmp_path / "p.json", {**_valid(), **change})
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize(
    "content", ["{not json", json.dumps({"format": "other"}), json.dumps([1, 2])]
)
def test_a_broken_profiles_file_is_a_clear_error(tmp_path: Path, content: str) -> None:
    path = tmp_path / "runs.profiles.json"
    path.write_text(content)
    with pytest.raises(ProfileError, match=str(path)):
        read_profiles(path)
