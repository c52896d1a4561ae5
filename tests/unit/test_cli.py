"""The ``pam-control`` command: contract names, outputs, and the error path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pam_control.cli import main
from pam_control.simulate import Trace


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pam_control.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (
            ["simulate", "--freq", "9", "--out", "x.csv"],
            "argument --freq: 9 is not a number in [0.01, 5.0]",
        ),
        (["simulate", "--alpha", "1.5", "--out", "x.csv"], "argument --alpha"),
        (["simulate", "--load-kg", "-1", "--out", "x.csv"], "argument --load-kg"),
        (["simulate", "--k-sw", "nan", "--out", "x.csv"], "argument --k-sw"),
        (["simulate", "--controller", "pid", "--out", "x.csv"], "argument --controller"),
        (["simulate"], "the following arguments are required: --out"),
        (["table3", "--plant", "moon"], "argument --plant"),
        (["sweep", "--k-sw", "1:2", "--alpha", "0.1", "--duration", "1"], "argument --k-sw"),
        (
            ["sweep", "--k-sw", "0:1:3", "--alpha", "0.1", "--duration", "1"],
            "argument --k-sw: k_sw must be in (0, 90] deg",
        ),
        (["nonsense"], "invalid choice"),
        (
            ["simulate", "--lam", "3", "--out", "x.csv"],
            "argument --lam: lam must be a field of type 'asmc'",
        ),
        (
            ["simulate", "--preset", "hardware", "--lam", "300", "--out", "x.csv"],
            "argument --lam: lam must be in (0, 200] rad/s",
        ),
        (
            ["simulate", "--preset", "hardware", "--controller", "smc", "--out", "x.csv"],
            "argument --controller: preset 'hardware' is a 'asmc_hw' controller",
        ),
        (["table3", "--preset", "hardware", "--mode", "safe"], "argument --preset"),
        (["table3", "--preset", "nope"], "argument --preset: preset must be one of 'hardware'"),
        (["sweep", "--preset", "hardware", "--duration", "1"], "at least one field as a grid"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args: list[str], needle: str, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "pam_control.cli", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_simulate_writes_contract_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "trace.csv"
    status = main(
        [
            "simulate",
            "--plant",
            "arx",
            "--controller",
            "smc",
            "--reference",
            "mixed-sine",
            "--freq",
            "0.25",
            "--duration",
            "4",
            "--load-kg",
            "5",
            "--load-at",
            "2",
            "--out",
            str(out),
        ]
    )
    assert status == 0
    assert "wrote 800 ticks" in capsys.readouterr().out
    tr = Trace.from_csv(out)
    assert len(tr) == 800
    assert list(tr.k) == list(range(800))
    assert tr.load_kg[399] == 0.0 and tr.load_kg[400] == 5.0


@pytest.mark.slow
def test_table3_arx_prints_24_cells_and_json(tmp_path: Path) -> None:
    js = tmp_path / "t3.json"
    proc = run_cli(
        "table3", "--plant", "arx", "--mode", "safe", "--duration", "20", "--json", str(js)
    )
    assert proc.returncode == 0, proc.stderr
    recs = json.loads(js.read_text())
    assert len(recs) == 24
    keys = {"signal", "freq_hz", "load_kg", "controller", "rmse_deg", "max_abs_e_deg"}
    assert keys <= set(recs[0])
    assert all(isinstance(r["rmse_deg"], float) for r in recs)
    assert "vs 0.7" in proc.stdout  # the paper's number printed beside ours


def test_sweep_best_first(tmp_path: Path) -> None:
    js = tmp_path / "sw.json"
    proc = run_cli(
        "sweep",
        "--plant",
        "arx",
        "--controller",
        "asmc",
        "--reference",
        "pure-sine",
        "--freq",
        "0.5",
        "--k-sw",
        "0.1:0.9:3",
        "--alpha",
        "0.1:0.5:2",
        "--phi",
        "0.01:0.04:2",
        "--duration",
        "4",
        "--mode",
        "safe",
        "--json",
        str(js),
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(js.read_text())
    recs = out["runs"]
    assert len(recs) == 12
    rm = [r["rmse_deg"] for r in recs if not r["diverged"]]
    assert rm == sorted(rm)
    assert [r["cost"] for r in recs if not r["diverged"]] == rm  # the default cost is the RMSE
    assert {"k_sw", "alpha", "phi", "rmse_deg", "max_abs_e_deg", "diverged"} <= set(recs[0])
    assert recs[0]["type"] == "asmc" and recs[0]["batched"] is True


def test_trend_refuses_a_bad_duration_in_one_line() -> None:
    proc = run_cli("trend", "--duration", "0")
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert "--duration" in err and "\n" not in err and "Traceback" not in err


@pytest.mark.slow
def test_table3_preset_runs_the_12_cells_beside_the_papers_asmc(tmp_path: Path) -> None:
    js = tmp_path / "t3.json"
    proc = run_cli(
        "table3", "--plant", "arx", "--preset", "hardware", "--duration", "6", "--json", str(js)
    )
    assert proc.returncode == 0, proc.stderr
    assert "controller=hardware (asmc_hw)" in proc.stdout and "worst: ratio" in proc.stdout
    recs = json.loads(js.read_text())
    assert len(recs) == 12
    from pam_control.experiments import PAPER_TABLE3

    for r in recs:
        assert r["controller"] == "asmc_hw" and r["preset"] == "hardware"
        assert (
            r["paper_rmse_deg"] == PAPER_TABLE3[(r["signal"], r["freq_hz"], r["load_kg"], "asmc")]
        )
        assert r["settings"]["type"] == "asmc_hw"
        assert r["saturated_fraction"] <= 0.01 and r["chattering_v"] <= 0.05


@pytest.mark.slow
def test_simulate_preset_and_sweep_over_a_new_kinds_field(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    proc = run_cli("simulate", "--preset", "baseline", "--duration", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "pid2dof (baseline)" in proc.stdout and "reversals/s" in proc.stdout
    js = tmp_path / "s.json"
    proc = run_cli(
        "sweep", "--preset", "hardware", "--lam", "8:12:2", "--duration", "3", "--json", str(js)
    )
    assert proc.returncode == 0, proc.stderr
    assert "not batched" in proc.stdout
    recs = json.loads(js.read_text())["runs"]
    assert sorted(r["lam"] for r in recs) == [8.0, 12.0]
    assert all(r["type"] == "asmc_hw" and r["batched"] is False for r in recs)
