"""The command starts without the numerics: what ``pam-control --help`` imports; the lazy package.

A behaviour check, not a timing (``benchmarks/bench_startup.py`` prints the times): each command
runs in a fresh interpreter under ``python -X importtime``, and none of the heavy modules may be
among those it imported.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("numpy", "scipy", "pandas", "pyarrow", "dask", "fastapi")

MAIN = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"


def imported_modules(args: list[str], env: dict[str, str] | None = None) -> set[str]:
    """The modules ``pam-control ARGS`` imports (from ``-X importtime``), as full names."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", MAIN, *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.returncode in (0, 2), proc.stderr[-2000:]
    names = set()
    for line in proc.stderr.splitlines():
        if line.startswith("import time:") and "self [us]" not in line:
            names.add(line.rsplit("|", 1)[1].strip())
    assert "pam_control.cli" in names
    return names


def heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in HEAVY)


@pytest.mark.parametrize(
    "args", [["--help"], ["runs", "--help"], ["serve", "--help"], ["presets", "list", "--help"]]
)
def test_help_imports_no_numerics(args: list[str]) -> None:
    assert heavy(imported_modules(args)) == []


def test_runs_list_imports_no_numerics(tmp_path: Path) -> None:
    from pam_control.controllers import TABLE2_GAINS, SlidingModeController
    from pam_control.loop import tick
    from pam_control.plants.arx import ArxPlant
    from pam_control.references import Reference
    from server.runs.storage import RunStore

    db = tmp_path / "runs.db"
    plant, ctrl = ArxPlant(seed=1), SlidingModeController(TABLE2_GAINS["asmc"])
    ref = Reference("pure_sine", 20.0, 0.5)
    with RunStore(db) as store:  # one run, so that the list formats a row (and its key gains)
        store.begin_run({"plant": "arx", "controller": ctrl.config.to_dict()}).result(5)
        store.on_samples([tick(k, plant, ctrl, ref) for k in range(50)])
        store.end_run("stopped")
    mods = imported_modules(["runs", "list", "--db", str(db)])
    assert "pam_control.runs.data" in mods
    assert heavy(mods) == []


def test_a_subcommands_help_builds_its_options() -> None:
    # simulate --help lists the controller fields, so it imports the controllers (and numpy)
    proc = subprocess.run(
        [sys.executable, "-c", MAIN, "simulate", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0
    assert "--k-sw" in proc.stdout and "--slew-v-per-s" in proc.stdout


def test_the_package_is_lazy_and_simulate_stays_the_function(tmp_path: Path) -> None:
    code = (
        "import sys, types\n"
        "import pam_control\n"
        "assert 'numpy' not in sys.modules, 'import pam_control imported numpy'\n"
        "from pam_control.simulate import Trace\n"  # the submodule, imported first
        "import pam_control.simulate\n"
        "f = pam_control.simulate\n"
        "assert not isinstance(f, types.ModuleType), f\n"
        "assert f is sys.modules['pam_control.simulate'].simulate\n"
        "from pam_control import simulate, Trace as T, zoh\n"
        "assert simulate is f and T is Trace\n"
        "assert pam_control.loop.TRACE_COLUMNS[0] == 'k'\n"  # a submodule by attribute
        "try:\n"
        "    pam_control.no_such_name\n"
        "except AttributeError:\n"
        "    pass\n"
        "else:\n"
        "    raise AssertionError('no AttributeError')\n"
        "assert set(pam_control.__all__) <= set(dir(pam_control))\n"
        "for name in pam_control.__all__:\n"
        "    getattr(pam_control, name)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_the_light_names_are_the_registries() -> None:
    from pam_control import names
    from pam_control.controllers import PRESETS
    from pam_control.loop import SAFE_MODES
    from pam_control.plants.registry import PLANTS
    from pam_control.runs.export import FORMATS

    assert tuple(PRESETS) == names.PRESET_NAMES
    assert PLANTS == names.PLANTS
    assert SAFE_MODES == names.SAFE_MODES
    assert FORMATS == names.EXPORT_FORMATS


def test_help_does_not_import_importlib_metadata() -> None:
    # half of --help's imports were importlib.metadata's (email, zipfile, ...), for one lookup
    assert "importlib.metadata" not in imported_modules(["--help"])


def test_plugin_commands_are_the_entry_points_importlib_metadata_finds() -> None:
    from importlib.metadata import entry_points

    from pam_control.cli.command import plugin_entry_points

    expected = [(ep.name, ep.value) for ep in entry_points(group="pam_control.commands")]
    assert plugin_entry_points("pam_control.commands") == expected
    assert {name for name, _ in expected} >= {"serve", "rig", "runs", "presets"}
