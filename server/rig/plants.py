"""The live plant factory: which rig the server drives (a simulated plant, ``udp``, ``serial``).

``make_live_plant(settings)`` is the one place that turns ``settings.plant`` into an object with
the :class:`pam_control.plants.base.Plant` interface. Simulated plants come from the plant
registry, :func:`pam_control.plants.registry.make_plant` (whose ``PLANTS`` lists their names);
``udp`` is the link to a real rig, :class:`server.rig.udp_plant.UdpPlant`, and ``serial`` the same
link on a serial line, :class:`server.rig.serial_plant.SerialPlant`.

A plant also has the optional abilities :data:`pam_control.plants.base.ABILITIES`, with their
defaults in :class:`pam_control.plants.base.PlantBase`; the server uses:

- ``fault``: None or a reason string; checked by ``guarded_tick`` every tick (a trip);
- ``arm(running)``: the watchdog switch, armed only while a run is in progress;
- ``link_stats()``: None, or a dict of numbers, shown as ``"link"`` in ``/api/status`` and as
  gauges in ``/metrics``;
- ``phase_nudge_ns()``: added to the next tick deadline (0: the loop's own clock);
- ``start()`` / ``close()`` (plain or ``async``): called by the app's lifespan before the first
  tick and after the last.
"""

from __future__ import annotations

from pam_control.plants.base import Plant
from pam_control.plants.registry import make_plant
from server.rig.udp_plant import UdpPlant
from server.settings import Settings

__all__ = ["PlantError", "make_live_plant"]


class PlantError(ValueError):
    """The requested plant cannot be made; the message is one line naming the setting."""


def make_live_plant(settings: Settings) -> Plant:
    """Make the plant named by ``settings.plant``.

    Parameters
    ----------
    settings : Settings
        Uses ``plant``, ``rig`` (``HOST:PORT``, or a device for ``serial``), ``baud``,
        ``rig_watchdog_ticks``, ``seed``, ``plant_noise_deg`` and ``invert_theta`` (the measured
        angle negated: the server-side sign fix, :class:`pam_control.plants.rigfaults.InvertTheta`).

    Returns
    -------
    Plant
        The rig: a simulated plant from the registry, or the UDP link for ``udp``.

    Raises
    ------
    PlantError
        For ``udp`` without ``rig``, or any construction error (the message names the setting).
    """
    plant = _make(settings)
    if settings.invert_theta:
        from pam_control.plants.rigfaults import InvertTheta

        plant = InvertTheta(plant)
    return plant


def _make(settings: Settings) -> Plant:
    name = settings.plant
    if name == "serial":
        if not settings.rig:
            raise PlantError("--rig DEVICE (PAM_RIG) is required with --plant serial")
        from server.rig.serial_plant import SerialPlant

        try:
            return SerialPlant(
                settings.rig, baud=settings.baud, watchdog_ticks=settings.rig_watchdog_ticks
            )
        except (OSError, ValueError) as exc:
            raise PlantError(f"--plant serial --rig {settings.rig}: {exc}") from exc
    if name == "udp":
        if not settings.rig:
            raise PlantError("--rig HOST:PORT (PAM_RIG) is required with --plant udp")
        try:
            return UdpPlant(settings.rig, watchdog_ticks=settings.rig_watchdog_ticks)
        except (OSError, ValueError) as exc:
            raise PlantError(f"--plant udp --rig {settings.rig}: {exc}") from exc
    try:
        return make_plant(name, seed=settings.seed, noise_std_deg=settings.plant_noise_deg)
    except ValueError as exc:
        raise PlantError(f"--plant {name}: {exc}") from exc
