"""The whole UDP path under ideal timing equals the simulator, tick for tick.

Server side: ``guarded_tick`` on a :class:`server.rig.udp_plant.UdpPlant`. Rig side: a
:class:`server.rig.emulator.RigEmulator` driven by hand with a fake clock (tick at k * 5 ms, the
server reads 1 ms later, its command is handed to the emulator at once). Real sockets carry every
packet; only the scheduling is scripted. With nothing late, the closed loop must be the one
:func:`pam_control.simulate.simulate` computes on the same plant: the protocol adds no delay,
drops nothing and changes no number beyond the float rounding of ``u -> (u1, u2) -> u``.
"""

from __future__ import annotations

import select
from collections.abc import Callable

import numpy as np
import pytest

from pam_control.controllers import ControllerConfig, SlidingModeController
from pam_control.experiments import make_plant
from pam_control.loop import guarded_tick
from pam_control.references import Reference
from pam_control.simulate import simulate
from server.rig.emulator import RigEmulator
from server.rig.udp_plant import UdpPlant

MS = 1_000_000
CFG = ControllerConfig(kind="asmc", mode="safe", boundary_layer=0.5)
REF = Reference("pure_sine", 20.0, 0.5)


def _udp_loop(
    plant_name: str, n: int, late: Callable[[int], bool] = lambda k: False, drop: float = 0.0
) -> tuple[np.ndarray, np.ndarray, RigEmulator, UdpPlant]:
    emu = RigEmulator(make_plant(plant_name, seed=0), port=0, drop=drop, seed=0)
    plant = UdpPlant(f"127.0.0.1:{emu.address[1]}")
    ctrl = SlidingModeController(CFG)
    pending: list[tuple[bytes, object]] = []

    def receive(now_ns: int) -> None:
        assert select.select([emu._sock], [], [], 2.0)[0]
        data, addr = emu._sock.recvfrom(256)
        pending.append((data, addr))

    def hand_over(now_ns: int) -> None:
        for data, addr in pending:
            emu.handle_datagram(data, addr, now_ns)
        pending.clear()

    plant.hold()  # the server introduces itself before the first rig tick
    receive(0)
    hand_over(0)
    theta, u = [], []
    ticked_ahead = False
    for k in range(n):
        dropped = emu.stats["meas_dropped"]
        if not ticked_ahead:
            emu.tick(k * 5 * MS)
        ticked_ahead = False
        if emu.stats["meas_dropped"] == dropped:
            assert select.select([plant._sock], [], [], 2.0)[0]
        sample, reason = guarded_tick(k, plant, ctrl, REF)
        assert reason is None, (k, reason)
        theta.append(sample.theta)
        u.append(sample.u)
        receive(k * 5 * MS + MS)
        if late(k):
            # The command misses the rig's next tick and is handed over just after it.
            emu.tick((k + 1) * 5 * MS)
            ticked_ahead = True
            hand_over((k + 1) * 5 * MS + 100_000)
        else:
            hand_over(k * 5 * MS + MS + 100_000)
    return np.array(theta), np.array(u), emu, plant


@pytest.mark.parametrize("plant_name", ["arx", "twin"])
def test_udp_loop_equals_the_simulator_tick_for_tick(plant_name: str) -> None:
    n = 600
    direct = simulate(make_plant(plant_name, seed=0), SlidingModeController(CFG), REF, n * 0.005)
    theta, u, emu, plant = _udp_loop(plant_name, n)
    try:
        np.testing.assert_allclose(theta, direct.columns["theta"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(u, direct.columns["u"], rtol=0, atol=1e-9)
        s = plant.link_stats()
        assert (s["sent"], s["lost"], s["late"], s["stale_reads"]) == (n + 1, 0, 0, 0)
        assert emu.stats["cmd_accepted"] == n + 1
    finally:
        plant.close()
        emu.stop()


def test_a_late_command_costs_exactly_one_slip() -> None:
    """A command that misses the rig's tick: the rig applies the previous one once more."""
    n = 60
    theta0, u0, emu, plant = _udp_loop("arx", n)
    plant.close()
    emu.stop()
    # Be late where it matters: the first tick from 20 on where the command changes.
    k_late = next(k for k in range(20, n) if abs(u0[k] - u0[k - 1]) > 0.1)
    theta, u, emu, plant = _udp_loop("arx", n, late=lambda k: k == k_late)
    try:
        # Replay by hand what the rig applied over each interval: u_{j-1} for the interval
        # ending at tick j, except that u_{k_late - 1} stayed in force one interval more and
        # u_{k_late}, superseded by u_{k_late + 1} before the next rig tick, never acted.
        applied = list(u)
        applied[k_late] = u[k_late - 1]
        ref_plant = make_plant("arx", seed=0)
        expected = [ref_plant.read()]
        for j in range(1, n):
            ref_plant.write(applied[j - 1])
            expected.append(ref_plant.read())
        np.testing.assert_allclose(theta, expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(theta[: k_late + 1], theta0[: k_late + 1], rtol=0, atol=1e-9)
        assert abs(theta[k_late + 1] - theta0[k_late + 1]) > 1e-3  # the slip shows
        assert emu.stats["cmd_accepted"] == n + 1  # u_{k_late} was accepted, then superseded
    finally:
        plant.close()
        emu.stop()


def test_five_percent_loss_each_way_keeps_the_loop_running() -> None:
    n = 600
    direct = simulate(make_plant("twin", seed=0), SlidingModeController(CFG), REF, n * 0.005)
    theta, _u, emu, plant = _udp_loop("twin", n, drop=0.05)  # no trip: asserted inside
    try:
        s = plant.link_stats()
        assert s["lost"] == emu.stats["meas_dropped"] > 10
        assert emu.stats["cmd_dropped"] > 10
        assert s["stale_reads"] == s["lost"]  # each lost measurement: one tick on the old theta
        e_udp = (direct.columns["ref"] - theta)[200:]
        e_sim = direct.columns["e"][200:]
        rmse_udp, rmse_sim = np.sqrt(np.mean(e_udp**2)), np.sqrt(np.mean(e_sim**2))
        assert rmse_sim < rmse_udp < 2.0 * rmse_sim
    finally:
        plant.close()
        emu.stop()
