"""The layers of docs/design.md (*Layers*), kept by reading the source: nothing is imported.

Every module under ``navapp/`` is parsed with ``ast``; each ``import`` in it, at the top, in
a function, or under ``if TYPE_CHECKING:``, is an edge to the navapp module it names. The
test fails on

- an import cycle, between modules or between the parts of navapp (a subpackage such as
  ``navapp.server``, or a top-level module such as ``navapp.targeting``), with the path;
- an import from the core or from the modules that only add files to it into the IO
  shell or the simulator (type-only imports count: the core does not name shell types);
- an import of the simulator from anywhere but the few modules named in ``SIM_USERS``;
- a part of navapp in no layer below (or a layer naming a module that is gone);
- an error class that derives from ``ValueError`` but not from ``navapp.errors.UserError``.

Importing ``navapp.a.b`` runs the ``__init__.py`` of ``navapp.a`` first: an edge to both.

Imports under ``if TYPE_CHECKING:`` are never executed, so they make no cycle; they still
say which layer knows which.
"""

from __future__ import annotations

import ast
import functools
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import pytest

NAVAPP = Path(__file__).resolve().parents[1] / "navapp"

# Every part of navapp in one layer (docs/design.md, *Layers*); a new module must be placed.
CORE = (
    "navapp.geometry",
    "navapp.config",
    "navapp.errors",
    "navapp.coilmesh",
    "navapp.tracking",
    "navapp.anatomy",
    "navapp.targeting",
    "navapp.guidance",
    "navapp.navigation",
    "navapp.clock",
    "navapp.frames",
    "navapp.pipeline",
    "navapp.poses_jsonl",
    "navapp.pose_history",
    "navapp.device_pose",
    "navapp.motor",
    "navapp.motormap",
)
CORE_WITH_FILES = (
    "navapp.atomicio",
    "navapp.jsonio",
    "navapp.workers",
    "navapp.recording",
    "navapp.session",
    "navapp.calibration",
    "navapp.printkit",
)
SHELL = (
    "navapp.cameras",
    "navapp.server",
    "navapp.streams",
    "navapp.offline",
    "navapp.memory",
    "navapp.netaddr",
    "navapp.cli",
    "navapp.cli_calibrate",
    "navapp.cli_options",
    "navapp.cli_register",
    "navapp.cli_reports",
    "navapp.demo",
    "navapp.bench",
    "navapp.devtools",
    "navapp.progress",
    "navapp.evaluation",
    "navapp.report",
    "navapp.qa",
    "navapp.paperbench",
    "navapp.lab",
)
SIM = "navapp.sim"
# Besides the simulator itself, tests and benchmarks: the CLI (`navapp simulate`), the
# terminal demo, `navapp bench` and the live demo's wiring (its frame source).
SIM_USERS = (
    "navapp.cli",
    "navapp.demo",
    "navapp.bench",
    "navapp.paperbench",
    "navapp.server.launch",
)


@dataclass(frozen=True)
class Import:
    source: str  # the importing module, "navapp.server.app"
    target: str  # the navapp module it names
    line: int
    type_only: bool  # under `if TYPE_CHECKING:`

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} ({module_path(self.source)}:{self.line})"


def module_files() -> dict[str, Path]:
    """``navapp.x.y`` -> its file; a package is its ``__init__.py``, or its folder when it
    has none (a namespace package)."""
    out: dict[str, Path] = {}
    for path in sorted(NAVAPP.rglob("*.py")):
        parts = path.relative_to(NAVAPP.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
        for i in range(1, len(parts)):
            out.setdefault(".".join(parts[:i]), NAVAPP.parent.joinpath(*parts[:i]))
    return out


MODULES = module_files()


def module_path(name: str) -> str:
    return str(MODULES[name].relative_to(NAVAPP.parent))


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _known(name: str) -> str | None:
    """The longest prefix of a dotted name that is a navapp module."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(name: str, path: Path) -> list[Import]:
    """The navapp modules one module imports (``from navapp.a import b`` names ``navapp.a.b``
    when that is a module, else ``navapp.a``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[Import] = []

    def visit(node: ast.AST, type_only: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_only)
            return
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names
            ]
        for t in targets:
            known = _known(t) if t.split(".")[0] == "navapp" else None
            if known is None:
                continue
            # Importing navapp.a.b runs the __init__.py of navapp.a first (unless we are inside a).
            parts = known.split(".")
            for n in range(2, len(parts) + 1):
                target = ".".join(parts[:n])
                is_init = MODULES[target].name == "__init__.py"
                if (n == len(parts) or is_init) and not within(name, target):
                    out.append(Import(name, target, node.lineno, type_only))
        for child in ast.iter_child_nodes(node):
            visit(child, type_only)

    visit(ast.parse(path.read_text(), str(path)), False)
    return list(dict.fromkeys(out))  # one per module and line


@functools.cache
def all_imports() -> list[Import]:
    return [
        imp for name, path in MODULES.items() if path.is_file() for imp in imports_of(name, path)
    ]


def part_of(module: str) -> str:
    """The part of navapp a module belongs to: ``navapp.server.app`` -> ``navapp.server``."""
    return ".".join(module.split(".")[:2])


def within(module: str, layer: str) -> bool:
    return module == layer or module.startswith(layer + ".")


def find_cycle(edges: dict[str, dict[str, Import]]) -> list[Import] | None:
    """One cycle of the graph as the imports along it, or None (depth-first search)."""
    done: set[str] = set()
    on_path: list[str] = []  # the nodes of the current path
    via: list[Import] = []  # via[i]: the import from on_path[i] to on_path[i + 1]

    def dfs(v: str) -> list[Import] | None:
        on_path.append(v)
        for w, imp in sorted(edges.get(v, {}).items()):
            if w in on_path:
                return [*via[on_path.index(w) :], imp]
            if w not in done:
                via.append(imp)
                found = dfs(w)
                if found:
                    return found
                via.pop()
        on_path.pop()
        done.add(v)
        return None

    for v in sorted(edges):
        if v not in done:
            found = dfs(v)
            if found:
                return found
    return None


def _graph(imports: list[Import], node) -> dict[str, dict[str, Import]]:
    edges: dict[str, dict[str, Import]] = defaultdict(dict)
    for imp in imports:
        a, b = node(imp.source), node(imp.target)
        if not imp.type_only and a != b and b != "navapp":  # the root holds only __version__
            edges[a].setdefault(b, imp)
    return edges


def _show(imports: list[Import]) -> str:
    return "\n  ".join(str(imp) for imp in imports)


def _named(imports: list[Import]) -> list[Import]:
    """The modules import statements name, without the packages they run on the way."""
    on_line = defaultdict(set)
    for imp in imports:
        on_line[imp.source, imp.line].add(imp.target)
    return [
        imp
        for imp in imports
        if not any(t.startswith(imp.target + ".") for t in on_line[imp.source, imp.line])
    ]


def test_the_reader_sees_every_kind_of_import(tmp_path: Path) -> None:
    """The walk itself: top-level, lazy, type-only and package imports, each with the
    package ``__init__`` it runs (else the rules below could pass on nothing)."""
    src = tmp_path / "example.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "import navapp.geometry\n"
        "from navapp.anatomy import model\n"
        "from navapp.tracking.tracker import Tracker\n"
        "if TYPE_CHECKING:\n"
        "    from navapp.config import Rig\n"
        "def later():\n"
        "    from navapp.targeting import Target\n"
    )
    found = {(i.target, i.line, i.type_only) for i in imports_of("navapp.example", src)}
    assert found == {
        ("navapp.geometry", 2, False),
        ("navapp.anatomy", 3, False),
        ("navapp.anatomy.model", 3, False),
        ("navapp.tracking", 4, False),
        ("navapp.tracking.tracker", 4, False),
        ("navapp.config", 6, True),
        ("navapp.targeting", 8, False),
    }
    assert len(MODULES) > 50 and len(all_imports()) > 200


