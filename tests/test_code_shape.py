"""The shape of the code of pipeline/, service/ and storage/ (issue 25, item 6), checked on the
source (ast, nothing imported).

- no function or method is longer than MAX_FUNCTION_LINES lines, counted as
  `end_lineno - lineno + 1` of its `def` (docstring and comments included, decorators not;
  a nested function counts for itself and inside its parent). Triton kernels (`@triton.jit`)
  are left out: they compile to one GPU kernel each, and splitting one changes the compiled
  code, which only a GPU run can check;
- no module uses another module's private name (`from .x import _y`, `x._y`);
- no `getattr(obj, "name", default)` / `hasattr(obj, "name")` hedge on a fixed attribute name
  (the attributes of specs, options, stores and contexts are typed: read them). The few
  genuinely dynamic look-ups are listed in ALLOWED_HEDGES, each with its reason; an entry that
  no longer matches fails the test too (remove it).
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80
PACKAGES = ("pipeline", "service", "storage")
FILES = [p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py")) if "__pycache__" not in p.parts]

# (file, attribute) -> why the look-up stays dynamic.
ALLOWED_HEDGES = {
    ("service/cluster.py", "_address"):
        "Ray's JobSubmissionClient keeps its address in the private `_address` (no public "
        "accessor, and not every Ray version or test client has it); only used in messages",
    ("service/job/runner.py", "cause"):
        "a RayTaskError's `cause` (the task's own exception) is set by Ray, not by a typed "
        "model; a RayTaskError rebuilt from another Ray version may lack it",
    ("service/server/job_worker.py", "cause"):
        "the same optional `cause` of a RayTaskError, to tell Ray failing from the job failing",
}


def _parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _is_triton_kernel(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    for dec in fn.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        if isinstance(target, ast.Attribute) and target.attr == "jit" and isinstance(target.value, ast.Name) \
                and target.value.id == "triton":
            return True
    return False


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


def test_files_found():
    names = {_rel(p) for p in FILES}
    assert {"pipeline/patchmatch.py", "pipeline/fusion.py", "pipeline/kernels/cpu.py", "service/job/steps.py",
            "service/scenes/paths.py", "storage/store.py"} <= names


def test_no_long_functions():
    long = []
    for path in FILES:
        for node in ast.walk(_parse(path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_triton_kernel(node):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{_rel(path)}:{node.lineno}: {node.name} has {n} lines")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them):\n" + "\n".join(long)


def test_no_private_names_across_modules():
    bad = []
    for path in FILES:
        tree = _parse(path)
        modules = set()  # names bound to a module by `from . import x` / `import patchflow.pipeline.x as x`
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                for alias in node.names:
                    if _is_private(alias.name):
                        bad.append(f"{_rel(path)}:{node.lineno}: imports {alias.name} from "
                                   f"{'.' * node.level}{node.module or ''}")
                    if node.level or (node.module or "").startswith("patchflow"):
                        modules.add(alias.asname or alias.name)
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("patchflow") and alias.asname:
                        modules.add(alias.asname)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr) and isinstance(node.value, ast.Name) \
                    and node.value.id in modules:
                bad.append(f"{_rel(path)}:{node.lineno}: uses {node.value.id}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def _hedges(path: Path) -> list[tuple[int, str, str]]:
    """(line, 'getattr'|'hasattr', attribute name) of each hedge on a fixed name in `path`."""
    out = []
    for node in ast.walk(_parse(path)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) >= 2 \
                and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str) and (
                (node.func.id == "getattr" and len(node.args) == 3) or node.func.id == "hasattr"):
            out.append((node.lineno, node.func.id, node.args[1].value))
    return out


def test_no_getattr_hedges():
    bad, used = [], set()
    for path in FILES:
        for lineno, fn, name in _hedges(path):
            if (_rel(path), name) in ALLOWED_HEDGES:
                used.add((_rel(path), name))
            else:
                bad.append(f"{_rel(path)}:{lineno}: {fn}(..., {name!r}, ...)")
    assert not bad, "attribute hedges on fixed names (read the typed attribute):\n" + "\n".join(bad)
    stale = sorted(set(ALLOWED_HEDGES) - used)
    assert not stale, f"ALLOWED_HEDGES entries that no longer match (remove them): {stale}"
