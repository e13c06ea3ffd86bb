import json
from importlib.metadata import version

import h5py
import hdf5plugin  # noqa: F401
import numpy as np

from chid import pair_metadata, schema
from chid.cli import FAILURE, USAGE_ERROR, info_main
from chid.info import format_summary, summarize


def test_json_summary_matches_the_file(small_file, small_config, run_cli):
    r = run_cli(info_main, small_file, "--json")
    assert r.returncode == 0, r.stderr
    (s,) = json.loads(r.stdout)
    meta = pair_metadata(small_file)
    with h5py.File(small_file) as f:
        label, n_obj = f["label"][...], f["scene/num_objects"][...]
        kinds, names = f["objects/kind"][...], json.loads(f.attrs["kinds"])
        stats = json.loads(f.attrs["stats"])
    assert s["pairs"] == 24 == len(meta) and s["split"] == "train" and s["schema_version"] == 2
    assert s["labels"] == {"separation": int(label.sum()), "aggregation": int(24 - label.sum())}
    assert s["scenes"] == len(np.unique(meta["scene_id"]))
    assert s["num_objects"] == {str(k): int((n_obj == k).sum()) for k in np.unique(n_obj)}
    assert sum(s["difficulty"].values()) == 24
    assert s["difficulty"]["difficult"] == int((meta["difficulty"] == "difficult").sum())
    for name, v in s["kinds"].items():
        k = names.index(name)
        assert v["objects"] == int((kinds == k).sum())
        assert v["pairs"] == int((kinds == k).any(1).sum())
    assert s["bytes"] == small_file.stat().st_size and s["bytes_per_pair"] == s["bytes"] / 24
    assert s["config"] == json.loads(small_config.to_json()) and s["stats"] == stats
    assert set(s["checksums"]) == {f.name for f in schema.FIELDS}
    assert s["software"]["pybullet"] == version("pybullet") and s["software"]["numpy"] == np.__version__
    assert set(s["software"]) == {"python", *schema.SOFTWARE}


def test_text_summary_fits_a_screen(small_file):
    text = format_summary(summarize(small_file))
    lines = text.splitlines()
    assert len(lines) <= 24 and "train split" in lines[0]
    assert "separation (1) 10 (41.7%)" in text and "seed 3" in text
    assert f"pybullet {summarize(small_file)['software']['pybullet']}" in text


def test_bad_inputs_fail_in_one_line(tmp_path, monkeypatch, run_cli):
    monkeypatch.chdir(tmp_path)
    for args, message, status in ((["missing.h5"], "no such file", FAILURE),
                                  ([], "the following arguments", USAGE_ERROR)):
        r = run_cli(info_main, *args)
        assert r.returncode == status and r.stdout == ""
        assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr
