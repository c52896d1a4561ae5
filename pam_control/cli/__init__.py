"""The ``pam-control`` command.

One module a command group: :mod:`.common` (the parser class, the bounded argument types, the
controller and preset options), :mod:`.simulate` (``simulate``, ``--from-run``), :mod:`.studies`
(``table3``, ``trend``, ``robustness``, ``ablation``), :mod:`.sweep`, :mod:`.tune`,
:mod:`.identify`, :mod:`.experiment`, and :mod:`.command` (the parser and :func:`main`, the
entry point). Commands that need the server (``serve``, ``rig``, ``runs``, ``presets``) are
registered by other packages through the ``pam_control.commands`` entry-point group, so this
package never imports the server; they use :class:`ArgError`, :func:`bounded_float` and
:func:`bounded_int` from here.

Importing this package imports no numerics: a sub-command's options are built when it is used
and its handler imports what it runs, so ``pam-control --help`` starts at once.

Bad arguments exit with status 2 and one line naming the argument and its bounds.
"""

from __future__ import annotations

from .command import build_parser, main
from .common import ArgError, bounded_float, bounded_int, refuse_inactive

__all__ = ["ArgError", "bounded_float", "bounded_int", "build_parser", "main", "refuse_inactive"]
