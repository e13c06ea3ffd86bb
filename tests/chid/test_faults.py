"""chid-generate under faults: a full disk, a second writer, a refused resume that names the
setting. Each one is one line on stderr, exit 1, no traceback, and no half-written file."""
from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from chid import cli
from chid.files import PartsError, first_difference, resume_parts, run_lock
from tests.tmpfs import tmpfs

pytestmark = pytest.mark.slow

CMD = ["--split", "train", "--pairs", "60", "--shard-size", "20", "--workers", "1", "--quiet"]


def generate(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from chid.cli import generate_main; "
                           "sys.exit(generate_main(sys.argv[1:]))", *CMD, "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=300)


def one_error_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == cli.FAILURE, done.stderr
    assert "Traceback" not in done.stderr and "Error:" not in done.stderr.split(": error: ")[0]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chid-generate: error: "), done.stderr
    return lines[0]


@pytest.fixture
def small_disk(tmp_path):
    """A 300 KB tmpfs at tmp_path/disk (root only), made larger by calling the fixture's value."""
    disk = tmp_path / "disk"
    disk.mkdir()
    with tmpfs(disk) as mount:
        mount(300)
        yield disk, lambda: mount(20 * 1024)


def test_a_full_disk_is_one_line_keeps_the_shards_and_resume_finishes(small_disk, tmp_path):
    disk, grow = small_disk
    out = disk / "pairs.h5"
    line = one_error_line(generate(out))
    assert "no space left on device" in line and str(disk / "pairs.h5.parts") in line
    parts = disk / "pairs.h5.parts"
    assert sorted(p.name for p in parts.iterdir() if p.suffix == ".tmp") == []
    kept = sorted(p.name for p in parts.glob("shard-*.h5"))
    assert kept, "the shards finished before the disk filled are kept"
    assert not out.exists() and not list(disk.glob("*.tmp")) and not list(disk.glob("*.lock"))
    grow()
    assert generate(out, "--resume").returncode == 0
    whole = tmp_path / "whole.h5"
    assert generate(whole).returncode == 0
    assert out.read_bytes() == whole.read_bytes()


def test_a_full_disk_injected_anywhere_is_one_line(tmp_path, monkeypatch, capsys):
    """Where no small filesystem can be made: ENOSPC from the n-th write of a file."""
    import chid.generate as generate_module

    real = generate_module.write_bytes
    for fail_at in (0, 2):
        calls = []

        def full(path, data, fail_at=fail_at, calls=calls):
            calls.append(path)
            if len(calls) > fail_at:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(path, data)

        monkeypatch.setattr(generate_module, "write_bytes", full)
        out = tmp_path / f"pairs-{fail_at}.h5"
        assert cli.generate_main([*CMD, "--out", str(out)]) == cli.FAILURE
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "no space left on device" in err[0], err
        assert not out.exists() and not list(tmp_path.glob("*.tmp"))
        parts = tmp_path / f"pairs-{fail_at}.h5.parts"
        assert len(list(parts.glob("shard-*.h5"))) == fail_at if fail_at else not parts.exists()


def test_a_second_writer_is_one_line_naming_the_first(tmp_path):
    out = tmp_path / "pairs.h5"
    with run_lock(out, "chid-generate"):
        line = one_error_line(generate(out, "--resume"))
    assert line == f"chid-generate: error: another chid-generate is writing {out}, pid {os.getpid()}"
    assert not out.exists() and not (tmp_path / "pairs.h5.parts").exists()


def test_a_lock_left_by_a_dead_writer_never_blocks(tmp_path):
    out = tmp_path / "pairs.h5"
    (tmp_path / "pairs.h5.lock").write_text("999999\n")    # a killed writer's file, unlocked
    assert generate(out).returncode == 0 and out.exists()
    assert not (tmp_path / "pairs.h5.lock").exists()


def test_a_refused_resume_names_the_setting_and_both_values(tmp_path):
    out = tmp_path / "pairs.h5"
    parts = tmp_path / "pairs.h5.parts"
    assert generate(out).returncode == 0
    line = one_error_line(generate(out, "--resume", "--seed", "5"))
    assert "(seed: 0 (started) != 5 (now))" in line
    out.unlink()
    parts.mkdir()
    started = {**json.loads(generate_config_json()), "pushes_per_scene": 3}
    (parts / "plan.json").write_text(json.dumps(started))
    line = one_error_line(generate(out, "--resume"))
    assert "pushes_per_scene: 3 (started) != 5 (now)" in line


def generate_config_json() -> str:
    from chid.config import GenerateConfig

    return GenerateConfig.for_split("train", pairs=60, shard_size=20).to_json()


def test_first_difference_names_the_first_differing_setting():
    assert first_difference({"a": 1, "b": {"c": [1, 2]}}, {"a": 1, "b": {"c": [1, 3]}}) == \
        "b.c: [1, 2] (started) != [1, 3] (now)"
    assert first_difference({"a": 1}, {"a": 1, "z": None}) == "z: absent (started) != null (now)"
    assert first_difference({"a": 1}, {"a": 1}) is None


def test_resume_parts_refusal_names_the_setting(tmp_path):
    out = tmp_path / "run"
    resume_parts(out, {"config": {"seed": 1, "n": 4}}, resume=False)
    with pytest.raises(PartsError, match=r"config.seed: 1 \(started\) != 2 \(now\)"):
        resume_parts(out, {"config": {"seed": 2, "n": 4}}, resume=True)
