"""The layout is the system diagram (docs/design.md), checked against the
code: every module the map names exists, and imports point one way."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROOMS = ("common", "actors", "learner", "deploy")


def _imports(path: Path) -> set[str]:
    """Every navctl module a file imports, at any depth (lazy imports too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("navctl"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("navctl"))
    return found


def _room_files(room: str) -> list[Path]:
    return sorted((ROOT / room).rglob("*.py"))


def test_imports_point_one_way():
    """common imports none of the sides; actors and learner never import
    each other (they meet on the bus); deploy imports neither; nothing in a
    room imports the wiring at the top (cli, local, experiment, claims, bus_bench)."""
    top = ("navctl.cli", "navctl.local", "navctl.experiment", "navctl.claims", "navctl.bus_bench")
    forbidden = {"common": ("navctl.actors", "navctl.learner", "navctl.deploy", *top),
                 "actors": ("navctl.learner", "navctl.deploy", *top),
                 "learner": ("navctl.actors", "navctl.deploy", *top),
                 "deploy": ("navctl.actors", "navctl.learner.service", "navctl.learner.replay", *top)}
    wrong = [f"{path.relative_to(ROOT)} imports {name}"
             for room, bad in forbidden.items() for path in _room_files(room)
             for name in _imports(path) if any(name == b or name.startswith(b + ".") for b in bad)]
    assert not wrong, wrong


def test_every_module_the_design_map_names_exists():
    text = (ROOT / "docs" / "design.md").read_text()
    named = set(re.findall(r"`((?:common|learner|actors|deploy)/[a-z_/]+\.py)`", text))
    assert len(named) >= 15, named
    missing = sorted(n for n in named if not (ROOT / n).is_file())
    assert not missing, missing
    # and every module of common/ appears in the map's tree
    tree = text.split("## Where each concept lives")[0]
    for path in (ROOT / "common").rglob("*.py"):
        if path.name != "__init__.py":
            assert path.stem in tree, f"{path.relative_to(ROOT)} is not on the map"
