"""The folders are the architecture: no module imports from a layer above it (README, "Architecture")."""

import ast
import importlib
import sys
from pathlib import Path

import pytest

import myocal

SRC = Path(myocal.__file__).resolve().parent

#: what each layer may import besides itself; the base layer is errors, fileio and the package root
ALLOWED = {
    "base": set(),
    "muscle": {"base"},
    "body": {"base", "muscle"},
    # process plumbing: how computations run (workers, clusters, progress, memory, compiled functions), not what
    "runtime": {"base"},
    "numerics": {"base", "muscle", "runtime"},
    "isometric": {"base", "muscle", "body", "numerics", "runtime"},
    "stretch": {"base", "muscle", "numerics", "runtime"},
    "export": {"base", "muscle", "body", "numerics", "runtime"},
    "osim": {"base", "muscle", "body", "numerics", "runtime", "isometric"},
    "reports": {"base", "muscle", "body", "numerics", "runtime", "isometric", "stretch", "export", "osim"},
    "cli": {"base", "muscle", "body", "numerics", "runtime", "isometric", "stretch", "export", "osim", "reports"},
}


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "myocal":
        raise ValueError(module)
    if len(parts) == 1 or parts[1] in ("errors", "fileio"):
        return "base"
    return parts[1]


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: Path, source: str | None = None, name: str | None = None):
    """Every myocal module ``path`` imports, at any depth (function-level imports included);
    ``from . import x`` counts as importing the module ``x`` of that package."""
    name = name or module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(source if source is not None else path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("myocal"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("myocal"):
                continue
            if node.module is None or target == "myocal":
                # from . import x / from myocal import x: x may be a module
                yield from (f"{target}.{a.name}" if a.name != "__version__" else target for a in node.names)
            else:
                yield target


MODULES = sorted(SRC.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: module_name(p))
def test_no_module_imports_from_a_layer_above_it(path):
    own = layer(module_name(path))
    assert own in ALLOWED, f"{module_name(path)} is in no layer of the architecture"
    for target in imports(path):
        other = layer(target)
        assert other == own or other in ALLOWED[own], f"{module_name(path)} ({own}) imports {target} ({other})"


def test_the_tree_is_the_architecture():
    packages = {p.name for p in SRC.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert packages == set(ALLOWED) - {"base", "cli"}
    loose = {p.stem for p in SRC.glob("*.py")}
    assert loose == {"__init__", "errors", "fileio", "cli"}


def test_the_layer_check_sees_relative_and_function_level_imports():
    path = SRC / "muscle" / "hill.py"
    found = set(imports(path))
    assert {"myocal.muscle.model", "myocal.muscle.force_length"} <= found
    cli = set(imports(SRC / "cli.py"))
    assert "myocal.reports.fit" in cli and "myocal.export.codegen" in cli  # imported inside functions
    # a physics module that imported a report, in each spelling, would be seen
    for spelling in ("from .. import reports", "from ..reports import fit", "import myocal.reports.fit",
                     "def f():\n    from myocal import reports"):
        targets = set(imports(SRC / "muscle" / "bad.py", spelling, "myocal.muscle.bad"))
        assert any(layer(t) == "reports" for t in targets), spelling
        assert not all(layer(t) in ALLOWED["muscle"] | {"muscle"} for t in targets)


def test_old_module_names_are_gone():
    """0.3.0 removed the 0.1 names (CHANGELOG.md says where each went): no import hook is left."""
    import myocal
    assert not any(type(f).__name__ == "MovedFinder" for f in sys.meta_path)
    for old in ("myocal.leg", "myocal.equilibrium", "myocal.stretch_fit"):
        sys.modules.pop(old, None)
        with pytest.raises(ModuleNotFoundError):
            importlib.import_module(old)
    assert myocal.__version__ == "0.3.0"


def imported_modules(path: Path, names: set) -> set:
    """The modules among ``names`` that ``path`` imports, at any depth: ``from ..pkg import x`` counts as
    importing ``pkg.x`` where that is a module (else ``pkg``), unlike :func:`imports`, which names the
    package for the layer check."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            target = ".".join(base + ([node.module] if node.module else []))
            for a in node.names:
                out.add(f"{target}.{a.name}" if f"{target}.{a.name}" in names else target)
    return out & names


def _module_graph() -> dict:
    """Module -> the myocal modules it imports (at any depth), packages' ``__init__`` left out: a package
    re-exports its rooms, which import each other's rooms, not the package."""
    names = {module_name(p): p for p in MODULES}
    packages = {module_name(p) for p in MODULES if p.name == "__init__.py"}
    graph = {}
    for name, path in names.items():
        if name in packages:
            continue
        graph[name] = {t for t in imported_modules(path, set(names)) if t not in packages and t != name}
    return graph


def import_cycles(graph: dict) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_two_modules_import_each_other_even_inside_a_function():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]  # the judge works
    graph = _module_graph()
    # an import spelled "from ..package import module" is an edge to that module (the judge sees it)
    assert "myocal.muscle.hill" in graph["myocal.isometric.assembly"]
    assert import_cycles(graph) == []


#: the largest a room may grow (lines): beyond it, it holds more than one job
MAX_MODULE_LINES = 1500


@pytest.mark.parametrize("path", MODULES, ids=lambda p: module_name(p))
def test_no_room_is_over_the_size_of_one_job(path):
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_MODULE_LINES, f"{module_name(path)}: {lines} lines; split it along its jobs"
