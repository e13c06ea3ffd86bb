"""Property tests of chid's readers: no input makes them raise anything but their own one-line
error (a config, a manifest, a CHID file)."""
from __future__ import annotations

import json

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from chid.catalogue import ManifestError, load_manifest  # noqa: E402
from chid.config import GenerateConfig, PhysicsConfig, SceneConfig, from_dict, to_dict  # noqa: E402
from chid.schema import SchemaError, open_pairs  # noqa: E402

# JSON values of any shape: what a hand-edited or damaged file can hold
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner,
                                                                max_size=4),
    max_leaves=12)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])


def mutated(doc: dict, draw_path, value):
    """``doc`` with the entry at ``draw_path`` (keys into nested dicts) replaced by ``value``."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in draw_path[:-1]:
        node = node[key]
    node[draw_path[-1]] = value
    return doc


def config_paths(doc: dict, prefix=()):
    for key, value in doc.items():
        yield (*prefix, key)
        if isinstance(value, dict):
            yield from config_paths(value, (*prefix, key))


GENERATE = to_dict(GenerateConfig())
PATHS = list(config_paths(GENERATE))


@FUZZ
@given(path=st.sampled_from(PATHS), value=json_values)
def test_a_config_with_any_value_is_built_or_refused_with_a_value_error(path, value):
    doc = mutated(GENERATE, path, value)
    try:
        config = from_dict(GenerateConfig, doc)
    except ValueError as e:
        assert "\n" not in str(e)
    else:
        assert isinstance(config, GenerateConfig)


@FUZZ
@given(doc=json_values)
def test_any_document_as_a_config_is_built_or_refused_with_a_value_error(doc):
    for cls in (GenerateConfig, SceneConfig, PhysicsConfig):
        try:
            from_dict(cls, doc)
        except ValueError as e:
            assert "\n" not in str(e)


@FUZZ
@given(doc=json_values)
def test_any_manifest_is_read_or_refused_with_a_manifest_error(tmp_path_factory, doc):
    path = tmp_path_factory.mktemp("manifest") / "manifest.json"
    path.write_text(json.dumps(doc))
    try:
        load_manifest(path)
    except ManifestError as e:
        assert "\n" not in str(e)


@FUZZ
@given(data=st.binary(max_size=2048))
def test_any_bytes_as_a_chid_file_are_refused_with_a_schema_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("h5") / "pairs.h5"
    path.write_bytes(data)
    with pytest.raises(SchemaError) as e:
        open_pairs(path).close()
    assert "\n" not in str(e.value)


def test_a_chid_file_cut_anywhere_is_refused_with_a_schema_error(small_file, tmp_path):
    data = small_file.read_bytes()
    for cut in (8, 96, 512, len(data) // 3, len(data) // 2, len(data) - 1):
        path = tmp_path / f"cut-{cut}.h5"
        path.write_bytes(data[:cut])
        with pytest.raises(SchemaError):
            open_pairs(path).close()


def test_a_manifest_that_is_a_folder_or_nested_too_deeply_is_a_manifest_error(tmp_path):
    with pytest.raises(ManifestError, match="cannot be read"):
        load_manifest(tmp_path)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ManifestError, match="nested too deeply|not valid JSON"):
        load_manifest(deep)
