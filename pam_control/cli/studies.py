"""``pam-control table3``, ``trend``, ``robustness``, ``ablation``: the studies of
:mod:`pam_control.studies`, printed and written as JSON (``table3`` also as CSV).
"""

from __future__ import annotations

import argparse

from .. import names
from .common import (
    ArgError,
    Command,
    Parser,
    add_controller_args,
    add_noise_arg,
    add_preset_args,
    bounded_float,
    bounded_int,
    controller_from_args,
    preset_from_args,
    preset_names,
    write_json,
)

__all__ = ["COMMANDS"]


def _populate_table3(p: Parser) -> None:
    p.add_argument("--plant", choices=names.PLANTS, default="arx")
    p.add_argument(
        "--mode", choices=("paper", "safe"), default=None, help="Table II's gains in this mode"
    )
    add_preset_args(
        p,
        "run this named controller on the 12 signal x load cells instead: a built-in preset "
        f"({', '.join(preset_names())}) or a user preset of the presets file",
    )
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default: 3 periods, at least 20 s)",
    )
    p.add_argument(
        "--boundary-layer",
        type=bounded_float(0.0, lo_open=True),
        default=None,
        help="boundary layer Phi, deg (safe mode only), added to Table II's gains",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    add_noise_arg(p)
    p.add_argument(
        "--split",
        action="store_true",
        help="also print each cell's error split: tracking part / the rest, equivalent lag",
    )
    p.add_argument("--json", default=None, help="write flat records to this JSON file")
    p.add_argument("--csv", default=None, help="write flat records to this CSV file")
    p.set_defaults(func=_cmd_table3)


def _populate_trend(p: Parser) -> None:
    p.add_argument("--mode", choices=("paper", "safe"), default="safe")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default: 3 periods, at least 20 s)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.set_defaults(func=_cmd_trend)


def _populate_robustness(p: Parser) -> None:
    add_controller_args(p)
    p.add_argument(
        "--duration", type=bounded_float(0.0, 3600.0, lo_open=True), default=None, help="s/cell"
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    add_noise_arg(p)
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_robustness)


def _populate_ablation(p: Parser) -> None:
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help=(
            "s per run, to shorten the study (default: a Table III cell 3 periods and at "
            "least 20 s, the square wave 20 s; the square at least 5 s)"
        ),
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_ablation)


def _cmd_table3(args: argparse.Namespace) -> int:
    from ..studies import format_error_split, format_preset_table3, format_table3, run_table3

    if args.preset is not None:
        if args.mode is not None or args.boundary_layer is not None:
            raise ArgError("argument --preset: give either a preset or --mode/--boundary-layer")
        recs = run_table3(
            plant=args.plant,
            duration_s=args.duration,
            seed=args.seed,
            controller=preset_from_args(args),
            preset=args.preset,
            noise_std_deg=args.plant_noise_deg,
        )
        print(format_preset_table3(recs))
    else:
        mode = args.mode or "paper"
        if args.boundary_layer is not None and mode != "safe":
            raise ArgError("argument --boundary-layer: acts in safe mode only (add --mode safe)")
        recs = run_table3(
            plant=args.plant,
            mode=mode,
            duration_s=args.duration,
            seed=args.seed,
            boundary_layer=args.boundary_layer,
            noise_std_deg=args.plant_noise_deg,
        )
        print(format_table3(recs))
    if args.split:
        print()
        print(format_error_split(recs))
    write_json(args.json, recs)
    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(recs[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(recs)
    return 0


def _cmd_trend(args: argparse.Namespace) -> int:
    from ..studies import format_trend_study, trend_study

    recs = trend_study(duration_s=args.duration, seed=args.seed, mode=args.mode)
    print(format_trend_study(recs))
    write_json(args.json, recs)
    return 0


def _cmd_robustness(args: argparse.Namespace) -> int:
    from ..studies import format_robustness, robustness_study

    cfg = controller_from_args(args)
    recs = robustness_study(
        cfg, duration_s=args.duration, seed=args.seed, noise_std_deg=args.plant_noise_deg
    )
    nz = "the twin's own" if args.plant_noise_deg is None else f"{args.plant_noise_deg:g} deg"
    print(f"controller {cfg.kind}{' (' + args.preset + ')' if args.preset else ''}, design "
          f"model Table I, on variants of the twin (noise {nz} where the variant does not "
          "set it)")  # fmt: skip
    print(format_robustness(recs))
    write_json(args.json, recs)
    return 0


def _cmd_ablation(args: argparse.Namespace) -> int:
    from ..studies import ablation_study, format_ablation

    recs = ablation_study(seed=args.seed, duration_s=args.duration)
    print(format_ablation(recs))
    write_json(args.json, recs)
    return 0


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "table3": Command(
        "the paper's Table III grid beside the paper's numbers",
        _populate_table3,
    ),
    "trend": Command(
        "does the SMC error rise with frequency and load? Table III's pure-sine rows on "
        "variants of the twin, each identified",
        _populate_trend,
    ),
    "robustness": Command(
        "one controller, design model unchanged, on twins with noise, dead time, gain, load",
        _populate_robustness,
    ),
    "ablation": Command(
        "the hardware ASMC with one part removed at a time",
        _populate_ablation,
    ),
}
