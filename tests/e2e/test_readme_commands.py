"""The README's scripting examples, run as printed against a real server on the defaults.

Every ``curl`` command quoted in README.md (inline code spans) is run with the real curl against
``pam-control serve`` with no options but a free port: the host and port ``127.0.0.1:8000`` in
the text are replaced by the server's, nothing else. Each must answer 2xx (``--fail``). The
PATCH example once named ``k_sw``, a field of the paper's law, while the live default is the
``hardware`` preset (``asmc_hw``), and answered 422.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import LiveServer

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()
CURLS = re.findall(r"`(curl [^`]+)`", README)

pytestmark = pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")


def test_the_readme_quotes_curl_examples() -> None:
    assert len(CURLS) >= 3, CURLS
    assert all("127.0.0.1:8000" in c for c in CURLS), CURLS


@pytest.fixture(scope="module")
def default_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    db = tmp_path_factory.mktemp("readme") / "runs.db"
    srv = LiveServer(args=[], env={"PAM_DB": str(db)}).start()
    yield srv
    srv.stop()


@pytest.mark.parametrize("command", CURLS)
def test_each_readme_curl_command_succeeds_on_the_defaults(
    default_server: LiveServer, command: str
) -> None:
    argv = shlex.split(command.replace("127.0.0.1:8000", f"127.0.0.1:{default_server.port}"))
    done = subprocess.run(
        [argv[0], "--fail-with-body", "--silent", "--show-error", "--max-time", "30", *argv[1:]],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, (command, done.stdout, done.stderr)


def test_the_readme_patch_changes_the_live_controller(default_server: LiveServer) -> None:
    """The PATCH example's field and value are what the controller then holds."""
    patch = next(c for c in CURLS if "PATCH" in c and "/api/controller" in c)
    body = re.search(r"-d '([^']+)'", patch)
    assert body is not None
    changes = json.loads(body.group(1))
    subprocess.run(
        shlex.split(patch.replace("127.0.0.1:8000", f"127.0.0.1:{default_server.port}")),
        capture_output=True,
        timeout=60,
        check=True,
    )
    cfg = httpx.get(default_server.base_url + "/api/controller", timeout=30).json()
    for name, value in changes.items():
        assert cfg[name] == value
