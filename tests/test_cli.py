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
    recs = json.loads(js.read_text())
    assert len(recs) == 12
    rm = [r["rmse_deg"] for r in recs if not r["diverged"]]
    assert rm == sorted(rm)
    assert {"k_sw", "alpha", "phi", "rmse_deg", "max_abs_e_deg", "diverged"} <= set(recs[0])
    assert recs[0]["type"] == "asmc" and recs[0]["batched"] is True


def test_trend_refuses_a_bad_duration_in_one_line() -> None:
    proc = run_cli("trend", "--duration", "0")
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert "--duration" in err and "\n" not in err and "Traceback" not in err
