"""The package's import directions, read from the source with `ast` (no import is executed).

Rooms, lowest first; a room may import only the rooms listed for it (and itself):

    planner                       pure numerics
    models                        -> planner
    companion.mavlink.dialect     generated MAVLink code: imported by anyone in companion
    companion.clock               the one clock (wall, or scaled in tests): imported by anyone in companion
    companion.mission             -> dialect                         (no vehicle I/O)
    companion.mavlink             -> dialect, mission                (MAVLink plumbing)
    companion.flight              -> mavlink, mission, planner       (a flight on a vehicle)
    companion.logs                -> flight, mavlink, mission, sim   (offline: readers, replay)
    companion.sim                 -> mavlink, mission only: never the companion's flight code
    companion.commands, cli       -> anything: entry points only

models is reached from the companion only through planner's allocator entry point.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DIALECT = "companion.mavlink.dialect"
CLOCK = "companion.clock"
ALLOWED = {
    "planner": {"planner"},
    "models": {"models", "planner"},
    DIALECT: {DIALECT},
    CLOCK: {CLOCK},
    "companion.mission": {"companion.mission", CLOCK, DIALECT},
    "companion.mavlink": {"companion.mavlink", CLOCK, DIALECT, "companion.mission"},
    "companion.flight": {"companion.flight", CLOCK, "companion.mavlink", DIALECT, "companion.mission", "planner"},
    "companion.logs": {"companion.logs", CLOCK, "companion.flight", "companion.mavlink", DIALECT, "companion.mission",
                       "companion.sim", "planner"},
    "companion.sim": {"companion.sim", CLOCK, "companion.mavlink", DIALECT, "companion.mission"},
    "companion.commands": {"*"},
    "companion.cli": {"*"},
}
OURS = ("planner", "models", "companion")


def room_of(module: str) -> str | None:
    """The most specific room a dotted module name belongs to."""
    best = None
    for room in ALLOWED:
        if (module == room or module.startswith(room + ".")) and (best is None or len(room) > len(best)):
            best = room
    return best


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


SOURCES = sorted(p for pkg in OURS for p in (ROOT / pkg).rglob("*.py") if "mavlink_v2" not in p.name)
MODULES = {module_name(p) for p in SOURCES} | {DIALECT + ".mavlink_v2"}


def imports_of(source: str, here: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, module) for every import of one of our modules in `source` (module `here`);
    relative imports resolved, `from pkg import sub` counted as pkg.sub when sub is a module."""
    package = here if is_package else here.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                parts = package.split(".")
                mod = ".".join(parts[: len(parts) - (node.level - 1)] + ([mod] if mod else []))
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((node.lineno, sub if sub in MODULES else mod))
    return [(line, m) for line, m in out if m.split(".")[0] in OURS]


def violations(source: str, here: str, is_package: bool = False) -> list[str]:
    room = room_of(here)
    allowed = ALLOWED.get(room, set()) if room else set()
    if "*" in allowed:
        return []
    return [f"line {line}: {mod} ({room_of(mod)})" for line, mod in imports_of(source, here, is_package)
            if room_of(mod) is not None and room_of(mod) not in allowed]


def test_every_module_is_in_a_room():
    homeless = [module_name(p) for p in SOURCES if room_of(module_name(p)) is None
                and module_name(p) not in ("companion", "companion.data")]
    assert not homeless, f"modules outside every room: {homeless}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_one_way(path):
    bad = violations(path.read_text(), module_name(path), path.name == "__init__.py")
    assert not bad, f"{module_name(path)} ({room_of(module_name(path))}) imports against the layering: {bad}"


def test_no_import_cycles_between_modules():
    """No module reaches itself through imports (lazy imports inside functions included)."""
    mods = {module_name(p): p for p in SOURCES}
    graph = {}
    for name, p in mods.items():
        deps = set()
        for _, m in imports_of(p.read_text(), name, p.name == "__init__.py"):
            while m and m not in mods:  # `from a.b import name` -> a.b
                m = m.rpartition(".")[0]
            if m and m != name:
                deps.add(m)
        graph[name] = deps
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in graph.get(n, ()):
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_the_checker_sees_wrong_way_imports():
    """The rule itself: the imports it must refuse are refused, lazy and relative ones too."""
    lazy = "def f():\n    from companion.flight.app import Companion\n"
    assert violations(lazy, "companion.sim.autopilot")
    assert violations("from ..flight import planning\n", "companion.sim.autopilot")
    assert violations("from companion.logs.reader import read_log\n", "companion.mission.files")
    assert violations("import models.nets\n", "planner.allocation")
    assert not violations("from companion.mavlink.dialect import mavlink\n", "companion.mission.route")
    assert not violations("from . import link\n", "companion.mavlink.mission_transfer")
    assert imports_of("from . import link\n", "companion.mavlink.mission_transfer") == [(1, "companion.mavlink.link")]
