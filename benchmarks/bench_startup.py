"""How long does ``pam-control`` take to start? Wall time of a few commands beside ``python``.

Usage: ``uv run python benchmarks/bench_startup.py [--runs 10]``

Each command runs ``--runs`` times in a fresh interpreter of this environment, the commands
interleaved so that load on the machine hits them alike; printed: the median and the fastest
wall time of each, and the same minus the bare interpreter's (``python -c pass``) median, in the
same run. Then each under ``python -X importtime``: the summed self time of every module it
imports (the median of ``--runs``), and whether any heavy module (numpy, scipy, pandas, pyarrow,
dask, fastapi) is among them. Asserts nothing about time;
``tests/e2e/test_startup.py`` checks that the light commands import none of the heavy modules.
"""

from __future__ import annotations

import argparse
import os
import platform
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pam_control.runs.schema import ensure_schema

HEAVY = ("numpy", "scipy", "pandas", "pyarrow", "dask", "fastapi")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from pam_control.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]  # fmt: skip


def wall_s(cmd: list[str], env: dict[str, str]) -> float:
    """One run of ``cmd``: its wall time (s), output discarded."""
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    return time.perf_counter() - t0


def import_profile(argv: list[str], env: dict[str, str]) -> tuple[float, list[str]]:
    """``python -X importtime ARGV...``: summed self time of its imports (s), top-level names."""
    out = subprocess.run(
        [sys.executable, "-X", "importtime", *argv[1:]],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    ).stderr
    total_us = 0
    tops: set[str] = set()
    for line in out.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, _cum, name = line.removeprefix("import time:").split("|")
        total_us += int(self_us)
        tops.add(name.strip().split(".")[0])
    return total_us / 1e6, sorted(tops)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    db = Path(tempfile.mkdtemp()) / "runs.db"
    con = sqlite3.connect(db, isolation_level=None)
    ensure_schema(con, db)  # runs list: an empty database
    con.close()
    env = {**os.environ, "PAM_DB": str(db)}
    cmds = {
        "python -c pass": [sys.executable, "-c", "pass"],
        "import pam_control.cli": [sys.executable, "-c", "import pam_control.cli"],
        "pam-control --help": _cli("--help"),
        "pam-control runs list": _cli("runs", "list"),
        "pam-control simulate --help": _cli("simulate", "--help"),
    }
    script = Path(sys.executable).with_name("pam-control")  # the installed console script
    if script.exists():
        cmds["(script) pam-control --help"] = [str(script), "--help"]
    times: dict[str, list[float]] = {name: [] for name in cmds}
    for _ in range(args.runs):
        for name, cmd in cmds.items():
            times[name].append(wall_s(cmd, env))
    print(
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    base = statistics.median(times["python -c pass"])
    print(f"{'command':<30} {'median s':>9} {'min s':>7} {'- python s':>10}  ({args.runs} runs)")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:<30} {med:9.3f} {min(ts):7.3f} {med - base:10.3f}")
    print(f"python -X importtime, summed self time of every import (median of {args.runs}):")
    for name, cmd in cmds.items():
        if name.startswith(("python -c pass", "(script)")):
            continue
        profiles = [import_profile(cmd, env) for _ in range(args.runs)]
        heavy = [m for m in HEAVY if m in profiles[0][1]]
        med = statistics.median(p[0] for p in profiles)
        print(f"  {name:<28} {med:6.3f} s; heavy modules: {', '.join(heavy) or 'none'}")


if __name__ == "__main__":
    main()
