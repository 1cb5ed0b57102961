"""The house's sizes: one idea per file (at most ~400 lines) and functions a screen long (at most
~60 lines) in the library, train.py and the benchmarks; and its floors: docs/architecture.md lists
every room on the floor its imports put it, no import goes up a floor, and no new circle of imports appears."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MAX_FILE_LINES = 400
MAX_FUNCTION_LINES = 60


def _sources() -> list[Path]:
    return sorted([*(ROOT / "cap_torch").rglob("*.py"), ROOT / "train.py", *(ROOT / "benchmarks").rglob("*.py")])


def test_no_file_over_400_lines():
    long = {str(p.relative_to(ROOT)): n for p in _sources() if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES}
    assert not long, long


def test_no_function_over_60_lines():
    long = {}
    for p in _sources():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES:
                long[f"{p.relative_to(ROOT)}:{node.name}"] = node.end_lineno - node.lineno + 1
    assert not long, long


def test_the_checks_see_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    tree = ast.parse(f"def f():\n{body}\n")
    (node,) = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)]
    assert node.end_lineno - node.lineno + 1 == MAX_FUNCTION_LINES + 1


# --- the floors of docs/architecture.md against the real import graph ---------------------------
#
# A room is a file directly under cap_torch/ (`errors.py`, the package root `__init__.py`) or a
# package (`data/`, `sim/`, ...). The graph has an edge for every `import cap_torch...` statement in
# cap_torch/**/*.py: at module level, inside functions, and under `if TYPE_CHECKING:`.
ARCHITECTURE = ROOT / "docs" / "architecture.md"
ENTRY_POINTS = ("train.py", "benchmarks/")  # the top floor, outside the package

# Groups of modules that import each other, directly or round a longer path: none. A circle fails
# `test_no_new_circles`; one that must stay is named here and on docs/architecture.md.
KNOWN_CIRCLES: set[frozenset[str]] = set()


def module_files(package: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under ``package``."""
    out = {}
    for p in sorted(package.rglob("*.py")):
        parts = list(p.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = p
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str:
    """The module ``name`` names, or the nearest package above it (``from pkg import symbol``)."""
    parts = name.split(".")
    while ".".join(parts) not in modules:
        parts.pop()
    return ".".join(parts)


def import_graph(package: Path) -> dict[str, set[str]]:
    """Module name -> the modules of ``package`` its import statements name (itself left out)."""
    modules, top = module_files(package), package.name
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {_resolve(a.name, modules) for a in node.names if a.name.split(".")[0] == top}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == top:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    targets.add(sub if sub in modules else _resolve(node.module, modules))
        graph[name] = targets - {name}
    return graph


def file_of(module: str, package: Path) -> str:
    """``cap_torch.extend.card`` -> ``extend/card.py``, ``cap_torch.extend`` -> ``extend/__init__.py``."""
    rel = module.split(".")[1:]
    if not rel or (package / Path(*rel)).is_dir():
        return "/".join([*rel, "__init__.py"])
    return "/".join(rel) + ".py"


def room_of(module: str, package: Path) -> str:
    rel = module.split(".")[1:]
    if not rel:
        return "__init__.py"
    return f"{rel[0]}/" if (package / rel[0]).is_dir() else f"{rel[0]}.py"


def lowest_floors(package: Path) -> dict[str, int]:
    """Each room's floor: 1 for a room that imports no other room, else one above the highest it imports."""
    graph, rooms = import_graph(package), {}
    for m, targets in graph.items():
        rooms.setdefault(room_of(m, package), set()).update(room_of(t, package) for t in targets)
    floors: dict[str, int] = {}

    def floor(room: str, path: tuple[str, ...] = ()) -> int:
        if room in path:
            raise AssertionError(f"rooms import each other: {' -> '.join((*path, room))}")
        if room not in floors:
            floors[room] = 1 + max((floor(r, (*path, room)) for r in rooms[room] - {room}), default=0)
        return floors[room]

    for room in rooms:
        floor(room)
    return floors


def circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = {stack.pop()}
            while v not in part:
                part.add(stack.pop())
            if len(part) > 1:
                found.append(part)

    for v in graph:
        if v not in index:
            visit(v)
    return found


def page_section(title: str) -> str:
    """The text of the page's section ``## title`` (up to the next ``## `` heading)."""
    text = ARCHITECTURE.read_text()
    head = f"\n## {title}\n"
    assert head in text, f"docs/architecture.md has no section '## {title}'"
    return text.split(head, 1)[1].split("\n## ", 1)[0]


def page_floors() -> dict[str, int]:
    """Room -> floor, from the rows ``| N | `room`, `room` | ... |`` of the page's floor table."""
    floors = {}
    for line in page_section("Floors: who imports whom").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].isdigit():
            for room in re.findall(r"`([^`]+)`", cells[1]):
                assert room not in floors, f"docs/architecture.md lists {room} on floors {floors[room]} and {cells[0]}"
                floors[room] = int(cells[0])
    return floors


