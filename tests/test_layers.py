"""The packages' layering (docs/design.md): each imports only the project packages below it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What each package may import from the project (its own modules always).
ALLOWED = {
    "plant": set(),
    "nss": {"plant"},
    "estimators": set(),
    "control": {"plant", "nss", "estimators"},
    "studies": {"plant", "nss", "estimators", "control"},
}


def _project_imports(path: Path) -> set[str]:
    """The top-level project packages a module imports (at any depth of its code)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out.update(name.split(".")[0] for name in names if name.split(".")[0] in ALLOWED)
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_the_layers_below_it(package: str) -> None:
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        extra = _project_imports(path) - ALLOWED[package] - {package}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"{package} imports above its layer: {bad}"


def test_the_check_sees_an_import_it_forbids(tmp_path: Path) -> None:
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from studies.config import load_study\n", encoding="utf-8")
    assert _project_imports(module) == {"studies"}
