"""Control you can leave running on real valves: safe states, the e-stop, the ramped start.

The live server in process with manual ticking (``timing="manual"``: ticks only on ``step(n)``),
on the physics twin (``pam_control.experiments.make_plant("twin", seed=...)``) and on the UDP
path to the rig emulator driven in lockstep (real loopback sockets, scripted scheduling, as in
``test_udp_lockstep.py``). Deterministic to the tick: no wall clock anywhere.

The scenario of the issue: a 5 kg load held at 15 deg under the ``hardware`` preset, then an
e-stop. With ``hold`` (the default) the valves keep the last command and theta stays within
1 deg for 5 s; with ``vent`` both muscles go to P0 and the load drops (today's behaviour, kept
as an option); with ``ramp`` the command goes linearly to 0 over ``ramp_s``.
"""

from __future__ import annotations

import math
import select
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from pam_control.experiments import make_plant
from pam_control.loop import TRIP_CAUSES
from server.rig.emulator import RigEmulator
from server.rig.udp_plant import UdpPlant

if TYPE_CHECKING:
    from conftest import AppClient

TS = 0.005
MS = 1_000_000
SLEW_V_PER_TICK = 20.0 * TS  # the hardware preset's slew limit, per tick (V)


def ok(r: Any) -> dict[str, Any]:
    assert r.status_code == 200, (r.status_code, r.text)
    body: dict[str, Any] = r.json()
    return body


def samples(ac: AppClient, last: int) -> dict[str, Any]:
    return ok(ac.client.get("/api/samples", params={"last": last}))


def hold_at_15_deg(ac: AppClient, step: Any = None) -> tuple[int, dict[str, Any]]:
    """Constant 15 deg, 5 kg, hardware preset: start, 4 s of control, e-stop, 5 s.

    Returns the e-stop's k and the samples from the start to the end.
    """
    step = step or ac.step
    c = ac.client
    assert ok(c.get("/api/controller"))["preset"] == "hardware"
    ok(c.put("/api/reference", json={"kind": "constant", "amplitude_deg": 15.0}))
    ok(c.post("/api/load", json={"mass_kg": 5.0}))
    k0 = ok(c.post("/api/start"))["k"]
    step(800)
    r = ok(c.post("/api/estop"))
    assert r["state"] == "safe"
    step(1000)
    d = samples(ac, 1800)
    assert d["k"][0] == k0 and r["k"] == k0 + 800
    return r["k"], d


@pytest.fixture
def twin(app_client_factory: Any) -> AppClient:
    """The app on the twin (seed 0), the default settings: hardware preset, hold on e-stop."""
    ac: AppClient = app_client_factory(plant=make_plant("twin", seed=0))
    return ac


# -- the e-stop under load -------------------------------------------------------------------


def test_estop_hold_keeps_a_5_kg_load_at_15_deg(twin: AppClient) -> None:
    k_e, d = hold_at_15_deg(twin)
    theta, u = np.array(d["theta"]), np.array(d["u"])
    i = 800  # index of the e-stop's tick
    assert abs(theta[i - 1] - 15.0) < 0.5  # tracking before the e-stop
    drift = float(np.max(np.abs(theta[i:] - theta[i - 1])))
    print(f"\nhold: theta {theta[i - 1]:.3f} deg at the e-stop, max drift {drift:.3f} deg in 5 s")
    assert drift < 1.0
    # the valves keep the command: its mean over the hold window (0.1 s) before the e-stop
    u_hold = float(np.mean(u[i - 20 : i]))
    assert np.allclose(u[i:], u_hold, rtol=0, atol=1e-12) and abs(u_hold) > 0.5
    st = ok(twin.client.get("/api/status"))
    assert st["safety"]["active"] == {
        "mode": "hold",
        "cause": "estop",
        "u_start": pytest.approx(u_hold, abs=1e-12),
        "k_start": k_e,
        "ramp_ticks": 400,
    }


def test_estop_vent_drops_the_load(twin: AppClient) -> None:
    ok(twin.client.put("/api/safety", json={"estop": "vent"}))
    _k_e, d = hold_at_15_deg(twin)
    theta, u = np.array(d["theta"]), np.array(d["u"])
    i = 800
    drop = float(np.max(np.abs(theta[i:] - theta[i - 1])))
    print(f"\nvent: theta {theta[i - 1]:.3f} deg at the e-stop, moved {drop:.1f} deg in 5 s")
    assert np.all(u[i:] == 0.0) and drop > 10.0  # both muscles at P0: the load swings down


