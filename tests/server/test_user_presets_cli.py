"""``--preset NAME`` of the offline commands resolves the server's user presets too.

A presets file is written by the server's own writer (``server.user_presets.UserPresets``), in
the format the server reads; each offline command is then run with a user preset's name and
compared with the same run given the settings another way (the built-in preset plus field
options, or the body read from the file with :func:`~pam_control.controllers.config_from_dict`
and run in process). The default file is the server's: beside ``$PAM_DB``. An unknown name
exits 2 listing every preset there is; a file that is not a presets file exits 1.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from pam_control.cli import main
from pam_control.controllers import PRESETS, HardwareConfig, config_from_dict
from pam_control.experiments import run_table3
from pam_control.simulate import Trace
from pam_control.userpresets import (
    PresetsFileError,
    UserPreset,
    default_presets_path,
    read_user_presets,
    resolve_preset,
)
from server.user_presets import UserPresets, presets_path

#: The user preset: the hardware preset with another lambda and slew limit.
CHANGES = {"lam": 7.0, "slew_v_per_s": 30.0}


@pytest.fixture
def db(tmp_path: Path) -> Path:
    """A run database path (never created) whose presets file holds ``soft-hw``."""
    path = tmp_path / "runs.db"
    store = UserPresets(presets_path(path))
    store.save("soft-hw", HardwareConfig().with_changes(**CHANGES), "softer hardware")
    return path


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    out = capsys.readouterr()
    return status, out.out, out.err


def test_one_reader_for_the_server_and_the_commands(db: Path) -> None:
    path = presets_path(db)
    assert path == db.with_name("runs.presets.json") and path.is_file()
    mine = read_user_presets(path)
    assert [p.name for p in mine] == ["soft-hw"]
    assert all(isinstance(p, UserPreset) for p in UserPresets(path).read_all())
    assert UserPresets(path).read_all() == mine
    stored = json.loads(path.read_text())["presets"][0]["body"]
    cfg, source = resolve_preset("soft-hw", path)
    assert source == "user" and cfg == config_from_dict(stored, whole=True)
    assert cfg.lam == 7.0 and cfg.slew_v_per_s == 30.0
    assert resolve_preset("hardware", path) == (PRESETS["hardware"].config, "built-in")
    assert default_presets_path({"PAM_DB": str(db)}) == path


def test_simulate_with_a_user_preset_equals_the_builtin_plus_options(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["simulate", "--plant", "arx", "--duration", "1.0", "--load-kg", "2"]
    user, ref = tmp_path / "user.csv", tmp_path / "ref.csv"
    pf = str(presets_path(db))
    status, out, _ = _run(
        capsys, *common, "--preset", "soft-hw", "--presets-file", pf, "--out", str(user)
    )
    assert status == 0 and "(soft-hw)" in out
    argv = [
        *common,
        "--preset",
        "hardware",
        "--lam",
        "7",
        "--slew-v-per-s",
        "30",
        "--out",
        str(ref),
    ]
    assert _run(capsys, *argv)[0] == 0
    a, b = Trace.from_csv(user), Trace.from_csv(ref)
    assert len(a) == 200
    for col in ("theta", "u", "e"):
        assert a[col].tolist() == b[col].tolist(), col
    # and differs from the built-in alone (the preset did something)
    plain = tmp_path / "plain.csv"
    assert _run(capsys, *common, "--preset", "hardware", "--out", str(plain))[0] == 0
    assert Trace.from_csv(plain).u.tolist() != a.u.tolist()


def test_the_default_file_is_the_servers_beside_pam_db(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PAM_DB", str(db))
    out = tmp_path / "x.csv"
    argv = [
        "simulate",
        "--plant",
        "arx",
        "--duration",
        "0.5",
        "--preset",
        "soft-hw",
        "--out",
        str(out),
    ]
    assert _run(capsys, *argv)[0] == 0
    monkeypatch.setenv("PAM_DB", str(tmp_path / "elsewhere" / "runs.db"))
    status, _, err = _run(capsys, *argv)
    assert status == 2 and "argument --preset: preset must be one of 'hardware'" in err


def test_an_unknown_name_lists_every_preset(db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pf = str(presets_path(db))
    argv = [
        "simulate",
        "--duration",
        "0.5",
        "--out",
        "x.csv",
        "--preset",
        "nope",
        "--presets-file",
        pf,
    ]
    status, _, err = _run(capsys, *argv)
    assert status == 2
    names = ", ".join(repr(n) for n in [*PRESETS, "soft-hw"])
    assert (
        f"argument --preset: preset must be one of {names} (built-in and the user presets of {pf})"
        in err
    )


def test_file_problems(db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = [
        "simulate",
        "--duration",
        "0.5",
        "--out",
        str(tmp_path / "x.csv"),
        "--preset",
        "soft-hw",
    ]
    status, _, err = _run(capsys, *base, "--presets-file", str(tmp_path / "none.json"))
    assert status == 2 and "argument --presets-file: no presets file at" in err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    status, _, err = _run(capsys, *base, "--presets-file", str(bad))
    assert status == 1 and "is not JSON" in err
    with pytest.raises(PresetsFileError):
        read_user_presets(bad)
    # a stored body that no longer validates is named, not run
    path = presets_path(db)
    data = json.loads(path.read_text())
    data["presets"][0]["body"]["lam"] = -1.0
    path.write_text(json.dumps(data))
    status, _, err = _run(capsys, *base, "--presets-file", str(path))
    assert status == 2 and "a user preset whose body validates (lam: must be" in err


@pytest.mark.slow
def test_table3_sweep_robustness_and_tune_take_a_user_preset(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pf = str(presets_path(db))
    cfg = config_from_dict(json.loads(Path(pf).read_text())["presets"][0]["body"], whole=True)
    out = tmp_path / "t3.json"
    argv = [
        "table3",
        "--duration",
        "0.4",
        "--preset",
        "soft-hw",
        "--presets-file",
        pf,
        "--json",
        str(out),
    ]
    assert _run(capsys, *argv)[0] == 0
    want = run_table3(plant="arx", duration_s=0.4, seed=0, controller=cfg, preset="soft-hw")
    got = json.loads(out.read_text())
    assert [r["rmse_deg"] for r in got] == pytest.approx([r["rmse_deg"] for r in want], rel=1e-12)
    assert {r["preset"] for r in got} == {"soft-hw"}

    out = tmp_path / "sweep.json"
    argv = ["sweep", "--duration", "0.4", "--preset", "soft-hw", "--presets-file", pf,
            "--k-s", "5:10:2", "--json", str(out)]  # fmt: skip
    assert _run(capsys, *argv)[0] == 0
    sweep = json.loads(out.read_text())
    assert sweep["base"] == cfg.to_dict() and sweep["grid"] == {"k_s": [5.0, 10.0]}
    assert sweep["preset"] == "soft-hw"

    out = tmp_path / "rob.json"
    argv = ["robustness", "--duration", "0.4", "--preset", "soft-hw", "--presets-file", pf]
    status, text, _ = _run(capsys, *argv)
    assert status == 0 and "controller asmc_hw (soft-hw)" in text

    out = tmp_path / "tune.json"
    argv = ["tune", "--preset", "soft-hw", "--presets-file", pf, "--budget", "1",
            "--variants", "0", "--cells", "pure:0.8", "--duration", "0.4", "--no-table3",
            "--json", str(out)]  # fmt: skip
    assert _run(capsys, *argv)[0] == 0
    res = json.loads(out.read_text())
    assert res["start_controller"] == cfg.to_dict()
    assert res["preset"] == "soft-hw" and res["kind"] == "asmc_hw"


def test_an_offline_experiment_names_a_user_preset(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pf = str(presets_path(db))
    exp = tmp_path / "exp.json"
    body: dict[str, Any] = {
        "controller": {"preset": "soft-hw"},
        "reference": {"kind": "pure_sine", "amplitude_deg": 10.0, "freq_hz": 0.5},
        "duration_s": 0.5,
    }
    exp.write_text(json.dumps(body))
    out = tmp_path / "exp-out.json"
    argv = ["experiment", str(exp), "--plant", "arx", "--presets-file", pf, "--json", str(out)]
    status, text, _ = _run(capsys, *argv)
    assert status == 0 and "controller soft-hw" in text
    got = json.loads(out.read_text())["experiment"]
    assert got["preset"] == "soft-hw"
    assert got["controller"] == resolve_preset("soft-hw", pf)[0].to_dict()
    # live, the server resolves the experiment's presets: the option is refused
    status, _, err = _run(capsys, "experiment", str(exp), "--presets-file", pf)
    assert status == 2 and "argument --presets-file: offline only (with --plant)" in err


@pytest.mark.parametrize(
    ("kind", "text"),
    [("fifo", "is a FIFO: only regular files are read"), ("deep", "nests deeper than 32 levels")],
)
def test_a_fifo_or_a_nesting_bomb_as_the_default_file_exits_1_naming_it(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    kind: str,
    text: str,
) -> None:
    from test_file_reads import DEEP, bounded

    db = tmp_path / "runs.db"
    pf = presets_path(db)
    if kind == "fifo":
        os.mkfifo(pf)  # an open() of it without O_NONBLOCK waits for a writer for ever
    else:
        pf.write_text(DEEP)
    monkeypatch.setenv("PAM_DB", str(db))
    argv = ["simulate", "--plant", "arx", "--duration", "0.5", "--preset", "soft-hw"]
    status, _, err = bounded(lambda: _run(capsys, *argv, "--out", str(tmp_path / "x.csv")), pf)
    assert status == 1 and str(pf) in err and text in err
