"""Every shell command printed in README.md and docs/*.md, run against the current defaults.

Which text is a printed command (the rule):

1. every line of a fenced block tagged ``sh``, ``bash``, ``shell`` or ``console`` (in ``console``
   blocks only the lines after a ``$`` prompt), its trailing ``# comment`` cut;
2. a line of an untagged fenced block that starts with ``uv run`` or ``pam-control`` (the docs'
   command lists and synopses), with its indented continuation lines;
3. an indented ``$ `` line outside a fence;
4. an inline code span that starts with ``uv run``, ``pam-control``, ``python``, ``curl``,
   ``printf``, ``docker``, ``npm`` or ``.ci/run``.

What is done with each (one test id per distinct command, named by its first place in the docs):

- **synopsis** (a usage line: ``[...]``, ``(a | b)``, ``...``): not typed as printed, so the
  command's ``--help`` must name every ``--option`` the line names and every lower-case choice
  it lists (``--plant twin|arx``);
- **name** (``pam-control WORD`` in prose, no ``uv run``, no options: "see ``pam-control tune``"):
  ``--help`` of the named command must succeed;
- **curl** / **printf | nc**: run with the real tool against one real ``pam-control serve`` on the
  defaults, started by a fixture on a free loopback port; ``127.0.0.1:8000`` in the text becomes
  its port, ``127.0.0.1:8001`` its e-stop port; a curl must answer 2xx (``--fail-with-body``);
- **serve** (long-running): started with its own options on a free loopback port
  (``--host``/``--port`` replaced, a fresh database), must answer ``/healthz`` and
  ``/api/status``, then is stopped;
- **rig** (long-running): started on a free UDP port, must answer a command datagram with a
  measurement (``--serial``: must print its pseudo-terminal), then is stopped;
- **benchmarks** (``python benchmarks/X.py``): measurements of minutes, so ``--help`` runs and
  must name every option the line names; their figures are not asserted anywhere;
- everything else runs as printed in a subprocess in a temporary directory, exit status 0, with
  these rewrites and nothing else: the placeholders ``ID`` (a recorded run in a fixture database,
  ``$PAM_DB``), ``PATH`` (that database), ``FILE`` (``examples/load-and-gain.toml``), ``F.csv``
  and ``HOST:PORT`` (the fixture's rig emulator) filled in; ``/tmp/`` paths moved into the
  temporary directory; a command that talks to a server (``experiment`` without ``--plant``,
  ``presets``) pointed at a fixture server; and the studies shortened (:data:`SHORTEN`: e.g.
  ``--duration 2``, ``tune --budget 2 --variants 0 --no-table3``) -- the figures the docs print
  at full length are checked by ``tests/test_readme.py``;
- **skipped**: ``pytest ...`` lines (parts of the suite that runs this), a command naming an
  IPv4 address other than loopback (a rig or machine on the lab's network: no traffic leaves
  this machine), and the explicit :data:`SKIP` list, each with its reason (hardware, a
  network beyond loopback, the test suite itself).

A command in the docs that fits none of these fails :func:`test_every_command_has_a_way_to_run`.
"""

from __future__ import annotations

import contextlib
import json
import re
import shlex
import shutil
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from conftest import ROOT, LiveServer, free_port

pytestmark = pytest.mark.slow

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SPAN_WORDS = (
    "uv run ",
    "pam-control ",
    "python ",
    "curl ",
    "printf ",
    "docker ",
    "npm ",
    ".ci/run",
)
#: A usage line: brackets, a group (not a shell's ``$(``), alternatives, ``...``, or an
#: upper-case placeholder other than those the test fills in (ID, PATH, FILE, T).
SYNOPSIS = re.compile(
    r"\[|(?<!\$)\(|\\\||\s\|\s|\.\.\.|\|[A-Za-z-]"
    r"|(?<![\w$])(?!ID\b|PATH\b|FILE\b|T\b)[A-Z][A-Z_]*\b(?![.:\w])"
)

