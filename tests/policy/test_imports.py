"""The one-way import rule, read from the source: chid -> prnet -> policy between the packages,
and inside policy its rooms in order (docs/architecture.md, "The rooms of policy"). Lazy
imports inside functions count too."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("chid", "prnet", "policy")
# a room may import the rooms before it; config and stop_config share a place
ROOMS = {"task": 0, "config": 1, "stop_config": 1, "nets": 2, "agents": 3, "evaluation": 4,
         "learning": 5, "release": 6, "cli": 7}


def imported(path: Path) -> set[str]:
    """The absolute module names ``path`` imports, anywhere in it."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield path.relative_to(ROOT)


def room(module: str) -> int | None:
    parts = module.split(".")
    return ROOMS.get(parts[1]) if parts[0] == "policy" and len(parts) > 1 else None


@pytest.mark.parametrize("path", list(modules()), ids=str)
def test_imports_run_one_way(path):
    package = path.parts[0]
    mine = room(".".join(path.with_suffix("").parts))
    for name in imported(ROOT / path):
        top = name.split(".")[0]
        if top not in PACKAGES:
            continue
        assert PACKAGES.index(top) <= PACKAGES.index(package), f"{path} imports {name}"
        theirs = room(name)
        if mine is not None and theirs is not None:
            assert theirs <= mine, f"{path} (room {mine}) imports {name} (room {theirs})"


def test_every_module_of_policy_is_in_a_room():
    loose = [p for p in (ROOT / "policy").glob("*.py")
             if p.stem not in ROOMS and p.stem != "__init__"]
    assert loose == [] and all((ROOT / "policy" / r).is_dir() or (ROOT / "policy" / f"{r}.py").is_file()
                               for r in ROOMS)


def test_the_reader_sees_lazy_imports_and_the_rooms_order_them(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from policy.learning.trainer import train\n")
    assert "policy.learning.trainer" in imported(module)
    assert room("policy.task.env") < room("policy.learning.trainer") < room("policy.cli.train")
    assert room("policy.config") == room("policy.stop_config") and room("chid.sim") is None
