"""Calibration of the physics twin on identification, as the paper's Table I was made.

The twin (:mod:`pam_control.plants.twin`) is a plant; identifying it is a use of the plant, so
the loop that identifies the twin and corrects its parameters sits here, above both
:mod:`pam_control.identify` and :mod:`pam_control.plants` in the import layers (see
``docs/design.md``). :data:`pam_control.plants.twin.DEFAULT_PARAMS` and
:data:`pam_control.plants.twin.ITV2030_PARAMS` hold this module's results, rounded, and
``docs/twin.md`` section 3 has the argument and the figures::

    uv run python -c "from pam_control.calibration import calibrate; calibrate(verbose=True)"
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .identify import identify_plant
from .model import TABLE1_K_WN_ZETA
from .plants.twin import (
    DEFAULT_PARAMS,
    TwinParams,
    TwinPlant,
    joint_stiffness_nm_per_rad,
    static_gain_radius_m,
)

__all__ = ["calibrate"]


def calibrate(
    base: TwinParams = DEFAULT_PARAMS,
    target: tuple[float, float, float] = TABLE1_K_WN_ZETA,
    seeds: tuple[int, ...] = (0, 1),
    iterations: int = 10,
    verbose: bool = False,
    tol: float = 2e-4,
) -> TwinParams:
    """Calibrate pulley radius, inertia and damping on identification, as the paper's model was.

    Table I is an identification result on the real rig (reference [17]): what the twin must
    reproduce is what identification *sees* around P0, not the bare joint. Starting from the
    closed-form radius for the static gain and inertia/damping for (wn, zeta) of the bare joint,
    each iteration runs :func:`pam_control.identify.identify_plant` (default settings: 60 s,
    +/- 0.3 V, output error) with a PRBS and a multisine for every seed, averages the identified
    (K, wn, zeta) and corrects multiplicatively ``R *= K_id / K``, ``J' = J (wn_id / wn)^2``,
    ``c *= (zeta / zeta_id) sqrt(J' / J)`` (for the bare joint K ~ 1/R, wn ~ J^-1/2 and
    zeta ~ c J^-1/2). It converges within ``tol`` (0.02 %) in five iterations; ~20 s.
    :data:`~pam_control.plants.twin.DEFAULT_PARAMS` holds the result for the defaults (rounded),
    and a test re-identifies it.

    Parameters
    ----------
    base : TwinParams
        The parameters to start from; all but ``pulley_radius_m`` (m), ``inertia_kgm2``
        (kg m^2) and ``viscous_nms`` (N m s/rad) are kept.
    target : tuple of float
        ``(K [deg/V], wn [rad/s], zeta [-])`` identification should give (Table I's by default).
    seeds : tuple of int
        Seeds of the plant noise and of the excitations; two identifications per seed.
    iterations : int
        Most correction steps.
    verbose : bool
        Print one line per iteration.
    tol : float
        Stop once the identified K, wn and zeta are each within this relative distance of
        ``target`` (after that iteration's correction); 0 runs all ``iterations``.

    Returns
    -------
    TwinParams
        ``base`` with ``pulley_radius_m``, ``inertia_kgm2`` and ``viscous_nms`` replaced.

    Raises
    ------
    RuntimeError
        If an identification has no continuous second-order equivalent.
    """
    K_t, wn_t, z_t = target
    p = replace(base, pulley_radius_m=static_gain_radius_m(base, K_t))
    k_th = joint_stiffness_nm_per_rad(p)
    J = k_th / wn_t**2
    p = replace(p, inertia_kgm2=J, viscous_nms=2.0 * z_t * wn_t * J)
    for it in range(iterations):
        res = []
        for seed in seeds:
            for exc in ("prbs", "multisine"):
                fit, _ = identify_plant(TwinPlant(params=p, seed=seed), exc, seed=seed)
                if fit.K is None or fit.wn is None or fit.zeta is None:
                    raise RuntimeError(f"identification has no (K, wn, zeta) at iteration {it}")
                res.append((fit.K, fit.wn, fit.zeta))
        K_id, wn_id, z_id = (float(v) for v in np.mean(np.array(res), axis=0))
        if verbose:
            print(
                f"iteration {it}: R={p.pulley_radius_m:.5f} J={p.inertia_kgm2:.5f} "
                f"c={p.viscous_nms:.5f} -> K={K_id:.3f} wn={wn_id:.4f} zeta={z_id:.4f}"
            )
        done = all(abs(v / t - 1.0) < tol for v, t in ((K_id, K_t), (wn_id, wn_t), (z_id, z_t)))
        J_new = p.inertia_kgm2 * (wn_id / wn_t) ** 2
        c_new = p.viscous_nms * (z_t / z_id) * math.sqrt(J_new / p.inertia_kgm2)
        p = replace(
            p,
            pulley_radius_m=p.pulley_radius_m * K_id / K_t,
            inertia_kgm2=J_new,
            viscous_nms=c_new,
        )
        if done:
            break
    return p
