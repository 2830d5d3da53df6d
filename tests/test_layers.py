"""Layers point one way: ``ppsr_cli`` -> ``server`` -> ``ppsr_core``.

Every import statement of every module is read with ``ast`` (the lazy ones inside functions
too, and those under ``if TYPE_CHECKING``), so an import that only runs on some path counts.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """Absolute names of the modules a file imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                out.add(".".join([*base, node.module] if node.module else base))
            elif node.module:
                out.add(node.module)
    return out


def _offenders(package: str, forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        bad = sorted(
            name
            for name in _imports(path)
            if any(name == f or name.startswith(f + ".") for f in forbidden)
        )
        if bad:
            found[str(path.relative_to(REPO))] = bad
    return found


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [("ppsr_core", ("server", "ppsr_cli")), ("server", ("ppsr_cli",))],
)
def test_lower_layers_never_import_upper_ones(package: str, forbidden: tuple[str, ...]) -> None:
    assert _offenders(package, forbidden) == {}


def test_the_walk_sees_lazy_imports() -> None:
    # the CLI's serve command imports the server inside a function: the walk must see it
    assert "server.main" in _imports(REPO / "ppsr_cli" / "serve.py")


def test_plan_spec_is_a_leaf_of_the_planning_package() -> None:
    assert not any(
        n.startswith("ppsr_core.planning") for n in _imports(REPO / "ppsr_core/planning/spec.py")
    )
