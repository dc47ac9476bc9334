"""docs/ARCHITECTURE.md stays true, and the package keeps the shape it describes.

(a) Every file and folder name ``WorkDir`` defines is a row of the doc's ownership table, and
    every row is a ``WorkDir`` name.
(b) No import cycle between damagemap modules.
(c) No module imports a private (``_name``) of another module.
(d) No import from a higher layer into a lower one (layers: the doc's layer table).
(e) No function longer than :data:`MAX_FUNCTION_LINES` (the simulator's painter excepted): a
    stage's public function reads as a page of named steps.

Imports are read with ``ast`` from the source, function-level ones included, and so are
``importlib.import_module("damagemap.x")`` names (in a module that calls ``import_module``,
any string constant that names a damagemap module).
Violations the code has today and that someone is removing are listed in ``KNOWN_*`` below;
each test requires its list to be exact, so a fixed one must be struck from the list and a new
one fails.
"""

from __future__ import annotations

import ast
import functools
import inspect
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from damagemap.workdir import WorkDir

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "damagemap"
DOC = ROOT / "docs" / "ARCHITECTURE.md"

# -- known violations (exact; strike an entry when its fix lands) ------------------------------
#: Import cycles, each as the sorted modules of one strongly connected component.
KNOWN_CYCLES: set[tuple[str, ...]] = set()
#: ``importer -> owner.name`` for private names imported from another module.
KNOWN_PRIVATE: set[str] = set()
#: ``importer -> imported`` where the importer sits in a lower layer than what it imports.
KNOWN_UPWARD: set[str] = set()
#: Longest function (``def`` to its last line, docstring included) a module may hold.
MAX_FUNCTION_LINES = 80
#: ``module.function`` allowed to be longer: the simulator's painter (one pass over the
#: ground's layers; its steps share a dozen rasters) and what is still being split.
KNOWN_LONG: set[str] = {
    "simulate.ground._paint",
}


def assert_exactly_known(found: set[Any], known: set[Any], name: str, what: str) -> None:
    """``found`` is exactly ``known``: a new violation fails, and so does a fixed one still
    listed (strike it from ``name``)."""
    assert found - known == set(), f"{what}: {sorted(found - known)}"
    assert known - found == set(), f"fixed: strike from {name}: {sorted(known - found)}"


# -- reading the package -------------------------------------------------------------------------


@dataclass(frozen=True)
class Import:
    importer: str  # module name relative to the package ("" for damagemap/__init__.py)
    target: str  # the damagemap module imported from (relative, "" for the package)
    name: str | None  # the name taken from it (None: the module itself)


def _relative(dotted: str) -> str | None:
    if dotted == "damagemap":
        return ""
    return dotted[len("damagemap.") :] if dotted.startswith("damagemap.") else None


@functools.cache
def modules(package: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by relative dotted name (packages by their folder name)."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve_from(module: str, node: ast.ImportFrom, is_package: bool) -> str | None:
    """The absolute module an ``ImportFrom`` reads from, relative to the package (or None)."""
    if not node.level:
        return _relative(node.module or "")
    base = ["damagemap", *module.split(".")] if module else ["damagemap"]
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return _relative(".".join(base + ([node.module] if node.module else [])))


@functools.cache
def imports(package: Path = PACKAGE) -> tuple[Import, ...]:
    """Every import of a damagemap module (or of a name from one) in ``package``'s source."""
    known = modules(package)
    found: list[Import] = []
    for module, path in known.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        is_package = path.name == "__init__.py"
        aliases: dict[str, str] = {}  # local name -> damagemap module it is bound to
        by_name = "import_module" in path.read_text(encoding="utf-8")
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    target = _relative(alias.name)
                    if target is not None:
                        found.append(Import(module, target, None))
                        if alias.asname:
                            aliases[alias.asname] = target
            elif isinstance(node, ast.ImportFrom):
                target = _resolve_from(module, node, is_package)
                if target is None:
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}" if target else alias.name
                    if sub in known:  # ``from damagemap import cam``: the module itself
                        found.append(Import(module, sub, None))
                        aliases[alias.asname or alias.name] = sub
                    else:
                        found.append(Import(module, target, alias.name))
            elif by_name and isinstance(node, ast.Constant) and isinstance(node.value, str):
                named = _relative(node.value)  # importlib.import_module("damagemap.x")
                if named and named in known and "." in node.value:
                    found.append(Import(module, named, None))
        for node in ast.walk(tree):  # ``mod._name`` / ``getattr(mod, "_name")`` on a module alias
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
            ):
                found.append(Import(module, aliases[node.value.id], node.attr))
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id == "getattr"
                and len(node.args) >= 2
                and isinstance(node.args[0], ast.Name)
                and node.args[0].id in aliases
                and isinstance(node.args[1], ast.Constant)
                and isinstance(node.args[1].value, str)
            ):
                found.append(Import(module, aliases[node.args[0].id], node.args[1].value))
    return tuple(found)


def graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in modules(package)}
    for imp in imports(package):
        if imp.target != imp.importer:
            edges[imp.importer].add(imp.target)
    return edges