#: Commands not run, each with why (the command as normalised: without ``uv run``).
SKIP: dict[str, str] = {
    "pytest": "the test suite itself",
    ".ci/run": "the whole CI run (the suite, the browser and firmware tests)",
    "uv sync": "fetches packages from the network and rewrites the environment the tests run in",
    "npm ci": "fetches uPlot from the npm registry (the network)",
    "docker build -t pam-control .": "pulls the base image and packages from the network",
    "export PAM_TOKEN=$(openssl rand -hex 16)": "sets a shell variable for the docker run below",
    "docker run --rm -p 8000:8000 -e PAM_TOKEN -v pam-runs:/data pam-control": (
        "needs the image that docker build makes (the network)"
    ),
    "pam-control serve --plant udp --rig 192.168.1.50:9870 --token T --estop-safe hold": (
        "a rig on the lab network (192.168.1.50)"
    ),
    "pam-control serve --plant serial --rig /dev/ttyACM0 --baud 1000000": (
        "a microcontroller on a USB serial port (hardware); tests/test_serial_link.py runs the "
        "same options on the emulator's pseudo-terminal"
    ),
    "pam-control sweep --preset hardware --plant twin --lam 6:24:6 --k-s 6:24:6 --duration 20 "
    "--dask tcp://10.0.0.5:8786": "a Dask scheduler on another machine (10.0.0.5)",
    "python -m server.jobs.tune_worker --nice 10": (
        "not typed: the server's tune job starts it and writes its arguments to its stdin "
        "(tests/test_tune_api.py runs it that way)"
    ),
    "python -c": "a fragment of a sentence, not a command",
}

#: An IPv4 address that is not loopback: traffic there would leave this machine.
_BEYOND_LOOPBACK = re.compile(r"\b(?!127\.)(?:\d{1,3}\.){3}\d{1,3}\b")

#: Options that make a study short, by sub-command: replaced when printed, appended if not.
SHORTEN: dict[str, dict[str, str | None]] = {
    "table3": {"--duration": "2"},
    "trend": {"--duration": "2"},
    "robustness": {"--duration": "2"},
    "ablation": {"--duration": "2"},
    "sweep": {"--duration": "2"},
    "simulate": {"--duration": "2"},
    "identify": {"--duration": "10"},
    "tune": {"--budget": "2", "--variants": "0", "--duration": "2", "--no-table3": None},
}


@dataclass(frozen=True)
class Printed:
    """One command as the docs print it: the text, where it first appears."""

    text: str
    where: str
    typed: bool  # in a fence or on a ``$`` line: to be typed, not a name in a sentence


def _strip_comment(line: str) -> str:
    """``cmd  # comment`` -> ``cmd`` (a ``#`` inside quotes is kept)."""
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:
        return line.strip()
    if not tokens:
        return ""
    cut = re.search(r"\s#\s", line)
    return line[: cut.start()].strip() if cut else line.strip()


def extract(path: Path) -> list[Printed]:
    """The commands ``path`` prints, by the rule in the module docstring, in order."""
    rel = path.relative_to(ROOT)
    lines = path.read_text().splitlines()
    out: list[Printed] = []
    prose: list[tuple[int, str]] = []
    i = 0
    while i < len(lines):
        m = re.match(r"^\s*```(\w*)", lines[i])
        if not m:
            if re.match(r"^\s{2,}\$ ", lines[i]):
                out.append(Printed(lines[i].strip()[2:].strip(), f"{rel}:{i + 1}", True))
            else:
                prose.append((i, lines[i]))
            i += 1
            continue
        lang, j = m.group(1), i + 1
        while not lines[j].strip().startswith("```"):
            j += 1
        body = lines[i + 1 : j]
        for n, line in enumerate(body):
            where = f"{rel}:{i + 2 + n}"
            if lang in ("sh", "bash", "shell"):
                cmd = _strip_comment(line)
            elif lang == "console":
                cmd = _strip_comment(line.strip()[2:]) if line.strip().startswith("$ ") else ""
            elif lang == "" and line.startswith(("uv run ", "pam-control ")):
                cmd = line.strip()
                for cont in body[n + 1 :]:  # a synopsis wrapped onto indented lines
                    if not cont.startswith(" ") or not cont.strip():
                        break
                    cmd += " " + cont.strip()
                cmd = _strip_comment(cmd)
            else:
                cmd = ""
            if cmd:
                out.append(Printed(cmd, where, True))
        i = j + 1
    # inline spans: join the prose so that a span wrapped over two lines is one span
    text = "\n".join(line for _, line in prose)
    starts = [0]
    for _, line in prose:
        starts.append(starts[-1] + len(line) + 1)
    for m in re.finditer(r"(?<!`)`([^`]+)`(?!`)", text):
        span = " ".join(m.group(1).split())
        if span.startswith(SPAN_WORDS) or span == ".ci/run":
            k = max(n for n, s in enumerate(starts) if s <= m.start())
            out.append(Printed(span, f"{rel}:{prose[k][0] + 1}", span.startswith("uv run ")))
    return out


