import h5py
import numpy as np
import pytest

from chid import schema
from chid.config import GenerateConfig
from chid.generate import write_pairs
from chid.schema import FIELDS, SchemaError, open_pairs, validate_arrays


def _arrays(n, size=224, m=6, seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for f in FIELDS:
        shape = (n, *f.concrete_shape(size, m))
        if np.issubdtype(np.dtype(f.dtype), np.integer):
            info = np.iinfo(np.dtype(f.dtype))
            out[f.name] = rng.integers(0, min(info.max, 1000), size=shape).astype(f.dtype)
        else:
            out[f.name] = rng.normal(size=shape).astype(f.dtype)
    return out


def test_round_trip(tmp_path):
    config = GenerateConfig.for_split("train", pairs=5)
    arrays = _arrays(5)
    path = tmp_path / "rt.h5"
    write_pairs(path, arrays, config, ["a", "b"], {})
    with open_pairs(path) as f:
        for name, a in arrays.items():
            assert np.array_equal(f[name][...], a), name
        assert f["before/depth"].chunks == (1, 224, 224)
        assert str(schema.BLOSC_FILTER_ID) in f["before/color"]._filters
        assert f["before/depth"].attrs["scale_m"] == schema.DEPTH_SCALE_M
        assert f.attrs["split"] == "train" and f.attrs["schema_version"] == schema.SCHEMA_VERSION
        assert GenerateConfig.from_json(f.attrs["config"]) == config


def test_validation_lists_every_problem():
    arrays = _arrays(3)
    arrays["label"] = arrays["label"].astype(np.int32)
    arrays["before/depth"] = arrays["before/depth"][:, :100]
    del arrays["scene/seed"]
    arrays["extra"] = np.zeros(3)
    with pytest.raises(SchemaError) as e:
        validate_arrays(arrays, 224, 6)
    msg = str(e.value)
    for part in ("label: dtype int32", "before/depth: shape (3, 100, 224)", "missing fields: scene/seed",
                 "unknown fields: extra"):
        assert part in msg


def test_depth_units_are_lossless_to_a_tenth_of_a_millimetre():
    depth = np.array([0.0, 0.01234, 0.2, 0.39999])
    units = schema.depth_to_units(depth)
    assert units.dtype == np.uint16
    assert np.abs(units * schema.DEPTH_SCALE_M - depth).max() <= schema.DEPTH_SCALE_M / 2


def test_foreign_truncated_and_other_versions_are_refused(tmp_path, small_file):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(SchemaError, match="not a CHID push-pair file"):
        open_pairs(foreign)

    data = small_file.read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(SchemaError, match="truncated"):
        open_pairs(truncated)

    other = tmp_path / "v99.h5"
    other.write_bytes(data)
    with h5py.File(other, "r+") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(SchemaError, match="schema version 99"):
        open_pairs(other)

    broken = tmp_path / "broken.h5"
    broken.write_bytes(data)
    with h5py.File(broken, "r+") as f:
        del f["after/seg"]
    with pytest.raises(SchemaError, match="missing dataset after/seg"):
        open_pairs(broken)

    with pytest.raises(SchemaError, match="no such file"):
        open_pairs(tmp_path / "absent.h5")

    text = tmp_path / "text.h5"
    text.write_text("hello")
    with pytest.raises(SchemaError, match="not a readable HDF5"):
        open_pairs(text)


def test_schema_markdown_lists_every_field():
    md = schema.schema_markdown()
    assert all(f"`{f.name}`" in md for f in FIELDS)


def test_software_of_shards_made_with_different_versions_is_kept_whole():
    one = {"python": "3.11.7", "pybullet": "3.2.6"}
    assert schema.merge_software([one, dict(one)]) == one
    merged = schema.merge_software([one, {"python": "3.11.7", "pybullet": "3.2.7", "numpy": "2.1"}])
    assert merged == {"python": "3.11.7", "pybullet": "3.2.6, 3.2.7", "numpy": "2.1"}
    assert schema.software_versions()["python"].count(".") == 2
