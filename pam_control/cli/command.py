"""The ``pam-control`` parser and its entry point.

The offline commands are this package's modules, one a command group; each declares its
sub-commands in ``COMMANDS`` (name, help, ``populate``), and ``populate`` adds the options only
when that sub-command is used, so nothing their choices come from is imported before. Commands
that need the server (``serve``, ``rig``, ``runs``, ``presets``) are registered by other
packages through the ``pam_control.commands`` entry-point group -- each entry point is a
function ``register(subparsers) -> None`` that adds a sub-parser with
``set_defaults(func=handler)``, ``handler(args) -> int`` -- so this package never imports the
server.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, cast

from . import experiment, identify, simulate, studies, sweep, tune
from .common import ArgError, Parser, fail

__all__ = ["build_parser", "main"]

#: The command modules, in the order ``pam-control --help`` lists their commands.
GROUPS = (simulate, studies, sweep, experiment, identify, tune)

#: The first line of the package's docstring: the parser's description.
DESCRIPTION = "The ``pam-control`` command."


def build_parser() -> argparse.ArgumentParser:
    """The full parser, with plugin commands from the ``pam_control.commands`` entry points."""
    parser = Parser(prog="pam-control", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for group in GROUPS:
        for name, cmd in group.COMMANDS.items():
            sub.add_parser(name, help=cmd.help, populate=cmd.populate)
    for name, target in plugin_entry_points("pam_control.commands"):
        try:
            register = _load(target)
        except (ImportError, AttributeError) as exc:  # a plugin not (yet) available
            msg = f"unavailable: {exc}"
            q = sub.add_parser(name, help=msg)
            q.set_defaults(func=lambda _a, m=msg: fail(m))
            continue
        register(sub)
    return parser


def plugin_entry_points(group: str) -> list[tuple[str, str]]:
    """``(name, "module:attr")`` of each entry point in ``group``; the first on ``sys.path`` wins.

    Read from the installed distributions' ``entry_points.txt`` (``*.dist-info``,
    ``*.egg-info`` on ``sys.path``), the file ``importlib.metadata.entry_points`` reads, in the
    same order: importing ``importlib.metadata`` (email, zipfile, csv, ...) was half of what
    ``pam-control --help`` imported, for this one lookup (``benchmarks/bench_startup.py``).
    """
    found: dict[str, str] = {}
    for base in sys.path:
        try:
            entries = sorted(os.scandir(base or "."), key=lambda d: d.name)
        except OSError:
            continue
        for d in entries:
            if not d.name.endswith((".dist-info", ".egg-info")):
                continue
            try:
                with open(os.path.join(d.path, "entry_points.txt"), encoding="utf-8") as f:
                    text = f.read()
            except OSError:
                continue
            section = None
            for raw in text.splitlines():
                line = raw.strip()
                if not line or line.startswith(("#", ";")):
                    continue
                if line.startswith("["):
                    section = line.strip("[]").strip()
                elif section == group and "=" in line:
                    name, _, value = line.partition("=")
                    found.setdefault(name.strip(), value.split("[", 1)[0].strip())
    return list(found.items())


def _load(target: str) -> Callable[[Any], None]:
    """``"module:attr.sub"`` -> that object (what ``EntryPoint.load`` does)."""
    module, _, attrs = target.partition(":")
    obj: Any = importlib.import_module(module.strip())
    for attr in filter(None, attrs.strip().split(".")):
        obj = getattr(obj, attr)
    return cast("Callable[[Any], None]", obj)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``pam-control``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status: int = args.func(args)
    except ArgError as exc:
        print(f"pam-control {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"pam-control {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return status