def test_architecture_lists_every_room():
    package, listed = ROOT / "cap_torch", page_floors()
    real = set(lowest_floors(package))
    missing, extra = sorted(real - set(listed)), sorted(set(listed) - real - set(ENTRY_POINTS))
    assert not missing and not extra, f"docs/architecture.md's floor table: add {missing}, remove {extra}"


def test_no_import_goes_up_a_floor():
    package, listed = ROOT / "cap_torch", page_floors()
    wrong = []
    for m, targets in import_graph(package).items():
        a = room_of(m, package)
        for t in targets:
            b = room_of(t, package)
            if a != b and listed.get(b, 0) >= listed.get(a, 0):
                wrong.append(f"{file_of(m, package)} (floor {listed.get(a)}) imports {file_of(t, package)} (floor {listed.get(b)})")
    assert not wrong, "imports that do not go down a floor:\n" + "\n".join(sorted(wrong))


def test_each_room_is_on_the_floor_its_imports_make():
    package, listed = ROOT / "cap_torch", page_floors()
    wrong = {r: (listed.get(r), f) for r, f in lowest_floors(package).items() if listed.get(r) != f}
    assert not wrong, f"room: (floor on docs/architecture.md, floor of its imports) {wrong}"
    entry = {r: listed.get(r) for r in ENTRY_POINTS}
    assert set(entry.values()) == {max(lowest_floors(package).values()) + 1}, f"the entry points belong one floor above the package: {entry}"


def test_nothing_in_the_package_imports_an_entry_point():
    names = {"train", "benchmarks"}
    found = []
    for p in (ROOT / "cap_torch").rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            found += [f"{p.relative_to(ROOT)}: {m}" for m in mods if m.split(".")[0] in names]
    assert not found, found


def test_no_new_circles():
    package = ROOT / "cap_torch"
    real = {frozenset(file_of(m, package) for m in part) for part in circles(import_graph(package))}
    assert real - KNOWN_CIRCLES == set(), f"a new circle of imports: {sorted(map(sorted, real - KNOWN_CIRCLES))}"
    gone = KNOWN_CIRCLES - real
    assert not gone, f"a known circle changed or is gone: drop it from KNOWN_CIRCLES and docs/architecture.md: {sorted(map(sorted, gone))}"


def test_the_page_names_each_circle():
    # a bullet runs on over the lines indented under it
    bullets = [b for b in re.split(r"\n(?=\S)", page_section("Floors: who imports whom")) if b.startswith("- **Circle")]
    for part in KNOWN_CIRCLES:
        assert any(all(f"`{m}`" in b for m in part) for b in bullets), f"docs/architecture.md names no circle of {sorted(part)}"
    assert len(bullets) == len(KNOWN_CIRCLES), bullets