def test_estop_ramp_takes_the_command_linearly_to_zero(twin: AppClient) -> None:
    ok(twin.client.put("/api/safety", json={"estop": "ramp", "ramp_s": 1.0}))
    _k_e, d = hold_at_15_deg(twin)
    u = np.array(d["u"])
    i, n = 800, 200  # 1 s of ticks
    u0 = float(np.mean(u[i - 20 : i]))  # from the held command (the hold window's mean)
    want = u0 * (1.0 - np.arange(1, n + 1) / n)
    np.testing.assert_allclose(u[i : i + n], want, rtol=0, atol=1e-12)
    assert np.all(u[i + n - 1 :] == 0.0) and abs(u0) > 0.5
    theta = np.array(d["theta"])
    print(f"\nramp: theta {theta[i - 1]:.3f} deg at the e-stop, {theta[-1]:.3f} deg 5 s later")


def test_an_estop_in_the_safe_state_keeps_the_held_command(twin: AppClient) -> None:
    ac = twin
    c = ac.client
    k_e, _d = hold_at_15_deg(ac)
    u_held = ok(c.get("/api/safety"))["active"]["u_start"]
    ok(c.put("/api/safety", json={"estop": "vent"}))  # the next e-stop would vent ...
    ok(c.post("/api/estop"))  # ... but the safe state in force keeps its command
    ac.step(50)
    assert samples(ac, 50)["u"] == [u_held] * 50
    active = ok(c.get("/api/safety"))["active"]
    assert active["k_start"] == k_e and active["mode"] == "hold"
    # stopped (a stop holds), then an e-stop: the held command stays too
    ok(c.post("/api/start"))
    ac.step(200)
    ok(c.post("/api/stop"))
    ac.step(10)
    u_stop = samples(ac, 1)["u"][0]
    ok(c.post("/api/estop"))
    ac.step(50)
    assert ok(c.get("/api/status"))["state"] == "safe"
    assert samples(ac, 60)["u"] == [u_stop] * 60


# -- the ramped start ---------------------------------------------------------------------------


def test_a_start_from_a_held_load_does_not_step(twin: AppClient) -> None:
    """After the e-stop, a new start: the law starts from the held command, the reference from
    the measured angle, so no tick's |du| exceeds the slew limit."""
    ac = twin
    c = ac.client
    hold_at_15_deg(ac)
    u_held = ok(c.get("/api/safety"))["active"]["u_start"]
    ok(c.put("/api/reference", json={"kind": "constant", "amplitude_deg": 5.0}))
    k1 = ok(c.post("/api/start"))["k"]
    ac.step(400)
    d = samples(ac, 401)
    assert d["k"][1] == k1
    u = np.array(d["u"])
    assert u[0] == u_held  # the last held tick
    du = np.abs(np.diff(u))
    print(f"\nstart from a held load: u {u_held:.3f} V held, first-ticks max |du| {du.max():.4f} V")
    assert float(du.max()) <= SLEW_V_PER_TICK + 1e-12
    # the reference starts where the joint is, with zero slope, and reaches 5 deg after 1 s
    ref, theta = np.array(d["ref"][1:]), np.array(d["theta"][1:])
    assert ref[0] == theta[0] and abs(ref[1] - ref[0]) < 1e-4
    assert np.all(ref[200:] == 5.0) and np.all(np.abs(np.diff(ref)) < 0.2)
    ev = [e for e in d["events"] if e["kind"] == "run" and e["action"] == "start"]
    assert ev and ev[0]["k"] == k1


def test_the_start_ramp_can_be_set_and_switched_off(app_client_factory: Any) -> None:
    ac = app_client_factory()  # the ARX plant, at rest at 0 deg
    c = ac.client
    ok(c.put("/api/reference", json={"kind": "constant", "amplitude_deg": 8.0}))
    body = ok(c.put("/api/safety", json={"start_ramp_s": 0.5}))
    assert body["start_ramp_s"] == 0.5 and body["k"] == 0
    ok(c.post("/api/start"))
    ac.step(120)
    ref = samples(ac, 120)["ref"]
    assert ref[0] == 0.0 and 0.0 < ref[50] < 8.0 and ref[100:] == [8.0] * 20
    ok(c.post("/api/stop"))
    ok(c.put("/api/safety", json={"start_ramp_s": 0}))
    k = ok(c.post("/api/start"))["k"]
    ac.step(5)
    d = samples(ac, 5)
    assert d["k"][0] == k and d["ref"] == [8.0] * 5  # no ramp: the reference as it is


