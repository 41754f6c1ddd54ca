"""The folders are the architecture: no module imports from a layer above it (README, "Architecture")."""

import ast
import sys
import warnings
from pathlib import Path

import pytest

import myocal

SRC = Path(myocal.__file__).resolve().parent

#: what each layer may import besides itself; the base layer is errors, fileio and the package root
ALLOWED = {
    "base": set(),
    "muscle": {"base"},
    "body": {"base", "muscle"},
    "numerics": {"base", "muscle"},
    "isometric": {"base", "muscle", "body", "numerics"},
    "stretch": {"base", "muscle", "numerics"},
    "export": {"base", "muscle", "body", "numerics"},
    "reports": {"base", "muscle", "body", "numerics", "isometric", "stretch", "export"},
    "cli": {"base", "muscle", "body", "numerics", "isometric", "stretch", "export", "reports"},
}


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "myocal":
        raise ValueError(module)
    if len(parts) == 1 or parts[1] in ("errors", "fileio", "_moved"):
        return "base"
    return parts[1]


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(path: Path):
    """Every myocal module ``path`` imports, at any depth (function-level imports included)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("myocal"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("myocal"):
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
    assert loose == {"__init__", "_moved", "errors", "fileio", "cli"}


def test_the_layer_check_sees_relative_and_function_level_imports(tmp_path):
    # the checker itself: a module of the physics importing a report must be seen
    path = SRC / "muscle" / "hill.py"
    found = set(imports(path))
    assert {"myocal.muscle.model", "myocal.muscle.force_length"} <= found
    cli = set(imports(SRC / "cli.py"))
    assert "myocal.reports.fit" in cli and "myocal.export.codegen" in cli  # imported inside functions


def test_old_module_names_say_where_they_went():
    for old in ("myocal.leg", "myocal.equilibrium"):
        sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        import myocal.leg
        from myocal.equilibrium import solve_isometric
    from myocal.body import leg
    from myocal.numerics.equilibrium import solve_isometric as new
    assert myocal.leg is leg and solve_isometric is new
    messages = [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)]
    assert any("myocal.leg moved to myocal.body.leg" in m for m in messages)
