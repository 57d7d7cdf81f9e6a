"""The promises of the package layout (docs/design.md), read off the import statements: the
boards' logic touches no socket, clock or thread, and does not know how it is clocked; the
host side is imported by nothing below it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# What a dsPIC's logic must not reach for (firmware/__init__.py): I/O, time, threads, and the
# layers above it.
FORBIDDEN_IN_LOGIC = ("select", "signal", "socket", "threading", "time", "subprocess")
ABOVE_LOGIC = ("firmware.runtime", "escooter", "plant")


def imports(path: Path) -> set[str]:
    """Every module `path` imports, by its full dotted name."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return names


def reaches(name: str, packages: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def logic_modules() -> list[Path]:
    runtime = ROOT / "firmware" / "runtime"
    return sorted(p for p in (ROOT / "firmware").rglob("*.py") if runtime not in p.parents)


def test_the_layout_is_read_from_real_files() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in logic_modules()}
    assert {"firmware/boards/master.py", "firmware/boards/wheel.py", "firmware/master.py"} <= names
    assert not any(n.startswith("firmware/runtime/") for n in names)
    assert "time" in imports(ROOT / "firmware" / "runtime" / "node.py")  # the parser sees it


@pytest.mark.parametrize("path", logic_modules(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_the_boards_logic_has_no_io_no_clock_and_no_layer_above(path: Path) -> None:
    bad = sorted(
        n for n in imports(path) if reaches(n, FORBIDDEN_IN_LOGIC) or reaches(n, ABOVE_LOGIC)
    )
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


@pytest.mark.parametrize(
    "path",
    sorted((ROOT / "firmware" / "boards").glob("*.py")),
    ids=lambda p: p.name,
)
def test_no_board_knows_how_it_is_clocked(path: Path) -> None:
    """The lock-step alignment is firmware/runtime/lockstep/'s, not the boards'."""
    tree = ast.parse(path.read_text(), str(path))
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    names |= {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert not names & {"Mode", "LOCKSTEP", "REALTIME"}, path.name


@pytest.mark.parametrize("package", ["firmware", "plant", "can_db"])
def test_the_host_side_is_imported_by_nothing_below_it(package: str) -> None:
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = sorted(n for n in imports(path) if reaches(n, ("escooter",)))
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
