"""Which design models a law can use: one rule for b1, and the checks of a model switch.

Every law is designed on an ARX(2, 2) model (eq. 3). The sliding-mode law (eq. 11) inverts it one
step ahead, solving the model's prediction of ``y_{k+1}`` for ``u_k``: it divides by b1 and
carries ``-b2 u_{k-1}`` over. :func:`check_design_model` is what every law's constructor and
``set_model`` enforce (ARX(2, 2), ``|b1| >= B1_MIN``); :func:`design_problems` is the full
check of a model offered to the loop (``PUT /api/model``, an identification's candidates), which
adds what makes the inversion diverge: unstable poles, b1 within its standard error of zero, a
zero on or outside the unit circle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..model import ArxModel

__all__ = ["B1_MIN", "b1_problem", "check_design_model", "design_problems", "pole_radius"]

#: Smallest |b1| (deg/V) a law accepts: the law divides by b1, so u ~ K_sw / b1. The paper's
#: b1 is 0.0126; 1e-3 is 8 % of it, where K_sw = 0.5 already asks for 500 V.
B1_MIN = 1.0e-3


def b1_problem(b1: float) -> str | None:
    """Why ``b1`` (deg/V) is refused (``|b1| < B1_MIN``), or None.

    Examples
    --------
    >>> b1_problem(0.0126) is None
    True
    >>> b1_problem(0.0)
    'b1 must be away from zero, |b1| >= 0.001 deg/V (got 0)'
    """
    if abs(b1) >= B1_MIN:
        return None
    return f"b1 must be away from zero, |b1| >= {B1_MIN} deg/V (got {b1:.6g})"


def check_design_model(model: ArxModel) -> None:
    """The design-model rule every law shares: ARX(2, 2) with b1 away from zero.

    Parameters
    ----------
    model : ArxModel
        The model a law is to be designed on.

    Raises
    ------
    ValueError
        If the model is not ARX(2, 2) or ``|b1| < B1_MIN`` (:func:`b1_problem`).
    """
    if model.na != 2 or model.nb != 2:
        raise ValueError(f"the law needs an ARX(2, 2) model, got na={model.na}, nb={model.nb}")
    why = b1_problem(model.b[0])
    if why is not None:
        raise ValueError(why)


def pole_radius(a: Sequence[float]) -> float:
    """Largest |z| of the roots of ``z^n + a1 z^(n-1) + ... + an``; inf if not computable."""
    import numpy as np  # here: the controllers import without numpy (pam-control runs list)

    with np.errstate(all="ignore"):
        try:
            r = np.abs(np.roots([1.0, *a]))
        except (ValueError, np.linalg.LinAlgError):
            return math.inf
    return float(np.max(r)) if r.size and np.all(np.isfinite(r)) else math.inf


def design_problems(
    a: Sequence[float], b: Sequence[float], b_std: Sequence[float] | None = None
) -> tuple[list[str], list[str]]:
    """Check an ARX(2, 2) design model for the law; returns ``(problems, warnings)``.

    Parameters
    ----------
    a : sequence of float
        ``[a1, a2]``.
    b : sequence of float
        ``[b1, b2]`` (deg/V).
    b_std : sequence of float, optional
        One standard error of b1, b2 (deg/V), when known.

    Returns
    -------
    problems : list of str
        Why the model is refused, each ``"field: why"``: ``|b1| < B1_MIN``
        (:func:`b1_problem`); b1 within two standard errors of zero; a pole on or outside the
        unit circle; ``|b2 / b1| >= 1`` -- the model's zero ``-b2/b1`` is then on or outside the
        unit circle (non-minimum phase), the law's command recursion
        ``u_k = (... - b2 u_{k-1}) / b1`` is unstable and the command diverges into saturation
        (docs/design.md section 4). An ARX(2, 2) fit of a plant with dead time (the twin, a real
        rig) typically lands there: b1 < 0 < b2 with b2 > |b1|.
    warnings : list of str
        Accepted, but said: ``0.95 <= |b2/b1| < 1``, the command rings with alternating sign
        (Table I's 0.984 does).

    Examples
    --------
    >>> design_problems([-1.9567, 0.9576], [0.0126, 0.0124])[0]
    []
    """
    problems: list[str] = []
    warnings: list[str] = []
    b1, b2 = b[0], b[1]
    why = b1_problem(b1)
    if why is not None:
        problems.append(f"b: {why}")
    elif b_std is not None and abs(b1) <= 2.0 * b_std[0]:
        problems.append(f"b: b1 = {b1:.6g} is within two standard errors ({b_std[0]:.3g}) of zero")
    a1, a2 = a
    # Jury's test for z^2 + a1 z + a2: no square roots, so no overflow for absurd coefficients.
    if not (abs(a2) < 1.0 and abs(a1) < 1.0 + a2):
        problems.append(
            f"a: the poles must lie inside the unit circle (largest |z| = {pole_radius(a):.6g})"
        )
    if why is None:
        ratio = abs(b2 / b1)
        if ratio >= 1.0:
            problems.append(
                f"b: |b2/b1| must be < 1 (got {ratio:.4g}): the model's zero at {-b2 / b1:.4g} "
                "is outside the unit circle (non-minimum phase, e.g. dead time), so the law's "
                "command recursion u_k = (... - b2 u_(k-1)) / b1 diverges"
            )
        elif ratio >= 0.95:
            warnings.append(
                f"|b2/b1| = {ratio:.4g}: the law's command rings with alternating sign "
                f"(its recursion has a pole at {-b2 / b1:.4g})"
            )
    return problems, warnings
