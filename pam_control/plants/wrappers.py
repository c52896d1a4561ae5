"""Plant decorators for robustness studies: a rig that differs from its model in one known way."""

from __future__ import annotations

import math
from collections.abc import Awaitable

from .base import LinkStats, Plant

__all__ = ["InputGain"]


class InputGain:
    """A plant whose actuator gain is off by ``gain`` (the valve driver or the muscles' dF/dP).

    ``write(u)`` applies ``gain * u``, clipped to the valves' +/- 2 V; everything else is the
    wrapped plant's, the optional abilities (:data:`~pam_control.plants.base.ABILITIES`) too.

    Parameters
    ----------
    plant : Plant
        The rig.
    gain : float
        Factor on the command (> 0); 1.3 is a rig 30 % stronger than its model.
    """

    def __init__(self, plant: Plant, gain: float) -> None:
        if not (math.isfinite(gain) and gain > 0.0):
            raise ValueError(f"gain must be > 0 (got {gain!r})")
        self.plant = plant
        self.gain = float(gain)
        self.Ts = plant.Ts
        self.name = f"{plant.name}*{gain:g}"
        self.simulated = plant.simulated

    def reset(self) -> None:
        """Reset the wrapped plant."""
        self.plant.reset()

    def read(self) -> float:
        """The wrapped plant's reading (deg)."""
        return self.plant.read()

    def write(self, u: float) -> None:
        """Apply ``gain * u`` (V), within +/- 2 V."""
        v = self.gain * u
        self.plant.write(2.0 if v > 2.0 else (-2.0 if v < -2.0 else v))

    def hold(self) -> None:
        """The wrapped plant's safe state."""
        self.plant.hold()

    @property
    def load_kg(self) -> float:
        """Load (kg)."""
        return self.plant.load_kg

    def set_load(self, mass_kg: float) -> None:
        """Change the load (kg)."""
        self.plant.set_load(mass_kg)

    @property
    def p_true(self) -> float:
        """The wrapped plant's true disturbance (deg)."""
        return self.plant.p_true

    @property
    def fault(self) -> str | None:
        """The wrapped plant's fault."""
        return self.plant.fault

    @property
    def theta_true(self) -> float:
        """The wrapped plant's noise-free angle (deg)."""
        return self.plant.theta_true

    def arm(self, running: bool) -> str | None:
        """Arm or disarm the wrapped plant's watchdog; its fault after."""
        return self.plant.arm(running)

    def phase_nudge_ns(self) -> int:
        """The wrapped plant's deadline shift (ns)."""
        return self.plant.phase_nudge_ns()

    def link_stats(self) -> LinkStats | None:
        """The wrapped plant's link figures."""
        return self.plant.link_stats()

    def start(self) -> Awaitable[None] | None:
        """Start the wrapped plant."""
        return self.plant.start()

    def close(self) -> Awaitable[None] | None:
        """Close the wrapped plant."""
        return self.plant.close()
