"""``pam-control runs list`` and ``runs export`` on a database written by the run store."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pam_control.cli import main
from pam_control.controllers import TABLE2_GAINS, SlidingModeController
from pam_control.loop import tick
from pam_control.plants.arx import ArxPlant
from pam_control.references import Reference
from pam_control.simulate import Trace
from server.runs.storage import RunStore


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, list[int], Trace]:
    db = tmp_path / "runs.db"
    plant = ArxPlant(seed=3, noise_std_deg=0.05)
    ctrl = SlidingModeController(TABLE2_GAINS["asmc"])
    ref = Reference("pure_sine", 20.0, 0.5)
    samples = [tick(k, plant, ctrl, ref) for k in range(600)]
    meta = {"plant": "arx", "controller": ctrl.config.to_dict(), "reference": ref.to_dict()}
    with RunStore(db) as store:
        a = store.begin_run(meta).result(5)
        store.on_samples(samples[:200])
        store.end_run("estop")
        b = store.begin_run(meta).result(5)
        store.on_samples(samples[200:])
        store.end_run("stopped")
    return db, [a, b], Trace.from_samples(samples[200:], 0.005)


def test_list_prints_newest_first(
    recorded: tuple[Path, list[int], Trace], capsys: pytest.CaptureFixture[str]
) -> None:
    db, (a, b), _ = recorded
    assert main(["runs", "list", "--db", str(db)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{db}: 2 runs"
    rows = [line.split() for line in out[2:]]
    assert [int(r[0]) for r in rows] == [b, a]
    assert rows[0][2:5] == ["2.00", "400", "stopped"]
    assert rows[1][2:5] == ["1.00", "200", "estop"]
    assert rows[0][6:9] == ["arx", "asmc", "paper"]


def test_export_writes_the_trace_csv(
    recorded: tuple[Path, list[int], Trace], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db, (_, b), expected = recorded
    out = tmp_path / "run.csv"
    assert main(["runs", "export", str(b), "--out", str(out), "--db", str(db)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote run {b}: 400 ticks to {out}"
    assert out.read_text() == expected.to_csv_string()
    back = Trace.from_csv(out)
    assert list(back.k) == list(range(200, 600))


def test_export_uses_pam_db(
    recorded: tuple[Path, list[int], Trace], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db, (a, _), _ = recorded
    monkeypatch.setenv("PAM_DB", str(db))
    out = tmp_path / "a.csv"
    assert main(["runs", "export", str(a), "--out", str(out)]) == 0
    assert len(out.read_text().splitlines()) == 201


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["runs", "export", "99", "--out", "x.csv"], "argument ID: run 99 not found"),
        (["runs", "list", "--db", "/nonexistent/r.db"], "argument --db: no run database"),
        (["runs", "export", "1", "--out", "x.csv", "--db", "/no/r.db"], "no run database"),
    ],
)
def test_errors_are_one_line_with_status_2(
    recorded: tuple[Path, list[int], Trace],
    argv: list[str],
    message: str,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("PAM_DB", str(recorded[0]))
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["runs", "export", "0", "--out", "x.csv"],
        ["runs", "export", "abc", "--out", "x.csv"],
        ["runs", "list", "--limit", "0"],
        ["runs", "export", "1"],
        ["runs"],
    ],
)
def test_bad_arguments_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_the_installed_command(recorded: tuple[Path, list[int], Trace]) -> None:
    db = recorded[0]
    cmd = [sys.executable, "-m", "pam_control.cli", "runs", "list", "--db", str(db)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "2 runs" in res.stdout
