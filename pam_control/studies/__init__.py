"""The offline studies of the paper's controllers, apart from their report.

One module a study: :mod:`.table3` (the paper's Table III grid and numbers), :mod:`.sweeps`
(gain grids over any controller's fields), :mod:`.trend` (Table III's pure-sine rows on
variants of the twin), :mod:`.robustness` (one controller on twins with noise, dead time, gain
and load), :mod:`.ablation` (the hardware ASMC with one part removed at a time); each returns
records (plain dicts). :mod:`.report` turns each study's records into the table the commands
print. ``pam_control.experiments`` is the older name of this package (an alias module).
"""

from .ablation import ABLATIONS, SATURATING_REFERENCE, ablation_study
from .report import (
    format_ablation,
    format_error_split,
    format_preset_table3,
    format_robustness,
    format_table3,
    format_trend_study,
)
from .robustness import ROBUST_CELLS, ROBUST_VARIANTS, robustness_study
from .sweeps import (
    SWEEP_COSTS,
    SWEEP_W_DU_DEG_PER_V,
    SWEEP_W_SAT_DEG,
    sweep,
    sweep_cost,
    sweep_edges,
    sweep_figures,
)
from .table3 import (
    PAPER_TABLE3,
    TABLE3_CELLS,
    default_duration_s,
    paper_lag_fit,
    plant_noise_deg,
    run_table3,
)
from .trend import TREND_VARIANTS, trend_study

__all__ = [
    "ABLATIONS",
    "PAPER_TABLE3",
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
