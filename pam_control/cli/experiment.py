"""``pam-control experiment FILE``: a declarative experiment, offline on a plant or on the live
server.
"""

from __future__ import annotations

import argparse
from typing import Any

from .. import names
from .common import (
    ArgError,
    Command,
    Parser,
    bounded_int,
    write_json,
)

__all__ = ["COMMANDS"]


def _populate_experiment(p: Parser) -> None:
    p.add_argument("file", help="the experiment file (.toml, or .json)")
    p.add_argument(
        "--plant", choices=names.PLANTS, default=None, help="run offline on this plant (else: live)"
    )
    p.add_argument(
        "--server",
        default="http://127.0.0.1:8000",
        help="the live server's URL (default http://127.0.0.1:8000)",
    )
    p.add_argument("--token", default=None, help="the live server's token")
    p.add_argument(
        "--presets-file",
        metavar="PATH",
        default=None,
        help="offline: the user presets file a {preset = NAME} controller may name (default: "
        "the server's, beside $PAM_DB's or the default database)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--out", default=None, help="trace CSV path (live: the recorded run's)")
    p.add_argument("--json", default=None, help="events as applied (and metrics offline)")
    p.set_defaults(func=_cmd_experiment)


def _cmd_experiment(args: argparse.Namespace) -> int:
    """``pam-control experiment FILE``: offline with ``--plant``, else on the live server."""
    from pathlib import Path

    from ..scenario import Experiment, ExperimentError
    from ..userpresets import PresetsFileError, default_presets_path

    presets_file = args.presets_file
    if presets_file is not None and args.plant is None:
        raise ArgError("argument --presets-file: offline only (with --plant)")
    if presets_file is not None and not Path(presets_file).is_file():
        raise ArgError(f"argument --presets-file: no presets file at {presets_file}")
    if args.plant is not None and presets_file is None:
        presets_file = default_presets_path()  # offline: the server's user presets too
    try:
        exp = Experiment.from_file(args.file, presets_file=presets_file)
    except PresetsFileError as exc:
        raise OSError(str(exc)) from None
    except ExperimentError as exc:
        if exc.field == "file":
            raise OSError(str(exc)) from None
        raise ArgError(f"{args.file}: {exc}") from None
    if args.plant is None:
        return _experiment_live(args, exp)
    return _experiment_offline(args, exp)


def _print_events(events: list[dict[str, Any]], Ts: float) -> None:
    for ev in events:
        skip = ("k", "t", "kind", "k_abs", "applied_k", "value")
        what = {**ev.get("value", {}), **{k: v for k, v in ev.items() if k not in skip}}
        print(f"  k={ev['k']:>7}  t={ev['k'] * Ts:9.3f} s  {ev['kind']} {what if what else ''}")


def _experiment_offline(args: argparse.Namespace, exp: Any) -> int:
    from ..plants.registry import make_plant
    from ..scenario import run_offline

    plant = make_plant(args.plant, seed=args.seed)
    tr, events = run_offline(exp, plant)
    name = exp.preset or exp.controller.kind
    print(f"experiment {args.file}: {exp.n_ticks} ticks on {plant.name}, controller {name}")
    _print_events(events, exp.Ts)
    m = tr.metrics(0.0, 2.0)
    print(
        f"RMSE {m['rmse_deg']:.3f} deg, max|e| {m['max_abs_e_deg']:.3f} deg, saturated "
        f"{100 * m['saturated_fraction']:.1f} %, mean |du| {m['chattering_v']:.4f} V/tick"
    )
    if args.out:
        tr.to_csv(args.out)
        print(f"wrote {len(tr)} ticks to {args.out}")
    write_json(args.json, {"experiment": exp.to_dict(), "events": events, "metrics": m})
    return 0


def _experiment_live(args: argparse.Namespace, exp: Any) -> int:
    """POST the file's body to ``/api/experiments``, follow it to its end, print its ticks."""
    import time
    from http import HTTPStatus

    from ..rest import request, request_json

    base = args.server.rstrip("/")
    status, rep = request_json("POST", f"{base}/api/experiments", args.token, exp.source)
    if status != 200:
        msg = rep.get("message", rep) if isinstance(rep, dict) else rep or ""
        if status == 422:
            raise ArgError(f"{args.file}: the server refused it: {msg}")
        raise OSError(f"the server refused the experiment ({status}): {msg}")
    run_id, k0 = rep["run_id"], rep["k_start"]
    print(f"experiment {args.file}: {rep['n_ticks']} ticks on {base}, run {run_id} from k={k0}")
    cur = rep
    deadline = time.monotonic() + exp.duration_s + 30.0
    while cur.get("state") == "running" or cur.get("db_run_id") is None:
        if time.monotonic() > deadline:
            raise OSError(f"the experiment did not end within {exp.duration_s + 30.0:g} s")
        time.sleep(min(0.25, max(0.05, exp.duration_s / 20)))
        status, got = request_json("GET", f"{base}/api/experiments/current", args.token)
        if status != 200 or not isinstance(got, dict):
            raise OSError(f"GET /api/experiments/current answered {status}: {got}")
        cur = got.get("experiment") or {}
        if cur.get("run_id") != run_id:
            raise OSError(f"another experiment replaced run {run_id}")
        if cur.get("state") != "running" and not args.out and not args.json:
            break  # the database id is only needed to fetch the run
    # each as applied: its run tick is the one the loop applied it at
    events = [{**e, "k": e["applied_k"]} for e in cur["events"] if e["applied_k"] is not None]
    _print_events(events, exp.Ts)
    total = int(cur.get("events_total", len(cur["events"])))
    if total > len(cur["events"]):  # the server shows a window of a long schedule
        lo = int(cur.get("events_from", 0))
        print(
            f"  (events {lo + 1}-{lo + len(cur['events'])} of {total} shown, "
            f"{cur.get('events_applied')} applied; all of them are in the recorded run)"
        )
    ended = cur.get("ended")
    print(f"ended: {ended} ({cur.get('reason')}), db run {cur.get('db_run_id')}")
    if args.out and cur.get("db_run_id") is not None:
        url = f"{base}/api/runs/{cur['db_run_id']}/samples.csv"
        status, raw = request("GET", url, args.token, timeout_s=60.0)
        if status != 200:
            raise OSError(f"HTTP Error {status}: {HTTPStatus(status).phrase}")
        with open(args.out, "wb") as fh:
            fh.write(raw)
        print(f"wrote the run to {args.out}")
    write_json(args.json, {"experiment": exp.to_dict(), "live": cur})
    return 0 if ended == "done" else 1


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "experiment": Command(
        "a declarative experiment file (TOML or JSON), live or offline",
        _populate_experiment,
    ),
}
