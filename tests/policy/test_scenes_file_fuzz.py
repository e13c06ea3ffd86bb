"""Property tests of the scene-file reader (policy.task.scenes_file): no document and no byte
string makes read_document or load_scenes raise anything but ScenesFileError, in one line."""
from __future__ import annotations

import json

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from policy.task.scenes_file import (FORMAT, SAMPLE, VERSION, ScenesFileError,  # noqa: E402
                                     load_scenes, read_document)

# JSON values of any shape: what a hand-edited or damaged file can hold
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**30, 10**30) | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner,
                                                                max_size=4),
    max_leaves=12)
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SAMPLE_DOC = json.loads(SAMPLE.read_text())


def entry_paths(doc, prefix=()):
    """Every key path into ``doc`` (dict keys and list indices), the leaves and the inner nodes."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        yield (*prefix, key)
        yield from entry_paths(value, (*prefix, key))


# the sample's first scene and every field of it, the document's own fields, and one new key
SMALL = {**SAMPLE_DOC, "scenes": SAMPLE_DOC["scenes"][:1]}
PATHS = [p for p in entry_paths(SMALL)] + [("scenes", 0, "objects", 0, "extra"), ("extra",)]


def mutated(doc, path, value):
    """``doc`` with the entry at ``path`` replaced by ``value`` (or added, at a new key)."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def refused_in_one_line(path, **kw) -> None:
    """load_scenes(path) either reads the file or raises a one-line ScenesFileError."""
    try:
        load_scenes(path, **kw)
    except ScenesFileError as e:
        assert "\n" not in str(e) and str(e), repr(e)


@FUZZ
@given(path=st.sampled_from(PATHS), value=json_values)
def test_a_scene_file_with_any_value_anywhere_is_read_or_refused_in_one_line(
        tmp_path_factory, path, value):
    file = tmp_path_factory.mktemp("scenes") / "scenes.json"
    file.write_text(json.dumps(mutated(SMALL, path, value)))
    refused_in_one_line(file)


@FUZZ
@given(doc=json_values)
def test_any_json_document_is_refused_in_one_line(tmp_path_factory, doc):
    file = tmp_path_factory.mktemp("scenes") / "scenes.json"
    file.write_text(json.dumps(doc))
    with pytest.raises(ScenesFileError) as e:
        read_document(file)
    assert "\n" not in str(e.value)


@FUZZ
@given(scenes=json_values, catalogue=json_values)
def test_any_scenes_and_catalogue_under_the_right_format_are_read_or_refused(
        tmp_path_factory, scenes, catalogue):
    file = tmp_path_factory.mktemp("scenes") / "scenes.json"
    file.write_text(json.dumps({"format": FORMAT, "version": VERSION, "scenes": scenes,
                                "catalogue": catalogue}))
    refused_in_one_line(file, check_overlap=False)


@FUZZ
@given(data=st.binary(max_size=512) | st.text(max_size=200).map(str.encode))
def test_any_bytes_are_refused_in_one_line(tmp_path_factory, data):
    file = tmp_path_factory.mktemp("scenes") / "scenes.json"
    file.write_bytes(data)
    with pytest.raises(ScenesFileError) as e:
        load_scenes(file)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("text", [
    "[" * 100_000 + "]" * 100_000,                    # nested past the parser's recursion
    '{"a": ' * 50_000 + "1" + "}" * 50_000,
    '{"format": "chid-benchmark-scenes", "version": 1e400, "scenes": []}',
    '{"format": "chid-benchmark-scenes", "version": 1, "scenes": [], "scenes": []}',
    '{"format": "chid-benchmark-scenes", "version": 1, "catalogue": "\\u0000", "scenes": '
    '[{"name": "a", "objects": [{"kind": "tea_cup", "scale": [1, 1, 1], "color": [0, 0, 0], '
    '"pose": [0.5, 0, 0]}]}]}',
    '{"format": "chid-benchmark-scenes", "version": 1, "catalogue": "", "scenes": '
    '[{"name": "a", "objects": [{"kind": "tea_cup", "scale": [1, 1, 1], "color": [0, 0, 0], '
    '"pose": [0.5, 0, 0]}]}]}',
    '{"format": "chid-benchmark-scenes", "version": 1, "catalogue": "missing/manifest.json", '
    '"scenes": [{"name": "a", "objects": [{"kind": "tea_cup", "scale": [1, 1, 1], '
    '"color": [0, 0, 0], "pose": [0.5, 0, 0]}]}]}',
    '{"format": "chid-benchmark-scenes", "version": 1, "scenes": [{"name": "a", "objects": '
    '[{"kind": "tea_cup", "scale": [1, 1, 1], "color": [0, 0, 0], '
    '"pose": [1e300, -1e300, 1e300]}]}]}',
], ids=["deep list", "deep object", "huge version", "repeated key", "nul in catalogue",
        "empty catalogue", "missing catalogue", "far pose"])
def test_hard_cases_are_refused_in_one_line(tmp_path, text):
    file = tmp_path / "scenes.json"
    file.write_text(text)
    with pytest.raises(ScenesFileError) as e:
        load_scenes(file)
    assert "\n" not in str(e.value) and str(file) in str(e.value)


def test_the_sample_is_read():
    assert [s.n for s in load_scenes(SAMPLE).scenes] == [3, 4, 5, 3]
