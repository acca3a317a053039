"""The import layers of docs/architecture.md, checked on the source (ast, nothing imported).

- patchflow.pipeline imports nothing of patchflow.storage or patchflow.service, and
  patchflow.storage nothing of patchflow.service (module-level, deferred in functions and
  type-checking-only imports alike);
- nothing (pipeline/, storage/, service/, patchflow/, tests/, benchmarks/) imports a top-level
  `pipeline`, `storage` or `service`, or names one in a string (a mock target, a `sys.modules`
  key, `python -m ...`): each module has one name, under `patchflow.`;
- the module-level imports have no circle; counting the imports deferred into functions too,
  the circles are exactly KNOWN_CIRCLES (to be removed, see below), so no new one appears.

A circle is a strongly connected component (more than one module, or one importing itself) of
the graph module -> module it imports: `import a.b` and `from a.b import c` point at `a.b`
(at `a.b.c` when that is a module). A package's `__init__` that a submodule's import runs first
is not an edge (Python handles that order), and `if TYPE_CHECKING:` imports never run.
"""
from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"pipeline": "patchflow.pipeline", "storage": "patchflow.storage",
           "service": "patchflow.service", "patchflow": "patchflow"}
BARE = ("pipeline", "storage", "service")
# Layer -> the patchflow packages it must never import.
FORBIDDEN = {
    "patchflow.pipeline": ("patchflow.storage", "patchflow.service"),
    "patchflow.storage": ("patchflow.service",),
}
# Circles closed by an import deferred into a function that are tolerated for now: none (the
# last three went in issue 25). A new one fails test_known_circles_are_exact; list it here only
# with an issue that removes it.
KNOWN_CIRCLES: set[frozenset[str]] = set()


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the module imported (absolute)
    line: int
    kind: str  # "module" (runs on import), "deferred" (inside a function), "typing" (TYPE_CHECKING)


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    top = FOLDERS.get(parts[0])
    if top is None:  # tests/, benchmarks/: their own names
        return ".".join(parts)
    name = ".".join([top, *parts[1:]])
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def source_files(*folders: str) -> list[Path]:
    out = []
    for folder in folders:
        out += [p for p in sorted((REPO / folder).rglob("*.py")) if "__pycache__" not in p.parts]
    return out


PACKAGE_FILES = source_files("patchflow", "pipeline", "storage", "service")
MODULES = {module_name(p) for p in PACKAGE_FILES}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path) -> list[Import]:
    """Every import statement of the file, absolute, with where it runs."""
    mod = module_name(path)
    is_pkg = path.name == "__init__.py"
    found: list[Import] = []

    def visit(node: ast.AST, kind: str) -> None:
        for child in ast.iter_child_nodes(node):
            k = kind
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                k = "deferred" if kind == "module" else kind
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for sub in child.body:
                    visit_stmt(sub, "typing")
                for sub in child.orelse:
                    visit_stmt(sub, kind)
                continue
            visit_stmt(child, k)

    def visit_stmt(node: ast.AST, kind: str) -> None:
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append(Import(mod, alias.name, node.lineno, kind))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                pkg = ".".join(base + ([node.module] if node.module else []))
            else:
                pkg = node.module or ""
            for alias in node.names:
                sub = f"{pkg}.{alias.name}"
                found.append(Import(mod, sub if sub in MODULES else pkg, node.lineno, kind))
        visit(node, kind)

    visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), "module")
    return found


def graph(kinds: set[str]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for path in PACKAGE_FILES:
        for imp in imports_of(path):
            if imp.kind in kinds and imp.target in MODULES:
                edges[imp.module].add(imp.target)
    return edges


def circles(edges: dict[str, set[str]]) -> set[frozenset[str]]:
    """Strongly connected components with a circle (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: set[frozenset[str]] = set()
    counter = 0
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(edges[nxt]))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = set()
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.add(m)
                    if m == node:
                        break
                if len(comp) > 1 or node in edges[node]:
                    out.add(frozenset(comp))
    return out


def _show(found: set[frozenset[str]]) -> str:
    return "; ".join(" <-> ".join(sorted(c)) for c in sorted(found, key=sorted))


def test_layers_import_only_downwards():
    bad = []
    for path in PACKAGE_FILES:
        for imp in imports_of(path):
            for layer, banned in FORBIDDEN.items():
                if (imp.module == layer or imp.module.startswith(layer + ".")) and any(
                        imp.target == b or imp.target.startswith(b + ".") for b in banned):
                    bad.append(f"{path.relative_to(REPO)}:{imp.line}: {imp.module} imports {imp.target} ({imp.kind})")
    assert not bad, "imports against docs/architecture.md's layers:\n" + "\n".join(bad)


_BARE_STR = re.compile(rf"^(?:{'|'.join(BARE)})(?:\.[\w{{}}]+)+$")
_BARE_DASH_M = re.compile(rf"(?<![\w.])-m (?:{'|'.join(BARE)})\b")


@pytest.mark.parametrize("folder", ["patchflow", "pipeline", "storage", "service", "tests", "benchmarks"])
def test_no_top_level_pipeline_storage_service(folder):
    bad = []
    for path in source_files(folder):
        rel = path.relative_to(REPO)
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in BARE:
                    bad.append(f"{rel}:{node.lineno}: import of {name} (patchflow.{name})")
            if isinstance(node, ast.Constant) and isinstance(node.value, (str, bytes)):
                text = node.value.decode("latin-1") if isinstance(node.value, bytes) else node.value
                if _BARE_STR.match(text) or _BARE_DASH_M.search(text):
                    bad.append(f"{rel}:{node.lineno}: string {text[:80]!r} names a top-level package")
            if isinstance(node, ast.JoinedStr):  # f"service.commands.{name}"
                head = node.values[0] if node.values else None
                if isinstance(head, ast.Constant) and isinstance(head.value, str) and re.match(
                        rf"^(?:{'|'.join(BARE)})\.", head.value) and len(node.values) > 1:
                    bad.append(f"{rel}:{node.lineno}: f-string {head.value[:80]!r}... names a top-level package")
    assert not bad, "\n".join(bad)


def test_no_circle_among_module_level_imports():
    found = circles(graph({"module"}))
    assert not found, f"module-level import circles: {_show(found)}"


def test_no_new_circle_with_deferred_imports():
    found = circles(graph({"module", "deferred"}))
    new = found - KNOWN_CIRCLES
    assert not new, (f"new import circles (through imports inside functions): {_show(new)}; "
                     f"break them instead of deferring an import")


def test_known_circles_are_exact():
    found = circles(graph({"module", "deferred"}))
    gone = KNOWN_CIRCLES - found
    assert not gone, f"circles gone (remove them from KNOWN_CIRCLES): {_show(gone)}"


def test_graph_sees_the_packages():
    """The checks above look at real modules (a wrong root would pass them vacuously)."""
    assert {"patchflow", "patchflow.pipeline.patchmatch", "patchflow.storage.store",
            "patchflow.service.cli", "patchflow.service.scenes", "patchflow.pipeline.kernels.cpu"} <= MODULES
    edges = graph({"module"})
    assert "patchflow.pipeline.types" in edges["patchflow.storage.store"]
    assert "patchflow.pipeline.kernels.cpu" in graph({"module", "deferred"})["patchflow.pipeline.kernels"]
