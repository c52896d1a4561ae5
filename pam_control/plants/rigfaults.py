"""Plants wired wrong or broken in one known way: what commissioning and the live guard must catch.

Each wraps a plant and changes one thing; everything else (the optional abilities of
:data:`~pam_control.plants.base.ABILITIES` too) is the wrapped plant's, through
:class:`~pam_control.plants.wrappers.InputGain` at gain 1.

- :class:`InvertTheta`: the potentiometer wired the other way (the reading is -theta).
- :class:`InvertInput`: the valves swapped (the plant sees -u).
- :class:`StuckSensor`: the reading frozen at a value (a broken wire, a seized pot).
- :class:`InputDelay`: the commands arrive late (a dead time the model must be told about).
"""

from __future__ import annotations

import math

from .base import Plant
from .wrappers import InputGain

__all__ = ["InputDelay", "InvertInput", "InvertTheta", "StuckSensor"]


class InvertTheta(InputGain):
    """A plant whose measured angle is negated (the potentiometer wired the other way).

    Parameters
    ----------
    plant : Plant
        The rig.
    """

    def __init__(self, plant: Plant) -> None:
        super().__init__(plant, 1.0)
        self.name = f"{plant.name}(-theta)"

    def read(self) -> float:
        """Minus the wrapped plant's reading (deg)."""
        return -self.plant.read()

    def write(self, u: float) -> None:
        """Apply ``u`` (V) unchanged."""
        self.plant.write(u)

    @property
    def theta_true(self) -> float:
        """Minus the wrapped plant's noise-free angle (deg), in the measured sense."""
        return -self.plant.theta_true


class InvertInput(InputGain):
    """A plant whose valves are swapped: it sees ``-u`` (V).

    Parameters
    ----------
    plant : Plant
        The rig.
    """

    def __init__(self, plant: Plant) -> None:
        super().__init__(plant, 1.0)
        self.name = f"{plant.name}(-u)"

    def write(self, u: float) -> None:
        """Apply ``-u`` (V)."""
        self.plant.write(-u)


class StuckSensor(InputGain):
    """A plant whose reading is frozen from tick ``stuck_from`` on (a seized or cut sensor).

    Parameters
    ----------
    plant : Plant
        The rig.
    stuck_from : int
        The first read (0-based count of reads since reset) that returns the frozen value.
    value_deg : float or None
        The frozen reading (deg); None: the last reading before ``stuck_from`` (at 0: the first).
    """

    def __init__(self, plant: Plant, stuck_from: int = 0, value_deg: float | None = None) -> None:
        super().__init__(plant, 1.0)
        if stuck_from < 0:
            raise ValueError(f"stuck_from must be >= 0 (got {stuck_from!r})")
        if value_deg is not None and not math.isfinite(value_deg):
            raise ValueError(f"value_deg must be finite or None (got {value_deg!r})")
        self.name = f"{plant.name}(stuck)"
        self.stuck_from = int(stuck_from)
        self.value_deg = value_deg
        self._n = 0
        self._frozen: float | None = value_deg

    def reset(self) -> None:
        """Reset the wrapped plant and the read count."""
        self.plant.reset()
        self._n = 0
        self._frozen = self.value_deg

    def read(self) -> float:
        """The wrapped reading until ``stuck_from``, then the frozen value (deg)."""
        y = self.plant.read()
        n = self._n
        self._n = n + 1
        if n < self.stuck_from:
            self._frozen = y if self.value_deg is None else self._frozen
            return y
        if self._frozen is None:
            self._frozen = y
        return self._frozen

    def write(self, u: float) -> None:
        """Apply ``u`` (V) unchanged."""
        self.plant.write(u)


class InputDelay(InputGain):
    """A plant that sees each command ``ticks`` ticks late (valve and tubing dead time).

    Parameters
    ----------
    plant : Plant
        The rig.
    ticks : int
        The delay (ticks, >= 0); the commands before the first are 0 V (P0).
    """

    def __init__(self, plant: Plant, ticks: int) -> None:
        super().__init__(plant, 1.0)
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0:
            raise ValueError(f"ticks must be an integer >= 0 (got {ticks!r})")
        self.name = f"{plant.name}+{ticks}T"
        self.ticks = ticks
        self._buf = [0.0] * ticks
        self._i = 0

    def reset(self) -> None:
        """Reset the wrapped plant and empty the delay line."""
        self.plant.reset()
        self._buf = [0.0] * self.ticks
        self._i = 0

    def write(self, u: float) -> None:
        """Apply the command of ``ticks`` ticks ago (V) and remember ``u``."""
        if self.ticks == 0:
            self.plant.write(u)
            return
        i = self._i
        late = self._buf[i]
        self._buf[i] = u
        self._i = (i + 1) % self.ticks
        self.plant.write(late)

    def hold(self) -> None:
        """The safe state enters the delay line like any command (u = 0)."""
        self.write(0.0)
