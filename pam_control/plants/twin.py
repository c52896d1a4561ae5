"""The physics twin of the antagonistic PAM rig: muscles, valves, hysteresis, joint, potentiometer.

This module is the simulated rig that behaves like hardware, behind the same plant interface as the
ARX plant (:class:`pam_control.plants.base.PlantBase`), so the dashboard, the studies and gain
tuning run against something with the real rig's large-signal behaviour: valve range and flow
limits, pressure hysteresis, friction, end stops, a switchable load, a quantised noisy sensor.
How it is built and calibrated, with sources, is in ``docs/twin.md``; the numbers are here.

Chain, per muscle i (1 = agonist, pulls theta positive; 2 = antagonist), integrated with
``n_sub`` sub-steps per Ts (default 5: 1 kHz), Heun's second-order method for the joint and the
exact update of the regulators' pressure response:

1. **Command.** Eq. (2): ``u_i = u0 +/- u`` (V), clamped to 0-5 V; set pressure
   ``u_i / k0`` clamped to the ITV2030-212S output range 0.005-0.5 MPa
   (:mod:`pam_control.valves`).
2. **Dead time** ``dead_time_s`` (pilot valve and tubing transport) on the command; 0 by
   default, because Table I admits none (below, and ``docs/twin.md`` section 3).
3. **Dead band** ``dead_band_mpa`` (the regulator's sensitivity): the set point the regulator acts
   on moves only when the command leaves a band of +/- ``dead_band_mpa`` around it (a play
   operator, rate-independent).
4. **Flow-limited pressure response** (:func:`valve_step`): the regulator's main valve opens in
   proportion to the pressure error, fully beyond ``prop_band_mpa``; fully open, the pressure
   moves at the rate the valve's flow allows (:func:`valve_flow_rate_mpa_s`): a sonic-conductance
   (ISO 6358) flow from the supply (``supply_mpa``) or to the atmosphere, with critical pressure
   ratio ``flow_critical_ratio``, into a fixed muscle volume. So a small step is a fast first-order
   response (``prop_band / rate``, tens of microseconds), a large step a ramp (``dP / rate``,
   milliseconds), and exhausting is slower than filling (the exhaust flow scales with the
   muscle's own absolute pressure and chokes off near the atmosphere). The pressure is advanced
   exactly over each sub-step (ramp, then exponential), and the joint sees its sub-step mean.
5. **Hysteresis** (Prandtl-Ishlinskii): the force-generating pressure is
   ``P_eff = w0 P + sum_j w_j play_{r_j}(P)``, ``w0 = 1 - sum_j w_j``, three play operators per
   muscle. Rate-independent and unconditionally stable (a play is a clamp).
6. **Muscle force** (Tondu and Lopez, 2000, with the end-effect factor k):
   ``F = A0 P_eff [a (1 - k eps)^2 - b]``, ``a = 3 / tan^2(alpha0)``, ``b = 1 / sin^2(alpha0)``,
   ``F >= 0`` (a muscle cannot push). Contractions ``eps_1 = eps0 + R theta / L0``,
   ``eps_2 = eps0 - R theta / L0`` (theta in rad).
7. **Joint**: ``(J + m R^2) theta'' = R (F1 - F2) - m g R - c theta' - tau_c tanh(theta'/w_s)``
   with end stops at +/- ``theta_stop_deg`` (inelastic); Heun's method with the muscle forces of
   the sub-step mean effective pressures.
8. **Potentiometer**: Gaussian noise ``noise_std_deg`` then quantisation to the myRIO's 12-bit
   ADC over the pot's ``pot_range_deg`` electrical angle.

**Why the valves are this fast.** Table I has b1 = 0.0126 ~ b2 = 0.0124 > 0, which is what the
zero-order hold of a delay-free second-order joint gives at 5 ms (b2/b1 = 0.986,
:func:`pam_control.model.zoh`). Any lag between command and force moves weight from b1 to b2.
Measured on this twin (PRBS identification, seed 0): as calibrated b1 = 0.01155, b2 = 0.01359;
with 1 ms of dead time added b1 = 0.0065, 2 ms 0.0017, 5 ms -0.013; with a third of the flow
(50 MPa/s) 0.0082. So the valves have no dead time and a flow capacity that completes an
identification step (0.03 MPa) in a fraction of a millisecond, while a full swing (0.2 to
0.006 MPa, the bang-bang command) takes 5-8 ms. ``docs/twin.md`` section 3 has the argument and
the figures.

**Calibration** (:func:`pam_control.calibration.calibrate`, a layer above this one). The muscle
data fix ``A0, a, b, k``; the rest contraction ``eps0`` is where ``dF/dP = 500 N/MPa`` (the value
the ARX plant's load reasoning uses, so both plants see the same load offset of 0.098 V/kg). The
valve parameters are fixed (above). Pulley radius, inertia and viscous damping are then set so
that the twin, identified as the paper's Table I was (ARX(2, 2) least squares on a small
excitation around P0, :mod:`pam_control.identify`), gives K = 27.8 deg/V, wn = 6.06 rad/s,
zeta = 0.714.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..model import PAPER_MODEL
from ..valves import K0_V_PER_MPA, P0_MPA, U0_V, VALVE_MAX_MPA, VALVE_MAX_V, VALVE_MIN_MPA
from .arx import DF_DP_N_PER_MPA, G_M_S2
from .base import PlantBase

__all__ = [
    "DEFAULT_PARAMS",
    "ITV2030_PARAMS",
    "P_ATM_MPA",
    "TwinParams",
    "TwinPlant",
    "joint_stiffness_nm_per_rad",
    "muscle_force_n",
    "static_gain_radius_m",
    "static_torque_nm",
    "valve_flow_rate_mpa_s",
    "valve_step",
]

#: Atmospheric pressure (MPa, absolute); the valves' pressures are gauge.
P_ATM_MPA = 0.101325

_NOISE_BLOCK = 4096


@dataclass(frozen=True)
class TwinParams:
    """Physical parameters of the twin (SI unless the name says otherwise).

    Parameters
    ----------
    alpha0_deg : float
        Braid angle at rest length (deg). 20 deg: typical McKibben braid (Chou and Hannaford
        1996 measured 20-25 deg); with the values below it gives the DMSP-10's 630 N at 0.6 MPa
        with a 4.9 mm radius, close to its 5 mm inner radius.
    max_contraction : float
        Contraction at which the force vanishes (-). 0.25: Festo DMSP datasheet.
    f_max_n : float
        Force at zero contraction and ``f_max_p_mpa`` (N). 630 N at 0.6 MPa: DMSP-10 datasheet.
    f_max_p_mpa : float
        Pressure of ``f_max_n`` (MPa).
    length_m : float
        Nominal (rest) length L0 of each muscle (m): a DMSP-10-250.
    df_dp_rest_n_per_mpa : float
        dF/dP at the rest contraction (N/MPa); fixes ``eps0`` (same 500 N/MPa as the ARX plant).
    pulley_radius_m : float
        R (m); set by :func:`~pam_control.calibration.calibrate` for the static gain.
    inertia_kgm2 : float
        J of pulley and arm without load (kg m^2); set by
        :func:`~pam_control.calibration.calibrate`.
    viscous_nms : float
        c (N m s / rad); set by :func:`~pam_control.calibration.calibrate`.
    coulomb_nm : float
        Coulomb friction torque tau_c (N m) of bearings and pot.
    coulomb_speed_rad_s : float
        Speed scale w_s of the smoothed Coulomb friction (rad/s).
    theta_stop_deg : float
        End stops (deg).
    dead_time_s : float
        Valve dead time (s), rounded to whole sub-steps; 0 (Table I admits none).
    supply_mpa : float
        Supply pressure (MPa, gauge); above the valve's 0.5 MPa range (the regulator needs it).
    fill_rate_mpa_s : float
        Pressure rate of a fully open regulator filling the muscle with choked flow from the
        supply (MPa/s): sonic conductance times supply pressure times ``p_atm / V``. 150: about
        2000 L/min (ANR) into 22.5 cm^3 (assumed); Table I's b1 ~ b2 needs at least about this
        much (``docs/twin.md`` section 3).
    exhaust_conductance_ratio : float
        Sonic conductance of the exhaust path over the supply path's (-). The exhaust rate also
        scales with the muscle's own absolute pressure, so it is slower than filling.
    flow_critical_ratio : float
        Critical pressure ratio b of ISO 6358 (-): the flow is choked below it, subsonic above.
    prop_band_mpa : float
        Pressure error at which the regulator's main valve is fully open (MPa); below it the
        flow is proportional to the error (a first-order response, ``prop_band / rate``).
    dead_band_mpa : float
        Regulator dead band (MPa), half width.
    hyst_thresholds_mpa : tuple of 3 float
        Play-operator thresholds r_j (MPa).
    hyst_weights : tuple of 3 float
        Play weights w_j (sum < 1).
    noise_std_deg : float
        Potentiometer noise (deg).
    adc_bits : int
        ADC resolution (bits).
    pot_range_deg : float
        Electrical angle spanned by the ADC's full scale (deg).
    """

    alpha0_deg: float = 20.0
    max_contraction: float = 0.25
    f_max_n: float = 630.0
    f_max_p_mpa: float = 0.6
    length_m: float = 0.25
    df_dp_rest_n_per_mpa: float = DF_DP_N_PER_MPA
    pulley_radius_m: float = 0.02863
    inertia_kgm2: float = 0.14725
    viscous_nms: float = 1.1991
    coulomb_nm: float = 0.02
    coulomb_speed_rad_s: float = 0.005
    theta_stop_deg: float = 60.0
    dead_time_s: float = 0.0
    supply_mpa: float = 0.6
    fill_rate_mpa_s: float = 150.0
    exhaust_conductance_ratio: float = 1.0
    flow_critical_ratio: float = 0.5
    prop_band_mpa: float = 0.005
    dead_band_mpa: float = 0.001
    hyst_thresholds_mpa: tuple[float, float, float] = (0.003, 0.006, 0.012)
    hyst_weights: tuple[float, float, float] = (0.06, 0.06, 0.06)
    noise_std_deg: float = 0.05
    adc_bits: int = 12
    pot_range_deg: float = 345.0
    derived: dict[str, float] = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        for name in (
            "alpha0_deg",
            "max_contraction",
            "f_max_n",
            "f_max_p_mpa",
            "length_m",
            "df_dp_rest_n_per_mpa",
            "pulley_radius_m",
            "inertia_kgm2",
            "fill_rate_mpa_s",
            "exhaust_conductance_ratio",
            "prop_band_mpa",
            "theta_stop_deg",
            "pot_range_deg",
            "coulomb_speed_rad_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be a finite number > 0 (got {v!r})")
        for name in ("viscous_nms", "coulomb_nm", "dead_time_s", "dead_band_mpa", "noise_std_deg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v!r})")
        if not 0.0 < self.alpha0_deg < 54.7:
            raise ValueError(f"alpha0_deg must be in (0, 54.7) deg (got {self.alpha0_deg})")
        if not 0.0 < self.max_contraction < 0.5:
            raise ValueError(f"max_contraction must be in (0, 0.5) (got {self.max_contraction})")
        if not (math.isfinite(self.supply_mpa) and VALVE_MAX_MPA < self.supply_mpa <= 1.0):
            raise ValueError(
                f"supply_mpa must be in ({VALVE_MAX_MPA}, 1.0] MPa (got {self.supply_mpa})"
            )
        if not (math.isfinite(self.flow_critical_ratio) and 0.0 <= self.flow_critical_ratio < 1):
            raise ValueError(
                f"flow_critical_ratio must be in [0, 1) (got {self.flow_critical_ratio})"
            )
        if len(self.hyst_thresholds_mpa) != 3 or len(self.hyst_weights) != 3:
            raise ValueError("hyst_thresholds_mpa and hyst_weights need 3 values each")
        if any(not (math.isfinite(r) and r >= 0.0) for r in self.hyst_thresholds_mpa):
            raise ValueError("hyst_thresholds_mpa must be finite and >= 0 MPa")
        if any(not (math.isfinite(w) and w >= 0.0) for w in self.hyst_weights) or not (
            sum(self.hyst_weights) < 1.0
        ):
            raise ValueError("hyst_weights must be >= 0 with a sum < 1")
        if not (isinstance(self.adc_bits, int) and 1 <= self.adc_bits <= 24):
            raise ValueError(f"adc_bits must be an integer in [1, 24] (got {self.adc_bits!r})")
        d: dict[str, float] = {}
        object.__setattr__(self, "derived", d)
        a0 = math.radians(self.alpha0_deg)
        a = 3.0 / math.tan(a0) ** 2
        b = 1.0 / math.sin(a0) ** 2
        k = (1.0 - math.sqrt(b / a)) / self.max_contraction
        area_n_per_mpa = self.f_max_n / (self.f_max_p_mpa * (a - b))
        # eps0 from dF/dP(eps0) = A0 [a (1 - k eps0)^2 - b]
        q = (self.df_dp_rest_n_per_mpa / area_n_per_mpa + b) / a
        if not 0.0 < q <= 1.0:
            raise ValueError("df_dp_rest_n_per_mpa is out of the muscle's range")
        eps0 = (1.0 - math.sqrt(q)) / k
        d.update(a=a, b=b, k=k, area_n_per_mpa=area_n_per_mpa, eps0=eps0)
        d["r0_m"] = math.sqrt(area_n_per_mpa * 1e-6 / math.pi)


def muscle_force_n(params: TwinParams, p_mpa: float, eps: float) -> float:
    """Tondu-Lopez muscle force (N) at effective pressure ``p_mpa`` (MPa) and contraction ``eps``.

    ``F = A0 P [a (1 - k eps)^2 - b]`` clipped at 0 (a slack muscle does not push).
    """
    d = params.derived
    q = 1.0 - d["k"] * eps
    f = d["area_n_per_mpa"] * p_mpa * (d["a"] * q * q - d["b"])
    return f if f > 0.0 else 0.0


def static_torque_nm(params: TwinParams, p1_mpa: float, p2_mpa: float, theta_deg: float) -> float:
    """Net muscle torque (N m) at effective pressures ``p1, p2`` (MPa) and angle (deg)."""
    d = params.derived
    x = params.pulley_radius_m * math.radians(theta_deg) / params.length_m
    eps0 = d["eps0"]
    return params.pulley_radius_m * (
        muscle_force_n(params, p1_mpa, eps0 + x) - muscle_force_n(params, p2_mpa, eps0 - x)
    )


def valve_flow_rate_mpa_s(params: TwinParams, p_mpa: float, filling: bool) -> float:
    """Pressure rate (MPa/s) of a fully open regulator at muscle pressure ``p_mpa`` (gauge).

    Isothermal filling of a fixed volume through a sonic conductance (ISO 6358): the rate is
    proportional to the upstream absolute pressure times
    ``psi(r) = 1`` for a downstream/upstream ratio ``r <= b`` (choked) and
    ``sqrt(1 - ((r - b) / (1 - b))^2)`` above (subsonic, zero at ``r = 1``). Filling, upstream is
    the supply: ``fill_rate * psi((P + p_atm) / (P_s + p_atm))``. Exhausting, upstream is the
    muscle: ``fill_rate * c_ratio * (P + p_atm) / (P_s + p_atm) * psi(p_atm / (P + p_atm))``.
    """
    pa = p_mpa + P_ATM_MPA
    ps = params.supply_mpa + P_ATM_MPA
    if filling:
        r = pa / ps
        scale = params.fill_rate_mpa_s
    else:
        r = P_ATM_MPA / pa
        scale = params.fill_rate_mpa_s * params.exhaust_conductance_ratio * pa / ps
    b = params.flow_critical_ratio
    if r <= b:
        return scale
    if r >= 1.0:
        return 0.0
    x = (r - b) / (1.0 - b)
    return scale * math.sqrt(1.0 - x * x)


def valve_step(
    p_mpa: float, set_mpa: float, h_s: float, rate_mpa_s: float, band_mpa: float
) -> tuple[float, float]:
    """Advance a regulator's output pressure toward its set point over ``h_s`` seconds, exactly.

    The main valve's opening is proportional to the pressure error up to full opening at
    ``band_mpa``: ``dP/dt = sign(e) rate min(|e| / band, 1)``, ``e = set - P``, with the fully
    open ``rate_mpa_s`` held constant over the step. Beyond the band the pressure ramps at
    ``rate``; within it, it approaches the set point with time constant ``band / rate``.

    Returns
    -------
    (float, float)
        The pressure at the end of the step and its mean over the step (MPa).
    """
    d = set_mpa - p_mpa
    ad = d if d > 0.0 else -d
    if ad == 0.0 or rate_mpa_s <= 0.0:
        return p_mpa, p_mpa
    sg = 1.0 if d > 0.0 else -1.0
    tau = band_mpa / rate_mpa_s
    if ad > band_mpa:
        t1 = (ad - band_mpa) / rate_mpa_s  # time to ramp down to the band
        if t1 >= h_s:
            e_end = ad - rate_mpa_s * h_s
            area = 0.5 * h_s * (ad + e_end)
            return set_mpa - sg * e_end, set_mpa - sg * area / h_s
        ex = math.exp(-(h_s - t1) / tau)
        e_end = band_mpa * ex
        area = 0.5 * t1 * (ad + band_mpa) + band_mpa * tau * (1.0 - ex)
    else:
        ex = math.exp(-h_s / tau)
        e_end = ad * ex
        area = ad * tau * (1.0 - ex)
    if e_end < 1e-12:  # settled (1 uPa): land on the set point, later steps take the fast path
        e_end = 0.0
    return set_mpa - sg * e_end, set_mpa - sg * area / h_s


DEFAULT_PARAMS = TwinParams()

#: The twin with the valves of the ITV2030-212S datasheet instead of delay-free ones: 20 ms dead
#: time (pilot valves and the regulator's control circuit), a first-order pressure lag of 25 ms
#: filling (``prop_band / fill_rate`` = 0.25 MPa / 10 MPa/s) and about 58 ms exhausting at P0,
#: fully open only beyond 0.25 MPa of error, so a 0.2 MPa step reaches 90 % in about 80 ms (the
#: datasheet: "response time 0.1 s or less"). Pulley radius, inertia and damping re-calibrated
#: with :func:`pam_control.calibration.calibrate` (defaults) so that identification still gives
#: Table I's K, wn, zeta; the b split then is not Table I's (b1 < 0: the dead time). The plant
#: ``twin-itv``; ``docs/twin.md`` section 6 shows what the Table II gains do on it.
ITV2030_PARAMS = replace(
    DEFAULT_PARAMS,
    dead_time_s=0.02,
    fill_rate_mpa_s=10.0,
    prop_band_mpa=0.25,
    pulley_radius_m=0.02631,
    inertia_kgm2=0.09184,
    viscous_nms=0.9790,
)


class TwinPlant(PlantBase):
    """The physics twin behind the plant interface (``read`` / ``write`` once per Ts = 5 ms).

    Parameters
    ----------
    load_kg : float
        Initial load (kg), a mass hanging from the pulley by a cable.
    seed : int or None
        Seed of the potentiometer noise.
    params : TwinParams
        Physical parameters; :data:`DEFAULT_PARAMS` (calibrated) by default.
    n_sub : int
        Integration sub-steps per Ts (>= 5: at least 1 kHz).
    noise_std_deg : float or None
        Override of ``params.noise_std_deg`` (deg).
    quantise : bool
        Quantise the reading to the ADC's resolution.
    theta0_deg : float
        Initial angle (deg).
    name : str
        The plant's name in traces and the status ("twin"; "twin-itv" for :data:`ITV2030_PARAMS`).
    """

    name = "twin"
    simulated = True
    Ts = 0.005

    def __init__(
        self,
        load_kg: float = 0.0,
        seed: int | None = None,
        params: TwinParams = DEFAULT_PARAMS,
        n_sub: int = 5,
        noise_std_deg: float | None = None,
        quantise: bool = True,
        theta0_deg: float = 0.0,
        name: str = "twin",
    ) -> None:
        super().__init__()
        self.name = name
        if not (isinstance(n_sub, int) and 5 <= n_sub <= 1000):
            raise ValueError(f"n_sub must be an integer in [5, 1000] (got {n_sub!r})")
        if noise_std_deg is not None and not (math.isfinite(noise_std_deg) and noise_std_deg >= 0):
            raise ValueError(f"noise_std_deg must be >= 0 (got {noise_std_deg})")
        if not (math.isfinite(theta0_deg) and abs(theta0_deg) <= params.theta_stop_deg):
            raise ValueError(f"theta0_deg must be within +/- {params.theta_stop_deg} deg")
        self.params = params
        self.seed = seed
        self.n_sub = n_sub
        self.noise_std_deg = params.noise_std_deg if noise_std_deg is None else noise_std_deg
        self.quantise = bool(quantise)
        self.theta0_deg = float(theta0_deg)
        self._initial_load = load_kg
        self._setup()
        self.reset()

    # -- constants -------------------------------------------------------------------------------
    def _setup(self) -> None:
        p = self.params
        d = p.derived
        h = self.Ts / self.n_sub
        self._h = h
        n_d = round(p.dead_time_s / h)
        # Lag in whole ticks of the command seen by each sub-step j of the current tick.
        self._lags = [max(0, -((j - n_d) // self.n_sub)) for j in range(self.n_sub)]
        self._hist_len = max(self._lags) + 1
        self._db = p.dead_band_mpa
        self._band = p.prop_band_mpa
        self._r = p.hyst_thresholds_mpa
        self._w = p.hyst_weights
        self._w0 = 1.0 - sum(p.hyst_weights)
        self._A = d["area_n_per_mpa"] * d["a"]
        self._B = d["area_n_per_mpa"] * d["b"]
        self._k = d["k"]
        self._eps0 = d["eps0"]
        self._R = p.pulley_radius_m
        self._RL = p.pulley_radius_m / p.length_m
        self._c = p.viscous_nms
        self._tc = p.coulomb_nm
        self._iws = 1.0 / p.coulomb_speed_rad_s
        self._stop = math.radians(p.theta_stop_deg)
        self._q = p.pot_range_deg / (2**p.adc_bits)

    # -- state -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Rest state at tick 0: theta0, at rest, both muscles (and every play) at P0."""
        self.set_load(self._initial_load)
        self._th = math.radians(self.theta0_deg)
        self._om = 0.0
        self._p1 = self._p2 = P0_MPA
        self._h1 = self._h2 = P0_MPA
        self._z1 = [P0_MPA, P0_MPA, P0_MPA]
        self._z2 = [P0_MPA, P0_MPA, P0_MPA]
        self._hist = [0.0] * self._hist_len
        y = self.theta0_deg
        self._y = y
        self._y1 = y  # theta_{k-1}
        self._y2 = y  # theta_{k-2}
        self._u1 = 0.0  # u_{k-1}
        self._u2 = 0.0  # u_{k-2}
        self._p = 0.0
        self._rng = np.random.default_rng(self.seed)
        self._noise: list[float] = []
        self._noise_i = 0

    def set_load(self, mass_kg: float) -> None:
        """Change the hanging mass (kg): gravity torque ``m g R`` and inertia ``m R^2``."""
        super().set_load(mass_kg)
        p = self.params
        R = p.pulley_radius_m
        self._tau_load = self._load_kg * G_M_S2 * R
        self._inv_j = 1.0 / (p.inertia_kgm2 + self._load_kg * R * R)

    @property
    def theta_true(self) -> float:
        """The angle without measurement noise or quantisation (deg)."""
        return self._y

    @property
    def p1_mpa(self) -> float:
        """Agonist muscle pressure (MPa)."""
        return self._p1

    @property
    def p2_mpa(self) -> float:
        """Antagonist muscle pressure (MPa)."""
        return self._p2

    @property
    def omega_deg_s(self) -> float:
        """Joint speed (deg/s)."""
        return math.degrees(self._om)

    @property
    def p_true(self) -> float:
        """``theta_k`` minus Table I's one-step prediction from the noise-free history (deg)."""
        return self._p

    # -- the plant interface ---------------------------------------------------------------------
    def read(self) -> float:
        """The potentiometer reading theta_k (deg): noise, then 12-bit quantisation."""
        y = self._y
        if self.noise_std_deg > 0.0:
            if self._noise_i >= len(self._noise):
                self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
                self._noise_i = 0
            y += self.noise_std_deg * self._noise[self._noise_i]
            self._noise_i += 1
        if self.quantise:
            q = self._q
            y = math.floor(y / q + 0.5) * q
        return y

    def write(self, u: float) -> None:
        """Apply u_k (V) for one Ts and integrate to tick k + 1.

        Raises
        ------
        ValueError
            If ``u`` is not finite (it would poison the state until ``reset``).
        """
        if not math.isfinite(u):
            raise ValueError(f"u must be a finite number of volts (got {u!r})")
        hist = self._hist
        hist.pop()
        hist.insert(0, u)
        h = self._h
        db, band, params = self._db, self._band, self.params
        r1, r2, r3 = self._r
        w1, w2, w3 = self._w
        w0 = self._w0
        A, B, kk, eps0, R, RL = self._A, self._B, self._k, self._eps0, self._R, self._RL
        c, tc, iws, inv_j, tl, stop = (
            self._c,
            self._tc,
            self._iws,
            self._inv_j,
            self._tau_load,
            self._stop,
        )
        th, om = self._th, self._om
        p1, p2, h1, h2 = self._p1, self._p2, self._h1, self._h2
        z11, z12, z13 = self._z1
        z21, z22, z23 = self._z2
        lag_prev = -1
        s1 = s2 = P0_MPA
        tanh = math.tanh
        rate = valve_flow_rate_mpa_s
        step = valve_step
        for lag in self._lags:
            if lag != lag_prev:
                lag_prev = lag
                uc = hist[lag]
                v1 = U0_V + uc
                v2 = U0_V - uc
                v1 = 0.0 if v1 < 0.0 else (VALVE_MAX_V if v1 > VALVE_MAX_V else v1)
                v2 = 0.0 if v2 < 0.0 else (VALVE_MAX_V if v2 > VALVE_MAX_V else v2)
                s1 = v1 / K0_V_PER_MPA
                s2 = v2 / K0_V_PER_MPA
                s1 = (
                    VALVE_MIN_MPA
                    if s1 < VALVE_MIN_MPA
                    else (VALVE_MAX_MPA if s1 > VALVE_MAX_MPA else s1)
                )
                s2 = (
                    VALVE_MIN_MPA
                    if s2 < VALVE_MIN_MPA
                    else (VALVE_MAX_MPA if s2 > VALVE_MAX_MPA else s2)
                )
                # regulator dead band: a play on the set point
                if h1 < s1 - db:
                    h1 = s1 - db
                elif h1 > s1 + db:
                    h1 = s1 + db
                if h2 < s2 - db:
                    h2 = s2 - db
                elif h2 > s2 + db:
                    h2 = s2 + db
            # pressures: flow-limited regulator response, exact over the sub-step (its mean is
            # what the muscle force integrates over the sub-step)
            # (the open valve's rate at the sub-step's midpoint pressure: a predictor-corrector,
            # second order where the flow goes subsonic)
            if p1 != h1:
                fill = h1 > p1
                e1, m1 = step(p1, h1, h, rate(params, p1, fill), band)
                p1, m1 = step(p1, h1, h, rate(params, 0.5 * (p1 + e1), fill), band)
            else:
                m1 = p1
            if p2 != h2:
                fill = h2 > p2
                e2, m2 = step(p2, h2, h, rate(params, p2, fill), band)
                p2, m2 = step(p2, h2, h, rate(params, 0.5 * (p2 + e2), fill), band)
            else:
                m2 = p2
            # Prandtl-Ishlinskii hysteresis: three play operators per muscle. The force uses the
            # plays of the sub-step's mean pressure (exact when the pressure settles early in the
            # sub-step, second order on a ramp); the state moves with the end pressure.
            pe1 = w0 * m1
            pe1 += w1 * (m1 - r1 if z11 < m1 - r1 else (m1 + r1 if z11 > m1 + r1 else z11))
            pe1 += w2 * (m1 - r2 if z12 < m1 - r2 else (m1 + r2 if z12 > m1 + r2 else z12))
            pe1 += w3 * (m1 - r3 if z13 < m1 - r3 else (m1 + r3 if z13 > m1 + r3 else z13))
            pe2 = w0 * m2
            pe2 += w1 * (m2 - r1 if z21 < m2 - r1 else (m2 + r1 if z21 > m2 + r1 else z21))
            pe2 += w2 * (m2 - r2 if z22 < m2 - r2 else (m2 + r2 if z22 > m2 + r2 else z22))
            pe2 += w3 * (m2 - r3 if z23 < m2 - r3 else (m2 + r3 if z23 > m2 + r3 else z23))
            z11 = p1 - r1 if z11 < p1 - r1 else (p1 + r1 if z11 > p1 + r1 else z11)
            z12 = p1 - r2 if z12 < p1 - r2 else (p1 + r2 if z12 > p1 + r2 else z12)
            z13 = p1 - r3 if z13 < p1 - r3 else (p1 + r3 if z13 > p1 + r3 else z13)
            z21 = p2 - r1 if z21 < p2 - r1 else (p2 + r1 if z21 > p2 + r1 else z21)
            z22 = p2 - r2 if z22 < p2 - r2 else (p2 + r2 if z22 > p2 + r2 else z22)
            z23 = p2 - r3 if z23 < p2 - r3 else (p2 + r3 if z23 > p2 + r3 else z23)
            # Joint: Heun's method (second order) with the sub-step's mean effective pressures:
            # the pressure can settle within a fraction of a sub-step, so evaluating it at the
            # sub-step's ends would add half a sub-step of artificial lag.
            x = RL * th
            q1 = 1.0 - kk * (eps0 + x)
            q2 = 1.0 - kk * (eps0 - x)
            f1 = pe1 * (A * q1 * q1 - B)
            f2 = pe2 * (A * q2 * q2 - B)
            if f1 < 0.0:
                f1 = 0.0
            if f2 < 0.0:
                f2 = 0.0
            acc1 = (R * (f1 - f2) - tl - c * om - tc * tanh(om * iws)) * inv_j
            th_e = th + h * om
            om_e = om + h * acc1
            x = RL * th_e
            q1 = 1.0 - kk * (eps0 + x)
            q2 = 1.0 - kk * (eps0 - x)
            f1 = pe1 * (A * q1 * q1 - B)
            f2 = pe2 * (A * q2 * q2 - B)
            if f1 < 0.0:
                f1 = 0.0
            if f2 < 0.0:
                f2 = 0.0
            acc2 = (R * (f1 - f2) - tl - c * om_e - tc * tanh(om_e * iws)) * inv_j
            th += 0.5 * h * (om + om_e)
            om += 0.5 * h * (acc1 + acc2)
            if th > stop:
                th = stop
                if om > 0.0:
                    om = 0.0
            elif th < -stop:
                th = -stop
                if om < 0.0:
                    om = 0.0
        self._th, self._om = th, om
        self._p1, self._p2, self._h1, self._h2 = p1, p2, h1, h2
        self._z1 = [z11, z12, z13]
        self._z2 = [z21, z22, z23]
        # lumped disturbance of eq. (3) against Table I, on the noise-free angle
        y_new = math.degrees(th)
        a1, a2 = PAPER_MODEL.a
        b1, b2 = PAPER_MODEL.b
        self._y2 = self._y1
        self._y1 = self._y
        self._y = y_new
        self._u2 = self._u1
        self._u1 = u
        self._p = y_new + a1 * self._y1 + a2 * self._y2 - b1 * self._u1 - b2 * self._u2