def strongly_connected(edges: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's algorithm (iterative): the components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []
    counter = 0
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(component)
    return found


# -- reading the doc -----------------------------------------------------------------------------


def _section(title: str) -> str:
    text = DOC.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"{DOC} has no section '## {title}'"
    return match.group(1)


def _table_rows(section: str) -> list[list[str]]:
    rows = []
    for line in section.splitlines():
        if line.startswith("|") and not re.match(r"^\|[\s:|-]+\|$", line):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return rows[1:]  # without the header


@functools.cache
def doc_layers() -> dict[str, int]:
    """Module prefix -> layer number, from the doc's layer table (``| 3 | `georeference` |``)."""
    layers: dict[str, int] = {}
    for row in _table_rows(_section("Layers")):
        number = int(row[0].split()[0])
        for name in re.findall(r"`([^`]+)`", row[1]):
            dotted = name.strip("/").removesuffix(".py").replace("/", ".")
            layers["" if dotted == "damagemap" else dotted] = number
    return layers


def layer_of(module: str, layers: dict[str, int] | None = None) -> int | None:
    """Layer of the longest prefix (whole dotted parts) of ``module`` in the doc's table."""
    layers = doc_layers() if layers is None else layers
    parts = module.split(".") if module else [""]
    for end in range(len(parts), 0, -1):
        layer = layers.get(".".join(parts[:end]))
        if layer is not None:
            return layer
    return None


def doc_output_names() -> set[str]:
    """First-column names of the doc's ownership table (``OUT/`` dropped)."""
    names = set()
    for row in _table_rows(_section("Who writes what under OUT/")):
        for name in re.findall(r"`([^`]+)`", row[0]):
            names.add(name.removeprefix("OUT/"))
    return names


#: Placeholders for the argument of WorkDir's per-item path methods, by parameter name.
PLACEHOLDERS = {"key": "KEY", "stage": "STAGE"}


def workdir_names(tmp_path: Path) -> dict[str, str]:
    """Name under OUT/ -> the WorkDir member that defines it (folders end with ``/``).

    Properties returning a Path give their path; methods of one argument returning a Path give
    their pattern: the argument as a placeholder (``sfm/cache-KEY/``), or ``FOLDER/*.EXT`` for
    the per-photo files (``masks/*.png``).
    """
    work = WorkDir(tmp_path / "out")
    names: dict[str, str] = {}
    for attr, member in inspect.getmembers(WorkDir):
        if attr.startswith("_"):
            continue
        if isinstance(member, property):
            value = getattr(work, attr)
        elif inspect.isfunction(member):
            params = list(inspect.signature(member).parameters)[1:]
            if (
                inspect.signature(member).return_annotation not in ("Path", Path)
                or len(params) != 1
            ):
                continue
            if params[0] in PLACEHOLDERS:
                value = getattr(work, attr)(PLACEHOLDERS[params[0]])
            else:  # one file per photo
                probe = getattr(work, attr)("probe.jpg")
                value = probe.parent / f"*{probe.suffix}"
        else:
            continue
        if not isinstance(value, Path):
            continue
        name = value.relative_to(work.root).as_posix()
        is_dir = attr.endswith("_dir") or attr == "gdb"
        names[name + ("/" if is_dir else "")] = attr
    return names


# -- (a) the doc's file table is WorkDir's list ----------------------------------------------------


def test_ownership_table_lists_every_workdir_name_and_nothing_else(tmp_path: Path) -> None:
    defined = workdir_names(tmp_path)
    listed = doc_output_names()
    missing = sorted(f"{name} (WorkDir.{defined[name]})" for name in set(defined) - listed)
    unknown = sorted(listed - set(defined))
    assert not missing, f"add to the table in {DOC.name}: {missing}"
    assert not unknown, f"in {DOC.name}'s table but not defined by WorkDir: {unknown}"
    assert len(defined) >= 25  # The probe saw WorkDir's members (not an empty list).


def test_every_module_has_a_layer_in_the_doc() -> None:
    unplaced = sorted(m or "damagemap" for m in modules() if layer_of(m) is None)
    assert not unplaced, f"give these modules a layer in {DOC.name} (## Layers): {unplaced}"
    stale = sorted(
        p for p in doc_layers() if p and not any(m == p or m.startswith(f"{p}.") for m in modules())
    )
    assert not stale, f"{DOC.name} names modules that do not exist: {stale}"


# -- (b) no import cycle -----------------------------------------------------------------------------


def test_no_import_cycle() -> None:
    cycles = {tuple(sorted(c)) for c in strongly_connected(graph())}
    assert_exactly_known(cycles, KNOWN_CYCLES, "KNOWN_CYCLES", "new import cycle(s)")


def test_cycle_finder_sees_a_cycle_through_three_modules() -> None:
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert strongly_connected(edges) == [{"a", "b", "c"}]


def test_import_reader_sees_function_level_and_relative_imports() -> None:
    # detect imports torch-heavy modules inside its stage function; georeference/__init__
    # imports its stage module: both must be seen, or the cycle test would prove nothing.
    seen = {(i.importer, i.target) for i in imports()}
    assert ("detect", "classify.modelfile") in seen
    assert ("georeference", "georeference.stage") in seen
    assert ("cli", "simulate.command") in seen  # importlib.import_module by name


# -- (c) no private name of another module ---------------------------------------------------------


def _private(name: str | None) -> bool:
    return (
        bool(name) and name.startswith("_") and not (name.startswith("__") and name.endswith("__"))
    )  # type: ignore[union-attr]


def private_imports(package: Path = PACKAGE) -> set[str]:
    return {
        f"{i.importer or 'damagemap'} -> {i.target or 'damagemap'}.{i.name}"
        for i in imports(package)
        if _private(i.name) and i.target != i.importer
    }


def test_no_module_imports_a_private_name_of_another() -> None:
    found = private_imports()
    assert_exactly_known(found, KNOWN_PRIVATE, "KNOWN_PRIVATE", "private names imported")


# -- (d) no import from a higher layer into a lower one ----------------------------------------------


def upward_imports(package: Path = PACKAGE, layers: dict[str, int] | None = None) -> set[str]:
    found = set()
    for imp in imports(package):
        low, high = layer_of(imp.importer, layers), layer_of(imp.target, layers)
        if low is not None and high is not None and high > low:
            found.add(f"{imp.importer or 'damagemap'} -> {imp.target or 'damagemap'}")
    return found


def test_no_import_from_a_higher_layer() -> None:
    found = upward_imports()
    what = f"imports from a higher layer (see {DOC.name}, ## Layers)"
    assert_exactly_known(found, KNOWN_UPWARD, "KNOWN_UPWARD", what)


@pytest.mark.parametrize(
    ("module", "layer"), [("errors", 0), ("georeference.sfm", 3), ("report.webmap", 6), ("cli", 8)]
)
def test_layer_lookup_uses_whole_dotted_prefixes(module: str, layer: int) -> None:
    assert layer_of(module) == layer


def test_checks_find_each_kind_of_violation_in_a_small_package(tmp_path: Path) -> None:
    """The three checks on a throwaway package with one violation of each kind (and look-alikes
    that are fine: a dunder, a same-layer import, a module's own private)."""
    pkg = tmp_path / "damagemap"
    (pkg / "low").mkdir(parents=True)
    files = {
        "__init__.py": '__version__ = "0"\n',
        "low/__init__.py": "",
        "low/base.py": "from damagemap import __version__\n_SECRET = 1\nX = _SECRET\n",
        "low/twin.py": "from . import base\n\ndef f():\n    return base.X\n",
        "high.py": "import damagemap.low.base as b\nY = getattr(b, '_SECRET')\n",
        "loop_a.py": "def f():\n    from damagemap.loop_b import g\n    return g\n",
        "loop_b.py": "from damagemap.loop_a import f as g\n",
        "upward.py": "",
    }
    files["low/twin.py"] += "\ndef h():\n    from damagemap.high import Y\n    return Y\n"
    for name, text in files.items():
        (pkg / name).write_text(text)
    layers = {"": 0, "low": 0, "loop_a": 1, "loop_b": 1, "upward": 1, "high": 2}
    cycles = sorted(tuple(sorted(c)) for c in strongly_connected(graph(pkg)))
    assert cycles == [("loop_a", "loop_b")]  # through a function-level import
    assert private_imports(pkg) == {"high -> low.base._SECRET"}
    assert upward_imports(pkg, layers) == {"low.twin -> high"}


# -- (e) short functions -----------------------------------------------------------------------------


def long_functions(package: Path = PACKAGE, limit: int = MAX_FUNCTION_LINES) -> set[str]:
    """``module.function`` (``module.Class.method``, ``module.outer.inner``) of every function
    over ``limit`` lines."""
    found: set[str] = set()

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}.{child.name}"
                length = (child.end_lineno or child.lineno) - child.lineno + 1
                if not isinstance(child, ast.ClassDef) and length > limit:
                    found.add(name)
                visit(child, name)
            else:
                visit(child, prefix)

    for module, path in modules(package).items():
        visit(ast.parse(path.read_text(encoding="utf-8"), str(path)), module)
    return found


def test_no_function_over_the_limit() -> None:
    assert_exactly_known(long_functions(), KNOWN_LONG, "KNOWN_LONG", "functions too long")


def test_length_check_sees_methods_and_nested_functions(tmp_path: Path) -> None:
    five = "\n".join(f"    x{i} = {i}" for i in range(5))
    seven = "\n".join(f"        x{i} = {i}" for i in range(7))
    (tmp_path / "mod.py").write_text(
        f"def short():\n{five}\n\n"  # 6 lines: at the limit, not over it
        f"class C:\n    def long(self):\n{seven}\n\n"
        f"def outer():\n    def inner():\n{seven}\n    return inner\n"
    )
    assert long_functions(tmp_path, limit=6) == {"mod.C.long", "mod.outer", "mod.outer.inner"}
