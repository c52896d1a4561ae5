"""Build hook: fetch the web page's third-party assets with npm at build time.

Nothing third-party is committed. ``web/package.json`` pins uPlot (the dashboard's charts),
swagger-ui-dist and redoc (the API docs at ``/docs`` and ``/redoc``, served from here instead of
a CDN) exactly, and ``web/package-lock.json`` locks them and their dependencies with integrity
hashes; this hook runs ``npm ci --omit=peer --ignore-scripts`` in ``web/`` (no peer packages:
only the self-contained bundles are used; no install scripts: swagger-ui-dist's dependency
would otherwise phone home) and copies :data:`VENDOR_FILES` into ``web/vendor/`` (gitignored),
where the server serves them. It runs whenever hatchling builds the project -- so ``uv sync`` /
``uv run`` on a fresh clone sets the page up -- and returns at once when ``web/vendor/``
already matches the lock file (a stamp holds the lock's SHA-256). For a regular wheel it also
places the page under ``server/web/`` inside the wheel.

Without Node.js and npm on PATH the build stops with one line saying so. The Dockerfile's node
stage produces the same ``web/vendor/`` (files and stamp) so the Python stage needs no Node.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface

__all__ = ["VENDOR_FILES", "WebAssetsHook", "ensure_vendor", "lock_digest"]

#: (source under web/node_modules/, name in web/vendor/): what the pages load, and the licences.
VENDOR_FILES: tuple[tuple[str, str], ...] = (
    ("uplot/dist/uPlot.esm.js", "uPlot.esm.js"),
    ("uplot/dist/uPlot.min.css", "uPlot.min.css"),
    ("uplot/LICENSE", "LICENSE"),
    ("swagger-ui-dist/swagger-ui-bundle.js", "swagger-ui-bundle.js"),
    ("swagger-ui-dist/swagger-ui.css", "swagger-ui.css"),
    ("swagger-ui-dist/favicon-32x32.png", "favicon-32x32.png"),
    ("swagger-ui-dist/LICENSE", "swagger-ui.LICENSE"),
    ("swagger-ui-dist/NOTICE", "swagger-ui.NOTICE"),
    ("swagger-ui-dist/swagger-ui-bundle.js.LICENSE.txt", "swagger-ui-bundle.js.LICENSE.txt"),
    ("redoc/bundles/redoc.standalone.js", "redoc.standalone.js"),
    ("redoc/bundles/redoc.standalone.js.LICENSE.txt", "redoc.standalone.js.LICENSE.txt"),
    ("redoc/LICENSE", "redoc.LICENSE"),
)
#: The npm command (in web/): exactly the lock, no peer packages, no install scripts.
NPM_CI: tuple[str, ...] = (
    "ci",
    "--omit=peer",
    "--ignore-scripts",
    "--no-audit",
    "--no-fund",
    "--loglevel=error",
)
STAMP = ".stamp"
#: What the wheel carries of web/ (the page itself, not the npm files).
PAGE_ITEMS: tuple[str, ...] = ("index.html", "dashboard.css", "js", "vendor")

NODE_MISSING = (
    "pam-control: building the dashboard needs Node.js and npm (to fetch uPlot, Swagger UI and "
    "ReDoc), "
    "but `{what}` is not on PATH; install Node.js >= 18 with npm and build again."
)


def lock_digest(web: Path) -> str:
    """SHA-256 (hex) of ``web/package-lock.json``: the stamp that marks web/vendor/ current."""
    return hashlib.sha256((web / "package-lock.json").read_bytes()).hexdigest()


def vendor_current(web: Path) -> bool:
    """True when web/vendor/ holds every vendor file and its stamp matches the lock file."""
    vendor = web / "vendor"
    stamp = vendor / STAMP
    if not stamp.is_file():
        return False
    if stamp.read_text().strip() != lock_digest(web):
        return False
    return all((vendor / dest).is_file() for _, dest in VENDOR_FILES)


def ensure_vendor(web: Path) -> bool:
    """Make web/vendor/ current: ``npm ci`` and copy the files. Returns True if it ran npm.

    Raises
    ------
    SystemExit
        With one line, when Node.js/npm is missing or ``npm ci`` fails.
    """
    if vendor_current(web):
        return False
    for what in ("node", "npm"):
        if shutil.which(what) is None:
            raise SystemExit(NODE_MISSING.format(what=what))
    npm = shutil.which("npm")
    assert npm is not None
    proc = subprocess.run(
        [npm, *NPM_CI],
        cwd=web,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        tail = " | ".join(line for line in proc.stderr.strip().splitlines()[-3:] if line)
        raise SystemExit(f"pam-control: `npm ci` in web/ failed ({proc.returncode}): {tail}")
    modules = web / "node_modules"
    vendor = web / "vendor"
    vendor.mkdir(exist_ok=True)
    for src, dest in VENDOR_FILES:
        shutil.copyfile(modules / src, vendor / dest)
    # The stamp goes last so that an interrupted copy is redone next time.
    tmp = vendor / (STAMP + ".tmp")
    tmp.write_text(lock_digest(web) + "\n")
    os.replace(tmp, vendor / STAMP)
    return True


class WebAssetsHook(BuildHookInterface):
    """Hatch build hook (``[tool.hatch.build.hooks.custom]`` in pyproject.toml)."""

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        """Fetch the assets before a wheel build; a regular wheel also gets the page."""
        if self.target_name != "wheel":
            return  # the sdist ships web/'s sources; its own wheel build fetches the assets
        web = Path(self.root) / "web"
        if ensure_vendor(web):
            self.app.display_info("pam-control: fetched uPlot, Swagger UI, ReDoc into web/vendor/")
        if version == "standard":
            for item in PAGE_ITEMS:
                build_data["force_include"][str(web / item)] = f"server/web/{item}"
