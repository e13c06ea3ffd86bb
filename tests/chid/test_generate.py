import hashlib
import subprocess
import sys

import h5py
import numpy as np
import pytest

from chid.cli import FAILURE
from chid.config import GenerateConfig
from chid.generate import (GenerateError, LocalPool, generate, parts_dir, run_shard, scene_seed,
                           shard_path)
from chid.schema import FIELDS, open_pairs
from tests.kill import kill_9_when


def _same_arrays(a, b):
    with open_pairs(a) as fa, open_pairs(b) as fb:
        for f in FIELDS:
            x, y = fa[f.name][...], fb[f.name][...]
            assert np.array_equal(x, y, equal_nan=np.issubdtype(x.dtype, np.floating)), f.name
        assert fa.attrs["config"] == fb.attrs["config"]
        assert fa.attrs["stats"] == fb.attrs["stats"]


# The content digest of ``small_file`` (train, 24 pairs, shards of 8, seed 3), recorded before the
# code was restructured (commit 0b00e11, pybullet 3.2.7, numpy 2.4.6): any change of a stored
# value, dtype or root attribute changes it. The ``software`` record is left out (it names the
# versions, not the data) and so are the ``checksums``, which hash the compressed bytes.
# Recorded again when GenerateConfig gained ``random_kinds``: the file made at commit 871ca67
# (digest 502c8579...) and the one made after differ only in the ``config`` attribute's new
# entry "random_kinds": 0; every dataset and every other attribute is equal. Recorded again for
# schema version 2 (the footprint rule, PhysicsConfig.footprint_margin): the file before it
# (digest d5423b07...) and after differ only in ``schema_version`` and the ``config`` attribute's
# new entry "footprint_margin": 0.0035; every dataset is equal (none of its scenes broke the rule).
SMALL_FILE_DIGEST = "e6ed7a62275dda0a189406e727b8c72fad1ef44bf85d5fd7a52dfb13f60af649"


def content_digest(path) -> str:
    h = hashlib.sha256()
    with open_pairs(path) as f:
        for key in sorted(set(f.attrs) - {"software", "checksums"}):
            h.update(key.encode())
            h.update(repr(f.attrs[key]).encode())
        for fld in FIELDS:
            a = f[fld.name][...]
            h.update(fld.name.encode())
            h.update(str(a.dtype).encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_small_file_is_unchanged_by_refactoring(small_file):
    assert content_digest(small_file) == SMALL_FILE_DIGEST


def test_small_file_content(small_file, small_config):
    with open_pairs(small_file) as f:
        assert f.attrs["num_pairs"] == 24 and f.attrs["split"] == "train"
        n = f["scene/num_objects"][...]
        assert ((3 <= n) & (n <= 6)).all()
        kinds = f["objects/kind"][...]
        assert ((kinds >= 0).sum(1) == n).all()
        assert set(f["label"][...]) <= {0, 1}
        assert (f["push/direction"][...] < 16).all()
        assert np.allclose(f["push/length"][...], 0.15)
        # The label follows from the stored scores, so it can be recomputed with another margin.
        from chid.separation import push_label
        assert np.array_equal(push_label(f["separation/before"][...], f["separation/after"][...],
                                         f["separation/out_of_workspace"][...],
                                         small_config.label.margin), f["label"][...])
        # Chains: in a scene, the after maps of one push are the before maps of the next.
        sid, k = f["scene/id"][...], f["scene/push_index"][...]
        nxt = np.nonzero((sid[1:] == sid[:-1]) & (k[1:] == k[:-1] + 1))[0]
        assert len(nxt) > 0
        for i in nxt[:3]:
            assert np.array_equal(f["after/depth"][i], f["before/depth"][i + 1])
        names = __import__("json").loads(f.attrs["kinds"])
        from chid.catalogue import builtin_catalogue
        train = {k.name for k in builtin_catalogue().in_split("train")}
        assert {names[i] for i in kinds[kinds >= 0]} <= train


@pytest.mark.slow
def test_output_does_not_depend_on_the_number_of_workers(tmp_path, small_file, small_config):
    two = tmp_path / "two.h5"
    generate(small_config, two, workers=2, progress=False)
    _same_arrays(small_file, two)
    assert not parts_dir(two).exists()


def test_a_shard_is_a_pure_unit_of_work(tmp_path, small_file, small_config):
    run_shard(small_config, 1, tmp_path)
    with h5py.File(shard_path(tmp_path, 1)) as s, open_pairs(small_file) as f:
        for fld in FIELDS:
            a, b = s[fld.name][...], f[fld.name][8:16]
            assert np.array_equal(a, b, equal_nan=np.issubdtype(a.dtype, np.floating)), fld.name


def test_a_backend_and_workers_are_not_both_given(tmp_path, small_config):
    with pytest.raises(ValueError, match="at least 1"):
        LocalPool(0)
    with pytest.raises(ValueError, match="LocalPool"):
        generate(small_config, tmp_path / "x.h5", workers=2, backend=LocalPool(2), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_shards_outside_the_plan_are_refused(tmp_path, small_config):
    with pytest.raises(ValueError, match="shards 0..2"):
        run_shard(small_config, 3, tmp_path)


def test_scene_seeds_differ_and_repeat():
    seeds = {scene_seed(0, shard, scene, 0) for shard in range(4) for scene in range(50)}
    assert len(seeds) == 200 and scene_seed(0, 1, 2, 0) == scene_seed(0, 1, 2, 0)
    assert scene_seed(1, 1, 2, 0) != scene_seed(0, 1, 2, 0)


def test_existing_output_is_never_overwritten(tmp_path, small_file, small_config):
    out = tmp_path / "x.h5"
    out.write_bytes(small_file.read_bytes())
    with pytest.raises(GenerateError, match="exists; pass --resume"):
        generate(small_config, out, progress=False)
    other = GenerateConfig.for_split("train", pairs=24, shard_size=8, seed=4)
    with pytest.raises(GenerateError, match="different configuration"):
        generate(other, out, resume=True, progress=False)
    # Resuming a complete file is a no-op that keeps it.
    generate(small_config, out, resume=True, progress=False)
    _same_arrays(small_file, out)


def test_unfinished_run_needs_resume_and_the_same_config(tmp_path, small_config):
    out = tmp_path / "y.h5"
    parts = parts_dir(out)
    parts.mkdir()
    (parts / "plan.json").write_text(small_config.to_json())
    with pytest.raises(GenerateError, match="unfinished run"):
        generate(small_config, out, progress=False)
    other = GenerateConfig.for_split("train", pairs=24, shard_size=8, seed=4)
    with pytest.raises(GenerateError, match="different configuration"):
        generate(other, out, resume=True, progress=False)


def test_resume_removes_what_a_killed_run_left_half_written(tmp_path):
    config = GenerateConfig.for_split("train", pairs=2, shard_size=2, seed=1)
    out = tmp_path / "z.h5"
    parts = parts_dir(out)
    parts.mkdir()
    (parts / "plan.json").write_text(config.to_json())
    stale = [parts / "shard-00000.h5.123.tmp", parts / "plan.json.123.tmp", tmp_path / "z.h5.123.tmp"]
    for path in stale:
        path.write_text("half")
    other = tmp_path / "other.h5.123.tmp"
    other.write_text("another file's")
    generate(config, out, resume=True, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.h5.123.tmp", "z.h5"]


@pytest.mark.slow
@pytest.mark.parametrize("wait_for", ["shard-00000.h5", "shard-00001.h5"])
def test_resume_after_kill_9_gives_the_uninterrupted_result(tmp_path, small_file, wait_for):
    out = tmp_path / "killed.h5"
    cmd = [sys.executable, "-m", "chid.cli", "--split", "train", "--pairs", "24", "--shard-size",
           "8", "--seed", "3", "--out", str(out), "--quiet"]
    target = parts_dir(out) / wait_for
    kill_9_when(cmd, target, 120)
    assert not out.exists(), "the run finished before it could be killed"
    assert target.exists()
    refused = subprocess.run(cmd, capture_output=True, text=True)
    assert refused.returncode == FAILURE and "--resume" in refused.stderr
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    _same_arrays(small_file, out)
    assert not parts_dir(out).exists()
