"""The import direction of docs/design.md: import-linter's contracts (pyproject.toml) hold, an
upward import breaks them, and no module of pam_control or server is on an import cycle."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("pam_control", "server")


def _lint_imports(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess[str]:
    """Run the venv's ``lint-imports`` in ``cwd`` with ``pythonpath`` first on the path."""
    exe = Path(sys.executable).parent / "lint-imports"
    if not exe.exists():
        found = shutil.which("lint-imports")
        if found is None:
            pytest.fail("lint-imports is not installed (import-linter: the dev dependency group)")
        exe = Path(found)
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run(
        [str(exe), "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _import_map(pythonpath: Path) -> dict[str, set[str]]:
    """Each module of PACKAGES (found first on ``pythonpath``) and the modules it imports.

    grimp builds the graph in a fresh interpreter, so the packages it reads are the ones on
    ``pythonpath``, not those this process has imported. Every import counts, function-level
    ones included.
    """
    code = (
        "import json, sys, grimp\n"
        "g = grimp.build_graph(*sys.argv[1:], cache_dir=None)\n"
        "print(json.dumps({m: sorted(g.find_modules_directly_imported_by(m)) for m in g.modules}))"
    )
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    proc = subprocess.run(
        [sys.executable, "-c", code, *PACKAGES],
        cwd=pythonpath,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return {m: set(v) for m, v in json.loads(proc.stdout).items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Groups of more than one module that import each other, directly or not.

    Tarjan's strongly connected components, iterative: ``work`` holds the depth-first path as
    (module, its sorted successors, index of the next successor to look at).
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    work: list[tuple[str, list[str], int]] = []
    out: list[list[str]] = []

    def enter(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        work.append((v, sorted(w for w in graph.get(v, ()) if w != v), 0))

    for root in sorted(graph):
        if root in index:
            continue
        enter(root)
        while work:
            v, succ, i = work[-1]
            if i < len(succ):
                work[-1] = (v, succ, i + 1)
                w = succ[i]
                if w not in index:
                    enter(w)
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[v])
            if low[v] == index[v]:
                group = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    group.append(w)
                    if w == v:
                        break
                if len(group) > 1:
                    out.append(sorted(group))
    return out


def test_cycle_finder_on_a_small_graph() -> None:
    g = {"p.a": {"p.b"}, "p.b": {"p.c"}, "p.c": {"p.a", "p.d"}, "p.d": set(), "p.e": {"p.e"}}
    assert _cycles(g) == [["p.a", "p.b", "p.c"]]
    g["p.d"] = {"p.e"}
    g["p.e"] = {"p.b"}
    assert _cycles(g) == [["p.a", "p.b", "p.c", "p.d", "p.e"]]


def test_lint_imports_keeps_every_contract() -> None:
    proc = _lint_imports(ROOT, ROOT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    assert "0 broken" in out
    for name in ("is layered", "does not import the server", "no import cycle"):
        assert name in out and "KEPT" in out


def test_no_module_of_pam_control_or_server_is_on_an_import_cycle() -> None:
    graph = _import_map(ROOT)
    assert {m.split(".")[0] for m in graph} == set(PACKAGES)
    assert "pam_control.plants.registry" in graph["server.rig.plants"]
    assert _cycles(graph) == []


def test_an_upward_import_breaks_the_layers(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    model = tmp_path / "pam_control" / "model.py"
    model.write_text(
        model.read_text()
        + "\n\ndef _upward() -> None:\n    import pam_control.cli  # noqa: F401  (deliberate)\n"
    )
    proc = _lint_imports(tmp_path, tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-4000:]
    assert "pam_control.model is not allowed to import pam_control.cli" in out
    assert "BROKEN" in out
    # and it closes a cycle: cli imports (through simulate, ...) model
    graph = _import_map(tmp_path)
    assert "pam_control.cli" in graph["pam_control.model"]
    assert any({"pam_control.model", "pam_control.cli"} <= set(c) for c in _cycles(graph))


def test_an_upward_import_in_the_server_breaks_its_layers(tmp_path: Path) -> None:
    """The rig link importing the HTTP side (an upward import) is caught by the server's layers
    contract, in a copy of the tree."""
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    link = tmp_path / "server" / "rig" / "link.py"
    link.write_text(
        link.read_text()
        + "\n\ndef _upward() -> None:\n    import server.api.app  # noqa: F401  (deliberate)\n"
    )
    proc = _lint_imports(tmp_path, tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out[-4000:]
    assert "server is layered" in out and "BROKEN" in out
    assert "server.rig is not allowed to import server.api" in out, out[-4000:]
    assert "server.rig.link -> server.api.app" in out


def test_the_server_is_in_its_packages() -> None:
    """No module of the server's parts lies loose in server/: only the base (settings, the JSON
    encoder, the user presets) and one package per part."""
    loose = sorted(p.stem for p in (ROOT / "server").glob("*.py") if p.stem != "__init__")
    assert loose == ["jsonenc", "settings", "user_presets"]
    parts = sorted(p.name for p in (ROOT / "server").iterdir() if (p / "__init__.py").exists())
    assert parts == ["api", "cli", "jobs", "loop", "port", "rig", "runs"]
