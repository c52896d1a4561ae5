"""The models an identification offers the law: the fit as it is, and its second-order equivalent.

A plant with dead time fits ARX(2, 2) with a zero outside the unit circle (b1 < 0 < b2), which the
law cannot invert; the zero-order-hold model of the fit's continuous equivalent keeps the poles
and the static gain and is what the law can use. Both are checked by
:func:`pam_control.controllers.design.design_problems` (the one b1 rule).
"""

from __future__ import annotations

from typing import Any

from ..controllers.design import design_problems
from ..model import zoh
from .estimators import ArxFit

__all__ = ["law_candidates", "zoh_b_std"]


def zoh_b_std(fit: ArxFit) -> list[float] | None:
    """Standard errors of ``zoh(K, wn, zeta).b`` (deg/V), propagated from those of K, wn, zeta.

    First order (central differences), the correlations of K, wn, zeta ignored; None when the
    fit has no standard errors of its continuous equivalent.
    """
    stds = (fit.K_std, fit.wn_std, fit.zeta_std)
    if fit.K is None or fit.wn is None or fit.zeta is None or any(v is None for v in stds):
        return None
    x0 = [fit.K, fit.wn, fit.zeta]
    var = [0.0, 0.0]
    for i, sd in enumerate(stds):
        assert sd is not None
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = list(x0), list(x0)
        xp[i] += h
        xm[i] -= h
        bp = zoh(xp[0], xp[1], xp[2], fit.Ts).b
        bm = zoh(xm[0], xm[1], xm[2], fit.Ts).b
        for j in range(2):
            var[j] += ((bp[j] - bm[j]) / (2 * h) * sd) ** 2
    return [v**0.5 for v in var]


def law_candidates(fit: ArxFit, run_id: int | None = None) -> list[dict[str, Any]]:
    """The models an identification offers the law, each with ``valid``, ``problems``, ``warnings``.

    ``fit``: the ARX(2, 2) least-squares model as fitted. ``second_order``: ``zoh(K, wn, zeta)``,
    the zero-order-hold model of the fit's continuous equivalent -- the same poles, no dead time,
    Table I's very form. A plant with dead time fits ARX(2, 2) with a zero outside the unit circle
    (b1 < 0 < b2), which the law cannot invert; its second-order model keeps what the fit knows
    well (the poles and the static gain) and is what the law can use. Its b_std is
    :func:`zoh_b_std`. Each is checked by
    :func:`pam_control.controllers.design_problems`.

    Parameters
    ----------
    fit : ArxFit
        The identified model.
    run_id : int, optional
        The recorded run it came from (named in ``source``).

    Returns
    -------
    list of dict
        ``{"name": "fit" | "second_order", "model": {a, b, Ts, source, ...}, "valid",
        "problems", "warnings"}``; the raw fit first.
    """
    src = "identified" if run_id is None else f"identified (run {run_id})"
    na, nb = len(fit.a), len(fit.b)
    if (na, nb) != (2, 2):
        return [
            {
                "name": "fit",
                "model": {"a": fit.a, "b": fit.b, "Ts": fit.Ts, "source": src},
                "valid": False,
                "problems": [f"model: the law needs ARX(2, 2), this fit is ({na}, {nb})"],
                "warnings": [],
            }
        ]
    out: list[dict[str, Any]] = []
    problems, warnings = design_problems(fit.a, fit.b, fit.b_std)
    base = {"K_std": fit.K_std, "wn_std": fit.wn_std, "zeta_std": fit.zeta_std}
    out.append(
        {
            "name": "fit",
            "model": {
                "a": fit.a,
                "b": fit.b,
                "Ts": fit.Ts,
                "source": src,
                "a_std": fit.a_std,
                "b_std": fit.b_std,
                **base,
                "fit_percent": fit.fit_percent,
                "run_id": run_id,
            },
            "valid": not problems,
            "problems": problems,
            "warnings": warnings,
        }
    )
    if fit.K is not None and fit.wn is not None and fit.zeta is not None:
        m2 = zoh(fit.K, fit.wn, fit.zeta, fit.Ts)
        b_std = zoh_b_std(fit)
        p2, w2 = design_problems(list(m2.a), list(m2.b), b_std)
        out.append(
            {
                "name": "second_order",
                "model": {
                    "a": list(m2.a),
                    "b": list(m2.b),
                    "Ts": m2.Ts,
                    "source": src + ", second order",
                    "a_std": fit.a_std,
                    "b_std": b_std,
                    "K": fit.K,
                    "wn": fit.wn,
                    "zeta": fit.zeta,
                    **base,
                    "run_id": run_id,
                },
                "valid": not p2,
                "problems": p2,
                "warnings": w2,
            }
        )
    return out
