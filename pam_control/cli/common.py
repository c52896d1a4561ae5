"""What the commands share: the parser class, bounded argument types, the controller options.

Bad arguments exit with status 2 and one line naming the argument and its bounds: the argument
types here say the bounds in their messages, and handlers raise :class:`ArgError` (``main``
prints it and returns 2).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple, NoReturn

from .. import names

__all__ = [
    "NULL",
    "ArgError",
    "Command",
    "Parser",
    "add_common_run_args",
    "add_controller_args",
    "add_noise_arg",
    "add_preset_args",
    "base_controller",
    "bounded_float",
    "bounded_int",
    "check_load_at",
    "controller_from_args",
    "dask_address",
    "fail",
    "grid",
    "preset_from_args",
    "preset_names",
    "refuse_inactive",
    "write_json",
]


class ArgError(Exception):
    """A command-line argument is out of bounds (raised inside handlers; exit status 2)."""


class Parser(argparse.ArgumentParser):
    """The command's parser: bad arguments exit with status 2 and one line.

    A sub-command's parser may be given ``populate``, a function ``(parser) -> None`` that adds
    its arguments: it runs the first time the parser is used (a parse, or its help), so that
    ``pam-control --help`` and the other commands never build it, nor import what its choices
    and option lists come from (the controller kinds' fields, the tuner's spaces: numpy).
    """

    def __init__(
        self, *args: Any, populate: Callable[[Parser], None] | None = None, **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self._populate = populate

    def _ensure_populated(self) -> None:
        populate, self._populate = self._populate, None
        if populate is not None:
            populate(self)

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        self._ensure_populated()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._ensure_populated()
        return super().format_help()

    def format_usage(self) -> str:
        self._ensure_populated()
        return super().format_usage()

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


class Command(NamedTuple):
    """One sub-command as its module declares it (each command module's ``COMMANDS``)."""

    help: str
    """The one line ``pam-control --help`` lists."""
    populate: Callable[[Parser], None]
    """Adds its options and ``set_defaults(func=handler)``, when the sub-command is used."""


def bounded_float(
    lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False
) -> Callable[[str], float]:
    """An argparse ``type`` for a finite float within bounds; the message states them."""
    lo_b = "(" if lo_open else "["
    hi_b = ")" if hi_open else "]"
    desc = f"a number in {lo_b}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{hi_b}"

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {desc}") from None
        ok = math.isfinite(v)
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v < hi if hi_open else v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"{text} is not {desc}")
        return v

    return conv


