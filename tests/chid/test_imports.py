"""Light tools stay light: what they import, checked in a fresh interpreter each."""
import json
import subprocess
import sys

import pytest

HEAVY = ("pybullet", "torch")


def _loaded(code: str, *args) -> list[str]:
    """Run ``code`` in a new interpreter and return which of the heavy modules it loaded."""
    probe = f"{code}\nimport sys, json\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    r = subprocess.run([sys.executable, "-c", probe, *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.splitlines()[-1])


@pytest.mark.slow
@pytest.mark.parametrize("module", ["chid.scenes", "chid.config", "chid.catalogue"])
def test_module_loads_neither_pybullet_nor_torch(module):
    assert _loaded(f"import {module}") == []


@pytest.mark.slow
def test_chid_info_loads_neither_pybullet_nor_torch(small_file):
    code = "from chid.cli import info_main\nassert info_main(sys.argv[1:]) == 0"
    assert _loaded("import sys\n" + code, str(small_file)) == []


@pytest.mark.slow
def test_a_catalogue_of_convex_meshes_does_not_load_pybullet(tmp_path):
    import trimesh
    trimesh.creation.box((0.05, 0.04, 0.03)).export(tmp_path / "box.stl")
    (tmp_path / "m.json").write_text(json.dumps({"objects": [
        {"name": "box", "file": "box.stl", "mass": 0.1, "friction": 0.5, "split": "train"}]}))
    code = "from chid.catalogue import load_manifest\nload_manifest(sys.argv[1])"
    assert "pybullet" not in _loaded("import sys\n" + code, str(tmp_path / "m.json"))
