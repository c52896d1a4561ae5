"""The plants' optional abilities: declared on the protocol, defaulted, forwarded by wrappers."""

from __future__ import annotations

import math
import socket
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import pytest

from pam_control.plants.base import ABILITIES, SERIAL_LINK_KEYS, LinkStats, Plant, PlantBase
from pam_control.plants.registry import PLANTS, make_plant
from pam_control.plants.wrappers import InputGain
from server.rig.udp_plant import UdpPlant

#: The members every plant implements itself (no default).
CORE = {"Ts", "name", "reset", "read", "write", "hold", "load_kg", "set_load", "p_true"}

#: Each ability's default in PlantBase, as a call on the plant.
DEFAULTS: dict[str, tuple[Callable[[Any], Any], Any]] = {
    "simulated": (lambda p: p.simulated, True),
    "fault": (lambda p: p.fault, None),
    "theta_true": (lambda p: p.theta_true, math.nan),
    "arm": (lambda p: (p.arm(True), p.arm(False)), (None, None)),
    "phase_nudge_ns": (lambda p: p.phase_nudge_ns(), 0),
    "link_stats": (lambda p: p.link_stats(), None),
    "start": (lambda p: p.start(), None),
    "close": (lambda p: p.close(), None),
}


def _members(cls: type) -> set[str]:
    names = {n for n in vars(cls) if not n.startswith("_")}
    return names | set(getattr(cls, "__annotations__", {}))


def test_the_abilities_are_the_protocol_members_beyond_the_core() -> None:
    assert set(ABILITIES) == _members(Plant) - CORE
    assert set(DEFAULTS) == set(ABILITIES)


@pytest.mark.parametrize("ability", ABILITIES)
def test_plant_base_gives_each_ability_its_default(ability: str) -> None:
    class Bare(PlantBase):
        def write(self, u: float) -> None:
            pass

    call, expected = DEFAULTS[ability]
    got = call(Bare())
    if isinstance(expected, float) and math.isnan(expected):
        assert math.isnan(got)
    else:
        assert got == expected


@pytest.mark.parametrize("name", PLANTS)
def test_every_registered_plant_has_every_ability(name: str) -> None:
    plant = make_plant(name, seed=0)
    assert isinstance(plant, Plant)
    for ability in ABILITIES:
        assert hasattr(plant, ability), ability
    assert plant.simulated is True
    assert plant.fault is None
    assert plant.theta_true == 0.0  # at rest, noise-free
    assert plant.arm(True) is None and plant.arm(False) is None
    assert plant.phase_nudge_ns() == 0
    assert plant.link_stats() is None
    assert plant.start() is None and plant.close() is None


@pytest.fixture
def udp_plant() -> Iterator[UdpPlant]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rig:
        rig.bind(("127.0.0.1", 0))
        plant = UdpPlant(f"127.0.0.1:{rig.getsockname()[1]}", watchdog_ticks=1)
        yield plant
        plant.close()


def test_the_udp_plant_has_every_ability(udp_plant: UdpPlant) -> None:
    p = udp_plant
    assert isinstance(p, Plant)
    assert p.simulated is False
    assert math.isnan(p.theta_true)
    assert p.start() is None
    assert p.phase_nudge_ns() == 0  # too young to judge
    stats = p.link_stats()
    assert set(stats) == set(LinkStats.__annotations__) - SERIAL_LINK_KEYS
    assert p.fault is None  # start-up grace
    p.read()
    p.read()  # silent for more than watchdog_ticks: a fault while armed, none while disarmed
    assert p.arm(False) is None and p.fault is None
    assert p.arm(True) == p.fault is not None and "no measurement" in p.fault
    assert p.close() is None
    assert p.close() is None  # idempotent


class Marked(PlantBase):
    """A plant whose every ability returns something other than the default, and says so."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[str, Any]] = []

    def reset(self) -> None:
        pass

    def read(self) -> float:
        return 0.0

    def write(self, u: float) -> None:
        pass

    @property
    def p_true(self) -> float:
        return 0.0

    simulated = False

    @property
    def fault(self) -> str | None:
        return "marked"

    @property
    def theta_true(self) -> float:
        return 12.5

    def arm(self, running: bool) -> str | None:
        self.calls.append(("arm", running))
        return f"armed={running}"

    def phase_nudge_ns(self) -> int:
        return 1234

    def link_stats(self) -> LinkStats | None:
        return {"sent": 7}

    def start(self) -> Awaitable[None] | None:
        self.calls.append(("start", None))
        return None

    def close(self) -> Awaitable[None] | None:
        self.calls.append(("close", None))
        return None


FORWARDED: dict[str, tuple[Callable[[Any], Any], Any, list[tuple[str, Any]]]] = {
    "simulated": (lambda p: p.simulated, False, []),
    "fault": (lambda p: p.fault, "marked", []),
    "theta_true": (lambda p: p.theta_true, 12.5, []),
    "arm": (lambda p: p.arm(True), "armed=True", [("arm", True)]),
    "phase_nudge_ns": (lambda p: p.phase_nudge_ns(), 1234, []),
    "link_stats": (lambda p: p.link_stats(), {"sent": 7}, []),
    "start": (lambda p: p.start(), None, [("start", None)]),
    "close": (lambda p: p.close(), None, [("close", None)]),
}


def test_the_forwarding_table_covers_every_ability() -> None:
    assert set(FORWARDED) == set(ABILITIES)


@pytest.mark.parametrize("ability", ABILITIES)
def test_input_gain_forwards_each_ability(ability: str) -> None:
    inner = Marked()
    wrapped = InputGain(inner, 1.3)
    assert isinstance(inner, Plant) and isinstance(wrapped, Plant)
    call, expected, calls = FORWARDED[ability]
    assert call(wrapped) == expected
    assert inner.calls == calls


def test_input_gain_forwards_the_udp_plant(udp_plant: UdpPlant) -> None:
    wrapped = InputGain(udp_plant, 1.0)
    assert wrapped.simulated is False
    assert set(wrapped.link_stats() or {}) == set(LinkStats.__annotations__) - SERIAL_LINK_KEYS
    wrapped.arm(False)
    assert udp_plant.armed is False
