"""The live stream on the Foxglove WebSocket protocol (``--foxglove-port``), read by a client
speaking the protocol over a real socket: every tick of the stream, in order, equal to the
samples the server keeps (``/api/samples``), and each event at its tick.
"""

from __future__ import annotations

import itertools
import json
import struct
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import pytest
from conftest import ROOT, LiveServer
from websockets.sync.client import connect

from pam_control.loop import TRACE_COLUMNS
from server.api.foxglove import EVENTS_TOPIC, SAMPLES_TOPIC
from server.settings import Settings

pytest.importorskip("foxglove")

SUBPROTOCOL = "foxglove.sdk.v1"
TS_NS = 5_000_000


def _messages(ws: Any, until: Callable[[list[Any], list[Any]], bool]) -> tuple[list, list]:
    """Read binary messageData frames (op 1: subscription id, log time, payload) until done."""
    samples: list[tuple[int, dict[str, Any]]] = []
    events: list[tuple[int, dict[str, Any]]] = []
    while not until(samples, events):
        msg = ws.recv(timeout=20)
        if isinstance(msg, str):
            continue
        op, sub, log_time = struct.unpack_from("<BIQ", msg)
        assert op == 1, op
        payload = json.loads(msg[13:])
        (samples if sub == 1 else events).append((log_time, payload))
    return samples, events


@pytest.mark.parametrize("loop_process", ["1", "0"])
def test_the_foxglove_stream_carries_every_tick_and_event(
    live_server_factory: Callable[..., LiveServer], loop_process: str
) -> None:
    srv = live_server_factory(
        "--plant", "arx", env={"PAM_LOOP_PROCESS": loop_process, "PAM_FOXGLOVE_PORT": "0"}
    )
    with srv.client() as c:
        fox = c.get("/api/loop").json()["foxglove"]
        assert fox["topics"] == [SAMPLES_TOPIC, EVENTS_TOPIC]
        with connect(f"ws://127.0.0.1:{fox['port']}", subprotocols=[SUBPROTOCOL]) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo" and info["name"] == "pam-control"
            adv = json.loads(ws.recv(timeout=10))
            assert adv["op"] == "advertise"
            chans = {ch["topic"]: ch for ch in adv["channels"]}
            schema = json.loads(chans[SAMPLES_TOPIC]["schema"])
            assert list(schema["properties"]) == list(TRACE_COLUMNS)
            assert chans[SAMPLES_TOPIC]["encoding"] == "json"
            subs = [
                {"id": 1, "channelId": chans[SAMPLES_TOPIC]["id"]},
                {"id": 2, "channelId": chans[EVENTS_TOPIC]["id"]},
            ]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            # the subscription takes effect on the server's own threads: wait for a sample
            _messages(ws, lambda s, e: len(s) > 0)
            k0 = c.post("/api/start").json()["k"]
            samples, events = _messages(ws, lambda s, e: bool(s) and s[-1][1]["k"] > k0 + 100)
            kl = c.post("/api/load", json={"mass_kg": 3.0}).json()["k"]
            more, evs = _messages(
                ws, lambda s, e: any(p["kind"] == "load" for _, p in e) and s[-1][1]["k"] > kl
            )
            samples += more
            events += evs
    # in order, no tick missing, log times exactly Ts apart
    ks = [p["k"] for _, p in samples]
    assert ks == list(range(ks[0], ks[0] + len(ks)))
    times = [t for t, _ in samples]
    assert all(b - a == TS_NS for a, b in itertools.pairwise(times))
    # each tick equal to what the server keeps (the same samples, another path)
    with srv.client() as c:
        hist = c.get("/api/samples").json()
    by_k = {k: i for i, k in enumerate(hist["k"])}
    common = [p for _, p in samples if p["k"] in by_k]
    assert len(common) > 100
    for p in common:
        i = by_k[p["k"]]
        for col in TRACE_COLUMNS:
            assert p[col] == hist[col][i], (p["k"], col)
    # the events: the run's start and the load step, each at its tick's log time
    start = next(p for _, p in events if p["kind"] == "run" and p.get("action") == "start")
    (lt, load) = next((t, p) for t, p in events if p["kind"] == "load")
    assert start["k"] == k0 and load["k"] == kl and load["mass_kg"] == 3.0
    t_of = {p["k"]: t for t, p in samples}
    if kl in t_of:
        assert lt == t_of[kl]


def test_the_foxglove_port_is_loopback_only() -> None:
    with pytest.raises(ValueError, match="loopback only"):
        Settings(host="0.0.0.0", token="x" * 32, foxglove_port=0)
    cmd = [sys.executable, "-m", "pam_control.cli", "serve", "--foxglove-port", "70000"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--foxglove-port" in r.stderr and "65535" in r.stderr
    assert "Traceback" not in r.stderr
