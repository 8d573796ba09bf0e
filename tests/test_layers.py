"""The layer contract: imports only point down.

    app (stvo_map.cli, stvo_map.commands, stvo_map.pipeline)  ->  stvo_map (library), viewers  ->  stvo

``stvo`` imports neither ``stvo_map`` nor ``viewers``; ``viewers`` does not import ``stvo_map``;
the mapping library (``stvo_map`` outside ``cli`` / ``commands`` / ``pipeline``) does not import ``viewers``.
Every import statement counts, including the ones inside functions (a cycle hidden by a
function-level import is still a cycle). The test walks the source with :mod:`ast`.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
APP_MODULES = ("stvo_map.cli", "stvo_map.commands", "stvo_map.pipeline")  # the command line and its stages: the top layer


def _layer(module: str) -> str | None:
    top = module.split(".")[0]
    if top == "stvo_map":
        return "app" if any(module == m or module.startswith(m + ".") for m in APP_MODULES) else "stvo_map"
    return top if top in ("stvo", "viewers") else None


# what each layer may import among the project's layers
ALLOWED = {
    "app": {"app", "stvo_map", "viewers", "stvo"},
    "stvo_map": {"stvo_map", "stvo"},
    "viewers": {"viewers", "stvo"},
    "stvo": {"stvo"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``source`` (relative ones resolved)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            out.append((node.lineno, base))
            # `from pkg import submodule`: the submodule is imported too
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names if a.name != "*"]
    return out


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """Import statements in ``source`` (the code of ``module``) that point up or sideways, one
    entry per offending statement (line)."""
    own = _layer(module)
    if own is None:
        return []
    bad: dict[int, str] = {}
    for line, name in imported_modules(source, module, is_package):
        target = _layer(name)
        if target is not None and target not in ALLOWED[own] and line not in bad:
            bad[line] = f"{module}:{line} ({own}) imports {name} ({target})"
    return [bad[k] for k in sorted(bad)]


def _sources():
    for pkg in ("stvo", "stvo_map", "viewers"):
        for path in sorted((REPO / pkg).rglob("*.py")):
            yield path


def test_every_import_points_down():
    files = list(_sources())
    assert len(files) > 50  # the walk found the packages
    bad = []
    for path in files:
        bad += violations(path.read_text(), _module_name(path), path.name == "__init__.py")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


@pytest.mark.parametrize("module, source, expected", [
    ("viewers.x", "def f():\n    from stvo_map.geometry import Mesh\n", 1),  # hidden in a function
    ("viewers.x", "import stvo_map.export.mesh as e\n", 1),
    ("stvo_map.fusion.tsdf", "from viewers import map_render\n", 1),
    ("stvo.vo.dense.frontend", "from stvo_map import pipeline\nimport viewers\n", 2),
    ("stvo_map.commands.render", "from viewers.map_render import render_map\nfrom stvo_map.pipeline import fuse_map\n", 0),
    ("stvo_map.commands.x", "from ..pipeline import fuse_map\nfrom ... import viewers\n", 0),
    ("stvo_map.report_lib", "from .commands import render\n", 1),  # library -> app: up
    ("viewers.x", "from stvo.geom.mesh_types import Mesh\nimport numpy\n", 0),
])
def test_the_checker_finds_upward_imports(module, source, expected):
    assert len(violations(source, module)) == expected
