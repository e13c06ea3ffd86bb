"""Atomic output: a reader sees the old state or the whole new one, never half; and the parts
folder in which a resumable job keeps its finished work."""
import json

import pytest

from chid.files import PartsError, atomic_dir, atomic_path, parts_dir, remove_if_empty, resume_parts


def test_atomic_dir_appears_whole_or_not_at_all(tmp_path):
    out = tmp_path / "run"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("a")
        assert not out.exists() and tmp.parent == tmp_path
    assert (out / "a.txt").read_text() == "a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with atomic_dir(empty) as tmp:                # an empty directory is replaced
        (tmp / "b.txt").write_text("b")
    assert (empty / "b.txt").read_text() == "b"


def test_a_failed_atomic_dir_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "half.txt").write_text("half")
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_atomic_path_keeps_the_old_file(tmp_path):
    path = tmp_path / "f.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("new, half")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_resume_parts_makes_keeps_or_refuses_the_parts_folder(tmp_path):
    out = tmp_path / "deep" / "run"
    plan = {"config": {"objects": (3, 8), "seed": 0}}
    parts = resume_parts(out, plan, resume=False)
    assert parts == parts_dir(out) == tmp_path / "deep" / "run.parts"
    assert json.loads((parts / "plan.json").read_text()) == {"config": {"objects": [3, 8],
                                                                        "seed": 0}}
    (parts / "episode-00000.json").write_text("{}")
    (parts / "episode-00001.json.77.tmp").write_text("{")
    with pytest.raises(PartsError, match="holds an unfinished run; pass --resume"):
        resume_parts(out, plan, resume=False)
    with pytest.raises(PartsError, match="started with other settings"):
        resume_parts(out, {"config": {"objects": (3, 8), "seed": 1}}, resume=True)
    assert resume_parts(out, plan, resume=True) == parts      # tuples read back as lists
    assert sorted(p.name for p in parts.iterdir()) == ["episode-00000.json", "plan.json"]
    assert not remove_if_empty(parts, "episode-*.json") and parts.exists()
    assert remove_if_empty(parts, "episode-*.npz") and not parts.exists()
