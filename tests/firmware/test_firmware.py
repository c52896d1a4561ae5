"""The reference firmware (``firmware/``): the portable core's host tests and the AVR build.

``make host-test`` compiles the core with gcc (C11, ``-Wall -Wextra -Werror``, sanitizers) and
checks it against ``firmware/golden/packets.txt``, the file ``tests/test_serialframe.py`` checks
the Python codec against. ``make avr`` builds the ATmega2560 image with avr-gcc and prints
avr-size. Both build into a temporary directory: nothing is written into the tree.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"


def _make(target: str, build: Path, **env: str) -> subprocess.CompletedProcess[str]:
    args = ["make", "-C", str(FIRMWARE), "-s", target, f"BUILD={build}"]
    args += [f"{k}={v}" for k, v in env.items()]
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None, reason="no gcc")
def test_core_host_tests_pass_against_the_golden_file(tmp_path: Path) -> None:
    r = _make("host-test", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 failures" in r.stdout
    m = re.search(r"golden: (\d+) commands, (\d+) measurements", r.stdout)
    assert m and int(m.group(1)) >= 5 and int(m.group(2)) >= 5
    print("\n" + r.stdout)


@pytest.mark.skipif(shutil.which("avr-gcc") is None, reason="no avr-gcc (apt-get install gcc-avr)")
def test_the_atmega2560_image_builds_and_fits(tmp_path: Path) -> None:
    r = _make("avr", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (tmp_path / "pam_rig.elf").is_file() and (tmp_path / "pam_rig.hex").is_file()
    flash = re.search(r"Program:\s+(\d+) bytes", r.stdout)
    ram = re.search(r"Data:\s+(\d+) bytes", r.stdout)
    assert flash and ram, r.stdout
    assert int(flash.group(1)) < 256 * 1024 and int(ram.group(1)) < 8 * 1024
    print(f"\navr-size: flash {flash.group(1)} bytes, RAM {ram.group(1)} bytes (atmega2560)")


def test_golden_file_is_where_both_sides_read_it() -> None:
    text = (FIRMWARE / "golden" / "packets.txt").read_text()
    assert "test_serialframe.py" in text and "test_core.c" in text