def static_gain_radius_m(base: TwinParams, K_deg_per_v: float) -> float:
    """The pulley radius (m) whose linearised static gain at P0, theta = 0, is ``K_deg_per_v``.

    Closed form of the torque balance: torque per volt ``2 R F_P / k0``, stiffness
    ``k_theta = -2 R^2 F_eps / L0``, so ``K = F_P L0 / (k0 R (-F_eps))`` rad/V, with ``F_P`` and
    ``F_eps`` the partial derivatives of the Tondu-Lopez force at (P0, eps0).
    """
    d = base.derived
    q = 1.0 - d["k"] * d["eps0"]
    f_p = d["area_n_per_mpa"] * (d["a"] * q * q - d["b"])
    f_eps = -2.0 * d["area_n_per_mpa"] * P0_MPA * d["a"] * d["k"] * q
    return f_p * base.length_m / (K0_V_PER_MPA * math.radians(K_deg_per_v) * (-f_eps))


def joint_stiffness_nm_per_rad(params: TwinParams) -> float:
    """Linearised stiffness ``-d tau / d theta`` (N m/rad) at theta = 0, both muscles at P0."""
    d = params.derived
    q = 1.0 - d["k"] * d["eps0"]
    f_eps = -2.0 * d["area_n_per_mpa"] * P0_MPA * d["a"] * d["k"] * q
    return -2.0 * params.pulley_radius_m**2 * f_eps / params.length_m
