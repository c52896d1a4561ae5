"""``pam-control tune``: gains of one kind for the worst of seeded plant variants."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from .common import (
    ArgError,
    Command,
    Parser,
    add_preset_args,
    bounded_float,
    bounded_int,
    dask_address,
    preset_from_args,
    write_json,
)

__all__ = ["COMMANDS"]


def _cells(text: str) -> tuple[tuple[str, float], ...]:
    from ..tune import parse_cells

    try:
        return parse_cells(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _populate(p: Parser) -> None:
    from ..tune import DEFAULT_BUDGET, DEFAULT_VARIANTS, TUNE_PLANTS, TUNE_SPACE

    p.add_argument("--plant", choices=tuple(TUNE_PLANTS), default="twin-itv")
    add_preset_args(
        p, "start from it (default hardware): a built-in preset or a user preset of the file"
    )
    p.add_argument(
        "--kind", choices=tuple(TUNE_SPACE), default=None, help="the kind (default the preset's)"
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=1, help="variants and DE")
    p.add_argument(
        "--budget",
        type=bounded_int(1, 100_000),
        default=DEFAULT_BUDGET,
        help=f"candidates scored at most [1, 100000] (default {DEFAULT_BUDGET})",
    )
    p.add_argument(
        "--quantile",
        type=bounded_float(0.0, 1.0, lo_open=True),
        default=1.0,
        help="of the variants' scores (0, 1] (default 1: the worst)",
    )
    p.add_argument(
        "--cells",
        type=_cells,
        default=None,
        help="Table III rows, e.g. pure:0.8,mixed:0.4 (default all six)",
    )
    p.add_argument(
        "--variants",
        type=bounded_int(0, 1000),
        default=DEFAULT_VARIANTS,
        help=f"drawn variants beside the nominal 0 and 5 kg [0, 1000] (default {DEFAULT_VARIANTS})",
    )
    p.add_argument("--fields", default=None, help="comma list of the kind's tuned fields")
    p.add_argument("--method", choices=("nelder-mead", "de"), default="nelder-mead")
    p.add_argument(
        "--w-sat", type=bounded_float(0.0, 1000.0), default=None, help="per saturated fraction"
    )
    p.add_argument("--w-du", type=bounded_float(0.0, 1000.0), default=None, help="per V/tick")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default Table III's: 3 periods, at least 20 s)",
    )
    p.add_argument(
        "--dask", type=dask_address, default=None, help="local, or tcp://HOST:PORT of a scheduler"
    )
    p.add_argument(
        "--workers", type=bounded_int(1, 256), default=2, help="with --dask local [1, 256]"
    )
    m = p.add_mutually_exclusive_group()
    m.add_argument(
        "--model-run",
        type=bounded_int(1, 2**62),
        default=None,
        help="design model: the ARX fit of this identification run (default Table I)",
    )
    m.add_argument(
        "--model-json",
        default=None,
        help="design model: a JSON file with a and b (identify --json's output)",
    )
    p.add_argument("--db", default=None, help="run database (with --model-run)")
    p.add_argument("--no-table3", action="store_true", help="skip Table III of both at the end")
    p.add_argument("--json", default=None, help="write the result to this JSON file")
    p.set_defaults(func=_cmd_tune)


def _tune_model(args: argparse.Namespace) -> Any:
    """``--model-run`` / ``--model-json``: the design model to tune on, or None (Table I)."""
    from ..model import ArxModel

    if args.model_json is not None:
        try:
            with open(args.model_json, encoding="utf-8") as fh:
                d = json.load(fh)
        except (OSError, ValueError) as exc:
            raise ArgError(f"argument --model-json: not a readable JSON file ({exc})") from None
        where = "argument --model-json"
    elif args.model_run is not None:
        from ..runs import data as rundata

        try:
            con = rundata.connect_ro(rundata.resolve_db_path(args.db))
        except (FileNotFoundError, ValueError) as exc:
            raise ArgError(f"argument --db: {exc}") from None
        try:
            run = rundata.get_run(con, args.model_run)
        finally:
            con.close()
        if run is None:
            raise ArgError(f"argument --model-run: no run {args.model_run}")
        d = (run.get("summary") or {}).get("identify")
        if not isinstance(d, dict):
            raise ArgError(f"argument --model-run: run {args.model_run} has no identification fit")
        where = "argument --model-run"
    else:
        return None
    try:
        return ArxModel(
            a=tuple(float(x) for x in d["a"]),
            b=tuple(float(x) for x in d["b"]),
            Ts=float(d.get("Ts", 0.005)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ArgError(f"{where}: a model with a, b (and Ts) ({exc})") from None


def _cmd_tune(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from ..tune import TUNE_SPACE, CostWeights, DaskExecutor, format_tune, table3_summary, tune

    kind = args.kind
    start = None
    if args.preset is not None:
        start = preset_from_args(args)
        pk = start.kind
        if kind is not None and kind != pk:
            raise ArgError(f"argument --kind: preset {args.preset!r} is a {pk!r} controller")
        if pk not in TUNE_SPACE:
            raise ArgError(f"argument --preset: one of a kind in {', '.join(TUNE_SPACE)}")
    fields = None
    if args.fields:
        fields = [f.strip() for f in args.fields.split(",") if f.strip()]
        k = kind or (start.kind if start is not None else "asmc_hw")
        names = [f.name for f in TUNE_SPACE[k]]
        bad = [f for f in fields if f not in names]
        if bad or not fields:
            raise ArgError(f"argument --fields: among {', '.join(names)} (got {args.fields!r})")
    w = CostWeights()
    weights = CostWeights(
        sat=w.sat if args.w_sat is None else args.w_sat,
        du=w.du if args.w_du is None else args.w_du,
    )
    extra: dict[str, Any] = {} if args.cells is None else {"cells": args.cells}
    model = _tune_model(args)
    with ExitStack() as stack:
        ex = None
        if args.dask is not None:
            ex = stack.enter_context(DaskExecutor(args.dask, args.workers))
            print(f"dask: scheduler {ex.address}", file=sys.stderr)
        best = [math.inf]

        def progress(rec: dict[str, Any]) -> None:
            best[0] = min(best[0], rec["cost"])
            vals = " ".join(f"{k}={v:g}" for k, v in rec["params"].items())
            print(
                f"eval {rec['n']:>4}/{args.budget}  cost {rec['cost']:.4f}  best {best[0]:.4f}  "
                f"{vals}",
                file=sys.stderr,
            )

        result = tune(
            kind=kind,
            preset_name=args.preset,
            start=start,
            plant=args.plant,
            seed=args.seed,
            budget=args.budget,
            quantile=args.quantile,
            n_variants=args.variants,
            fields=fields,
            method=args.method,
            weights=weights,
            duration_s=args.duration,
            executor=ex,
            progress=progress,
            model=model,
            **extra,
        )
    if not args.no_table3:
        result.table3 = {
            "start": table3_summary(result.start),
            "tuned": table3_summary(result.controller),
        }
    print(format_tune(result))
    write_json(args.json, result.to_dict())
    return 0


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "tune": Command(
        "gains of one controller kind for the worst of seeded plant variants (Table III cost)",
        _populate,
    ),
}
