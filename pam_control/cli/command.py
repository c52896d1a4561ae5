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
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points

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
    for ep in entry_points(group="pam_control.commands"):
        try:
            register = ep.load()
        except (ImportError, AttributeError) as exc:  # a plugin not (yet) available
            msg = f"unavailable: {exc}"
            q = sub.add_parser(ep.name, help=msg)
            q.set_defaults(func=lambda _a, m=msg: fail(m))
            continue
        register(sub)
    return parser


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
