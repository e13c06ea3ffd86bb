import json
import os

import numpy as np
import pytest

from chid import schema
from chid.config import GenerateConfig
from chid.separation import push_label
from chid.validate import validate
from policy.cli.record import record_main as cli
from policy.evaluation.record import RECORD_ATTR, RecordConfig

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
    assert cli(["--out", str(tmp_path / "missing" / "x.h5")]) == 1
    assert "the folder of --out" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.h5"]
    with pytest.raises(ValueError, match="unknown policies"):
        RecordConfig(policies=("dqn",))


@pytest.mark.slow
def test_an_interrupted_recording_resumes_to_the_same_pairs(recorded, tmp_path, capsys,
                                                            monkeypatch):
    import h5py

    import policy.evaluation.record as record

    calls, run = [], record._run

    def interrupted_at_the_third(runner, config, i, n, k):
        calls.append((i, n, k))
        if len(calls) == 3:
            raise KeyboardInterrupt             # Ctrl-C in the third episode
        return run(runner, config, i, n, k)
    monkeypatch.setattr(record, "_run", interrupted_at_the_third)
    out = tmp_path / "onpolicy.h5"
    assert cli([*TINY, "--out", str(out)]) == 130
    assert "rerun with --resume" in capsys.readouterr().err
    parts = tmp_path / "onpolicy.h5.parts"
    assert not out.exists()
    assert sorted(p.name for p in parts.iterdir()) == ["episode-00000.npz", "episode-00001.npz",
                                                       "plan.json"]
    other = [*TINY[:-2], "2", "--no-progress"]            # --pushes 2
    for argv, message in (([*TINY], "pass --resume"), ([*other, "--resume"], "other settings")):
        assert cli([*argv, "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not out.exists()
    calls.clear()
    assert cli([*TINY, "--resume", "--out", str(out)]) == 0
    assert calls == [(1, 3, 0), (1, 3, 1)]               # the heuristic's episodes alone
    assert not parts.exists()
    with h5py.File(out, "r") as a, h5py.File(recorded, "r") as b:
        names = []

        def dataset(name, obj):             # visititems stops at a callback's first non-None
            if isinstance(obj, h5py.Dataset):
                names.append(name)
        a.visititems(dataset)
        assert names and all(np.array_equal(a[name][...], b[name][...]) for name in names)
        assert a.attrs["stats"] == b.attrs["stats"]
