"""The policy commands under faults: a full disk, a second writer, a resume that is refused or
extends the run, kill -9. A failure is one line on stderr and exit 1, never a traceback; it
leaves no half-written file, and what was finished stays for ``--resume``, which then gives the
uninterrupted result.

A full disk is made two ways (the ``disk`` fixture): a tmpfs that the test fills up at a chosen
moment (root only; skipped otherwise), and, on any machine, every atomic write of the toolkit
(``chid.files.atomic_path``) sent to ``/dev/full``, whose writes fail with ENOSPC."""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import chid.files
from chid.files import run_lock
from policy.cli.evaluate import eval_main
from policy.cli.export import export_main
from policy.cli.fit_stop import fit_stop_main
from policy.cli.record import record_main
from policy.cli.results import results_main
from policy.cli.train import train_main
from policy.nets.checkpoint import KINDS, read_checkpoint, save_state
from tests.kill import kill_9_when
from tests.tmpfs import tmpfs

pytestmark = pytest.mark.slow

FILLER = ".filler"          # what fills the tmpfs


class Disk:
    """The folder ``root``, whose filesystem is full between :meth:`fill` and :meth:`free`."""

    def __init__(self, root: Path, mode: str, monkeypatch):
        self.root, self.mode, self.monkeypatch = root, mode, monkeypatch
        self.temporary_path = chid.files.temporary_path

    def fill(self) -> None:
        if self.mode == "tmpfs":                 # a filler file up to the last page
            fd = os.open(self.root / FILLER, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
            try:
                for block in (b"\0" * (1 << 20), b"\0" * 4096):
                    try:
                        while True:
                            os.write(fd, block)
                    except OSError as e:
                        assert e.errno == errno.ENOSPC
            finally:
                os.close(fd)
            return

        def to_dev_full(path):                   # the temporary file is /dev/full
            tmp = self.temporary_path(path)
            os.symlink("/dev/full", tmp)
            return tmp
        self.monkeypatch.setattr(chid.files, "temporary_path", to_dev_full)

    def free(self) -> None:
        (self.root / FILLER).unlink(missing_ok=True)
        self.monkeypatch.setattr(chid.files, "temporary_path", self.temporary_path)

    def left(self) -> list[str]:
        """What lies in the disk's folder, the filler aside."""
        return sorted(p.name for p in self.root.iterdir() if p.name != FILLER)


@pytest.fixture(params=["tmpfs", "injected"])
def disk(request, tmp_path, monkeypatch):
    root = tmp_path / "disk"
    root.mkdir()
    if request.param != "tmpfs":
        yield Disk(root, request.param, monkeypatch)
        return
    with tmpfs(root) as mount:
        mount(64 * 1024)
        yield Disk(root, request.param, monkeypatch)


def after_calls(monkeypatch, owner, name: str, n: int, then) -> None:
    """Call ``then()`` once ``owner.name`` has returned ``n`` times."""
    real, calls = getattr(owner, name), []

    def counted(*args, **kw):
        out = real(*args, **kw)
        calls.append(1)
        if len(calls) == n:
            then()
        return out
    monkeypatch.setattr(owner, name, counted)


def one_line(capsys, prog: str) -> str:
    """The one line a failing command printed on stderr (and no traceback)."""
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if "%|" not in line]   # progress bars
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    return lines[0]


def full(path: Path, kept: Path | None = None, what: str = "episodes") -> str:
    """The tail of the line of a command that met a full disk writing ``path``."""
    line = f"cannot write {path}: no space left on device"
    return line + (f" (the finished {what} are kept in {kept} for --resume)" if kept else "")


