"""``pam-control commission``: guided bring-up of a rig from the command line.

Registered through the ``pam_control.commands`` entry points like ``serve``. It takes the plant
options of ``serve`` (a simulated plant, ``--plant udp --rig HOST:PORT``, ``--plant serial --rig
DEV``), runs :func:`pam_control.commissioning.sequence.run_commissioning` against it -- asking
before each stage that moves the joint unless ``--yes`` -- prints each stage's result, writes
the result JSON with ``--json FILE`` and exits 0 when the rig is ready, 1 naming the failing
stage and why, 2 for bad arguments. On a real rig the ticks are paced to Ts on absolute
deadlines (this module owns the clock; the sequence is pure numerics). ``--invert-theta`` is
the server-side sign setting: the measured angle negated before anything sees it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

from pam_control.cli import ArgError, bounded_float, bounded_int
from pam_control.names import PLANTS

__all__ = ["register_commission"]

#: SCHED_FIFO priority of the pacing thread on a real rig (the loop process's default).
RT_PRIORITY = 10


def register_commission(sub: Any) -> None:
    """Add the ``commission`` sub-command to the ``pam-control`` parser."""
    p: argparse.ArgumentParser = sub.add_parser(
        "commission",
        help="guided bring-up of a rig: link, sensor, sign, dead time, model, controller",
        description="Runs the commissioning stages one after the other with the joint kept in a "
        "window; exit 0 when the rig is ready, 1 with the failing stage.",
    )
    p.add_argument("--plant", choices=(*PLANTS, "udp", "serial"), default="twin", help="the rig")
    p.add_argument("--rig", default=None, help="HOST:PORT with --plant udp, a device with serial")
    p.add_argument("--baud", type=bounded_int(300, 4_000_000), default=1_000_000)
    p.add_argument(
        "--plant-noise-deg",
        type=bounded_float(0.0, 10.0),
        default=None,
        help="potentiometer noise of a simulated plant, deg (1 sigma)",
    )
    p.add_argument(
        "--seed",
        type=bounded_int(0, 2**32 - 1),
        default=0,
        help="seed of a simulated plant and the PRBS [0, 2**32 - 1]",
    )
    p.add_argument(
        "--invert-theta",
        action="store_true",
        help="the server-side sign setting: negate the measured angle",
    )
    p.add_argument(
        "--window-deg",
        type=bounded_float(0.5, 45.0),
        default=10.0,
        help="theta stays within +/- this of its rest until the loop is verified [0.5, 45]",
    )
    p.add_argument(
        "--du-limit-v",
        type=bounded_float(0.01, 2.0),
        default=0.3,
        help="|u - bias| stays within this until the loop is verified, V [0.01, 2]",
    )
    p.add_argument(
        "--profile",
        default="rig",
        help="the rig profile's name (default rig): saved beside the run database when the rig "
        "is ready, for serve --profile NAME",
    )
    p.add_argument("--db", default=None, help="the run database whose folder keeps the profile")
    p.add_argument("--no-save", dest="save", action="store_false", help="do not save the profile")
    p.add_argument(
        "--tune-budget",
        type=bounded_int(0, 400),
        default=16,
        help="candidates the design stage's robust tuner scores on variants of the identified "
        "model [0, 400]; 0: off (default 16)",
    )
    p.add_argument("--yes", action="store_true", help="run every stage without asking")
    p.add_argument("--json", default=None, metavar="FILE", help="write the result JSON here")
    p.set_defaults(func=_commission)


def _clean(v: Any) -> Any:
    """JSON-safe: NaN and inf as null, tuples as lists."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


class _Paced:
    """Paces a real rig's reads to Ts on absolute deadlines (monotonic clock).

    Between two stages the sequence computes its estimates (up to a few seconds) and no command
    goes out, so the rig's command timeout puts it in its own safe state. A read that finds the
    clock more than ``gap_ticks`` behind is the first of a new stage: the watchdog is disarmed,
    the link held at P0 until fresh measurements flow again, then re-armed. (The live server
    runs the estimators off its loop, which holds the bias meanwhile.)
    """

    def __init__(self, plant: Any, gap_ticks: int = 5) -> None:
        self._plant = plant
        self._gap_s = gap_ticks * plant.Ts
        self._next = time.monotonic()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def _wait(self) -> None:
        now = time.monotonic()
        if self._next > now:
            time.sleep(self._next - now)
        self._next = max(self._next + self._plant.Ts, time.monotonic() - self._plant.Ts)

    def read(self) -> float:
        if time.monotonic() - self._next > self._gap_s:
            self._resync()
        self._wait()
        return float(self._plant.read())

    def _resync(self) -> None:
        p = self._plant
        p.arm(False)
        self._next = time.monotonic()
        fresh = 0
        for _ in range(400):
            self._wait()
            y = p.read()
            p.hold()
            fresh = fresh + 1 if math.isfinite(y) and p.fault is None else 0
            if fresh >= 20:
                break
        p.arm(True)