def bounded_int(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type`` for an integer in ``[lo, hi]``."""

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not an integer in [{lo}, {hi}]"
            ) from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is not an integer in [{lo}, {hi}]")
        return v

    return conv


def grid(text: str) -> list[float]:
    """Parse ``LO:HI:N`` into N evenly spaced values (N in [1, 1000]), or a single number."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            v = float(parts[0])
            if not math.isfinite(v):
                raise ValueError
            return [v]
        if len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not LO:HI:N (N an integer)") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not 1 <= n <= 1000:
        raise argparse.ArgumentTypeError(f"{text!r}: LO, HI finite and N in [1, 1000]")
    if n == 1:
        return [lo]
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


FREQ = bounded_float(0.01, 5.0)
REF_KINDS = ("pure-sine", "mixed-sine", "step", "square", "triangle", "chirp", "constant")


def _kinds() -> tuple[str, ...]:
    from ..controllers import kind_names

    return kind_names()


def preset_names() -> tuple[str, ...]:
    """The built-in presets' names (without importing the controllers)."""
    return names.PRESET_NAMES


_PRESET_HELP = (
    "a named controller: a built-in preset ({}) or a user preset of the presets file "
    "(--presets-file)"
)


def add_preset_args(p: argparse.ArgumentParser, help_text: str | None = None) -> None:
    """``--preset NAME`` (built-in, then the user presets file) and ``--presets-file PATH``."""
    p.add_argument(
        "--preset",
        metavar="NAME",
        default=None,
        help=help_text or _PRESET_HELP.format(", ".join(preset_names())),
    )
    p.add_argument(
        "--presets-file",
        metavar="PATH",
        default=None,
        help="the user presets file (default: the server's, beside the run database: "
        "$PAM_DB's or the default database's <name>.presets.json)",
    )


def preset_from_args(args: argparse.Namespace) -> Any:
    """The settings of ``--preset``: a built-in preset, else a user preset of the presets file.

    The file is ``--presets-file``, else the one the server uses with the same environment
    (:func:`pam_control.userpresets.default_presets_path`). A given ``--presets-file`` must
    exist; the default one may be absent (no user presets).

    Raises
    ------
    ArgError
        An unknown name (the message lists every preset there is), a user preset that no longer
        validates, or a ``--presets-file`` that does not exist.
    OSError
        The presets file exists but is not one (exit status 1, as for any file error).
    """
    from pathlib import Path

    from ..controllers import GainError
    from ..userpresets import PresetsFileError, default_presets_path, resolve_preset

    path = args.presets_file
    if path is not None and not Path(path).is_file():
        raise ArgError(f"argument --presets-file: no presets file at {path}")
    if path is None:
        path = default_presets_path()
    try:
        cfg, _source = resolve_preset(args.preset, path)
    except GainError as exc:
        raise ArgError(f"argument --preset: {exc}") from None
    except PresetsFileError as exc:
        raise OSError(str(exc)) from None
    return cfg


class _Null:
    """``none`` on the command line: set a nullable field to null (off / derived)."""

    def __repr__(self) -> str:
        return "none"


NULL = _Null()


def _field_value(text: str) -> float | _Null:
    """A controller field's value on the command line: a number, or ``none``/``null``."""
    if text.lower() in ("none", "null"):
        return NULL
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (or none)") from None


def add_controller_args(p: argparse.ArgumentParser, grids: bool = False) -> None:
    """``--controller``, ``--preset`` and one option per controller field, from the registry.

    The options are generated from the kinds' :class:`~pam_control.controllers.Param` records
    (``--k-sw``, ``--lam``, ``--slew-v-per-s`` ...); a field that is not the chosen kind's is
    refused with a message, and bounds are checked by the settings themselves.
    """
    from ..controllers import all_params

    p.add_argument(
        "--controller",
        choices=_kinds(),
        default=None,
        help="controller kind (default asmc, or the preset's)",
    )
    add_preset_args(p)
    for prm in all_params().values():
        opt = "--" + prm.name.replace("_", "-")
        unit = f" ({prm.unit})" if prm.unit else ""
        if prm.type == "choice":
            p.add_argument(opt, choices=prm.choices, default=None, help=prm.doc)
        elif grids:
            p.add_argument(
                opt, type=grid, default=None, help=f"{prm.doc}{unit}: LO:HI:N or one value"
            )
        else:
            p.add_argument(opt, type=_field_value, default=None, help=f"{prm.doc}{unit}")


def base_controller(args: argparse.Namespace) -> Any:
    """The settings the controller options start from: ``--preset``'s, else the defaults of
    ``--controller``'s kind (``asmc`` when neither is given).

    Raises
    ------
    ArgError
        ``--controller`` contradicting ``--preset``, or as :func:`preset_from_args`.
    """
    if args.preset is not None:
        base = preset_from_args(args)
        if args.controller is not None and args.controller != base.kind:
            raise ArgError(
                f"argument --controller: preset {args.preset!r} is a {base.kind!r} controller"
            )
        return base
    from ..controllers import spec

    return spec(args.controller or "asmc").default_config()


def controller_from_args(args: argparse.Namespace) -> Any:
    """The controller settings the options ask for (``--preset``, ``--controller``, fields).

    Raises
    ------
    ArgError
        Naming the option and its bounds, for a value out of bounds, a field the kind does not
        have, or ``--controller`` contradicting ``--preset``.
    """
    from ..controllers import GainError, all_params, patch_config

    try:
        base = base_controller(args)
        changes: dict[str, Any] = {}
        for name in all_params():
            v = getattr(args, name, None)
            if v is not None:
                changes[name] = None if v is NULL else v
        given = {n for n, v in changes.items() if v is not None}
        if base.kind in ("asmc", "smc") and "mode" not in changes and args.preset is None:
            changes["mode"] = "paper"
        cfg = patch_config(base, changes)
    except GainError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    refuse_inactive(cfg, given)
    return cfg


def refuse_inactive(cfg: Any, given: Iterable[str]) -> None:
    """Refuse a controller field given on the command line that ``cfg`` would not use.

    Raises
    ------
    ArgError
        ``argument --FIELD: <why it would be ignored>`` for the first such field (in the kind's
        field order), e.g. ``--boundary-layer`` in the paper's mode.
    """
    inactive = cfg.inactive_fields()
    given = set(given)
    for name in cfg.field_names():
        if name in given and name in inactive:
            raise ArgError(
                f"argument --{name.replace('_', '-')}: {inactive[name]}; a {cfg.kind} "
                "controller here would ignore it"
            )


def add_noise_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant-noise-deg",
        type=bounded_float(0.0, 10.0),
        default=None,
        help="potentiometer noise of the simulated plant, deg (1 sigma) [0, 10] (default: the "
        "plant's own, 0.05 for every plant)",
    )


def check_load_at(args: argparse.Namespace) -> None:
    if args.load_at is not None and args.load_kg == 0.0:
        raise ArgError("argument --load-at: a load step needs --load-kg > 0 (the load is 0 kg)")


def add_common_run_args(p: argparse.ArgumentParser, plants: Sequence[str]) -> None:
    p.add_argument("--plant", choices=plants, default="arx", help="simulated rig (default arx)")
    p.add_argument("--reference", choices=REF_KINDS, default="pure-sine")
    p.add_argument("--freq", type=FREQ, default=0.1, help="reference frequency, Hz [0.01, 5]")
    p.add_argument(
        "--load-kg", type=bounded_float(0.0, 20.0), default=0.0, help="load mass, kg [0, 20]"
    )
    p.add_argument(
        "--load-at",
        type=bounded_float(0.0),
        default=None,
        help="time of the load step, s (default: load present from the start)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    add_noise_arg(p)


def write_json(path: str | None, records: Any) -> None:
    """Write ``records`` as indented JSON to ``path`` (nothing when None)."""
    if path:
        with open(path, "w") as fh:
            json.dump(records, fh, indent=1, default=_json_default)


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dask_address(text: str) -> str:
    """``--dask``: ``local`` or ``tcp://HOST:PORT``."""
    host, _, port = text.removeprefix("tcp://").rpartition(":")
    if text == "local" or (text.startswith("tcp://") and host and port.isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not 'local' or tcp://HOST:PORT")


def fail(message: str) -> int:
    raise ArgError(message)
