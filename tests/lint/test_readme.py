"""The README's quoted figures are what the tools print now (issue 14).

Checked here (each test names its README passage):

- the six Table III blocks (``table3`` on arx and twin, ``--mode paper``, ``--mode safe``,
  ``--mode safe --boundary-layer 1``): the command's printout appears verbatim in the README;
- the ``identify --plant twin`` block: verbatim;
- the presets table (``table3 --preset hardware|baseline|safe`` on twin and twin-itv): every
  figure to its printed digits;
- the prose ranges around them (saturation with and without a boundary layer, the error split,
  paper mode's wind-up, the ARX load offset, ASMC beating SMC): the sentence is in the README and
  the measured range rounds to it.

Not checked (stated in the report and here): the ``trend`` excerpt (23 s a run), the benchmark
figures (timings of one machine), the server's timing tables. The commands run in process
through :func:`pam_control.cli.main` with the README's own arguments.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from pam_control.cli import main
from pam_control.controllers import preset
from pam_control.experiments import run_table3

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()
# The README wraps prose at 100 columns; compare sentences with the line breaks as spaces.
PROSE = " ".join(README.split())


def printed(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out.strip()


@pytest.mark.parametrize("plant", ["arx", "twin"])
@pytest.mark.parametrize(
    "mode", [["--mode", "paper"], ["--mode", "safe"], ["--mode", "safe", "--boundary-layer", "1"]]
)
def test_table3_blocks_are_verbatim(
    plant: str, mode: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = printed(["table3", "--plant", plant, *mode], capsys)
    assert out.startswith(f"Table III, plant={plant}")
    assert out in README


def test_identify_block_is_verbatim(capsys: pytest.CaptureFixture[str]) -> None:
    out = printed(["identify", "--plant", "twin"], capsys)
    assert out in README


#: The README's presets table: (label, plant, worst ratio, saturated %, mean |du| V).
PRESET_ROWS = [
    ("hardware, twin", "hardware", "twin", "0.126", "0.00 %", "0.016 V"),
    ("hardware, twin-itv", "hardware", "twin-itv", "0.152", "0.00 %", "0.017 V"),
    ("baseline, twin", "baseline", "twin", "0.198", "0.00 %", "0.017 V"),
    ("baseline, twin-itv", "baseline", "twin-itv", "0.489", "0.05 %", "0.018 V"),
    ("safe (old default), twin", "safe", "twin", "0.475", "95.4 %", "1.00 V"),
    ("safe, twin-itv", "safe", "twin-itv", "7.85", "94.2 %", "0.69 V"),
]


@pytest.mark.parametrize(("label", "name", "plant", "ratio", "sat", "du"), PRESET_ROWS)
def test_presets_table_figures(
    label: str, name: str, plant: str, ratio: str, sat: str, du: str
) -> None:
    row = next(line for line in README.splitlines() if line.startswith(label + " "))
    assert row.split()[-5:] == [ratio, *sat.split(), *du.split()]
    recs = run_table3(plant=plant, controller=preset(name).config, preset=name)
    worst = max(r["rmse_deg"] / r["paper_rmse_deg"] for r in recs)
    s = 100 * max(r["saturated_fraction"] for r in recs)
    d = max(r["chattering_v"] for r in recs)
    digits = len(ratio.split(".")[1]) if "." in ratio else 0
    assert f"{worst:.{digits}f}" == ratio
    sd = len(sat.split()[0].split(".")[1])
    assert f"{s:.{sd}f}" == sat.split()[0]
    dd = len(du.split()[0].split(".")[1])
    assert f"{d:.{dd}f}" == du.split()[0]


def _range(vals: list[float], scale: float = 1.0, digits: int = 0) -> tuple[float, float]:
    return round(min(vals) * scale, digits), round(max(vals) * scale, digits)


def test_prose_figures_on_the_twin() -> None:
    safe = run_table3(plant="twin", mode="safe")
    bl = run_table3(plant="twin", mode="safe", boundary_layer=1.0)
    paper = run_table3(plant="twin", mode="paper")
    # "A boundary layer (`--boundary-layer 1`) lowers the error (0.16–0.29° on the twin) but not
    # the saturation (86–92 % of ticks)"
    assert "lowers the error (0.16–0.29° on the twin) but not the saturation (86–92 %" in PROSE
    assert _range([r["rmse_deg"] for r in bl], digits=2) == (0.16, 0.29)
    assert _range([r["saturated_fraction"] for r in bl], 100.0) == (86.0, 92.0)
    # "With Table II's gains the command is saturated on 99–100 % of ticks"
    assert "the command is saturated on 99–100 % of ticks" in PROSE
    assert _range([r["saturated_fraction"] for r in safe], 100.0) == (99.0, 100.0)
    # --split: the tracking part "0.5–0.7° at every frequency", the rest "1.2–1.4°"
    assert "(0.5–0.7° at every frequency" in PROSE and "the chattering band, 1.2–1.4°" in PROSE
    assert _range([r["tracking_rms_deg"] for r in safe], digits=1) == (0.5, 0.7)
    assert _range([r["residual_rms_deg"] for r in safe], digits=1) == (1.2, 1.4)
    # "in safe mode ASMC beats SMC in every cell, and the 5 kg load raises the error in every cell"
    assert "in safe mode ASMC beats SMC in every cell, and the 5 kg load raises the error" in PROSE
    by = {(r["signal"], r["freq_hz"], r["load_kg"], r["controller"]): r["rmse_deg"] for r in safe}
    for sig, f, kg, c in by:
        if c == "asmc":
            assert by[(sig, f, kg, "asmc")] < by[(sig, f, kg, "smc")]
        if kg == 0.0:
            assert by[(sig, f, 5.0, c)] > by[(sig, f, 0.0, c)]
    # "Paper-mode ASMC winds up and drives the joint to its end stops (33–40° RMSE)"
    assert "to its end stops (33–40° RMSE)" in PROSE
    asmc = [r["rmse_deg"] for r in paper if r["controller"] == "asmc"]
    assert _range(asmc) == (33.0, 40.0)


def test_prose_figures_on_the_arx_plant() -> None:
    paper = run_table3(plant="arx", mode="paper")
    safe = run_table3(plant="arx", mode="safe")
    bl = run_table3(plant="arx", mode="safe", boundary_layer=1.0)
    # "paper-mode ASMC diverges to 30–50° RMSE on the plant with 0.05° potentiometer noise"
    assert "paper-mode ASMC diverges to 30–50° RMSE on the plant with 0.05°" in PROSE
    asmc = [r["rmse_deg"] for r in paper if r["controller"] == "asmc"]
    assert 30.0 <= min(asmc) and max(asmc) <= 50.0
    assert {r["plant_noise_deg"] for r in paper} == {0.05}
    # "the bang-bang chatter of the saturated switching term, 0.8–0.95° RMSE at every frequency"
    assert "switching term, 0.8–0.95° RMSE at every frequency" in PROSE
    chatter = [r["rmse_deg"] for r in safe] + [
        r["rmse_deg"] for r in paper if r["controller"] == "smc"
    ]
    assert _range(chatter, digits=2) == (0.78, 0.95)  # "0.8" is 0.78 rounded to one digit
    # "under SMC the 5 kg load leaves a steady mean offset of about +0.3° (safe mode, no boundary
    # layer) to +0.07–0.08° (boundary layer 1°)"
    assert "offset of about +0.3° (safe mode, no boundary layer) to +0.07–0.08°" in PROSE
    off = [r["offset_deg"] for r in safe if r["controller"] == "smc" and r["load_kg"] == 5.0]
    assert _range(off, digits=1) == (0.3, 0.3)
    off = [r["offset_deg"] for r in bl if r["controller"] == "smc" and r["load_kg"] == 5.0]
    assert _range(off, digits=2) == (0.07, 0.08)
