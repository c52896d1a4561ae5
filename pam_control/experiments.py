"""The older name of :mod:`pam_control.studies`: every name it had, re-exported.

The Table III grid, the gain sweep, the trend, robustness and ablation studies and their text
now live in :mod:`pam_control.studies` (one module a study, the formatting in
:mod:`pam_control.studies.report`), so that "experiment" can come to mean one thing, the
declarative runs of :mod:`pam_control.scenario`. Code that imports from here keeps working,
and so do ``PLANTS`` and ``make_plant``, re-exported from :mod:`pam_control.plants.registry`
for older callers. New code imports from :mod:`pam_control.studies`.
"""

from .plants.registry import PLANTS, make_plant
from .studies import (
    ABLATIONS,
    PAPER_TABLE3,
    ROBUST_CELLS,
    ROBUST_VARIANTS,
    SATURATING_REFERENCE,
    SWEEP_COSTS,
    SWEEP_W_DU_DEG_PER_V,
    SWEEP_W_SAT_DEG,
    TABLE3_CELLS,
    TREND_VARIANTS,
    ablation_study,
    default_duration_s,
    format_ablation,
    format_error_split,
    format_preset_table3,
    format_robustness,
    format_table3,
    format_trend_study,
    paper_lag_fit,
    plant_noise_deg,
    robustness_study,
    run_table3,
    sweep,
    sweep_cost,
    sweep_edges,
    sweep_figures,
    trend_study,
)
from .studies.table3 import _split as _split  # a test of the error split imports it from here

__all__ = [
    "ABLATIONS",
    "PAPER_TABLE3",
    "PLANTS",
    "ROBUST_CELLS",
    "ROBUST_VARIANTS",
    "SATURATING_REFERENCE",
    "SWEEP_COSTS",
    "SWEEP_W_DU_DEG_PER_V",
    "SWEEP_W_SAT_DEG",
    "TABLE3_CELLS",
    "TREND_VARIANTS",
    "ablation_study",
    "default_duration_s",
    "format_ablation",
    "format_error_split",
    "format_preset_table3",
    "format_robustness",
    "format_table3",
    "format_trend_study",
    "make_plant",
    "paper_lag_fit",
    "plant_noise_deg",
    "robustness_study",
    "run_table3",
    "sweep",
    "sweep_cost",
    "sweep_edges",
    "sweep_figures",
    "trend_study",
]
