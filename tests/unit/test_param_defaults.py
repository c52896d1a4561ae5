"""Each controller field's default is written once, in its ``Param`` record (issue 20).

Read from the source (``ast``), so that a second *written* default fails even while it still
equals the first (``tests/test_controllers.py`` compares the values, which a copy passes):

- every field of a settings dataclass (a class with ``PARAMS``) takes its default from
  ``param_default(...)``, never a literal;
- no two ``Param(...)`` records in ``pam_control/controllers/`` are written with the same
  arguments (a shared field is one record, e.g. ``common.U_MAX_PARAM``);
- no settings constructor in ``pam_control/`` passes a field its default as a literal
  (``ControllerConfig(kind="asmc", k_sw=0.5)`` writes Table II's 0.5 a second time).
"""

from __future__ import annotations

import ast
from pathlib import Path

from pam_control.controllers import ControllerConfig, HardwareConfig, PidConfig

PKG = Path(__file__).resolve().parents[2] / "pam_control"
CONTROLLERS = sorted((PKG / "controllers").glob("*.py"))
CONFIGS = {cls.__name__: cls for cls in (ControllerConfig, HardwareConfig, PidConfig)}


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def test_every_field_default_comes_from_its_param() -> None:
    found: set[str] = set()
    for path in CONTROLLERS:
        for node in ast.walk(_tree(path)):
            if not isinstance(node, ast.ClassDef):
                continue
            body = [s for s in node.body if isinstance(s, ast.AnnAssign)]
            if node.name not in CONFIGS or not any(
                isinstance(s.target, ast.Name) and s.target.id == "PARAMS" for s in body
            ):
                continue  # not a kind's settings (ConfigBase declares an empty PARAMS)
            found.add(node.name)
            for s in body:
                assert isinstance(s.target, ast.Name)
                name, ann = s.target.id, ast.unparse(s.annotation)
                if name == "kind" or ann.startswith("ClassVar"):
                    continue
                call = s.value
                assert (
                    isinstance(call, ast.Call)
                    and isinstance(call.func, ast.Name)
                    and call.func.id == "param_default"
                ), f"{path.name}:{s.lineno} {node.name}.{name}: default written outside its Param"
    assert found == set(CONFIGS)


def test_no_param_record_is_written_twice() -> None:
    seen: dict[str, str] = {}
    for path in CONTROLLERS:
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Param":
                key = ast.dump(ast.Call(ast.Name("Param"), node.args, node.keywords))
                where = f"{path.name}:{node.lineno}"
                assert key not in seen, f"the same Param at {seen.get(key)} and {where}"
                seen[key] = where
    assert len(seen) >= 15


def test_no_constructor_repeats_a_default() -> None:
    repeats = []
    for path in sorted(PKG.rglob("*.py")):
        for node in ast.walk(_tree(path)):
            if not (isinstance(node, ast.Call) and getattr(node.func, "id", None) in CONFIGS):
                continue
            cls = CONFIGS[node.func.id]  # type: ignore[attr-defined]
            defaults = {p.name: p.default for p in cls.PARAMS}
            for kw in node.keywords:
                value = kw.value.value if isinstance(kw.value, ast.Constant) else None
                if kw.arg in defaults and value is not None and value == defaults[kw.arg]:
                    repeats.append(f"{path.relative_to(PKG)}:{node.lineno} {kw.arg}")
    assert not repeats, repeats
