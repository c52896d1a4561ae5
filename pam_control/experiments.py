"""The older name of :mod:`pam_control.studies`: every name it had, re-exported.

The Table III grid, the gain sweep, the trend, robustness and ablation studies and their text
now live in :mod:`pam_control.studies` (one module a study, the formatting in
:mod:`pam_control.studies.report`), so that "experiment" can come to mean one thing, the
declarative runs of :mod:`pam_control.scenario`. Code that imports from here keeps working,
and so do ``PLANTS`` and ``make_plant``, re-exported from :mod:`pam_control.plants.registry`
for older callers. New code imports from :mod:`pam_control.studies`.
"""

from . import studies
from .plants.registry import PLANTS, make_plant
from .studies import *  # noqa: F403 (every name of the package, as its __all__ lists them)
from .studies.table3 import _split as _split  # a test of the error split imports it from here

__all__ = [*studies.__all__, "PLANTS", "make_plant"]