@pytest.fixture
def one_thread():
    """policy-train --threads 1 sets torch's threads for the process: put them back."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def without_wall(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


def datasets(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        found = {}
        f.visititems(lambda name, obj: found.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return found


def assert_same_datasets(a: Path, b: Path) -> None:
    x, y = datasets(a), datasets(b)
    assert sorted(x) == sorted(y)
    for name in x:
        np.testing.assert_array_equal(x[name], y[name], err_msg=name)


# --- policy-train ----------------------------------------------------------------------------

TRAIN = ["--preset", "cpu", "--reward", "ground_truth", "--push-steps", "10", "--grasp-steps",
         "2", "--no-progress", "--threads", "1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The uninterrupted run of TRAIN's command line: its last.pt."""
    out = tmp_path_factory.mktemp("train") / "run"
    threads = torch.get_num_threads()
    try:
        assert train_main([*TRAIN, "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)
    return read_checkpoint(out / "last.pt")


def assert_same_nets(a: dict, b: dict) -> None:
    for k in KINDS:
        assert a["nets"][k].keys() == b["nets"][k].keys()
        for name, x in a["nets"][k].items():
            assert torch.equal(x, b["nets"][k][name]), (k, name)


def test_policy_train_on_a_full_disk_keeps_its_last_checkpoint_and_resumes(
        disk, trained, monkeypatch, capsys, one_thread):
    from policy.learning.trainer import Trainer

    out = disk.root / "run"
    after_calls(monkeypatch, Trainer, "checkpoint", 1, disk.fill)     # full after the first
    assert train_main([*TRAIN, "--out", str(out)]) == 1
    line = one_line(capsys, "policy-train")
    assert line == "policy-train: error: " + full(out / "last.pt", out, "steps up to its last.pt")
    assert disk.left() == ["run"]                  # no lock, nothing half-written
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert read_checkpoint(out / "last.pt")["run"]["step"] < 12
    disk.free()
    assert train_main([*TRAIN, "--out", str(out), "--resume"]) == 0
    resumed = read_checkpoint(out / "last.pt")
    assert resumed["run"]["step"] == trained["run"]["step"] == 12
    assert_same_nets(resumed, trained)


def test_a_second_policy_train_on_a_run_is_one_line(tmp_path, capsys):
    out = tmp_path / "run"
    for resume in (False, True):
        with run_lock(out, "policy-train"):
            assert train_main([*TRAIN, "--out", str(out), *(["--resume"] * resume)]) == 1
        line = one_line(capsys, "policy-train")
        assert line == (f"policy-train: error: another policy-train is writing {out}, "
                        f"pid {os.getpid()}")
        if not resume:
            assert sorted(p.name for p in tmp_path.iterdir()) == []
            out.mkdir()                            # a run to resume: untouched
            (out / "last.pt").write_bytes(b"kept")
    assert (out / "last.pt").read_bytes() == b"kept"


SHORT = ["--preset", "cpu", "--reward", "final", "--push-steps", "4", "--grasp-steps", "2",
         "--no-progress", "--threads", "1"]


def test_policy_train_resume_names_what_differs_and_extends_the_last_phase(
        tmp_path, capsys, one_thread):
    out = tmp_path / "run"
    assert train_main([*SHORT, "--out", str(out)]) == 0
    capsys.readouterr()
    started = (out / "last.pt").read_bytes()
    run = f"policy-train: error: --resume: the run in {out} "
    for extra, message in (
            (["--seed", "5"], "was started with other settings (seed: 0 (started) != 5 (now)); "
                              "repeat its command line with --resume (only --push-steps and "
                              "--grasp-steps may change)"),
            (["--gamma", "0.9"], "was started with other settings (preset.dqn.gamma: 0.5 "
                                 "(started) != 0.9 (now))"),
            (["--push-steps", "6"], "cannot take --push-steps 6: its push phase is over (4 steps) "
                                    "and cannot grow"),
            (["--grasp-steps", "1"], "cannot take --grasp-steps 1: its grasp phase has made 2 "
                                     "steps")):
        assert train_main([*SHORT, *extra, "--resume", "--out", str(out)]) == 1
        line = one_line(capsys, "policy-train")
        assert line.startswith(run + message), line
    assert (out / "last.pt").read_bytes() == started

    # a finished run takes a larger budget for its last phase, and goes on from where it ended
    assert train_main([*SHORT, "--grasp-steps", "4", "--resume", "--out", str(out)]) == 0
    assert capsys.readouterr().err.startswith("2 steps in ")
    state = read_checkpoint(out / "last.pt")
    assert state["run"]["step"] == 8 and state["config"]["preset"]["dqn"]["grasp_steps"] == 4
    record = json.loads((out / "config.json").read_text())
    assert record["command"].startswith("policy-train --preset cpu")
    assert record["config"] == json.loads(json.dumps(state["config"]))
    assert [e["step"] for e in record["extended"]] == [6]
    assert "--grasp-steps 4 --resume" in record["extended"][0]["command"]
    assert train_main([*SHORT, "--grasp-steps", "4", "--resume", "--out", str(out)]) == 0
    assert capsys.readouterr().err.startswith("0 steps in ")      # finished again
    assert train_main([*SHORT, "--resume", "--out", str(out)]) == 1
    assert "cannot take --grasp-steps 2: its grasp phase has made 4 steps" in \
        one_line(capsys, "policy-train")


def budgets(push: int, grasp: int):
    """A tiny run whose schedules do not depend on its budgets: epsilon constant, no easy
    scenes (so a run extended at an episode's end equals one with the budget from the start)."""
    from policy.config import PRESETS, TrainConfig

    p = PRESETS["cpu"]
    dqn = dataclasses.replace(p.dqn, push_steps=push, grasp_steps=grasp, epsilon_start=0.3,
                              epsilon_end=0.3)
    return TrainConfig(preset=dataclasses.replace(p, dqn=dqn), reward="ground_truth",
                       objects=(3, 3), easy_share=0.0, train_scenes=2, eval_scenes=1,
                       eval_objects=3, checkpoint_every=1000, eval_every=1000)


def test_an_extended_run_equals_the_run_with_the_larger_budget_from_the_start(tmp_path,
                                                                              one_thread):
    from policy.learning.trainer import train
    from tests.policy.test_train import assert_same_run

    push, grasp = 8, 10
    whole = train(budgets(push, grasp), tmp_path / "whole", progress=False)
    ends = [(r["phase"], r["step"]) for r in whole.state.rows if r["row"] == "episode"]
    # budgets that end at an episode's end: no episode is cut short by them
    push_cut = next(s for phase, s in ends if phase == "push" and 0 < s < push)
    grasp_cut = next(s - push for phase, s in ends if phase == "grasp" and 0 < s - push < grasp)
    out = tmp_path / "grown"
    first = train(budgets(push_cut, 0), out, progress=False)           # push-only, finished
    assert (first.state.phase, first.state.phase_step) == (0, push_cut)
    train(budgets(push, grasp_cut), out, resume=True, progress=False)   # more pushes, grasps
    grown = train(budgets(push, grasp), out, resume=True, progress=False)   # more grasps
    assert grown.state.step == push + grasp
    assert_same_run(whole, grown)
    with pytest.raises(ValueError, match="cannot take --push-steps 9: its push phase is over"):
        train(budgets(push + 1, grasp), out, resume=True, progress=False)


# --- policy-eval -----------------------------------------------------------------------------

EVAL = ["--policy", "random", "--objects", "3", "4", "--scenes-per-n", "2", "--max-pushes", "2",
        "--grasps-per-object", "1", "--no-progress"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """The uninterrupted run of EVAL's command line: its folder."""
    out = tmp_path_factory.mktemp("eval") / "whole"
    assert eval_main([*EVAL, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("at", [2, 4], ids=["in an episode", "in the results"])
def test_policy_eval_on_a_full_disk_keeps_its_episodes_and_resumes(disk, at, evaluated,
                                                                    monkeypatch, capsys):
    import policy.evaluation.runner as runner

    out, parts = disk.root / "eval", disk.root / "eval.parts"
    after_calls(monkeypatch, runner, "keep_episode", at, disk.fill)
    assert eval_main([*EVAL, "--out", str(out)]) == 1
    failed = parts / "episode-00002.json" if at == 2 else out / "config.json"
    assert one_line(capsys, "policy-eval") == "policy-eval: error: " + full(failed, parts)
    assert disk.left() == ["eval.parts"]
    assert sorted(p.name for p in parts.iterdir()) == \
        [f"episode-{i:05d}.json" for i in range(at)] + ["plan.json"]
    disk.free()
    assert eval_main([*EVAL, "--out", str(out), "--resume"]) == 0
    assert disk.left() == ["eval"]
    assert without_wall(out / "episodes.csv") == without_wall(evaluated / "episodes.csv")
    assert (out / "results.csv").read_text() == (evaluated / "results.csv").read_text()


def test_a_lock_left_by_a_dead_policy_eval_never_blocks(tmp_path, capsys):
    out = tmp_path / "eval"
    (tmp_path / "eval.lock").write_text("999999\n")       # a killed writer's, unlocked
    assert eval_main([*EVAL, "--objects", "3", "3", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]


# --- policy-record ---------------------------------------------------------------------------

RECORD = ["--policy", "random", "heuristic", "--objects", "3", "3", "--scenes-per-n", "2",
          "--pushes", "3", "--no-progress"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("record") / "whole.h5"
    assert record_main([*RECORD, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("at", [2, 4], ids=["in an episode", "in the file"])
def test_policy_record_on_a_full_disk_keeps_its_episodes_and_resumes(disk, at, recorded,
                                                                      monkeypatch, capsys):
    import policy.evaluation.record as record

    out, parts = disk.root / "pairs.h5", disk.root / "pairs.h5.parts"
    after_calls(monkeypatch, record, "keep_episode", at, disk.fill)
    assert record_main([*RECORD, "--out", str(out)]) == 1
    failed = parts / "episode-00002.npz" if at == 2 else out
    assert one_line(capsys, "policy-record") == "policy-record: error: " + full(failed, parts)
    assert disk.left() == ["pairs.h5.parts"]
    assert sorted(p.name for p in parts.iterdir()) == \
        [f"episode-{i:05d}.npz" for i in range(at)] + ["plan.json"]
    disk.free()
    assert record_main([*RECORD, "--out", str(out), "--resume"]) == 0
    assert disk.left() == ["pairs.h5"]
    assert_same_datasets(out, recorded)


def test_policy_record_killed_with_sigkill_resumes_to_the_uninterrupted_pairs(tmp_path):
    argv = [*RECORD, "--scenes-per-n", "3"]              # 6 episodes
    whole, killed = tmp_path / "whole.h5", tmp_path / "killed.h5"
    assert record_main([*argv, "--out", str(whole)]) == 0
    cmd = [sys.executable, "-m", "policy.cli.record", *argv, "--out", str(killed)]
    target = tmp_path / "killed.h5.parts" / "episode-00001.npz"
    kill_9_when(cmd, target, 120)
    assert not killed.exists(), "the recording finished before it could be killed"
    assert target.exists()
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "finished episodes kept" in done.stderr
    assert_same_datasets(killed, whole)
    assert not (tmp_path / "killed.h5.parts").exists()


# --- policy-fit-stop -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_net(tmp_path_factory):
    """An untrained DQN checkpoint of the cpu preset on scenes of 1-2 objects."""
    from tests.policy.test_stop import tiny_checkpoint

    path = tmp_path_factory.mktemp("net") / "net.pt"
    tiny_checkpoint(path)
    return path


def fit_argv(net: Path, scenes: int = 4) -> list[str]:
    return ["--checkpoint", str(net), "--stop", "q", "--scenes", str(scenes)]


@pytest.fixture(scope="module")
def fitted(tiny_net, tmp_path_factory):
    """The uninterrupted fit of fit_argv: its stop_fit entry, the command line aside."""
    out = tmp_path_factory.mktemp("fit") / "whole.pt"
    assert fit_stop_main([*fit_argv(tiny_net), "--out", str(out)]) == 0
    return {**read_checkpoint(out)["stop_fit"], "command": ""}


@pytest.mark.parametrize("at", [2, 4], ids=["in an episode", "in the checkpoint"])
def test_policy_fit_stop_on_a_full_disk_keeps_its_episodes_and_resumes(
        disk, at, tiny_net, fitted, monkeypatch, capsys):
    import policy.learning.stop_episodes as stop_episodes

    out, parts = disk.root / "stop.pt", disk.root / "stop.pt.parts"
    after_calls(monkeypatch, stop_episodes, "keep_stop_episode", at, disk.fill)
    assert fit_stop_main([*fit_argv(tiny_net), "--out", str(out)]) == 1
    failed = parts / "episode-00002.fit.npz" if at == 2 else out
    assert one_line(capsys, "policy-fit-stop") == \
        "policy-fit-stop: error: " + full(failed, parts, "episodes and nets")
    assert disk.left() == ["stop.pt.parts"]
    assert sorted(p.name for p in parts.iterdir()) == \
        [f"episode-{i:05d}.fit.npz" for i in range(at)] + ["plan.json"]
    disk.free()
    assert fit_stop_main([*fit_argv(tiny_net), "--out", str(out), "--resume"]) == 0
    assert disk.left() == ["stop.png", "stop.pt"]
    assert {**read_checkpoint(out)["stop_fit"], "command": ""} == fitted


def test_policy_fit_stop_killed_with_sigkill_resumes_to_the_uninterrupted_fit(tiny_net,
                                                                             tmp_path):
    argv = fit_argv(tiny_net, scenes=8)
    whole, killed = tmp_path / "whole.pt", tmp_path / "killed.pt"
    assert fit_stop_main([*argv, "--out", str(whole)]) == 0
    cmd = [sys.executable, "-m", "policy.cli.fit_stop", *argv, "--out", str(killed)]
    target = tmp_path / "killed.pt.parts" / "episode-00001.fit.npz"
    kill_9_when(cmd, target, 120)
    assert not killed.exists(), "the fit finished before it could be killed"
    assert target.exists()
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    a, b = read_checkpoint(whole), read_checkpoint(killed)
    assert {**a["stop_fit"], "command": ""} == {**b["stop_fit"], "command": ""}
    assert a["config"] == b["config"]
    assert_same_nets(a, b)
    assert not (tmp_path / "killed.pt.parts").exists()


# --- every command that writes a run folder or OUT.parts: one writer ------------------------

@pytest.mark.parametrize("prog", ["policy-eval", "policy-record", "policy-fit-stop"])
def test_a_second_writer_is_one_line_naming_the_first(prog, tiny_net, tmp_path, capsys):
    out = tmp_path / {"policy-eval": "eval", "policy-record": "pairs.h5",
                      "policy-fit-stop": "stop.pt"}[prog]
    main, argv = {"policy-eval": (eval_main, EVAL), "policy-record": (record_main, RECORD),
                  "policy-fit-stop": (fit_stop_main, fit_argv(tiny_net))}[prog]
    for resume in ([], ["--resume"]):
        with run_lock(out, prog):
            assert main([*argv, "--out", str(out), *resume]) == 1
        assert one_line(capsys, prog) == \
            f"{prog}: error: another {prog} is writing {out}, pid {os.getpid()}"
        assert sorted(p.name for p in tmp_path.iterdir()) == []


# --- the exports and the results: one file or folder, whole or not at all --------------------

def test_policy_export_on_a_full_disk_is_one_line_and_keeps_the_file_before(disk, tiny_net,
                                                                            capsys):
    out = disk.root / "dqn.pt"
    disk.fill()
    assert export_main(["--checkpoint", str(tiny_net), "--out", str(out)]) == 1
    assert one_line(capsys, "policy-export") == "policy-export: error: " + full(out)
    assert disk.left() == []
    disk.free()
    assert export_main(["--checkpoint", str(tiny_net), "--out", str(out)]) == 0
    capsys.readouterr()
    before = out.read_bytes()
    disk.fill()
    assert export_main(["--checkpoint", str(tiny_net), "--out", str(out)]) == 1
    assert one_line(capsys, "policy-export") == "policy-export: error: " + full(out)
    assert disk.left() == ["dqn.pt"] and out.read_bytes() == before


def test_policy_results_on_a_full_disk_is_one_line_and_leaves_nothing(disk, evaluated, capsys):
    out = disk.root / "results"
    disk.fill()
    assert results_main([str(evaluated), "--out", str(out)]) == 1
    assert one_line(capsys, "policy-results") == \
        "policy-results: error: " + full(out / "sources.json")
    assert disk.left() == []
    disk.free()
    assert results_main([str(evaluated), "--out", str(out)]) == 0
    assert (out / "tables.md").is_file()


def test_a_checkpoint_that_meets_a_full_disk_is_an_os_error_naming_it(disk):
    path = disk.root / "net.pt"
    disk.fill()
    with pytest.raises(OSError) as e:
        save_state(path, {"weights": torch.zeros(1 << 18)})      # 1 MB
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    assert disk.left() == []
