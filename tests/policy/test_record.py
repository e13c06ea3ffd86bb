import json
import os

import numpy as np
import pytest

from chid import schema
from chid.config import GenerateConfig
from chid.separation import push_label
from chid.validate import validate
from policy.record import RECORD_ATTR, RecordConfig, cli

TINY = ["--policy", "random", "heuristic", "--objects", "3", "3", "--scenes-per-n", "2",
        "--pushes", "3", "--no-progress"]


def _record(directory):
    """Run the tiny recording in ``directory`` with ``--out onpolicy.h5`` (the stored command
    line names the output, so two runs compare byte for byte only with the same name)."""
    cwd = os.getcwd()
    os.chdir(directory)
    try:
        assert cli([*TINY, "--out", "onpolicy.h5"]) == 0
    finally:
        os.chdir(cwd)
    return directory / "onpolicy.h5"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return _record(tmp_path_factory.mktemp("record"))


@pytest.mark.slow
def test_recorded_pairs_are_a_valid_chid_file_labelled_by_the_rule(recorded):
    report = validate(recorded, quick=True)
    assert report.ok, report.problems
    with schema.open_pairs(recorded) as f:
        config = GenerateConfig.from_json(f.attrs["config"])
        a = {name: f[name][...] for name in ("label", "separation/before", "separation/after",
                                              "separation/out_of_workspace", "scene/id",
                                              "scene/num_objects", "scene/difficulty",
                                              "scene/push_index")}
        record = json.loads(f.attrs[RECORD_ATTR])
        stats = json.loads(f.attrs["stats"])
    assert np.array_equal(a["label"], push_label(a["separation/before"], a["separation/after"],
                                                 a["separation/out_of_workspace"], config.label.margin))
    assert (config.split, config.scene.objects_min, config.scene.objects_max,
            config.scene.difficulty, config.pushes_per_scene) == ("test", 3, 3, "difficult", 3)
    assert record["config"]["policies"] == ["random", "heuristic"]
    assert record["command"] == "policy-record " + " ".join([*TINY, "--out", "onpolicy.h5"])
    assert stats["episodes"] == 4 and stats["pairs"] == len(a["label"]) > 0
    assert set(a["scene/num_objects"]) == {3} and set(a["scene/difficulty"]) == {1}
    assert len(np.unique(a["scene/id"])) <= 4 and a["scene/push_index"].max() <= 2


@pytest.mark.slow
def test_the_same_options_give_the_same_bytes(recorded, tmp_path):
    assert _record(tmp_path).read_bytes() == recorded.read_bytes()


def test_bad_options_are_usage_errors(tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert cli(["--policy", "random", "random", "--out", str(out)]) == 2
    assert "named twice" in capsys.readouterr().err
    assert cli(["--objects", "4", "3", "--out", str(out)]) == 2
    assert cli(["--workers", "0", "--out", str(out)]) == 2
    out.write_bytes(b"")
    assert cli(["--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown policies"):
        RecordConfig(policies=("dqn",))
