"""pam-control numerics: the ASMC/SMC of Dao et al. (ETASR 2023), plants, simulation, analysis.

Pure numerics: no web framework, no event loop, no wall clock. Time arrives as k / Ts.

The names below are re-exported lazily (PEP 562): ``import pam_control`` imports nothing else,
so a command that needs no numerics (``pam-control --help``, ``runs list``) does not pay for
numpy; ``pam_control.Trace`` imports :mod:`pam_control.simulate` on first use. A submodule is
reached the same way (``pam_control.loop`` after ``import pam_control``).

``pam_control.simulate`` is the function :func:`pam_control.simulate.simulate`, as it always
was, although the module of that name exists: importing the module (``from
pam_control.simulate import Trace``) does not rebind the package's attribute.
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING, Any

from .lazy import attach

if TYPE_CHECKING:
    from .controllers import TABLE2_GAINS, ControllerConfig, GainError, SlidingModeController
    from .loop import TRACE_COLUMNS, Sample, hold_tick, tick
    from .model import PAPER_MODEL, ArxModel, continuous, zoh
    from .references import Reference
    from .simulate import Simulator, Trace, simulate, simulate_batch

__version__ = "0.1.0"

__all__ = [
    "PAPER_MODEL",
    "TABLE2_GAINS",
    "TRACE_COLUMNS",
    "ArxModel",
    "ControllerConfig",
    "GainError",
    "Reference",
    "Sample",
    "Simulator",
    "SlidingModeController",
    "Trace",
    "__version__",
    "continuous",
    "hold_tick",
    "simulate",
    "simulate_batch",
    "tick",
    "zoh",
]

#: Each re-exported name and the module it lives in (the function ``simulate`` is the one of
#: the module ``pam_control.simulate``).
_HOME: dict[str, str] = {
    "TABLE2_GAINS": "controllers",
    "ControllerConfig": "controllers",
    "GainError": "controllers",
    "SlidingModeController": "controllers",
    "TRACE_COLUMNS": "loop",
    "Sample": "loop",
    "hold_tick": "loop",
    "tick": "loop",
    "PAPER_MODEL": "model",
    "ArxModel": "model",
    "continuous": "model",
    "zoh": "model",
    "Reference": "references",
    "Simulator": "simulate",
    "Trace": "simulate",
    "simulate": "simulate",
    "simulate_batch": "simulate",
}


__getattr__, __dir__ = attach(__name__, _HOME, __all__)


class _Package(types.ModuleType):
    """The package's module type: the submodule ``simulate`` does not replace the function."""

    def __setattr__(self, name: str, value: Any) -> None:
        # Importing a submodule binds it on its package; for ``simulate`` the package's name
        # is the function (resolved by __getattr__), so that binding is dropped.
        if name == "simulate" and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
