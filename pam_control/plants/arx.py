"""The Table I model as a plant, with the disturbances a rig has.

State update (eq. 3): ``y_{k+1} = -a1 y_k - a2 y_{k-1} + b1 u_k + b2 u_{k-1} + p_{k+1}``.

**Load.** A mass m hanging from the pulley by a cable pulls with the gravity torque
``tau_L = m g R`` (R the pulley radius). The muscles answer a command u (V) with the pressure
change ``dP = u / k0`` in each (eq. 1, 2), a net force ``2 (dF/dP) dP`` and the torque
``2 (dF/dP) R u / k0``. The load therefore acts exactly like an input offset

``d_L = -m g k0 / (2 dF/dP)``  volts (R cancels),

entering eq. (3) through the same input polynomial: ``p_{k+1} = b1 d_L,k + b2 d_L,k-1`` (a constant
load gives ``p = (b1 + b2) d_L`` and an open-loop offset of ``K d_L`` degrees). With
``dF/dP = 500 N/MPa`` -- a FESTO DMSP-10 class muscle at about 10 % contraction (about 1050 N/MPa
at zero contraction falling to zero at about 25 %, Festo DMSP datasheet force curves) -- this is
0.098 V/kg: 5 kg offsets the open-loop angle by about -13.6 deg and needs 0.49 V of the +/-2 V
authority; 20 kg takes almost all of it. The load's added inertia is ignored here (the twin has it).

**Mismatch.** With a seed, the true plant's (a1, a2, b1, b2) are drawn uniformly within
``mismatch`` times Table I's +/- bounds; since those bounds span unstable plants (docs/design.md
section 4), draws are rejected until the plant is stable with a DC gain between 0.5 and 2 times
Table I's.

**Noise.** Seeded Gaussian potentiometer noise on the reading (deg), not fed into the dynamics.

**One definition.** :func:`arx_step` is eq. (3) with the load, written once: its arithmetic has no
branch and no ``math`` call, so the same expression advances one run on Python floats
(:meth:`ArxPlant.write`) and many runs on numpy arrays
(:func:`pam_control.simulate.simulate_batch`).
The call costs under 100 ns a tick over an inlined copy, 4 % of a live tick
(``benchmarks/bench_batch.py``).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from ..model import PAPER_MODEL, PAPER_MODEL_STD, ArxModel
from ..valves import K0_V_PER_MPA
from .base import PlantBase

__all__ = ["LOAD_V_PER_KG", "ArxPlant", "arx_step", "draw_mismatch", "load_offset_v"]

F = TypeVar("F", float, NDArray[np.float64])

G_M_S2 = 9.80665
#: Muscle force per pressure (N/MPa) of a DMSP-10 class muscle near its working contraction.
DF_DP_N_PER_MPA = 500.0
#: Input-equivalent voltage of 1 kg of load (V/kg); see the module docstring.
LOAD_V_PER_KG = G_M_S2 * K0_V_PER_MPA / (2.0 * DF_DP_N_PER_MPA)

_NOISE_BLOCK = 4096


def load_offset_v(mass_kg: float) -> float:
    """Input-equivalent offset (V) of a hanging load of ``mass_kg`` (negative: it pulls down)."""
    return -LOAD_V_PER_KG * mass_kg


def arx_step(
    y: F,
    y_prev: F,
    u: F,
    u_prev: F,
    d: float,
    d_prev: float,
    a1: F | float,
    a2: F | float,
    b1: F | float,
    b2: F | float,
) -> tuple[F, F]:
    """Eq. (3) with the load's input-side offset: one tick of an ARX(2, 2) plant.

    Every argument is a Python float (one run) or a numpy array across runs (a batch); the
    arithmetic is the same for both, term for term, so the two paths agree bit for bit.

    Parameters
    ----------
    y, y_prev : float or ndarray
        theta_k and theta_{k-1} without noise (deg).
    u, u_prev : float or ndarray
        u_k and u_{k-1} (V).
    d, d_prev : float
        The load's input-equivalent offset at ticks k and k - 1 (V, :func:`load_offset_v`).
    a1, a2, b1, b2 : float or ndarray
        The true plant's coefficients.

    Returns
    -------
    y_next : float or ndarray
        theta_{k+1} (deg).
    p : float or ndarray
        p_{k+1} of eq. (3), the load's part (deg).

    Examples
    --------
    >>> arx_step(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.9, 0.9, 0.01, 0.01)
    (0.01, 0.0)
    """
    p = b1 * d + b2 * d_prev
    return -a1 * y - a2 * y_prev + b1 * u + b2 * u_prev + p, p  # type: ignore[return-value]


def draw_mismatch(
    seed: int, scale: float = 1.0, nominal: ArxModel = PAPER_MODEL, std: ArxModel = PAPER_MODEL_STD
) -> ArxModel:
    """Draw a stable true plant within ``scale`` times Table I's +/- bounds.

    Parameters
    ----------
    seed : int
        Seed of the draw.
    scale : float
        Multiple of the printed +/- (>= 0).
    nominal, std : ArxModel
        Centre and half-widths.

    Returns
    -------
    ArxModel
        A stable model with DC gain within [0.5, 2] times the nominal's.

    Raises
    ------
    ValueError
        If ``scale`` is negative or no acceptable draw is found in 10,000 tries.
    """
    if not (math.isfinite(scale) and scale >= 0.0):
        raise ValueError(f"mismatch scale must be >= 0 (got {scale})")
    rng = np.random.default_rng(seed)
    k0 = nominal.dc_gain()
    for _ in range(10_000):
        a = [c + scale * s * rng.uniform(-1.0, 1.0) for c, s in zip(nominal.a, std.a, strict=True)]
        b = [c + scale * s * rng.uniform(-1.0, 1.0) for c, s in zip(nominal.b, std.b, strict=True)]
        m = ArxModel(a=tuple(a), b=tuple(b), Ts=nominal.Ts)
        if m.is_stable() and 0.5 * k0 <= m.dc_gain() <= 2.0 * k0:
            return m
    raise ValueError("no stable draw within the bounds after 10,000 tries")


class ArxPlant(PlantBase):
    """Table I (or another ARX(2, 2)) model with load, mismatch and potentiometer noise.

    Parameters
    ----------
    model : ArxModel
        The true plant; Table I by default.
    load_kg : float
        Initial load mass (kg).
    noise_std_deg : float
        Potentiometer noise standard deviation (deg), >= 0.
    seed : int or None
        Seed of the noise; also of the mismatch draw when ``mismatch`` > 0.
    mismatch : float
        Scale of the parameter mismatch in multiples of Table I's +/- (0: none).
    theta0_deg : float
        Initial angle (deg).
    """

    name = "arx"
    simulated = True

    def __init__(
        self,
        model: ArxModel = PAPER_MODEL,
        load_kg: float = 0.0,
        noise_std_deg: float = 0.0,
        seed: int | None = None,
        mismatch: float = 0.0,
        theta0_deg: float = 0.0,
    ) -> None:
        super().__init__()
        if model.na != 2 or model.nb != 2:
            raise ValueError("ArxPlant needs an ARX(2, 2) model")
        if not (math.isfinite(noise_std_deg) and noise_std_deg >= 0.0):
            raise ValueError(f"noise_std_deg must be >= 0 (got {noise_std_deg})")
        if mismatch > 0.0:
            model = draw_mismatch(0 if seed is None else seed, mismatch, nominal=model)
        self.model = model
        self.Ts = model.Ts
        self.noise_std_deg = float(noise_std_deg)
        self.seed = seed
        self.theta0_deg = float(theta0_deg)
        self._initial_load = load_kg
        self.reset()

    def reset(self) -> None:
        """Rest state: y_0 = y_{-1} = theta0, u_{-1} = 0, the initial load, noise restarted."""
        self.set_load(self._initial_load)
        self._y = self.theta0_deg
        self._y_prev = self.theta0_deg
        self._u_prev = 0.0
        self._d_prev = load_offset_v(self._load_kg)
        self._p = 0.0
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []
        self._noise_i = 0

    @property
    def theta_true(self) -> float:
        """The angle without measurement noise (deg)."""
        return self._y

    @property
    def p_true(self) -> float:
        """p_k of eq. (3) in the current reading (deg)."""
        return self._p

    def read(self) -> float:
        """theta_k plus potentiometer noise (deg)."""
        if self.noise_std_deg == 0.0:
            return self._y
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        return self._y + self.noise_std_deg * n

    def write(self, u: float) -> None:
        """Apply u_k (V) and advance to tick k + 1."""
        a1, a2 = self.model.a
        b1, b2 = self.model.b
        d = -LOAD_V_PER_KG * self._load_kg
        y_next, p = arx_step(
            self._y, self._y_prev, u, self._u_prev, d, self._d_prev, a1, a2, b1, b2
        )
        self._y_prev = self._y
        self._y = y_next
        self._u_prev = u
        self._d_prev = d
        self._p = p
