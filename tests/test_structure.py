"""The package's structure: no import cycle between its files, no use of another subpackage's
private (underscore) names, and a clean ruff lint.

The import graph is read from the source with ``ast`` (nothing is imported): every
``import`` / ``from ... import`` of a tissuejax module counts, at module level or inside a
function (a lazy import is still a dependency), except those under ``if TYPE_CHECKING:``.
Plugin modules looked up by name (``tissuejax.scene.kinds.BODY_KIND_MODULES``) are not
imports: they depend on the registry, not the registry on them.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "tissuejax"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


FILES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    if level == 0:
        return name or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _under_type_checking(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def _analyse() -> tuple[dict[str, set[str]], list[tuple[str, str, str]]]:
    """(module -> imported tissuejax modules, [(module, other module, private name used)])."""
    edges: dict[str, set[str]] = defaultdict(set)
    private: list[tuple[str, str, str]] = []
    for mod, path in FILES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
        aliases: dict[str, str] = {}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or _under_type_checking(node, parents):
                continue
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "tissuejax":
                        edges[mod].add(a.name)
                        aliases[a.asname or a.name] = a.name
                continue
            base = _resolve(mod, path.name == "__init__.py", node.level, node.module)
            if base.split(".")[0] != "tissuejax":
                continue
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in FILES:  # a submodule
                    edges[mod].add(full)
                    aliases[a.asname or a.name] = full
                else:
                    edges[mod].add(base)
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        private.append((mod, base, a.name))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases and node.attr.startswith("_") and not node.attr.startswith("__"):
                private.append((mod, aliases[node.value.id], node.attr))
    return edges, private


def _cycles(edges: dict[str, set[str]], nodes=FILES) -> list[list[str]]:
    """Strongly connected components of ``nodes`` with more than one member (Tarjan), each a cycle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in nodes:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return found


def _subpackage(module: str) -> str:
    """``tissuejax.haptics.loop`` -> ``haptics``; a top-level file is its own subpackage."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_analysis_sees_cycles_and_private_names():
    # the checks below can fail: a made-up graph with a cycle, and the known dependencies of a real file
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, nodes=("a", "b", "c", "d")) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "d": {"a"}}, nodes=("a", "b", "d")) == []
    edges, _ = _analyse()
    assert "tissuejax.scene" in edges["tissuejax.lem.scene"]  # lem.scene registers a body kind into scene
    assert "tissuejax.lem.scene" not in edges["tissuejax.scene.run"]  # ... and scene finds it by name only
    assert _private_modules({"tissuejax.solvers.newton": {"tissuejax.models._guard"}}) == [("tissuejax.solvers.newton", "tissuejax.models._guard", "_guard")]
    assert _private_modules({"tissuejax.models.fem": {"tissuejax.models._guard"}}) == []  # within its subpackage


def test_no_import_cycles_between_files():
    edges, _ = _analyse()
    cycles = _cycles(edges)
    assert not cycles, "import cycles (break them with a registry, a shared lower module, or by moving code): " + "; ".join(" <-> ".join(c) for c in cycles)


def _private_modules(edges: dict[str, set[str]]) -> list[tuple[str, str, str]]:
    """(module, target, the private component) for imports of another subpackage's private
    module (``from ..models import _guard``)."""
    out = []
    for mod, targets in edges.items():
        for t in targets:
            comps = t.split(".")[1:]
            hidden = [c for c in comps if c.startswith("_") and not c.startswith("__")]
            if hidden and _subpackage(mod) != _subpackage(t):
                out.append((mod, t, hidden[0]))
    return out


def test_no_private_names_of_another_subpackage():
    edges, private = _analyse()
    private = private + _private_modules(edges)
    cross = sorted({(m, o, n) for m, o, n in private if _subpackage(m) != _subpackage(o)})
    assert not cross, "private names used across subpackages (make them public, with a docstring, or move the code): " + "; ".join(f"{m} uses {o}.{n}" for m, o, n in cross)


def _ruff(*args: str) -> subprocess.CompletedProcess:
    # ruff comes with the test extras (pip install -e '.[test]'); its rules are in pyproject.toml
    if subprocess.run([sys.executable, "-m", "ruff", "--version"], capture_output=True).returncode != 0:
        pytest.fail("ruff is not installed: pip install -e '.[test]' installs it")
    return subprocess.run([sys.executable, "-m", "ruff", *args, "--no-cache", "tissuejax", "tests", "experiments"], cwd=ROOT, capture_output=True, text=True)


def test_ruff_lint_is_clean():
    out = _ruff("check")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


def test_ruff_format_is_applied():
    """The tree is as ``ruff format`` leaves it (the formatter's style is pinned with ruff's
    minor version in the test extras): run ``ruff format tissuejax tests experiments``."""
    out = _ruff("format", "--check")
    assert out.returncode == 0, "run `ruff format tissuejax tests experiments`:\n" + out.stdout[-4000:] + out.stderr[-2000:]


#: layer -> package parts it must not import (a lower layer never reaches up)
FORBIDDEN = {
    "tissuejax.atomic": ("tissuejax",),  # a leaf, like version.py
    "tissuejax.math": ("tissuejax.models", "tissuejax.materials", "tissuejax.linalg", "tissuejax.solvers", "tissuejax.scene", "tissuejax.output"),
    "tissuejax.linalg": ("tissuejax.models", "tissuejax.materials", "tissuejax.mesh", "tissuejax.solvers", "tissuejax.scene", "tissuejax.output"),
    "tissuejax.mesh": ("tissuejax.models", "tissuejax.materials", "tissuejax.linalg", "tissuejax.solvers", "tissuejax.scene", "tissuejax.output"),
    "tissuejax.materials": ("tissuejax.models", "tissuejax.solvers", "tissuejax.scene", "tissuejax.output"),
    "tissuejax.models": ("tissuejax.solvers", "tissuejax.scene", "tissuejax.output", "tissuejax.batch", "tissuejax.haptics"),
    "tissuejax.solvers": ("tissuejax.models", "tissuejax.scene", "tissuejax.output", "tissuejax.lem", "tissuejax.identify", "tissuejax.haptics", "tissuejax.batch", "tissuejax.studies"),
    # the broad phase and distance kernels sit below the contact terms and the scenes that use them
    "tissuejax.collision": ("tissuejax.solvers", "tissuejax.scene", "tissuejax.output", "tissuejax.batch", "tissuejax.haptics", "tissuejax.studies", "tissuejax.identify"),
}


def test_lower_layers_never_import_higher_ones():
    # e.g. a solver raises with its last good state and the caller saves it: solvers import no file writer
    edges, _ = _analyse()
    bad = [
        (m, t)
        for m, targets in edges.items()
        for layer, banned in FORBIDDEN.items()
        if m == layer or m.startswith(layer + ".")
        for t in targets
        if any(t == b or t.startswith(b + ".") for b in banned)
    ]
    assert not bad, "layering: " + "; ".join(f"{m} imports {t}" for m, t in sorted(bad))
