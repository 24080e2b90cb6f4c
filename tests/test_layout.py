"""The repository's shape, as docs/ARCHITECTURE.md states it: the import layers, and the size limits on files
and functions. Walks the source with ``ast`` (every import, also those inside functions); runs nothing."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("echotrack", "model", "export", "bench", "service", "clients")
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80

# layer -> the layers it may import (docs/ARCHITECTURE.md, "Layers"). "core" is echotrack without its CLI;
# "wire" is the wire format (echotrack.wire), the one module of ours that clients may import.
ALLOWED = {
    "core": {"core", "wire"},
    "wire": {"wire"},
    "model": {"core", "wire", "model"},
    "export": {"core", "wire", "model", "export"},
    "bench": {"core", "wire", "model", "export", "bench"},
    "service": {"core", "wire", "service"},
    "clients": {"wire", "clients"},
    "cli": set(PACKAGES) | {"core", "wire", "cli"},
}


def layer_of(module: str) -> str | None:
    """The layer of a dotted module name of ours, or None for a module that is not ours."""
    parts = module.split(".")
    if parts[0] != "echotrack":
        return parts[0] if parts[0] in PACKAGES else None
    if len(parts) > 1 and parts[1] == "cli":
        return "cli"
    if len(parts) > 1 and parts[1] == "wire":
        return "wire"
    return "core"


def source_files(*tops: str) -> list[Path]:
    return sorted(p for top in tops for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """Every (line, module) that ``tree`` imports, relative imports resolved against ``module``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: len(module.split(".")) - node.level + (1 if is_package else 0)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # ``from echotrack import wire`` names the submodule, not the package
            found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names
                      if name in PACKAGES and alias.name != "*"]
    return found


def layer_violations() -> list[str]:
    bad = []
    for path in source_files(*PACKAGES):
        module = module_name(path)
        own = layer_of(module)
        tree = ast.parse(path.read_text(), str(path))
        for line, name in imported_modules(tree, module, path.name == "__init__.py"):
            other = layer_of(name)
            if name in PACKAGES and other in ("core",):
                continue  # ``from echotrack import x``: judged by the submodule entry added above
            if other is not None and other not in ALLOWED[own]:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {own} imports {name} ({other})")
    return bad


def test_layers_import_only_downwards():
    assert layer_violations() == []


def test_the_layer_walk_sees_an_upward_import(tmp_path):
    """The walk is not vacuous: the rule table forbids what the docs forbid, and the walk finds imports
    inside functions."""
    assert "service" not in ALLOWED["core"] and "torch" not in ALLOWED["service"]
    assert "service" not in ALLOWED["model"] and "clients" not in ALLOWED["service"]
    tree = ast.parse("def f():\n    from service.engine import x\n")
    assert imported_modules(tree, "model.x", False) == [(2, "service.engine")]
    assert layer_of("echotrack.cli.demo") == "cli" and layer_of("echotrack.wire") == "wire"
    assert layer_of("echotrack.engine") == "core" and layer_of("numpy") is None


def function_lengths(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


@pytest.mark.parametrize("limit_kind", ["file", "function"])
def test_no_file_or_function_over_the_limit(limit_kind):
    too_long = []
    for path in source_files(*PACKAGES, "scripts", "research"):
        text = path.read_text()
        rel = path.relative_to(ROOT)
        if limit_kind == "file":
            lines = text.count("\n")
            if lines > MAX_FILE_LINES:
                too_long.append(f"{rel}: {lines} lines")
        else:
            too_long += [f"{rel}:{line} {name}: {n} lines" for name, line, n in function_lengths(ast.parse(text))
                         if n > MAX_FUNCTION_LINES]
    assert too_long == []
