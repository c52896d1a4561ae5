"""The step-wise sequence gives exactly what the sequence gave before it was split into steps.

The golden file (``tests/unit/data/commission_golden.json``) was written by
``tests/commission_support.py`` with the sequence as it was before (one function driving the
plant); each case is run again here and compared bit for bit: every figure (floats as their
hex form), every stage, and every stage trace's columns (sha256 of their bytes).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from commission_support import CASES, outputs

from pam_control.commissioning.drivers import Window
from pam_control.commissioning.sequence import CommissionSettings, commissioning_steps
from pam_control.commissioning.stages import StageReference, StageSpec
from pam_control.controllers import preset
from pam_control.model import PAPER_MODEL
from pam_control.references import Reference

GOLDEN = json.loads((Path(__file__).parent / "data" / "commission_golden.json").read_text())


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_sequence_is_bit_identical_to_the_one_before_the_steps(case: str) -> None:
    got = outputs(case)
    want = GOLDEN[case]
    assert got["result"] == want["result"]
    assert got["traces"] == want["traces"]


def test_the_steps_ask_for_stages_as_data_that_round_trip_exactly() -> None:
    steps = commissioning_steps(0.005, CommissionSettings())
    spec = next(steps)
    assert spec.name == "link" and spec.kind == "sequence" and spec.window is None
    assert spec.max_ticks == 400
    again = StageSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec
    closed = StageSpec(
        "verification",
        "closed_loop",
        StageReference(1.5, Reference("pure_sine", 5.0, 0.25), 0.25, 1.0),
        Window(1.5, 10.0, 0.1, 0.3, t_stop_s=0.3, slope_ticks=9),
        0.1,
        controller=preset("hardware").config,
        model=PAPER_MODEL,
        u_prev_v=0.1,
        n_ticks=1600,
        u_max_v=0.4,
    )
    assert StageSpec.from_dict(json.loads(json.dumps(closed.to_dict()))) == closed


def test_a_stage_spec_names_the_field_it_refuses() -> None:
    ok = StageSpec("x", "sequence", StageReference(), None, offsets_v=(0.0,)).to_dict()
    for change, field in (
        ({"offsets_v": []}, "offsets_v"),
        ({"offsets_v": [float("nan")]}, "offsets_v[0]"),
        ({"bias_v": 3.0}, "bias_v"),
        ({"kind": "other"}, "kind"),
        ({"kind": "closed_loop"}, "controller"),
        ({"window": {"half_width_deg": 0.0}}, "half_width_deg"),
        ({"reference": {"ramp_s": -1.0}}, "reference.ramp_s"),
        ({"bogus": 1}, "bogus"),
    ):
        with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
            StageSpec.from_dict({**ok, **change})
