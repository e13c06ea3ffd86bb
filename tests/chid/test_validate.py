import json
import shutil

import h5py
import hdf5plugin  # noqa: F401  (the Blosc filter)
import numpy as np
import pytest

from chid import schema
from chid.cli import FAILURE, validate_main
from chid.validate import validate


@pytest.fixture
def copy(small_file, tmp_path):
    path = tmp_path / "copy.h5"
    shutil.copy(small_file, path)
    return path


def _rewrite(path, name, change):
    """Apply ``change`` to a dataset's values in place, keeping the stored checksums as they were."""
    with h5py.File(path, "r+") as f:
        a = f[name][...]
        change(a)
        f[name][...] = a


def test_the_merge_stores_checksums_of_the_stored_chunks(small_file):
    with schema.open_pairs(small_file) as f:
        stored = json.loads(f.attrs[schema.CHECKSUMS_ATTR])
        assert set(stored) == {fld.name for fld in schema.FIELDS}
        assert stored == schema.file_checksums(f)
        chunks = list(schema.stored_chunks(f["before/depth"]))
        assert [c[0] for c in chunks] == [(i, 0, 0) for i in range(24)]


@pytest.mark.slow
def test_adding_checksums_later_gives_the_merged_file_byte_for_byte(small_file, small_config,
                                                                    tmp_path, monkeypatch):
    from chid import generate as gen

    monkeypatch.setattr(gen.schema, "add_checksums", lambda path: None)  # a merge of before
    old = tmp_path / "old.h5"
    gen.generate(small_config, old, workers=1, progress=False)
    with schema.open_pairs(old) as f:
        assert schema.CHECKSUMS_ATTR not in f.attrs
    monkeypatch.undo()
    schema.add_checksums(old)
    assert old.read_bytes() == small_file.read_bytes()


def test_the_clean_file_passes_every_check(small_file, run_cli):
    report = validate(small_file)
    assert report.ok, report.problems
    assert report.pairs == 24 and report.checks > 50
    r = run_cli(validate_main, small_file)
    assert r.returncode == 0 and r.stdout.count("\n") == 1 and ": OK, 24 pairs" in r.stdout


@pytest.mark.parametrize("corrupt, message", [
    (lambda p: _rewrite(p, "label", lambda a: a.__setitem__(3, 1 - a[3])),
     "label disagrees with the label rule"),
    (lambda p: _rewrite(p, "push/direction", lambda a: a.__setitem__(5, 16)),
     "push/direction not in 0..15"),
    (lambda p: _rewrite(p, "separation/after", lambda a: a.__setitem__(2, 1.5)),
     "separation/after not in [0, 1]"),
    (lambda p: _rewrite(p, "before/depth", lambda a: a.__setitem__((4, 0, 0), 60000)),
     "before/depth has heights above"),
])
def test_each_corruption_is_found_and_the_checksum_catches_it_too(copy, corrupt, message):
    corrupt(copy)
    report = validate(copy)
    assert any(message in p for p in report.problems), report.problems
    assert any("checksum mismatch" in p for p in report.problems), report.problems


def test_a_duplicated_pair_is_found(copy):
    # Copy pair 0 (every field, chunks as stored) over pair 23, then refresh the checksums so
    # that only the duplicate itself is left to find.
    with h5py.File(copy, "r+") as f:
        for fld in schema.FIELDS:
            ds = f[fld.name]
            if fld.image:
                zeros = (0,) * (ds.ndim - 1)
                mask, chunk = ds.id.read_direct_chunk((0, *zeros))
                ds.id.write_direct_chunk((23, *zeros), chunk, mask)
            else:
                a = ds[...]
                a[23] = a[0]
                ds[...] = a
    schema.add_checksums(copy)
    report = validate(copy)
    assert any("duplicated pair" in p and "(23)" in p for p in report.problems), report.problems
    assert not any("checksum" in p for p in report.problems)


def test_a_tampered_chunk_fails_its_checksum_only(copy):
    with h5py.File(copy, "r+") as f:
        ds = f["after/color"]
        mask, chunk = ds.id.read_direct_chunk((7, 0, 0, 0))
        data = np.frombuffer(chunk, np.uint8).copy()
        data[-1] ^= 0xFF  # damage the compressed bytes' tail
        ds.id.write_direct_chunk((7, 0, 0, 0), data.tobytes(), mask)
    report = validate(copy, quick=True)
    assert report.problems == [p for p in report.problems if p.startswith("after/color: checksum")]
    assert len(report.problems) == 1


def test_every_problem_is_listed_and_the_exit_status_is_1(copy, run_cli):
    _rewrite(copy, "label", lambda a: a.__setitem__(0, 1 - a[0]))
    _rewrite(copy, "push/direction", lambda a: a.__setitem__(1, 200))
    r = run_cli(validate_main, copy)
    assert r.returncode == FAILURE == 1
    lines = r.stdout.splitlines()
    assert "problems" in lines[0]
    assert sum("label disagrees" in x for x in lines) == 1
    assert sum("push/direction not in" in x for x in lines) == 1
    assert sum("checksum mismatch" in x for x in lines) == 2


def test_a_file_without_checksums_is_one_problem(copy):
    with h5py.File(copy, "r+") as f:
        del f.attrs[schema.CHECKSUMS_ATTR]
    report = validate(copy)
    assert len(report.problems) == 1 and "no stored checksums" in report.problems[0]


@pytest.mark.parametrize("make, message", [
    (lambda d: d / "missing.h5", "no such file"),
    (lambda d: (d / "text.h5").write_text("hello") and d / "text.h5", "not a readable HDF5"),
    (lambda d: (h5py.File(d / "foreign.h5", "w").close(), d / "foreign.h5")[1], "not a CHID"),
])
def test_bad_files_fail_in_one_line(tmp_path, make, message, run_cli):
    r = run_cli(validate_main, make(tmp_path))
    assert r.returncode == FAILURE and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
