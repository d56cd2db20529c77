"""Which package may import which: the floors of the house, checked on the source.

Every ``import`` and ``from ... import`` of the product files is read with :mod:`ast`, those inside
functions (lazy imports) and under ``if TYPE_CHECKING:`` included, so an import hidden in a function body
counts like one at the top. Beside :mod:`tests.architecture.test_torch_free` (which imports the torch-free
packages with torch blocked), this test says which first-party packages each package may reach at all.
"""

from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# Top-level import name -> its source folder.
ROOTS = {
    "slprnet": REPO / "slprnet",
    "service": REPO / "service",
    "slprnet_client": REPO / "clients" / "slprnet_client",
    "model_export": REPO / "model_export",
}
SKIP_PARTS = {"generated", "_proto", "__pycache__"}  # protoc output


@dataclass(frozen=True)
class Import:
    importer: str  # module doing the import
    imported: str  # module (or package) imported, resolved to absolute
    line: int
    type_only: bool  # under ``if TYPE_CHECKING:``

    def __str__(self) -> str:
        return f"{self.importer}:{self.line} imports {self.imported}"


def _module_name(top: str, root: Path, path: Path) -> str:
    parts = [top, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@functools.cache
def modules() -> dict[str, Path]:
    found = {}
    for top, root in ROOTS.items():
        for path in sorted(root.rglob("*.py")):
            if SKIP_PARTS.isdisjoint(path.relative_to(root).parts):
                found[_module_name(top, root, path)] = path
    return found


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = (
                test.id
                if isinstance(test, ast.Name)
                else test.attr
                if isinstance(test, ast.Attribute)
                else ""
            )
            if name == "TYPE_CHECKING":
                for child in node.body:
                    lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def _imports_of(module: str, path: Path) -> list[Import]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    type_only = _type_checking_lines(tree)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    known = modules()
    found = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from pkg import sub`` imports the submodule ``pkg.sub`` where there is one.
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        for name in dict.fromkeys(names):
            found.append(Import(module, name, node.lineno, node.lineno in type_only))
    return found


@functools.cache
def all_imports() -> tuple[Import, ...]:
    return tuple(i for module, path in modules().items() for i in _imports_of(module, path))


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def imports_from(package: str) -> list[Import]:
    return [i for i in all_imports() if _within(i.importer, package)]


# -- the floors -----------------------------------------------------------------------------------------
# What each package may import of the project (besides itself). ``slprnet`` alone is the top package's
# ``__init__`` (the version). The CLI (``slprnet.cli``) is the top floor and may import anything.
FIRST_PARTY_ALLOWED: dict[str, set[str]] = {
    "slprnet.geometry": set(),
    "slprnet.objects": {"slprnet.geometry"},
    "slprnet.pipeline": {"slprnet.geometry", "slprnet.objects"},
    # Pictures of answers: drawn by the service and the evaluation alike.
    "slprnet.visualize": {"slprnet.geometry"},
    "slprnet.scenes": {"slprnet", "slprnet.geometry", "slprnet.objects"},
    "slprnet.network": {"slprnet", "slprnet.geometry"},
    "slprnet.training": {
        "slprnet",
        "slprnet.geometry",
        "slprnet.objects",
        "slprnet.network",
        "slprnet.pipeline",
        "slprnet.scenes",
    },
    # A ``.pt`` checkpoint is evaluated through the torch runner (imported lazily, only for checkpoints).
    "slprnet.evaluation": {
        "slprnet",
        "slprnet.geometry",
        "slprnet.objects",
        "slprnet.pipeline",
        "slprnet.scenes",
        "slprnet.network",
        "slprnet.visualize",
    },
    # The demo is a client of the service: the SDK, never the pipeline or the service's insides.
    "slprnet.demo": {"slprnet", "slprnet.geometry", "slprnet.objects", "slprnet.scenes", "slprnet_client"},
    "service.settings": {"slprnet.geometry", "slprnet.objects", "slprnet.pipeline"},
    "service.core": {
        "service.settings",
        "slprnet.geometry",
        "slprnet.objects",
        "slprnet.pipeline",
        "slprnet.visualize",
    },
    "service.api": {"service.core", "service.settings", "slprnet", "slprnet.geometry", "slprnet.pipeline"},
    "service.grpc_api": {"service.core", "service.settings", "slprnet.geometry", "slprnet.pipeline"},
    "slprnet_client": set(),
}

# Third-party packages a package must never import (torch: the serving runtime and the torch-free core).
FORBIDDEN_THIRD_PARTY = {
    "slprnet.geometry": {"torch"},
    "slprnet.objects": {"torch"},
    "slprnet.scenes": {"torch"},
    "slprnet.pipeline": {"torch"},
    "slprnet.visualize": {"torch", "matplotlib"},
    "slprnet.demo": {"torch"},
    "service": {"torch"},
    "slprnet_client": {"torch"},
}

# Named rules of the list, each also implied by the table above, spelled out so that a failure
# reads as the rule it breaks.
FORBIDDEN_FIRST_PARTY = [
    ("slprnet.geometry", {"slprnet.objects", "slprnet.pipeline", "slprnet.scenes", "service"}),
    ("slprnet.pipeline", {"slprnet.network", "slprnet.training", "slprnet.cli", "service"}),
    ("service", {"slprnet.network", "slprnet.training", "slprnet.cli", "slprnet.demo"}),
    ("service.core", {"service.api", "service.grpc_api", "service.main", "service.runner"}),
    ("service.grpc_api", {"service.api"}),
    ("slprnet_client", {"slprnet", "service"}),
]


def _package_of(name: str) -> str | None:
    """The package of the table a first-party module belongs to (the longest prefix), else None."""
    best = None
    for package in [*FIRST_PARTY_ALLOWED, "slprnet"]:
        if _within(name, package) and (best is None or len(package) > len(best)):
            best = package
    return best


def _first_party(name: str) -> bool:
    return name.split(".")[0] in ROOTS


def test_every_package_of_the_table_exists() -> None:
    known = modules()
    missing = [p for p in FIRST_PARTY_ALLOWED if p not in known]
    assert not missing, f"packages in the layering table but not in the tree: {missing}"


@pytest.mark.parametrize("package", sorted(FIRST_PARTY_ALLOWED))
def test_package_imports_only_the_floors_below(package: str) -> None:
    allowed = FIRST_PARTY_ALLOWED[package]
    wrong = []
    for i in imports_from(package):
        if not _first_party(i.imported):
            continue
        target = _package_of(i.imported) or i.imported
        if _within(target, package) or _within(i.imported, package):
            continue  # itself
        if not any(_within(i.imported, a) for a in allowed) and target not in allowed:
            wrong.append(str(i))
    assert not wrong, (
        f"{package} may import only {sorted(allowed) or 'nothing of the project'}:\n" + "\n".join(wrong)
    )


@pytest.mark.parametrize("package", sorted(FORBIDDEN_THIRD_PARTY))
def test_package_never_imports_forbidden_libraries(package: str) -> None:
    forbidden = FORBIDDEN_THIRD_PARTY[package]
    wrong = [str(i) for i in imports_from(package) if i.imported.split(".")[0] in forbidden]
    assert not wrong, f"{package} must not import {sorted(forbidden)}:\n" + "\n".join(wrong)


def _rule_id(rule: tuple[str, set[str]]) -> str:
    return f"{rule[0]}-not-{'+'.join(sorted(rule[1]))}"


@pytest.mark.parametrize("rule", FORBIDDEN_FIRST_PARTY, ids=[_rule_id(r) for r in FORBIDDEN_FIRST_PARTY])
def test_named_rules(rule: tuple[str, set[str]]) -> None:
    package, forbidden = rule
    wrong = [str(i) for i in imports_from(package) if any(_within(i.imported, f) for f in forbidden)]
    assert not wrong, f"{package} must not import {sorted(forbidden)}:\n" + "\n".join(wrong)


def test_no_import_cycles() -> None:
    """No two modules import each other, directly or around a loop, lazy imports included.

    Not counted: imports under ``if TYPE_CHECKING:`` (never run), and a module importing one of its own
    parent packages (a package's ``__init__`` re-exporting its submodules while one of them reads the
    package's ``__version__`` is how Python packages are built, not a cycle between two ideas).
    """
    known = modules()
    graph: dict[str, set[str]] = {m: set() for m in known}
    for i in all_imports():
        if i.type_only or i.imported not in known or i.imported == i.importer:
            continue
        if _within(i.importer, i.imported):
            continue  # a submodule importing its own package
        graph[i.importer].add(i.imported)
    cycles = _strongly_connected(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _strongly_connected(graph) == [["a", "b", "c"]]
    assert _strongly_connected({"a": {"b"}, "b": set()}) == []
