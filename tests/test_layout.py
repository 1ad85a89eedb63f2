"""The package's layout: no import cycles, one error tree, the airspace twins' seam."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import networkx as nx

import skylanes
from skylanes import errors
from skylanes.airspace import STORAGE_HOOKS, Airspace, CompiledAirspace

SRC = Path(skylanes.__file__).parent


def _module_name(path: Path) -> str:
    parts = ["skylanes", *path.relative_to(SRC).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, known: set[str]) -> set[str]:
    """Every module of the package that ``path`` imports, anywhere in the file.

    Imports inside functions and under ``TYPE_CHECKING`` count too: a cycle through them
    is still two modules that cannot be read, tested or moved apart.
    """
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name in known)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in known:
                    out.add(sub)
                elif node.module in known:
                    out.add(node.module)
    return out


def import_graph() -> nx.DiGraph:
    paths = {_module_name(p): p for p in SRC.rglob("*.py")}
    known = set(paths)
    graph = nx.DiGraph()
    graph.add_nodes_from(known)
    for name, path in paths.items():
        for target in _imports(path, known):
            # a package importing its own submodules (its public face) is not a cycle
            if target != name and not target.startswith(name + "."):
                graph.add_edge(name, target)
    return graph


def test_no_import_cycle_inside_the_package():
    cycles = list(nx.simple_cycles(import_graph()))
    assert cycles == [], f"import cycles: {cycles}"


def test_the_cycle_check_sees_a_cycle(tmp_path, monkeypatch):
    # the check itself can fail: two modules that import each other inside functions
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "a.py").write_text("def f():\n    from skylanes.b import g\n")
    (tmp_path / "b.py").write_text("def g():\n    from skylanes.a import f\n")
    monkeypatch.setattr(f"{__name__}.SRC", tmp_path)
    assert list(nx.simple_cycles(import_graph())) != []


def test_every_exception_class_lives_in_errors():
    stray = []
    for path in SRC.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef) and path.name != "errors.py":
                bases = {ast.unparse(b) for b in node.bases}
                if any(b.endswith(("Error", "Exception")) for b in bases):
                    stray.append(f"{path.relative_to(SRC)}:{node.name}")
    assert stray == []


def test_nothing_raises_the_root_of_the_tree():
    # the root says nothing of what went wrong: raise a class of a branch
    bare = [
        str(p.relative_to(SRC))
        for p in SRC.rglob("*.py")
        if "raise SkylanesError(" in p.read_text(encoding="utf-8")
    ]
    assert bare == []


def test_every_error_has_its_branch_and_answers():
    branches = (errors.InputError, errors.NotFoundError, errors.RefusalError, errors.ServiceError)
    for name in errors.__all__:
        cls = getattr(errors, name)
        assert issubclass(cls, errors.SkylanesError)
        if cls is errors.SkylanesError or cls in branches:
            continue
        assert issubclass(cls, branches), f"{name} is in no branch"
    assert errors.InvalidRequestError.http_status == 422
    assert errors.InvalidRequestError.exit_code == 2
    assert errors.UnknownOperationError.http_status == 404
    assert errors.TransitionError.http_status == 409
    assert errors.AllocationError.exit_code == 1
    assert errors.AirspaceFullError.http_status == 503
    assert errors.StorageError.http_status == 503


def test_the_compiled_twin_overrides_every_storage_hook():
    for hook in STORAGE_HOOKS:
        plain = inspect.getattr_static(Airspace, hook)
        compiled = inspect.getattr_static(CompiledAirspace, hook)
        assert compiled is not plain, f"CompiledAirspace does not override {hook}"


def test_nothing_outside_the_airspace_reaches_into_its_store():
    offenders = []
    for path in SRC.rglob("*.py"):
        if path.parent.name == "airspace":
            continue
        text = path.read_text(encoding="utf-8")
        if ".store." in text or ".store\n" in text:
            offenders.append(str(path.relative_to(SRC)))
    assert offenders == []