def test_the_checks_see_an_upward_import_and_a_circle(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "room").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from pkg.room import a\n")  # up, inside a function
    (pkg / "room" / "__init__.py").write_text("from pkg.room.a import x\n")
    (pkg / "room" / "a.py").write_text("import pkg.low\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.room import b\n")
    (pkg / "room" / "b.py").write_text("from pkg.room import a, x\n")
    graph = import_graph(pkg)
    assert graph == {"pkg": set(), "pkg.low": {"pkg.room.a"}, "pkg.room": {"pkg.room.a"},
                     "pkg.room.a": {"pkg.low", "pkg.room.b"}, "pkg.room.b": {"pkg.room.a", "pkg.room"}}
    assert sorted(map(sorted, circles(graph))) == [["pkg.low", "pkg.room", "pkg.room.a", "pkg.room.b"]]
    with pytest.raises(AssertionError, match="rooms import each other: low.py -> room/ -> low.py"):
        lowest_floors(pkg)
    assert file_of("pkg.room", pkg) == "room/__init__.py" and room_of("pkg.room.b", pkg) == "room/"


# --- no module reaches into another's private names ----------------------------------------------


def private_uses(files: list[Path], package: Path) -> list[str]:
    """``file:line: name`` for each private name (one leading underscore) of a cap_torch module that
    another file takes: ``from cap_torch.m import _x`` or ``m._x`` with ``m`` an imported cap_torch
    module (attributes of objects are not followed)."""
    modules = set(module_files(package))
    found = []
    for path in files:
        tree = ast.parse(path.read_text())
        aliases = {}  # local name -> cap_torch module
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(package.name):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        found.append(f"{path.name}:{node.lineno}: from {node.module} import {a.name}")
                    if f"{node.module}.{a.name}" in modules:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                aliases.update({a.asname: a.name for a in node.names if a.asname and a.name.startswith(package.name)})
        for node in ast.walk(tree):
            private = isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
            if private and isinstance(node.value, ast.Name) and node.value.id in aliases:
                found.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
    return found


def test_no_module_takes_another_modules_private_name():
    assert private_uses(_sources(), ROOT / "cap_torch") == []


def test_the_check_sees_a_private_name_taken(tmp_path):
    pkg = tmp_path / "cap_torch"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("_x = 1\n")
    (pkg / "b.py").write_text("from cap_torch.a import _x\nfrom cap_torch import a\ny = a._x\n")
    assert private_uses([pkg / "b.py"], pkg) == ["b.py:1: from cap_torch.a import _x", "b.py:3: a._x"]


def second_hand_imports(files: list[Path], package: Path) -> list[str]:
    """``file:line: name from module (lives in other)`` for each ``from cap_torch.module import name``
    where ``module`` is not a package's ``__init__`` and only imports ``name`` from ``other``."""
    modules = module_files(package)
    own, taken = {}, {}
    for name, path in modules.items():
        own[name], taken[name] = set(), {}
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                own[name].add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                own[name].update(x.id for t in targets for x in ast.walk(t) if isinstance(x, ast.Name))
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(package.name):
                taken[name].update({a.asname or a.name: node.module for a in node.names})
    found = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in modules and modules[node.module].name != "__init__.py":
                for a in node.names:
                    if a.name not in own[node.module] and a.name in taken[node.module] and f"{node.module}.{a.name}" not in modules:
                        found.append(f"{path.name}:{node.lineno}: {a.name} from {node.module} (lives in {taken[node.module][a.name]})")
    return found


def test_names_are_imported_from_where_they_live():
    assert second_hand_imports([*_sources(), *sorted((ROOT / "tests").glob("*.py"))], ROOT / "cap_torch") == []


def test_the_check_sees_a_second_hand_import(tmp_path):
    pkg = tmp_path / "cap_torch"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("class X: ...\n")
    (pkg / "b.py").write_text("from cap_torch.a import X\n")
    (pkg / "c.py").write_text("from cap_torch.b import X\nfrom cap_torch.a import X as Y\n")
    assert second_hand_imports([pkg / "c.py"], pkg) == ["c.py:1: X from cap_torch.b (lives in cap_torch.a)"]