def _make_plant(args: argparse.Namespace) -> Any:
    from pam_control.plants.registry import make_plant

    if args.plant in ("udp", "serial"):
        if not args.rig:
            raise ArgError(f"--rig is required with --plant {args.plant}")
        if args.plant == "udp":
            from server.rig.udp_plant import UdpPlant

            return UdpPlant(args.rig)
        from server.rig.serial_plant import SerialPlant

        return SerialPlant(args.rig, baud=args.baud)
    return make_plant(args.plant, seed=args.seed, noise_std_deg=args.plant_noise_deg)


def _first_measurement(rig: Any, ticks: int = 400) -> bool:
    """Hold at P0 on the tick clock until the rig's first measurement arrives (a link reads NaN
    until then); False if none within ``ticks``."""
    for _ in range(ticks):
        y = rig.read()
        rig.hold()
        if math.isfinite(y) and rig.fault is None:
            return True
    return False


def _ask(stage: str, what: str) -> bool:
    try:
        reply = input(f"stage {stage}: {what}. Run it? [y/N] ")
    except EOFError:
        return False
    return reply.strip().lower() in ("y", "yes")


def _profile_paths(args: argparse.Namespace) -> tuple[Any, Any]:
    from pam_control.runs.data import resolve_db_path
    from pam_control.userpresets import presets_path
    from server.rig.profiles import profiles_path

    db = resolve_db_path(args.db)
    return profiles_path(db), presets_path(db)


def _save_profile(args: argparse.Namespace, result: dict[str, Any]) -> Any:
    """Save the profile and its controller as a user preset of the same name; the file."""
    from datetime import UTC, datetime

    from server.rig.profiles import ProfileError, save_profile
    from server.user_presets import UserPresets

    prof_file, presets_file = _profile_paths(args)
    data = dict(_clean(result["profile_data"]))
    data["invert_theta"] = bool(args.invert_theta)
    data["created_at"] = datetime.now(UTC).isoformat(timespec="seconds")
    try:
        prof = save_profile(prof_file, data)
        UserPresets(presets_file).save(
            prof.name,
            prof.config(),
            f"commissioned {data['created_at']}: dead time {prof.dead_time_ms:g} ms",
            overwrite=True,
        )
    except (ProfileError, ValueError, OSError) as exc:
        raise ArgError(f"--profile {args.profile}: the rig is ready but not saved: {exc}") from None
    return prof_file


def _commission(args: argparse.Namespace) -> int:
    from pam_control.commissioning.sequence import CommissionSettings, run_commissioning
    from pam_control.plants.rigfaults import InvertTheta
    from server.user_presets import builtin_clash, check_name

    try:
        check_name(args.profile)
    except ValueError as exc:
        raise ArgError(f"--profile: {exc}") from None
    if builtin_clash(args.profile):
        raise ArgError(f"--profile {args.profile}: the name of a built-in preset; choose another")

    try:
        plant = _make_plant(args)
    except (OSError, ValueError) as exc:
        raise ArgError(f"--plant {args.plant}: {exc}") from exc
    if args.invert_theta:
        plant = InvertTheta(plant)
    settings = CommissionSettings(
        half_width_deg=args.window_deg,
        du_limit_v=args.du_limit_v,
        profile=args.profile,
        seed=args.seed,
        tune_budget=args.tune_budget,
    )
    live = not plant.simulated
    rig: Any = _Paced(plant) if live else plant
    tuner = None
    if live:
        # On a real rig this thread keeps the period (SCHED_FIFO where permitted, like the
        # server's timing thread) and the tuner's seconds of simulation go to a worker process.
        from server.jobs.commission import tune_in_a_process

        tuner = tune_in_a_process
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
        except (AttributeError, OSError) as exc:
            print(f"note: the pacing runs without real-time priority ({exc})", file=sys.stderr)
    try:
        started = plant.start()
        if started is not None:  # an awaitable: run it to completion
            import asyncio

            asyncio.run(started)
        if live and not _first_measurement(rig):
            print(
                "commission: stopped at stage link: no measurement from the rig within 2 s "
                f"({args.rig})",
                file=sys.stderr,
            )
            return 1
        plant.arm(True)
        result = run_commissioning(rig, settings, confirm=None if args.yes else _ask, tuner=tuner)
    finally:
        plant.arm(False)
        closed = plant.close()
        if closed is not None:
            import asyncio

            asyncio.run(closed)
    result.pop("traces", None)
    result["sign_setting"] = {"invert_theta": bool(args.invert_theta)}
    for st in result["stages"]:
        print(f"{'PASS' if st['ok'] else 'FAIL'} {st['name']:15s} {st['message']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(_clean(result), fh, indent=1)
    if result["ok"]:
        if args.save:
            where = _save_profile(args, result)
            print(
                f"ready: profile {result['profile']!r} saved in {where} (serve --profile "
                f"{result['profile']})"
            )
        else:
            print(f"ready: profile {result['profile']!r} (not saved: --no-save)")
        return 0
    failed = result.get("failed_stage") or "?"
    why = result["stages"][-1]["message"] if result["stages"] else ""
    print(f"commission: stopped at stage {failed}: {why}", file=sys.stderr)
    return 1