# -- the policy per cause, and its REST ------------------------------------------------------------


def test_the_policy_per_cause_and_its_changes(app_client: AppClient) -> None:
    ac = app_client
    c = ac.client
    events: list[dict[str, Any]] = []

    class Rec:
        def on_samples(self, batch: list[Any]) -> None:
            pass

        def on_event(self, ev: dict[str, Any]) -> None:
            events.append(ev)

    ac.service.add_listener(Rec())
    body = ok(c.get("/api/safety"))
    assert body["estop"] == "hold" and body["ramp_s"] == 2.0 and body["start_ramp_s"] == 1.0
    assert body["modes"] == ["hold", "ramp", "vent"]
    assert body["per_cause"] == {
        "estop": "hold",
        "stop": "hold",
        "fault": "hold",
        "measurement": "hold",
        "theta_limit": "ramp",
        "diverging": "ramp",
        "loop_error": "ramp",
        "runaway": "hold",  # the live guard: the command in force at the run's start
    }
    assert set(body["per_cause"]) == set(TRIP_CAUSES)
    assert body["active"] == {
        "mode": "vent",
        "cause": "reset",
        "u_start": 0.0,
        "k_start": 0,
        "ramp_ticks": 400,
    }
    ac.step(3)
    got = ok(c.put("/api/safety", json={"estop": "ramp", "ramp_s": 0.5}))
    assert got["k"] == 3 and got["per_cause"]["estop"] == "ramp" and got["ramp_s"] == 0.5
    ok(c.post("/api/start"))
    assert ok(c.get("/api/safety"))["active"] is None  # running: no safe state
    ac.step(1)
    ev = [e for e in events if e["kind"] == "safety"]
    assert len(ev) == 1 and ev[0]["k"] == 3 and ev[0]["changed"] == ["estop", "ramp_s"]
    assert ev[0]["estop"] == "ramp" and ev[0]["per_cause"]["estop"] == "ramp"
    assert ok(c.get("/api/status"))["safety"]["estop"] == "ramp"


@pytest.mark.parametrize(
    ("body", "field", "bound"),
    [
        ({"ramp_s": 0}, "ramp_s", "> 0 and <= 60"),
        ({"ramp_s": 61.0}, "ramp_s", "> 0 and <= 60"),
        ({"start_ramp_s": -0.1}, "start_ramp_s", ">= 0 and <= 60"),
        ({"start_ramp_s": 60.5}, "start_ramp_s", ">= 0 and <= 60"),
        ({"estop": "drop"}, "estop", "one of 'hold', 'ramp', 'vent'"),
        ({"estop": None}, "estop", "one of 'hold', 'ramp', 'vent'"),
        ({"ramp_s": "1"}, "ramp_s", "> 0 and <= 60"),
        ({"ramp": 1.0}, "ramp", ""),
        ({}, "body", "give at least one of estop, ramp_s, start_ramp_s"),
    ],
)
def test_a_bad_safety_body_is_a_422_naming_the_field(
    app_client: AppClient, body: dict[str, Any], field: str, bound: str
) -> None:
    c = app_client.client
    before = ok(c.get("/api/safety"))
    r = c.put("/api/safety", json=body)
    assert r.status_code == 422, r.text
    msg = r.json()["message"]
    assert msg.startswith(f"{field}: ") and bound in msg, msg
    assert ok(c.get("/api/safety")) == before


def test_a_theta_limit_trip_ramps_to_p0(app_client_factory: Any) -> None:
    ac = app_client_factory(plant=make_plant("twin", seed=1), theta_limit_deg=10.0)
    c = ac.client
    ok(c.put("/api/safety", json={"ramp_s": 0.5}))
    ok(c.put("/api/reference", json={"kind": "constant", "amplitude_deg": 5.0}))
    ok(c.post("/api/start"))
    ac.step(600)
    ok(c.post("/api/load", json={"mass_kg": 20.0}))
    ok(c.post("/api/stop"))  # held at the command for no load: 20 kg pull the joint down
    ac.step(600)
    assert ok(c.get("/api/status"))["state"] == "stopped"  # no trip while holding
    assert samples(ac, 1)["theta"][0] < -10.0
    k1 = ok(c.post("/api/start"))["k"]
    ac.step(200)
    st = ok(c.get("/api/status"))
    assert st["state"] == "safe" and "beyond the limit 10 deg" in st["alarms"][-1]["reason"]
    active = st["safety"]["active"]
    assert active["mode"] == "ramp" and active["cause"] == "theta_limit"
    assert active["k_start"] == k1  # the run's first tick found theta beyond the limit
    d = samples(ac, 200)
    assert d["k"][0] == k1
    u, n = np.array(d["u"]), active["ramp_ticks"]
    assert n == 100 and abs(active["u_start"]) > 0.1  # the held command, ramped to P0
    want = active["u_start"] * (1.0 - np.arange(1, n + 1) / n)
    np.testing.assert_allclose(u[:n], want, rtol=0, atol=1e-12)
    assert np.all(u[n - 1 :] == 0.0)


