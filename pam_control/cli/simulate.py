"""``pam-control simulate``: one closed-loop run to a trace CSV, or a recorded run replayed."""

from __future__ import annotations

import argparse

from .. import names
from .common import (
    ArgError,
    Command,
    Parser,
    add_common_run_args,
    add_controller_args,
    bounded_float,
    bounded_int,
    check_load_at,
    controller_from_args,
)

__all__ = ["COMMANDS"]


def _populate(p: Parser) -> None:
    add_common_run_args(p, names.PLANTS)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0, help="deg [0, 90]")
    p.add_argument("--duration", type=bounded_float(0.0, 3600.0, lo_open=True), default=30.0)
    add_controller_args(p)
    p.add_argument("--out", required=True, help="trace CSV path")
    _add_from_run_args(p)
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    if getattr(args, "from_run", None) is not None:
        return _cmd_simulate_from_run(args)
    from ..controllers import make_controller
    from ..plants.registry import make_plant
    from ..references import Reference, ReferenceError
    from ..simulate import simulate
    from ..studies import plant_noise_deg

    cfg = controller_from_args(args)
    check_load_at(args)
    try:
        ref = Reference(args.reference, args.amplitude, args.freq)
    except ReferenceError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    if ref.peak_deg > 90.0:
        raise ArgError(f"argument --amplitude: peak {ref.peak_deg:g} deg exceeds 90 deg")
    at_start = args.load_at is None
    plant = make_plant(
        args.plant,
        load_kg=args.load_kg if at_start else 0.0,
        seed=args.seed,
        noise_std_deg=args.plant_noise_deg,
    )
    events = [] if at_start else [(args.load_at, args.load_kg)]
    tr = simulate(plant, make_controller(cfg), ref, args.duration, events)
    tr.to_csv(args.out)
    m = tr.metrics(min(ref.period_s, args.duration / 2), float(cfg.u_max))
    print(
        f"wrote {len(tr)} ticks to {args.out}; plant {plant.name} "
        f"(noise {plant_noise_deg(plant):g} deg); {cfg.kind}"
        f"{' (' + args.preset + ')' if args.preset else ''}: steady-state RMSE "
        f"{m['rmse_deg']:.3f} deg, max|e| {m['max_abs_e_deg']:.3f} deg (t >= "
        f"{m['window_start_s']:g} s); saturated {100 * m['saturated_fraction']:.1f} %, mean |du| "
        f"{m['chattering_v']:.4f} V/tick, {m['du_sign_flips_per_s']:.1f} reversals/s"
    )
    return 0


def _add_from_run_args(p: argparse.ArgumentParser) -> None:
    """``simulate --from-run ID [--db PATH]``: replay a recorded run (:mod:`.replay`)."""
    p.add_argument(
        "--from-run",
        metavar="ID",
        type=bounded_int(1, 2**62),
        default=None,
        help="replay recorded run ID on --plant (its controller, reference, load and events); "
        "the reference, controller and load options are then ignored",
    )
    p.add_argument(
        "--db",
        default=None,
        help="run database for --from-run (default: $PAM_DB, else "
        "$XDG_DATA_HOME/pam-control/runs.db)",
    )


def _cmd_simulate_from_run(args: argparse.Namespace) -> int:
    """Replay ``--from-run``: a trace CSV (JSON for a ``.json`` path), RMSE vs the run."""
    import json

    from ..replay import ReplayError, replay_run
    from ..runs.data import RunNotFoundError

    try:
        res = replay_run(args.db, args.from_run, plant=args.plant, seed=args.seed)
    except FileNotFoundError as exc:
        raise ArgError(f"argument --db: {exc}") from None
    except RunNotFoundError as exc:
        raise ArgError(f"argument --from-run: {exc}") from None
    except ReplayError as exc:
        raise ArgError(f"argument --from-run: {exc}") from None
    if str(args.out).lower().endswith(".json"):
        with open(args.out, "w") as fh:
            json.dump(res.to_dict(), fh)
    else:
        res.trace.to_csv(args.out)
    c = res.comparison

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    print(
        f"replayed run {args.from_run} ({c['ticks']} ticks, {len(res.applied)} events) on "
        f"{args.plant} to {args.out}: theta RMSE vs the recorded run {f(c['theta_rmse_deg'])} deg "
        f"(max {f(c['theta_max_abs_deg'])} deg), u {f(c['u_rmse_v'])} V; tracking RMSE "
        f"{f(c['rmse_deg'])} deg (recorded {f(c['recorded_rmse_deg'])} deg)"
    )
    return 0


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "simulate": Command(
        "one closed-loop run to a trace CSV",
        _populate,
    ),
}