def normalise(cmd: str) -> str:
    """The command as it is looked up: README tables' ``\\|`` as ``|``, without ``uv run``."""
    cmd = cmd.replace("\\|", "|")
    return cmd.removeprefix("uv run ").strip()


def all_commands() -> dict[str, list[str]]:
    """Each distinct normalised command and every place the docs print it."""
    seen: dict[str, list[str]] = {}
    for path in DOCS:
        for p in extract(path):
            seen.setdefault(normalise(p.text), []).append(p.where)
    return seen


COMMANDS = all_commands()
TYPED = {normalise(p.text) for path in DOCS for p in extract(path) if p.typed}


def kind_of(cmd: str) -> str:
    """How the command is run (see the module docstring)."""
    if cmd in SKIP:
        return "skip"
    if cmd.startswith("pytest "):  # the suite, or a part of it: the suite runs it already
        return "skip"
    if _BEYOND_LOOPBACK.search(cmd):  # a real rig or machine on the lab's network
        return "skip"
    if cmd.startswith("python benchmarks/"):
        return "benchmark"
    if cmd.startswith("curl "):
        return "curl"
    if cmd.startswith("printf "):
        return "printf"
    if cmd.startswith("pam-control") and SYNOPSIS.search(cmd):
        return "synopsis"
    words = cmd.split()[1:]
    bare = all(not w.startswith("-") and w.islower() for w in words)
    if cmd.startswith("pam-control") and cmd not in TYPED and bare and words != ["runs", "list"]:
        return "name"
    if cmd.startswith("pam-control serve"):
        return "serve"
    if cmd.startswith("pam-control rig"):
        return "rig"
    if cmd.startswith(("pam-control", "python ", "lint-imports")):
        return "run"
    return "unknown"


def test_the_docs_print_commands() -> None:
    """The extraction finds the commands it should (a guard against a rule that finds none)."""
    assert len(COMMANDS) >= 60, sorted(COMMANDS)
    assert "pam-control serve" in COMMANDS
    assert any(c.startswith("curl -X PATCH 127.0.0.1:8000/api/controller") for c in COMMANDS)
    assert all("127.0.0.1:8000" in c for c in COMMANDS if c.startswith("curl ") and "8001" not in c)


def test_every_command_has_a_way_to_run() -> None:
    unknown = {c: COMMANDS[c] for c in COMMANDS if kind_of(c) == "unknown"}
    assert not unknown, unknown
    stale = [c for c in SKIP if c not in COMMANDS]
    assert not stale, f"skip-list entries no longer printed in the docs: {stale}"


def _needs_live(cmd: str) -> bool:
    """True for a command that talks to a running server or the rig emulator (wall-clock), or
    starts a Dask cluster of its own (two more processes busy beside a live loop's test)."""
    if kind_of(cmd) not in ("run", "synopsis", "name", "benchmark"):
        return True
    words = cmd.split()
    return (
        "HOST:PORT" in words
        or "--dask" in words
        or (len(words) > 1 and words[1] == "experiment" and "--plant" not in words)
    )


def _ids(kind: str) -> list[pytest.param]:  # type: ignore[valid-type]
    # A command that runs offline (no server, no emulator on the wall clock) is its own xdist
    # group, handed to any worker: only those that keep time join the one "realtime" worker.
    return [
        pytest.param(
            c,
            id=f"{COMMANDS[c][0]}: {c}"[:120],
            marks=() if _needs_live(c) else (pytest.mark.xdist_group(f"docs-offline: {c}"),),
        )
        for c in COMMANDS
        if kind_of(c) == kind
    ]