def test_no_import_cycle_between_modules() -> None:
    cycle = find_cycle(_graph(all_imports(), lambda m: m))
    assert cycle is None, f"import cycle between modules:\n  {_show(cycle)}"


def test_no_import_cycle_between_the_parts_of_navapp() -> None:
    """``navapp.calibration`` -> ``navapp.cameras`` -> ``navapp.calibration`` is a cycle even
    when no single module closes it: each part can then not be understood, tested or
    replaced without the other."""
    cycle = find_cycle(_graph(all_imports(), part_of))
    assert cycle is None, f"import cycle between parts of navapp:\n  {_show(cycle)}"


def test_the_core_does_not_import_the_shell_or_the_simulator() -> None:
    below = CORE + CORE_WITH_FILES
    above = (*SHELL, SIM)
    bad = [
        imp
        for imp in _named(all_imports())
        if any(within(imp.source, c) for c in below) and any(within(imp.target, s) for s in above)
    ]
    assert not bad, "the core imports the IO shell or the simulator:\n  " + _show(bad)


def test_only_the_cli_the_demos_and_the_benchmark_import_the_simulator() -> None:
    missing = [m for m in SIM_USERS if m not in MODULES]
    assert not missing, f"SIM_USERS names modules that do not exist: {missing}"
    bad = [
        imp
        for imp in _named(all_imports())
        if within(imp.target, SIM)
        and not within(imp.source, SIM)
        and not any(within(imp.source, u) for u in SIM_USERS)
    ]
    assert not bad, (
        "imports of the simulator outside " + ", ".join(SIM_USERS) + ":\n  " + _show(bad)
    )


def test_every_part_of_navapp_is_in_one_layer() -> None:
    """A new, renamed or moved module is placed in its layer here (and in docs/design.md)."""
    layers = (*CORE, *CORE_WITH_FILES, *SHELL, SIM)
    parts = {part_of(m) for m in MODULES} - {"navapp"}
    assert sorted(parts - set(layers)) == [], "not in any layer"
    assert sorted(set(layers) - parts) == [], "no such module"
    assert len(layers) == len(set(layers)), "in two layers"


def test_every_value_error_is_a_user_error() -> None:
    """One base class for the mistakes a user can fix (``navapp.errors.UserError``), which
    ``cli.main`` and the web API each format in one place: no other class derives from
    ``ValueError`` itself."""
    bad = []
    for name, path in MODULES.items():
        if not path.is_file():
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and not (
                name == "navapp.errors" and node.name == "UserError"
            ):
                bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
                if "ValueError" in bases:
                    bad.append(f"{module_path(name)}:{node.lineno}: class {node.name}")
    assert not bad, "derive these from navapp.errors.UserError:\n  " + "\n  ".join(bad)


@pytest.mark.parametrize(
    ("edges", "expected"),
    [
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c"]),
        ({"a": {"b"}, "b": {"c"}, "c": {"b"}}, ["b", "c"]),
        ({"a": {"b", "c"}, "b": {"c"}}, None),
    ],
)
def test_find_cycle_reports_the_path(edges: dict[str, set[str]], expected) -> None:
    graph = {v: {w: Import(v, w, 1, False) for w in ws} for v, ws in edges.items()}
    cycle = find_cycle(graph)
    if expected is None:
        assert cycle is None
    else:
        assert [imp.source for imp in cycle] == expected
        assert cycle[-1].target == cycle[0].source
