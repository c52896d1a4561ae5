"""System identification: excitation design and ARX(na, nb) least squares with standard errors.

This package turns input/output data of a rig -- run here on a simulated plant with a small
excitation around P0, or any :class:`~pam_control.simulate.Trace` (a trace CSV or a recorded run,
which the command ``pam-control identify`` in :mod:`pam_control.cli` reads) -- into the model the
controller is designed on (eq. 3 without p), with the paper's Table I presentation: coefficients
with +/- one standard error, the fit on held-out data, and the continuous equivalent (K, wn,
zeta). It raises ``ValueError`` for bad arguments or data and imports nothing above it.

Modules, each importing only those after it (an import-linter contract in pyproject.toml):

``run``
    :func:`identify_plant` (reset, settle, excite, fit) and :func:`identify_trace`.
``candidates``
    :func:`law_candidates`: the models a fit offers the law (the fit, its second-order
    equivalent), each checked by the one design rule; :func:`zoh_b_std`.
``excitation``
    :func:`design_excitation` (PRBS, multisine) and :func:`run_excitation` (the open-loop run).
``estimators``
    :func:`fit_arx` (equation-error ``"ls"`` and output-error ``"oe"`` least squares, why two:
    that module's docstring), :func:`simulate_arx` and the result, :class:`ArxFit`.

The names below are re-exported here, so ``from pam_control.identify import fit_arx`` is the way
to import them.
"""

from .candidates import law_candidates, zoh_b_std
from .estimators import METHODS, ArxFit, fit_arx, simulate_arx
from .excitation import EXCITATIONS, design_excitation, run_excitation
from .run import identify_plant, identify_trace

__all__ = [
    "EXCITATIONS",
    "METHODS",
    "ArxFit",
    "design_excitation",
    "fit_arx",
    "identify_plant",
    "identify_trace",
    "law_candidates",
    "run_excitation",
    "simulate_arx",
    "zoh_b_std",
]
