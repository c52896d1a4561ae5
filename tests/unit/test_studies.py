"""``pam_control.studies`` is the studies' package; ``pam_control.experiments`` its older name."""

from __future__ import annotations

import pam_control.experiments as old
import pam_control.studies as studies
from pam_control.plants import registry


def test_the_alias_module_re_exports_every_name_of_the_package() -> None:
    for name in studies.__all__:
        assert getattr(old, name) is getattr(studies, name), name
    assert set(old.__all__) == {*studies.__all__, "PLANTS", "make_plant"}
    assert old.make_plant is registry.make_plant and old.PLANTS == registry.PLANTS


def test_each_name_lives_in_one_study_module() -> None:
    from pam_control.studies import ablation, report, robustness, sweeps, table3, trend

    homes = {}
    for mod in (ablation, report, robustness, sweeps, table3, trend):
        for name in mod.__all__:
            assert name not in homes, f"{name} in {homes.get(name)} and {mod.__name__}"
            homes[name] = mod.__name__
    assert set(homes) == set(studies.__all__)
    assert all(n.startswith("format_") for n in report.__all__)
