"""The server-side sign fix and the emulated rig's wiring faults (issue 21).

``serve --invert-theta`` (``PAM_INVERT_THETA``) negates the measured angle, so a lab whose
potentiometer is wired the other way fixes it without rewiring; ``pam-control rig --wiring``
emulates the rig wired wrong in one known way, ``--input-gain`` and ``--dead-time-ms`` a rig
unlike the model. Each is checked against the plain plant stepped beside it.
"""

from __future__ import annotations

import pytest

from pam_control.plants.registry import make_plant
from server.cli.rig import _rewire
from server.rig.plants import make_live_plant
from server.settings import Settings


def _drive(plant: object, us: list[float]) -> list[float]:
    out = []
    for u in us:
        out.append(plant.read())  # type: ignore[attr-defined]
        plant.write(u)  # type: ignore[attr-defined]
    return out


US = [0.0] * 20 + [0.3] * 200 + [-0.2] * 200


def test_invert_theta_negates_every_reading_and_nothing_else() -> None:
    plain = make_live_plant(Settings(plant="twin", seed=3))
    fixed = make_live_plant(Settings(plant="twin", seed=3, invert_theta=True))
    assert fixed.name.endswith("(-theta)")
    a, b = _drive(plain, US), _drive(fixed, US)
    assert b == [-x for x in a]  # the same physics, the same noise draws, the sign flipped
    assert max(a) > 2.0  # the pulses moved the joint


def test_invert_theta_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PAM_INVERT_THETA", "true")
    assert Settings().invert_theta


@pytest.mark.parametrize("wiring", ["inverted-theta", "inverted-valves"])
def test_an_emulated_rig_wired_the_other_way_moves_against_the_command(wiring: str) -> None:
    plain = make_plant("twin", seed=1)
    wrong = _rewire(make_plant("twin", seed=1), wiring, 1.0, 0.0)
    a, b = _drive(plain, US), _drive(wrong, US)
    rest = a[19]
    if wiring == "inverted-theta":
        assert b == [-x for x in a]
    else:  # the valves swapped: a positive command moves the joint the negative way
        assert max(a[20:220]) - rest > 2.0 and min(b[20:220]) - b[19] < -2.0


def test_a_stuck_sensor_reads_one_value_while_the_joint_moves() -> None:
    stuck = _rewire(make_plant("twin", seed=1), "stuck-sensor", 1.0, 0.0)
    readings = _drive(stuck, US)
    assert len(set(readings)) == 1
    assert abs(stuck.theta_true - readings[0]) > 1.0  # the joint did move


def test_input_gain_and_dead_time_of_the_emulated_rig() -> None:
    plain = make_plant("twin", seed=2, noise_std_deg=0.0)
    late = _rewire(make_plant("twin", seed=2, noise_std_deg=0.0), "normal", 1.0, 35.0)
    a, b = _drive(plain, US), _drive(late, US)
    # 35 ms = 7 ticks: the late rig's response is the plain one's, 7 ticks later
    assert b[27 : 27 + 150] == pytest.approx(a[20 : 20 + 150], abs=1e-9)
    weak = _rewire(make_plant("twin", seed=2, noise_std_deg=0.0), "normal", 0.65, 0.0)
    c = _drive(weak, US)
    assert abs(c[219] - c[19]) < abs(a[219] - a[19])


@pytest.mark.parametrize(
    ("bad", "flag"),
    [(["--input-gain", "0"], "--input-gain"), (["--dead-time-ms", "500"], "--dead-time")],
)
def test_rig_refuses_an_out_of_bounds_fault_naming_the_flag(
    bad: list[str], flag: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from pam_control.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["rig", *bad, "--duration", "0.01"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err
