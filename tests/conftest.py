"""Shared fixtures: a real ``pam-control serve`` on loopback, and an in-process app.

- ``live_server_factory(*args, env={...})`` starts ``pam-control serve`` (``python -c``) on
  127.0.0.1 on a free port in a subprocess (no ``uv run``), waits for ``/healthz`` and returns a
  :class:`LiveServer` (``base_url``, ``ws_url``, ``restart()``, ``stop()``, ``log()``). Every
  server it started is stopped at teardown (SIGTERM, then kill). The run database goes to the
  test's tmp dir unless ``PAM_DB`` is given.
- ``live_server``: one such server with ``--plant arx`` (module-scoped).
- ``app_client``: the app in process with ``timing="manual"`` (ticks only on ``step(n)``), a
  Starlette ``TestClient`` with the lifespan running, deterministic to the tick.

It also gives every test its markers and its xdist group (``pytest_collection_modifyitems``,
below; the layout and the quick command are in docs/testing.md):

- by folder: ``unit/`` → ``unit``, ``server/`` → ``server``, ``e2e/`` → ``e2e``, ``browser/`` →
  ``browser``, ``firmware/`` → ``firmware``, ``lint/`` → ``lint``; the last four are also ``slow``;
- by fixture, in any folder (a file added at the ``tests/`` root too): a test on a real
  ``pam-control serve`` (``live_server``, ``live_server_factory``, or a fixture annotated to
  return or yield a ``LiveServer``) is ``e2e`` and ``slow``, one on
  Chromium (``browser``) is ``browser`` and ``slow``; a file at the root with the word
  ``browser``, ``e2e`` or ``live`` in its name (``test_browser_phone.py``) is marked so, and
  ``slow``;
- a test that uses a fixture of module (or class) scope stays on one xdist worker with the other
  tests of its file (``xdist_group``: its server or cluster starts once); the rest are handed
  out one by one. An explicit ``@pytest.mark.xdist_group`` wins.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

#: Debian's Chromium and the flags it needs here (root, no GPU, no network but loopback).
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

ROOT = Path(__file__).resolve().parent.parent

#: ``pam-control`` without the console script and without ``-m pam_control.cli``: run as
#: ``__main__``, that module's ``ArgError`` would not be the class ``server.cli.serve`` raises, and
# a
#: refusal would exit 1 instead of 2.
SERVE_MAIN = "import sys; from pam_control.cli import main; sys.exit(main(sys.argv[1:]))"


def pid_alive(pid: int) -> bool:
    """True while process ``pid`` runs (a zombie has ended)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ", 1)[1][0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def wait_until(cond: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    """Poll ``cond`` every 20 ms until it holds or ``timeout_s`` passes; its last value.

    A bound on waiting for a state, not a timed assertion.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LiveServer:
    """``pam-control serve`` in a subprocess on 127.0.0.1.

    Parameters
    ----------
    args : list of str
        Extra ``serve`` arguments (``--plant arx``, ``--token T``, ...).
    env : dict
        Extra environment (``PAM_*`` settings); the parent's ``PAM_*`` variables are dropped.
    port : int
        0 picks a free port at each start.
    """

    args: list[str] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)
    port: int = 0
    startup_timeout_s: float = 120.0  # a bound, not a timing: a loaded machine imports slowly
    proc: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None
    token: str | None = None

    @property
    def base_url(self) -> str:
        """``http://127.0.0.1:PORT``."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        """``ws://127.0.0.1:PORT/ws``."""
        return f"ws://127.0.0.1:{self.port}/ws"

    def headers(self) -> dict[str, str]:
        """The bearer header when the server has a token."""
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def client(self, **kw: Any) -> httpx.Client:
        """An httpx client on the base URL (with the token's header)."""
        return httpx.Client(base_url=self.base_url, headers=self.headers(), timeout=10.0, **kw)

    def start(self) -> LiveServer:
        """Start and wait for ``/healthz``; raises with the log's tail if it does not come up."""
        if self.proc is not None and self.proc.poll() is None:
            return self
        picked = not self.port
        if picked:
            self.port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
        # the e-stop listener on a free port: port + 1 may be the next test server's port
        env["PAM_ESTOP_PORT"] = "0"
        env.update(self.env)
        if "--token" in self.args:
            self.token = self.args[self.args.index("--token") + 1]
        elif "PAM_TOKEN" in env:
            self.token = env["PAM_TOKEN"]
        cmd = [sys.executable, "-c", SERVE_MAIN, "serve", "--host", "127.0.0.1"]
        cmd += ["--port", str(self.port), *self.args]
        fd, name = tempfile.mkstemp(prefix=f"pam-server-{self.port}-", suffix=".log")
        os.close(fd)
        self.log_path = Path(name)
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                if picked and "address already in use" in self.log():
                    # another xdist worker's server took the port between free_port() and bind
                    self.proc = None
                    self.port = 0
                    return self.start()
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.base_url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            time.sleep(0.05)  # polling for start-up, not a timed assertion
        self.stop()
        raise RuntimeError(f"server did not answer /healthz in {self.startup_timeout_s} s")

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, wait, then SIGKILL; returns the exit status."""
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=timeout_s)
        self.proc = None
        return proc.returncode

    def kill(self) -> None:
        """SIGKILL at once (crash tests)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def restart(self) -> LiveServer:
        """Stop and start again on the same port with the same arguments."""
        self.stop()
        return self.start()

    def log(self) -> str:
        """The server's output so far (stdout and stderr)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")


@pytest.fixture
def live_server_factory(tmp_path: Path) -> Iterator[Callable[..., LiveServer]]:
    """``factory(*args, env=None, port=0) -> LiveServer`` (started); all stopped at teardown."""
    started: list[LiveServer] = []

    def factory(*args: str, env: dict[str, str] | None = None, port: int = 0) -> LiveServer:
        e = {"PAM_DB": str(tmp_path / f"runs-{len(started)}.db")}
        e.update(env or {})
        srv = LiveServer(args=list(args), env=e, port=port)
        started.append(srv)
        return srv.start()

    yield factory
    for srv in started:
        srv.stop()
        if srv.log_path is not None:
            srv.log_path.unlink(missing_ok=True)


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A real server with ``--plant arx`` for the module (started once), without sensor noise.

    The tests on it pin exact figures (a reference of 0 before a step, p_hat converging to
    p_true), so they ask for the noise-free plant; the plant's default is 0.05 deg.
    """
    db = tmp_path_factory.mktemp("live") / "runs.db"
    args = ["--plant", "arx", "--plant-noise-deg", "0"]
    srv = LiveServer(args=args, env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()
    if srv.log_path is not None:
        srv.log_path.unlink(missing_ok=True)


@dataclass
class AppClient:
    """An in-process app with manual ticking: ``client`` (TestClient), ``service``, ``hub``."""

    client: Any
    app: Any

    @property
    def service(self) -> Any:
        """The app's :class:`server.loop.core.LoopService`."""
        return self.app.state.service

    @property
    def hub(self) -> Any:
        """The app's :class:`server.loop.hub.Hub`."""
        return self.app.state.hub

    def step(self, n: int = 1) -> int:
        """Run n ticks, then let the hub fan them out (history, listeners, clients)."""
        k = int(self.service.step(n))
        self.pump()
        return k

    def pump(self) -> None:
        """Run the hub's pump on the app's event loop now."""
        portal = self.client.portal
        assert portal is not None
        portal.call(self.app.state.hub.pump)


@pytest.fixture
def app_client_factory(tmp_path: Path) -> Iterator[Callable[..., AppClient]]:
    """``factory(**settings) -> AppClient``: an in-process app, lifespan entered; closed after.

    ``plant=`` may be a plant name or a plant object (injected instead of making one). The ARX
    plant by name is noise-free unless ``plant_noise_deg`` is given: the tests pin exact figures
    (the plant's default is 0.05 deg).
    """
    from fastapi.testclient import TestClient

    from server.api.app import create_app
    from server.settings import Settings

    stack = contextlib.ExitStack()

    def factory(**overrides: Any) -> AppClient:
        opts: dict[str, Any] = {
            "plant": "arx",
            "timing": "manual",
            "allowed_hosts": ["testserver"],
            "db": tmp_path / "runs.db",
            "record": False,
            "gc_freeze": False,
        }
        plant = overrides.pop("plant", None)
        if isinstance(plant, str):
            opts["plant"] = plant
            plant = None
        opts.update(overrides)
        if opts["plant"] == "arx" and "plant_noise_deg" not in overrides:
            opts["plant_noise_deg"] = 0.0
        app = create_app(Settings(**opts), plant=plant)
        client = stack.enter_context(TestClient(app, base_url="http://testserver"))
        return AppClient(client, app)

    with stack:
        yield factory


@pytest.fixture
def app_client(app_client_factory: Callable[..., AppClient]) -> AppClient:
    """The app in process, ``--plant arx``, manual ticking."""
    return app_client_factory()


# -- markers and xdist groups -------------------------------------------------------------------
TESTS = Path(__file__).resolve().parent

#: The folders of tests/ and the markers each gives its tests.
FOLDER_MARKERS: dict[str, tuple[str, ...]] = {
    "unit": ("unit",),
    "server": ("server",),
    "e2e": ("e2e", "slow"),
    "browser": ("browser", "slow"),
    "firmware": ("firmware", "slow"),
    "lint": ("lint", "slow"),
}

#: Fixtures that mean a real server or a real browser, wherever the test lives.
FIXTURE_MARKERS: dict[str, tuple[str, ...]] = {
    "live_server": ("e2e", "slow"),
    "live_server_factory": ("e2e", "slow"),
    "browser": ("browser", "slow"),
}

#: A file at the tests/ root (not yet in its folder) with one of these words in its name.
ROOT_NAME_MARKERS: dict[str, tuple[str, ...]] = {
    "browser": ("browser", "slow"),
    "e2e": ("e2e", "slow"),
    "live": ("e2e", "slow"),
}


#: The markers of tests that run on the wall clock (one xdist worker runs them all, in turn).
REALTIME_MARKERS = frozenset({"e2e", "browser", "firmware"})


def _markers_of(item: pytest.Item) -> set[str]:
    """The markers ``item`` gets from its folder, its fixtures and (at the root) its name."""
    path = Path(str(item.path)).resolve()
    names: set[str] = set()
    try:
        parts = path.relative_to(TESTS).parts
    except ValueError:  # a test outside tests/ (a path given on the command line)
        parts = ()
    if len(parts) > 1:
        names.update(FOLDER_MARKERS.get(parts[0], ()))
    elif parts:
        for word in path.stem.split("_"):
            names.update(ROOT_NAME_MARKERS.get(word, ()))
    for fixture in getattr(item, "fixturenames", ()):
        names.update(FIXTURE_MARKERS.get(fixture, ()))
    info = getattr(item, "_fixtureinfo", None)
    for defs in info.name2fixturedefs.values() if info is not None else ():
        for d in defs:
            # a fixture that yields a real server (``-> Iterator[LiveServer]``)
            if "LiveServer" in str(getattr(d.func, "__annotations__", {}).get("return", "")):
                names.update(("e2e", "slow"))
    return names


def _shares_a_module_fixture(item: pytest.Item) -> bool:
    """True when a fixture in ``item``'s closure lives for its module or class."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(
        d.scope in ("module", "class", "package")
        for defs in info.name2fixturedefs.values()
        for d in defs
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Markers by folder and fixture; module-fixture tests of a file kept on one xdist worker."""
    for item in items:
        names = _markers_of(item)
        for name in sorted(names):
            item.add_marker(name)
        if item.get_closest_marker("xdist_group") is not None:
            continue
        if names & REALTIME_MARKERS:
            # Real servers, browsers and the emulated MCU keep time on the wall clock: they run
            # one after the other on one worker (as in a serial run), never two loops at once.
            # (Handed out to both workers they took 1059 s instead of 1401, and two of
            # them failed on the load: docs/testing.md.)
            item.add_marker(pytest.mark.xdist_group("realtime"))
        elif _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