# -- the same hold on the UDP path ---------------------------------------------------------------


@dataclass
class Lockstep:
    """The server's loop and the rig emulator, one tick each in turn, over loopback sockets."""

    ac: AppClient
    emu: RigEmulator
    plant: UdpPlant
    k: int = 0

    def introduce(self) -> None:
        """The server introduces itself before the first rig tick (a hold datagram)."""
        self.plant.hold()
        self._hand_over(0)

    def step(self, n: int = 1) -> None:
        """n ticks: the rig ticks (a measurement), the server ticks (a command), handed over."""
        for _ in range(n):
            now = self.k * 5 * MS
            self.emu.tick(now)
            assert select.select([self.plant._sock], [], [], 2.0)[0]
            self.ac.service.step(1)
            self._hand_over(now + MS)
            self.k += 1
        self.ac.pump()

    def _hand_over(self, now_ns: int) -> None:
        # The tick's command, and any sent between ticks (an e-stop writes one at once).
        sock = self.emu._sock
        assert select.select([sock], [], [], 2.0)[0]
        while select.select([sock], [], [], 0.0)[0]:
            data, addr = sock.recvfrom(256)
            self.emu.handle_datagram(data, addr, now_ns)


@pytest.fixture
def udp(app_client_factory: Any) -> Iterator[Lockstep]:
    emu = RigEmulator(make_plant("twin", seed=0), port=0, seed=0)
    plant = UdpPlant(f"127.0.0.1:{emu.address[1]}")
    try:
        ac = app_client_factory(plant=plant)  # closed by the app's lifespan at teardown
        lock = Lockstep(ac, emu, plant)
        lock.introduce()
        yield lock
    finally:
        emu.stop()


def test_estop_hold_on_the_udp_path_keeps_the_load(udp: Lockstep) -> None:
    ac = udp.ac
    c = ac.client
    st = ok(c.get("/api/status"))
    assert st["plant"] == "udp" and st["simulated"] is False and st["preset"] == "hardware"
    udp.emu.plant.set_load(5.0)  # the load hangs on the rig
    udp.step(40)  # the link comes up; the joint hangs under the load, held at P0
    k_e, d = hold_at_15_deg(ac, udp.step)
    theta, u = np.array(d["theta"]), np.array(d["u"])
    i = 800
    assert abs(theta[i - 1] - 15.0) < 0.5
    drift = float(np.max(np.abs(theta[i:] - theta[i - 1])))
    print(f"\nUDP hold: theta {theta[i - 1]:.3f} deg at the e-stop, max drift {drift:.3f} deg")
    u_hold = float(np.mean(u[i - 20 : i]))
    assert drift < 1.0 and np.allclose(u[i:], u_hold, rtol=0, atol=1e-12)
    # what the rig applied: the held command, every tick (no HOLD flag, no timeout)
    rs = udp.emu.status()
    assert not rs["safe"] and rs["u_v"] == pytest.approx(u_hold, abs=1e-6)
    link = udp.plant.link_stats()
    assert link["lost"] == 0 and link["stale_reads"] == 0 and link["healthy"]
    assert math.isfinite(theta[-1]) and k_e == d["k"][i]


def test_serve_flags_set_the_safe_state_and_the_preset() -> None:
    from pam_control.cli import build_parser
    from server.cli.serve import _settings

    argv = ["serve", "--estop-safe", "vent", "--preset", "baseline", "--confirm-paper"]
    s = _settings(build_parser().parse_args(argv))
    assert (s.estop_safe, s.preset, s.confirm_paper) == ("vent", "baseline", True)
    s = _settings(build_parser().parse_args(["serve"]))
    assert (s.estop_safe, s.preset, s.confirm_paper) == ("hold", "hardware", False)
    assert (s.safe_ramp_s, s.start_ramp_s) == (2.0, 1.0)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--estop-safe", "drop"])
