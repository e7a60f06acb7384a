"""The package's import graph: no circle between modules, imports at the top of a module (a
deferred one names its reason), short functions in the app layer, and the models load without
the simulator's and the trainer's dependencies."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("a2maml", "trainers")
MAX_DEFERRED = 3  # function-local imports of the project's own modules, in a2maml/ and trainers/ together
MAX_FUNCTION_LINES = 60  # in trainers/


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _targets(node, package: str) -> list[str]:
    """The dotted names an import statement may load (a module, or a name inside one)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        up = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(up + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def project_imports(packages=PACKAGES):
    """(module, import node, whether it sits inside a function, the project modules it names) for
    every import statement of ``packages``."""
    files = [p for pkg in packages for p in (ROOT / pkg).rglob("*.py")]
    known = {module_name(p) for p in files}
    for path in files:
        name = module_name(path)
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        tree = ast.parse(path.read_text())
        deferred = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                    for n in ast.walk(f)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found = {t for t in _targets(node, package) if t in known and t != name}
                yield path, name, node, id(node) in deferred, found


def import_graph(packages=PACKAGES) -> dict[str, set[str]]:
    """Module -> the project modules it imports, at module level or inside a function (a deferred
    import still runs, so it still closes a circle)."""
    graph: dict[str, set[str]] = {module_name(p): set() for pkg in packages for p in (ROOT / pkg).rglob("*.py")}
    for _, name, _, _, found in project_imports(packages):
        graph[name] |= found
    return graph


def find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` as a path, or None."""
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            # a package importing its own submodules is how __init__ files export names
            if nxt.startswith(node + "."):
                continue
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if not state.get(nxt):
                found = visit(nxt, stack + [nxt])
                if found:
                    return found
        state[node] = 2
        return None

    for node in sorted(graph):
        if not state.get(node):
            found = visit(node, [node])
            if found:
                return found
    return None


def test_no_import_circle():
    graph = import_graph()
    assert {"trainers.experiment", "trainers.training"} <= graph["trainers.train"]  # the graph sees imports
    assert "a2maml.contract" in graph["a2maml.models.stages"]  # relative ones too
    assert "a2maml.config" in graph["a2maml.runtime"]  # and deferred ones
    circle = find_circle(graph)
    assert circle is None, "import circle: " + " -> ".join(circle)
    assert find_circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_the_library_never_imports_the_app():
    leaks = sorted(f"{name} -> {t}" for _, name, _, _, found in project_imports(("a2maml",))
                   for t in found if t.startswith("trainers"))
    assert not leaks, leaks


def test_few_deferred_imports_each_with_its_reason():
    deferred = [(path, node) for path, _, node, inside, found in project_imports() if inside and found]
    where = [f"{path.relative_to(ROOT)}:{node.lineno}" for path, node in deferred]
    assert len(deferred) <= MAX_DEFERRED, f"{len(deferred)} function-local imports of project modules: {where}"
    for path, node in deferred:
        line = path.read_text().splitlines()[node.end_lineno - 1]
        assert "#" in line, f"{path.relative_to(ROOT)}:{node.lineno} defers an import without a comment saying why"
    # the counter sees them
    assert "a2maml/runtime.py" in " ".join(where)


def long_functions(folder: str, limit: int) -> list[str]:
    out = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([node.lineno] + [d.lineno for d in node.decorator_list])
                if node.end_lineno - start + 1 > limit:
                    out.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - start + 1} lines)")
    return out


def test_no_long_function_in_the_app_layer():
    assert not long_functions("trainers", MAX_FUNCTION_LINES), long_functions("trainers", MAX_FUNCTION_LINES)
    assert long_functions("trainers", 5)  # the measure sees functions


def test_the_models_load_without_gymnasium_torchrl_or_hydra():
    code = ("import sys, a2maml.models, a2maml.methods, a2maml.metrics; "
            "print(sorted(m for m in ('gymnasium', 'torchrl', 'hydra') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout
