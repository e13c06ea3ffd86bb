import json

import numpy as np
import pytest
import trimesh

from chid.catalogue import ManifestError, builtin_catalogue, load_manifest


def test_builtin_catalogue_has_15_train_and_15_test_kinds():
    cat = builtin_catalogue()
    train, test = cat.in_split("train"), cat.in_split("test")
    assert len(cat.kinds) == 30 and len(train) == 15 and len(test) == 15
    assert not {k.name for k in train} & {k.name for k in test}
    for kind in cat.kinds:
        with open(kind.collision_file) as f:
            assert sum(line.startswith("o ") for line in f) == len(kind.parts)
        assert len(kind.planes) == len(kind.parts)
    with pytest.raises(KeyError, match="unknown object kind"):
        cat.index("teapot")
    with pytest.raises(ValueError, match="unknown split"):
        cat.in_split("val")
    rest = cat.without({"apple", "mug", "teapot"})           # unknown names change nothing
    assert len(rest.kinds) == 28 and {"apple", "mug"}.isdisjoint(rest.names)
    assert [k for k in cat.kinds if k.name not in ("apple", "mug")] == list(rest.kinds)


def _write_meshes(folder):
    box = trimesh.creation.box((0.05, 0.04, 0.03))
    box.export(folder / "box.stl")
    # A U-shaped channel (concave): V-HACD must give several parts that keep the slot open.
    parts = [trimesh.creation.box((0.06, 0.01, 0.04)).apply_translation((0, y, 0.02))
             for y in (-0.025, 0.025)]
    parts.append(trimesh.creation.box((0.06, 0.06, 0.01)).apply_translation((0, 0, 0.005)))
    trimesh.util.concatenate(parts).export(folder / "channel.obj")
    return folder


def _manifest(folder, objects):
    path = folder / "manifest.json"
    path.write_text(json.dumps({"objects": objects}))
    return path


@pytest.mark.slow
def test_manifest_turns_meshes_into_a_catalogue(tmp_path):
    _write_meshes(tmp_path)
    path = _manifest(tmp_path, [
        {"name": "block", "file": "box.stl", "scale": 2.0, "mass": 0.2, "friction": 0.6,
         "split": "train", "colors": [[0.9, 0.1, 0.1]]},
        {"name": "channel", "file": "channel.obj", "scale": [1, 1, 1], "mass": 0.1,
         "friction": 0.5, "split": "test"},
    ])
    cat = load_manifest(path)
    assert cat.names == ["block", "channel"]
    block, channel = cat.kinds
    assert np.allclose(block.extents, [0.1, 0.08, 0.06], atol=1e-6)   # scaled to meters
    assert np.concatenate(block.parts)[:, 2].min() == pytest.approx(0.0)  # resting on z = 0
    assert len(block.parts) == 1 and block.colors == ((0.9, 0.1, 0.1),)
    assert len(channel.parts) > 1                                      # decomposed
    # The slot between the walls stays free of collision geometry.
    slot = np.array([[0.0, 0.0, 0.03]])
    assert not any(trimesh.convex.convex_hull(p).contains(slot)[0] for p in channel.parts)
    assert cat.in_split("test") == [channel]


@pytest.mark.parametrize("entry, message", [
    ({"file": "box.stl", "mass": 1, "friction": 0.5, "split": "train"}, "missing field 'name'"),
    ({"name": "a", "file": "box.stl", "mass": 1, "friction": 0.5, "split": "val"}, "split must be"),
    ({"name": "a", "file": "nope.obj", "mass": 1, "friction": 0.5, "split": "train"}, "does not exist"),
    ({"name": "a", "file": "box.stl", "mass": -1, "friction": 0.5, "split": "train"}, "mass > 0"),
    ({"name": "a", "file": "box.txt", "mass": 1, "friction": 0.5, "split": "train"}, "is not one of"),
])
def test_bad_manifest_entries_are_refused(tmp_path, entry, message):
    _write_meshes(tmp_path)
    with pytest.raises(ManifestError, match=message):
        load_manifest(_manifest(tmp_path, [entry]))


def test_bad_manifest_files_are_refused(tmp_path):
    with pytest.raises(ManifestError, match="does not exist"):
        load_manifest(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        load_manifest(bad)
    bad.write_text(json.dumps({"objects": []}))
    with pytest.raises(ManifestError, match="at least one entry"):
        load_manifest(bad)


def test_random_catalogue_draws_household_sized_primitives_reproducibly():
    from chid.catalogue import random_catalogue, with_random_kinds
    from chid.meshes import RANDOM_FAMILIES, random_kind

    cat = random_catalogue(30, 7)
    assert random_catalogue(30, 7) is cat                      # cached: built once per seed
    again = random_catalogue.__wrapped__(30, 7)                # and rebuilt, the same kinds
    assert again.names == cat.names == [f"random_7_{i}" for i in range(30)]
    assert all(np.array_equal(a.visual_vertices, b.visual_vertices) and a.colors == b.colors
               for a, b in zip(cat.kinds, again.kinds))
    other = random_catalogue(30, 8)
    assert not any(np.allclose(a.extents, b.extents) for a, b in zip(cat.kinds, other.kinds))
    assert {k.split for k in cat.kinds} == {"train"} and {k.source for k in cat.kinds} == {"random"}
    assert random_catalogue(2, 7, "test").in_split("test") and random_catalogue(0, 7).kinds == ()
    for kind in cat.kinds:
        assert 0.03 <= kind.extents[:2].max() <= 0.21 and 0.02 <= kind.extents[2] <= 0.15
        assert 0.015 <= kind.mass_kg <= 0.6 and 0.4 <= kind.friction <= 0.8
        assert len(kind.colors) == 3 and len(kind.parts) >= 1
        assert np.concatenate(kind.parts)[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        with open(kind.collision_file) as f:
            assert sum(line.startswith("o ") for line in f) == len(kind.parts)
    rng = np.random.default_rng(0)          # every family is drawn, each a closed solid
    builders = set()
    for i in range(40):
        spec = random_kind(rng, f"k{i}")
        mesh = spec.build()
        assert mesh.visual.is_watertight and all(p.is_convex for p in mesh.parts)
        builders.add(spec.build.func)
    assert len(builders) == len(RANDOM_FAMILIES) == 5
    with pytest.raises(ValueError, match="non-negative"):
        random_catalogue(-1, 0)
    assert with_random_kinds(builtin_catalogue(), 0, 7) is builtin_catalogue()
    assert with_random_kinds(builtin_catalogue(), 30, 7).names == builtin_catalogue().names + cat.names
