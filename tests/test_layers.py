"""The packages' dependencies point one way (README, Layout): ``coordinator`` uses ``robots``
and ``drone``; ``robots`` and ``drone`` import neither it nor (``robots``) each other; inside
``coordinator`` the engine knows nothing of deciding, the decision logic nothing of the
service, and so on down the list.  Every import counts, also those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package → packages (prefixes) it must not import.
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "robots": ("coordinator", "drone"),
    "drone": ("coordinator",),
    "robots.model": ("robots.wire", "robots.sim", "robots.ros2"),
    "robots.wire": ("robots.sim", "robots.ros2"),
    "robots.sim": ("robots.ros2",),
    # ROS 2 robots over rmw_zenoh: beside the simulated ones, on the same wire and model (the
    # simulated Nav2 robot drives robots.sim's model).
    "robots.ros2": (),
    "drone.vehicle": ("drone.client",),
    "drone.client": ("drone.vehicle",),
    "coordinator.voa": (
        "coordinator.decide",
        "coordinator.service",
        "coordinator.api",
        "coordinator.cli",
        "coordinator.bench",
        "coordinator.evaluation",
        "coordinator.settings",
    ),
    "coordinator.decide": (
        "coordinator.service",
        "coordinator.api",
        "coordinator.cli",
        "coordinator.bench",
        "coordinator.evaluation",
    ),
    "coordinator.service": ("coordinator.api", "coordinator.cli", "coordinator.bench"),
    "coordinator.evaluation": ("coordinator.service", "coordinator.api", "coordinator.cli"),
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports (``from a import b`` counts as ``a`` and ``a.b``)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


SOURCES = sorted(
    p for top in ("coordinator", "robots", "drone") for p in (ROOT / top).rglob("*.py")
)


#: The outermost layers: they may use every other one, and nothing uses them.
TOP = ("coordinator.api", "coordinator.cli", "coordinator.bench", "coordinator.chaos")


def test_every_package_has_its_place_in_the_layers() -> None:
    """A new package has to be put in FORBIDDEN (or TOP) before this passes."""
    packages = {module_name(p) for p in SOURCES if p.name == "__init__.py"}
    placed = set(FORBIDDEN) | set(TOP) | {"coordinator"}
    assert packages <= placed, sorted(packages - placed)
    assert len(SOURCES) > 50


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: module_name(p))
def test_imports_point_one_way(path: Path) -> None:
    me = module_name(path)
    bad = sorted(
        f"{me} imports {name} (the {package} layer must not use {banned})"
        for package, banned_list in FORBIDDEN.items()
        if within(me, package)
        for banned in banned_list
        for name in imports_of(path)
        if within(name, banned)
    )
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_wrong_way_import(tmp_path: Path) -> None:
    bad = tmp_path / "x.py"
    bad.write_text("def f():\n    from coordinator.service.core import Service\n")
    assert "coordinator.service.core" in imports_of(bad)
