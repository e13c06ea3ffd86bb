import json
import os
import subprocess
import sys

import pytest

from chid.cli import FAILURE, USAGE_ERROR, generate_main
from chid.schema import open_pairs


@pytest.mark.slow
def test_generate_smoke(tmp_path, run_cli):
    out = tmp_path / "test.h5"
    r = run_cli(generate_main, "--split", "test", "--pairs", "6", "--objects", "7", "8",
                "--difficulty", "difficult", "--seed", "9", "--out", out, "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "6 pairs" in r.stdout and "separation (1)" in r.stdout and "KB per pair" in r.stdout
    with open_pairs(out) as f:
        assert f.attrs["split"] == "test" and f.attrs["num_pairs"] == 6
        assert set(f["scene/num_objects"][...]) <= {7, 8}
        assert set(f["scene/difficulty"][...]) == {1}
        config = json.loads(f.attrs["config"])
        assert config["seed"] == 9 and config["scene"]["objects_max"] == 8


def test_console_script_is_installed():
    from pathlib import Path
    script = Path(sys.executable).parent / "chid-generate"
    r = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--resume" in r.stdout


def test_help_shows_the_config_defaults(run_cli):
    r = run_cli(generate_main, "--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    for shown in ("31628 train, 7907 test", "3 6 train, 3 8 test", "root seed (default 0)",
                  "mixed (default mixed)", "(default 0.5)", "(default 5)", "(default 100)"):
        assert shown in text, shown


@pytest.mark.parametrize("args, message, status", [
    (["--split", "train", "--pairs", "-5"], "--pairs must be at least 1", USAGE_ERROR),
    (["--split", "train", "--pairs", "0"], "--pairs must be at least 1", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--objects", "6", "3"], "MIN <= MAX", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--objects", "0", "3"], "MIN <= MAX", USAGE_ERROR),
    (["--split", "val", "--pairs", "4"], "invalid choice: 'val'", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--workers", "0"], "--workers must be at least 1",
     USAGE_ERROR),
    (["--split", "train", "--pairs", "four"], "invalid int value", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--easy-share", "2"], "easy_share", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--shard-size", "0"], "shard_size", USAGE_ERROR),
    (["--split", "train", "--pairs", "4", "--catalogue", "missing.json"], "does not exist", FAILURE),
    (["--split", "train", "--pairs", "4", "--random-kinds", "-1"],
     "--random-kinds must be non-negative", USAGE_ERROR),
])
def test_bad_arguments_fail_in_one_line_and_write_nothing(tmp_path, monkeypatch, run_cli, args,
                                                          message, status):
    monkeypatch.chdir(tmp_path)
    r = run_cli(generate_main, *args, "--out", tmp_path / "out.h5")
    assert r.returncode == status
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert sorted(os.listdir(tmp_path)) == []


def test_unwritable_output_fails_cleanly(tmp_path, run_cli):
    r = run_cli(generate_main, "--split", "train", "--pairs", "4", "--out",
                tmp_path / "no" / "such" / "x.h5")
    assert r.returncode == FAILURE and "does not exist" in r.stderr
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user that can write anywhere")
        r = run_cli(generate_main, "--split", "train", "--pairs", "4", "--out", locked / "x.h5")
        assert r.returncode == FAILURE and "cannot write" in r.stderr
    finally:
        locked.chmod(0o700)


def test_manifest_without_objects_of_the_split_is_refused(tmp_path, run_cli):
    import trimesh
    trimesh.creation.box((0.05, 0.05, 0.05)).export(tmp_path / "b.stl")
    (tmp_path / "m.json").write_text(json.dumps({"objects": [
        {"name": "b", "file": "b.stl", "mass": 0.1, "friction": 0.5, "split": "train"}]}))
    r = run_cli(generate_main, "--split", "test", "--pairs", "4", "--catalogue", tmp_path / "m.json",
                "--out", tmp_path / "x.h5")
    assert r.returncode == FAILURE and "no objects of split 'test'" in r.stderr
    assert not (tmp_path / "x.h5").exists()


def test_generate_with_a_user_catalogue(tmp_path, run_cli):
    import trimesh
    for name, ext in (("cube", (0.05, 0.05, 0.05)), ("brick", (0.08, 0.04, 0.03))):
        trimesh.creation.box(ext).export(tmp_path / f"{name}.stl")
    (tmp_path / "m.json").write_text(json.dumps({"objects": [
        {"name": n, "file": f"{n}.stl", "mass": 0.1, "friction": 0.5, "split": "train"}
        for n in ("cube", "brick")]}))
    out = tmp_path / "mine.h5"
    r = run_cli(generate_main, "--split", "train", "--pairs", "5", "--objects", "2", "3",
                "--catalogue", tmp_path / "m.json", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    with open_pairs(out) as f:
        assert json.loads(f.attrs["kinds"]) == ["cube", "brick"]


@pytest.mark.slow
def test_generate_with_randomised_kinds(tmp_path, run_cli):
    from chid.card import generate_command
    from chid.catalogue import builtin_catalogue, random_catalogue
    from chid.config import GenerateConfig
    from chid.generate import file_catalogue
    from chid.validate import validate

    out = tmp_path / "random.h5"
    r = run_cli(generate_main, "--split", "train", "--pairs", "10", "--objects", "4", "5",
                "--random-kinds", "12", "--seed", "4", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    with open_pairs(out) as f:
        names = json.loads(f.attrs["kinds"])
        config = GenerateConfig.from_json(f.attrs["config"])
        kinds = f["objects/kind"][...]
    randomised = random_catalogue(12, 4).names
    assert names == builtin_catalogue().names + randomised      # appended after the built-in 30
    assert config.random_kinds == 12 and file_catalogue(config).names == names
    drawn = {names[k] for k in kinds[kinds >= 0]}
    assert drawn & set(randomised) and drawn <= {k.name for k in file_catalogue(config).in_split("train")}
    assert validate(out).ok
    command, exact = generate_command(config, "random.h5")
    assert "--random-kinds 12" in command and exact