# --- fixtures ------------------------------------------------------------------------------


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-u", "-m", "pam_control.cli", *args]


def _env(db: Path) -> dict[str, str]:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("PAM_")}
    env["PAM_DB"] = str(db)
    return env


@pytest.fixture(scope="module")
def run_db(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A run database with one recorded closed-loop run (12 s, twin, the hardware preset)."""
    from pam_control.controllers import preset
    from pam_control.controllers.registry import make_controller
    from pam_control.loop import tick
    from pam_control.plants.registry import make_plant
    from pam_control.references import Reference
    from server.runs.storage import RunStore

    db = tmp_path_factory.mktemp("docs-db") / "runs.db"
    cfg = preset("hardware").config
    plant, ctrl = make_plant("twin", seed=1), make_controller(cfg)
    ref = Reference("pure_sine", 20.0, 0.5)
    with RunStore(db) as store:
        store.begin_run({"plant": "twin", "controller": cfg.to_dict()}).result(30)
        store.on_samples([tick(k, plant, ctrl, ref) for k in range(2400)])
        store.end_run("stopped")
    con = sqlite3.connect(db)
    (run_id,) = con.execute("SELECT max(id) FROM runs").fetchone()
    con.close()
    return db, int(run_id)


@dataclass
class Rig:
    """A ``pam-control rig`` subprocess and its UDP address."""

    proc: subprocess.Popen[str]
    host: str
    port: int
    first_line: str

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


def start_rig(args: list[str]) -> Rig:
    """``pam-control rig ARGS`` on a free port (``--port 0``); waits for its first line."""
    args = [a for a in args]
    if "--port" in args:
        args[args.index("--port") + 1] = "0"
    elif "--serial" not in args:
        args += ["--port", "0"]
    proc = subprocess.Popen(
        _cli("rig", *args), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # blocks until it prints (or exits: an empty line)
    m = re.search(r"(?:udp://)([\d.]+):(\d+)", line)
    if m is None:
        proc.kill()
        rest = proc.stdout.read()
        raise AssertionError(f"rig did not come up: {line!r} {rest[-2000:]!r}")
    return Rig(proc, m.group(1), int(m.group(2)), line)


def rig_answers(host: str, port: int) -> bool:
    """A command datagram to the rig comes back as a measurement."""
    from pam_control.rigproto import decode_measurement, encode_command

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        for seq in range(120):  # up to a minute on a loaded machine: a bound, not a timing
            s.sendto(encode_command(seq, 2.0, 2.0), (host, port))
            with contextlib.suppress(TimeoutError, OSError):
                data, _ = s.recvfrom(2048)
                decode_measurement(data)
                return True
    return False


def control_status(host: str, port: int) -> dict[str, object]:
    """The emulator's ``PAMX {"op": "status"}`` control datagram, answered (rig-protocol.md)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.5)
        for _ in range(120):  # a bound for a loaded machine, not a timing
            s.sendto(b"PAMX" + json.dumps({"op": "status"}).encode(), (host, port))
            with contextlib.suppress(TimeoutError, OSError):
                data, _ = s.recvfrom(65536)
                assert data[:4] == b"PAMX", data[:40]
                reply: dict[str, object] = json.loads(data[4:])
                return reply
    raise AssertionError("no answer to a control datagram")


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    """The README's emulator (``rig --plant twin``), for the ``serve --plant udp`` commands."""
    r = start_rig(["--plant", "twin"])
    yield r
    r.stop()


@pytest.fixture(scope="module")
def default_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """``pam-control serve`` with no options but a free port and a fresh database."""
    db = tmp_path_factory.mktemp("docs-server") / "runs.db"
    srv = LiveServer(args=[], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()


def _estop_port(srv: LiveServer) -> int:
    info = httpx.get(srv.base_url + "/api/loop", timeout=30).json()["estop_port"]
    return int(info["port"])


# --- the commands ----------------------------------------------------------------------------


def _help(argv: list[str]) -> str:
    done = subprocess.run(_cli(*argv, "--help"), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (argv, done.stderr[-2000:])
    return done.stdout


def _subcommand(words: list[str]) -> list[str]:
    """The sub-command words at the start of ``words`` (``runs export``, ``presets save``)."""
    sub: list[str] = []
    for w in words:
        if not re.fullmatch(r"[a-z][a-z0-9-]*", w) or len(sub) == 2:
            break
        sub.append(w)
    # a second word is a sub-sub-command only for the groups that have them
    if len(sub) == 2 and sub[0] not in ("runs", "presets"):
        sub = sub[:1]
    return sub


@pytest.mark.parametrize("cmd", _ids("synopsis"))
def test_synopsis_options_exist(cmd: str) -> None:
    words = cmd.replace("(", " ").replace("[", " ").replace("]", " ").replace(")", " ").split()
    sub = _subcommand(words[1:])
    text = _help(sub)
    for opt in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", cmd):
        assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), (opt, sub)
    for choices in re.findall(
        r"--[a-z][a-z0-9-]* \[?([a-z0-9.-]+(?:\|[a-z0-9.-]+)+)(?=[\s\])])", cmd
    ):
        for choice in choices.split("|"):
            assert re.search(rf"[{{,\s]{re.escape(choice)}[}},\s]", text), (choice, sub)


@pytest.mark.parametrize("cmd", _ids("name"))
def test_named_command_exists(cmd: str) -> None:
    _help(_subcommand(cmd.split()[1:]))


@pytest.mark.parametrize("cmd", _ids("benchmark"))
def test_benchmark_accepts_its_printed_options(cmd: str) -> None:
    argv = shlex.split(cmd)
    script = ROOT / argv[1]
    assert script.is_file(), script
    done = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    for opt in (a for a in argv[2:] if a.startswith("--")):
        assert opt in done.stdout, (opt, done.stdout)


def _rewrite_ports(cmd: str, srv: LiveServer) -> str:
    cmd = cmd.replace("127.0.0.1:8001", f"127.0.0.1:{_estop_port(srv)}")
    return cmd.replace("127.0.0.1:8000", f"127.0.0.1:{srv.port}")


@pytest.mark.parametrize("cmd", _ids("curl"))
@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_command_succeeds(default_server: LiveServer, cmd: str) -> None:
    argv = shlex.split(_rewrite_ports(cmd, default_server))
    done = subprocess.run(
        [argv[0], "--fail-with-body", "--silent", "--show-error", "--max-time", "30", *argv[1:]],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, (cmd, done.stdout, done.stderr)


def test_the_readme_patch_changes_the_live_controller(default_server: LiveServer) -> None:
    """The README's PATCH example names a field of the default controller, and it takes."""
    patch = next(c for c in COMMANDS if c.startswith("curl -X PATCH") and "/api/controller" in c)
    body = re.search(r"-d '([^']+)'", patch)
    assert body is not None
    changes = json.loads(body.group(1))
    argv = shlex.split(_rewrite_ports(patch, default_server))
    subprocess.run([argv[0], "--fail", *argv[1:]], capture_output=True, timeout=60, check=True)
    cfg = httpx.get(default_server.base_url + "/api/controller", timeout=30).json()
    for name, value in changes.items():
        assert cfg[name] == value


@pytest.mark.parametrize("cmd", _ids("printf"))
def test_shell_pipeline_succeeds(default_server: LiveServer, cmd: str) -> None:
    if shutil.which("nc") is None:
        pytest.skip("nc (netcat) is not installed; tests/test_estop_attacks.py sends the datagram")
    done = subprocess.run(
        ["bash", "-c", _rewrite_ports(cmd, default_server)], capture_output=True, timeout=60
    )
    assert done.returncode == 0, done.stderr


def _server_args(argv: list[str], rig: Rig) -> tuple[list[str], str | None]:
    """``serve``'s printed options for :class:`LiveServer` (which sets host and port)."""
    out: list[str] = []
    token = None
    it = iter(argv)
    for a in it:
        if a in ("--host", "--port"):
            next(it)
            continue
        if a == "--foxglove-port":  # a free port too: another test may hold 8765
            next(it)
            out += [a, str(free_port())]
            continue
        if a == "--token":
            token = next(it)
            if token.startswith("$("):
                token = "0123456789abcdef0123456789abcdef"  # $(openssl rand -hex 16)
            out += [a, token]
            continue
        out.append(a)
    addr = f"{rig.host}:{rig.port}"
    return [addr if a in ("HOST:PORT", "127.0.0.1:9870") else a for a in out], token


@pytest.mark.parametrize("cmd", _ids("serve"))
def test_serve_comes_up_and_answers(
    cmd: str, rig: Rig, tmp_path: Path, run_db: tuple[Path, int]
) -> None:
    argv = shlex.split(cmd)[2:]
    args, token = _server_args(argv, rig)
    db = tmp_path / "runs.db"
    args = [str(db) if a == "PATH" else a for a in args]
    srv = LiveServer(args=args, env={"PAM_DB": str(db)}).start()
    try:
        with srv.client() as c:
            assert c.get("/healthz").json() == {"ok": True}
            status = c.get("/api/status")
            assert status.status_code == 200, status.text
            if "--plant" in args:
                assert status.json()["plant"] == args[args.index("--plant") + 1]
    finally:
        srv.stop()
    assert token is None or srv.token == token


@pytest.mark.parametrize("cmd", _ids("rig"))
def test_rig_comes_up_and_answers(cmd: str) -> None:
    argv = shlex.split(cmd)[2:]
    r = start_rig(argv)
    try:
        if "--serial" in argv:  # its UDP port is the control port: a status request
            assert "on serial /dev/" in r.first_line, r.first_line
            assert control_status(r.host, r.port)["ok"] is True
        else:
            assert rig_answers(r.host, r.port), r.first_line
    finally:
        assert r.stop() == 0


def _shorten(argv: list[str]) -> list[str]:
    sub = argv[0] if argv else ""
    if sub == "identify" and "--plant" not in argv:
        return argv
    if sub == "simulate" and "--from-run" in argv:
        return argv
    out = list(argv)
    for opt, value in SHORTEN.get(sub, {}).items():
        if opt in out:
            if value is not None:
                out[out.index(opt) + 1] = value
        else:
            out += [opt] if value is None else [opt, value]
    return out


@pytest.mark.parametrize("cmd", _ids("run"))
def test_command_runs(
    cmd: str,
    tmp_path: Path,
    run_db: tuple[Path, int],
    request: pytest.FixtureRequest,
) -> None:
    db, run_id = run_db
    # the emulator only for the commands that name it (the others run offline, on any worker)
    rig: Rig | None = request.getfixturevalue("rig") if "HOST:PORT" in cmd.split() else None
    # a copy: the commands that record (experiment offline) do not change the fixture's runs
    mine = tmp_path / "runs.db"
    src, dst = sqlite3.connect(db), sqlite3.connect(mine)
    src.backup(dst)  # the WAL's pages too, which a file copy would miss
    src.close()
    dst.close()
    subs = {
        "ID": str(run_id),
        "PATH": str(mine),
        "FILE": str(ROOT / "examples" / "load-and-gain.toml"),
        "F.csv": str(tmp_path / "F.csv"),
    }
    if rig is not None:
        subs["HOST:PORT"] = f"{rig.host}:{rig.port}"
    argv = [str(tmp_path / a[5:]) if a.startswith("/tmp/") else a for a in shlex.split(cmd)]
    argv = [subs.get(a, a) for a in argv]  # after: tmp_path itself may be under /tmp
    if argv[0] == "pam-control":
        rest = _shorten(argv[1:])
        if rest[0] == "experiment" and "--plant" not in rest:
            # its own server: the curl commands may have left the default one running
            srv = LiveServer(args=[], env={"PAM_DB": str(tmp_path / "live.db")}).start()
            request.addfinalizer(srv.stop)
            rest += ["--server", srv.base_url]
        full = _cli(*rest)
    elif argv[0] == "python":
        full = [sys.executable, *argv[1:]]
    else:  # a console script of this environment (lint-imports: reads ./pyproject.toml)
        full = [str(Path(sys.executable).with_name(argv[0])), *argv[1:]]
    cwd = ROOT if argv[0] == "lint-imports" else tmp_path
    done = subprocess.run(
        full, cwd=cwd, env=_env(mine), capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, (full, done.stdout[-3000:], done.stderr[-3000:])
