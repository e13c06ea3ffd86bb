"""prnet-train, prnet-eval and prnet-export under faults: a full disk, a second writer, Ctrl-C,
kill -9, a refused or extended --resume. Each fault is one line on stderr and no traceback;
prnet-train keeps the epochs it finished and --resume then gives the uninterrupted run;
nothing is left half-written."""
from __future__ import annotations

import contextlib
import csv
import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import chid.files
import prnet.checkpoint
import prnet.evaluate
import prnet.train
from chid.cli import FAILURE, INTERRUPTED
from chid.files import run_lock
from prnet.checkpoint import read_checkpoint
from prnet.cli import eval_main, export_main, train_main
from tests.tmpfs import tmpfs

pytestmark = pytest.mark.slow

EPOCHS = 2
# The quick preset's model (compact trunk, dense head, in memory) on the toy file: about a second
# an epoch on one core. A constant schedule, so that a run of N epochs is the first N of a
# longer one.
TINY = ["--quick", "--schedule", "constant", "--workers", "0", "--quiet"]
TIMING = {"seconds", "train_pairs_per_s", "data_wait_share"}     # of an epoch's history row


def train_argv(toy_file, out, *extra, epochs=EPOCHS) -> list[str]:
    return ["--train", str(toy_file), "--out", str(out), *TINY, "--epochs", str(epochs), *extra]


def one_line(err: str, prog: str = "prnet-train") -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: "), err
    return lines[0]


def stray_files(folder: Path) -> list[str]:
    """What a writer may not leave: temporary files and folders (``*.tmp``), locks."""
    return sorted(p.name for p in folder.rglob("*") if p.suffix in (".tmp", ".lock"))


def _history(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def assert_same_run(a: Path, b: Path) -> None:
    """The run folders ``a`` and ``b`` hold the same training: weights, optimizer state and
    history (but for timings) of last.pt, best.pt's weights, metrics.csv's values."""
    for name in ("last.pt", "best.pt"):
        x, y = read_checkpoint(a / name), read_checkpoint(b / name)
        assert x["epoch"] == y["epoch"], name
        assert all(torch.equal(x["model"][k], y["model"][k]) for k in x["model"]), name
        assert _history(x["history"]) == _history(y["history"]), name
    x, y = read_checkpoint(a / "last.pt")["optimizer"], read_checkpoint(b / "last.pt")["optimizer"]
    assert x["state"].keys() == y["state"].keys()
    assert all(torch.equal(v, y["state"][i][k]) for i, st in x["state"].items()
               for k, v in st.items())
    rows = [_history(list(csv.DictReader((f / "metrics.csv").read_text().splitlines())))
            for f in (a, b)]
    assert rows[0] == rows[1]


@pytest.fixture(scope="module")
def uninterrupted(toy_file, tmp_path_factory):
    """uninterrupted(epochs): the folder of the run of that many epochs, made once, on one
    thread as every run here (a run's float rounding depends on the thread count)."""
    runs = {}

    def run(epochs: int) -> Path:
        if epochs not in runs:
            out = tmp_path_factory.mktemp("whole") / "run"
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                assert train_main(train_argv(toy_file, out, epochs=epochs)) == 0
            finally:
                torch.set_num_threads(threads)
            runs[epochs] = out
        return runs[epochs]

    return run


@pytest.fixture(scope="module")
def whole(uninterrupted) -> Path:
    """The uninterrupted run of EPOCHS epochs."""
    return uninterrupted(EPOCHS)


@contextlib.contextmanager
def failing_write(at: int, error: BaseException | None = None):
    """Make the ``at``-th file that prnet writes (0 = the first, through chid.files.atomic_path)
    fail once its temporary copy is written, as a disk that fills up there: ENOSPC, or
    ``error``. Yields the list of the files written so far (the failing one last)."""
    real, written = chid.files.atomic_path, []

    @contextlib.contextmanager
    def atomic_path(path):
        with real(path) as tmp:
            written.append(Path(path))
            yield tmp
            if len(written) == at + 1:
                raise error if error is not None else OSError(errno.ENOSPC,
                                                              os.strerror(errno.ENOSPC))

    with pytest.MonkeyPatch.context() as patch:
        for module in (chid.files, prnet.train, prnet.evaluate):   # checkpoints: chid.files.write_bytes
            patch.setattr(module, "atomic_path", atomic_path)
        yield written


# A full disk

# Where the disk fills: (the index of the file among those a 2-epoch run writes, the epochs
# finished then). It writes config.json, then in each epoch best.pt (when validation improves:
# on the toy file in both), metrics.csv, curves.png and last.pt, the epoch's last.
WRITES = {"config.json": (0, 0), "epoch 1's best.pt": (1, 0), "epoch 1's last.pt": (4, 0),
          "epoch 2's first file": (5, 1), "epoch 2's last.pt": (8, 1)}


@pytest.mark.parametrize("where", WRITES)
def test_a_full_disk_is_one_line_keeps_the_finished_epochs_and_resume_finishes(
        where, toy_file, tmp_path, whole, capsys, one_thread):
    out = tmp_path / "run"
    at, finished = WRITES[where]
    with failing_write(at) as written:
        assert train_main(train_argv(toy_file, out)) == FAILURE
    line = one_line(capsys.readouterr().err)
    assert len(written) == at + 1, [p.name for p in written]
    assert f"cannot write {written[-1]}: no space left on device" in line
    assert stray_files(tmp_path) == []
    if not finished:                 # no epoch finished: the folder this run made is removed
        assert not out.exists() and line.endswith("no space left on device")
    else:                            # the finished epochs are kept, each file whole
        assert read_checkpoint(out / "last.pt")["epoch"] == finished
        assert line.endswith(f"(the finished epochs are kept in {out} for --resume)")
    assert train_main(train_argv(toy_file, out, "--resume")) == 0
    assert stray_files(tmp_path) == []
    assert_same_run(out, whole)


@pytest.fixture
def small_disk(tmp_path):
    """mount(kilobytes): a tmpfs of that size at tmp_path/disk, remounted larger by calling it
    again (root only; skipped otherwise)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    with tmpfs(disk) as mount:
        yield mount


def test_training_on_a_disk_that_fills_in_epoch_2_keeps_epoch_1(toy_file, whole, small_disk,
                                                                 capsys, one_thread):
    # room for epoch 1's files and half a best.pt: epoch 2's first checkpoint fills the disk
    files = {p.name: p.stat().st_size for p in whole.iterdir()}
    disk = small_disk((sum(files.values()) + files["best.pt"] // 2) // 1024)
    out = disk / "run"
    assert train_main(train_argv(toy_file, out)) == FAILURE
    line = one_line(capsys.readouterr().err)
    assert line == (f"prnet-train: error: cannot write {out / 'best.pt'}: no space left on device "
                    f"(the finished epochs are kept in {out} for --resume)")
    assert read_checkpoint(out / "last.pt")["epoch"] == 1 and stray_files(disk) == []
    small_disk(64 * 1024)
    assert train_main(train_argv(toy_file, out, "--resume")) == 0
    assert_same_run(out, whole)
    assert stray_files(disk) == []


def test_evaluating_on_a_full_disk_leaves_no_files(whole, toy_test_file, small_disk, capsys):
    disk = small_disk(64)                             # its plots need more
    out = disk / "eval"
    argv = ["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file), "--out", str(out),
            "--workers", "0"]
    assert eval_main(argv) == FAILURE
    line = one_line(capsys.readouterr().err, "prnet-eval")
    assert line.startswith(f"prnet-eval: error: cannot write {out}/")    # not its staged copy
    assert line.endswith(": no space left on device")
    assert sorted(disk.iterdir()) == []               # no eval/, no staging folder, no lock
    small_disk(4096)
    assert eval_main(argv) == 0
    assert {"metrics.json", "MODEL_CARD.md", "roc.png"} <= {p.name for p in out.iterdir()}
    assert sorted(p.name for p in disk.iterdir()) == ["eval"]


@pytest.mark.parametrize("at", [0, 3, 6])      # config.json, a plot, MODEL_CARD.md
def test_an_evaluation_that_fails_leaves_the_earlier_one_as_it_was(
        at, whole, toy_test_file, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file), "--out", str(out),
            "--workers", "0"]
    assert eval_main(argv) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    (out / "metrics.json").write_text("{}")          # so that a rewrite would show
    before["metrics.json"] = b"{}"
    with failing_write(at) as written:
        assert eval_main(argv) == FAILURE
    line = one_line(capsys.readouterr().err, "prnet-eval")
    assert line == \
        f"prnet-eval: error: cannot write {out / written[-1].name}: no space left on device"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]


def test_export_on_a_full_disk_leaves_no_file(whole, small_file, toy_test_file, tmp_path,
                                              monkeypatch, capsys):
    import prnet.shipped

    monkeypatch.setattr(prnet.shipped, "make_check_file", lambda folder: small_file)
    metrics = tmp_path / "eval" / "metrics.json"
    assert eval_main(["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file),
                      "--out", str(metrics.parent), "--workers", "0"]) == 0
    capsys.readouterr()
    out = tmp_path / "prnet.pt"
    argv = ["--checkpoint", str(whole / "best.pt"), "--metrics", str(metrics), "--out", str(out),
            "--card", str(tmp_path / "card.md")]
    for at, missing in ((0, out), (1, tmp_path / "card.md")):
        with failing_write(at):
            assert export_main(argv) == FAILURE
        line = one_line(capsys.readouterr().err, "prnet-export")
        assert line == f"prnet-export: error: cannot write {missing}: no space left on device"
        assert not missing.exists() and stray_files(tmp_path) == []
    assert export_main(argv) == 0 and out.exists() and (tmp_path / "card.md").exists()


def test_exporting_to_a_full_disk_leaves_no_file(whole, small_file, small_disk, monkeypatch,
                                                 capsys):
    import prnet.shipped

    monkeypatch.setattr(prnet.shipped, "make_check_file", lambda folder: small_file)
    disk = small_disk(1024)                           # less than the checkpoint
    (disk.parent / "metrics.json").write_text("{}")
    out = disk / "prnet.pt"
    assert export_main(["--checkpoint", str(whole / "best.pt"), "--metrics",
                        str(disk.parent / "metrics.json"), "--out", str(out)]) == FAILURE
    assert one_line(capsys.readouterr().err, "prnet-export") == \
        f"prnet-export: error: cannot write {out}: no space left on device"
    assert sorted(disk.iterdir()) == []


def test_export_refuses_metrics_that_no_evaluation_wrote(whole, tmp_path, capsys):
    out, card = tmp_path / "prnet.pt", tmp_path / "card.md"
    for content, says in (("[1, 2]", "it holds a JSON list, not an object"),
                          ('{"accuracy": 1.0, "data": "toy.h5"}',
                           "it has no 'n', which the model card reads")):
        (tmp_path / "metrics.json").write_text(content)
        assert export_main(["--checkpoint", str(whole / "best.pt"), "--metrics",
                            str(tmp_path / "metrics.json"), "--out", str(out), "--card",
                            str(card)]) == FAILURE
        assert one_line(capsys.readouterr().err, "prnet-export") == (
            f"prnet-export: error: {tmp_path / 'metrics.json'} is not a prnet-eval "
            f"metrics.json: {says}")
        assert not out.exists() and not card.exists()


# Ctrl-C

def test_ctrl_c_keeps_the_finished_epochs_or_removes_a_folder_with_none(
        toy_file, tmp_path, whole, capsys, one_thread):
    out = tmp_path / "run"
    with failing_write(2, KeyboardInterrupt()):        # in epoch 1
        assert train_main(train_argv(toy_file, out)) == INTERRUPTED
    assert one_line(capsys.readouterr().err) == \
        "prnet-train: interrupted; nothing finished, nothing kept"
    assert not out.exists() and stray_files(tmp_path) == []
    with failing_write(6, KeyboardInterrupt()):        # in epoch 2
        assert train_main(train_argv(toy_file, out)) == INTERRUPTED
    assert one_line(capsys.readouterr().err) == (
        f"prnet-train: interrupted; the finished epochs are kept in {out}, rerun with --resume")
    assert read_checkpoint(out / "last.pt")["epoch"] == 1 and stray_files(tmp_path) == []
    assert train_main(train_argv(toy_file, out, "--resume")) == 0
    assert_same_run(out, whole)


def test_ctrl_c_in_eval_and_export_is_one_line(whole, toy_test_file, small_file, tmp_path,
                                               monkeypatch, capsys):
    import prnet.shipped

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(prnet.evaluate, "predict", interrupt)
    monkeypatch.setattr(prnet.shipped, "make_check_file", lambda folder: small_file)
    out = tmp_path / "eval"
    assert eval_main(["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file),
                      "--out", str(out)]) == INTERRUPTED
    assert one_line(capsys.readouterr().err, "prnet-eval") == \
        f"prnet-eval: interrupted; {out} is as it was"
    assert sorted(tmp_path.iterdir()) == []
    (tmp_path / "metrics.json").write_text("{}")
    assert export_main(["--checkpoint", str(whole / "best.pt"), "--metrics",
                        str(tmp_path / "metrics.json"), "--out", str(tmp_path / "x.pt")]) == \
        INTERRUPTED
    assert one_line(capsys.readouterr().err, "prnet-export") == "prnet-export: interrupted"
    assert not (tmp_path / "x.pt").exists()


# One writer per run

def test_a_second_writer_is_one_line_naming_the_first(toy_file, toy_test_file, whole, tmp_path,
                                                      capsys):
    out = tmp_path / "run"
    with run_lock(out, "prnet-train"):
        assert train_main(train_argv(toy_file, out, "--resume")) == FAILURE
    assert one_line(capsys.readouterr().err) == \
        f"prnet-train: error: another prnet-train is writing {out}, pid {os.getpid()}"
    assert sorted(tmp_path.iterdir()) == []
    out = tmp_path / "eval"
    with run_lock(out, "prnet-eval"):
        assert eval_main(["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file),
                          "--out", str(out)]) == FAILURE
    assert one_line(capsys.readouterr().err, "prnet-eval") == \
        f"prnet-eval: error: another prnet-eval is writing {out}, pid {os.getpid()}"
    assert sorted(tmp_path.iterdir()) == []


def test_a_lock_left_by_a_dead_writer_never_blocks(toy_file, tmp_path, capsys):
    out = tmp_path / "run"
    (tmp_path / "run.lock").write_text("999999\n")     # a killed writer's file, unlocked
    assert train_main(train_argv(toy_file, out, epochs=1)) == 0, capsys.readouterr().err
    assert (out / "last.pt").exists() and not (tmp_path / "run.lock").exists()


def test_eval_clears_what_a_killed_evaluation_left(whole, toy_test_file, tmp_path, capsys):
    out = tmp_path / "eval"
    (tmp_path / ".eval.999999.tmp").mkdir()              # its staging folder, half written
    (tmp_path / ".eval.999999.tmp" / "metrics.json").write_text("{")
    (tmp_path / "eval.lock").write_text("999999\n")     # its lock file, unlocked
    assert eval_main(["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file),
                      "--out", str(out), "--workers", "0"]) == 0, capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]
    assert json.loads((out / "metrics.json").read_text())["n"] == 64


def test_an_out_that_is_a_file_is_refused(toy_file, toy_test_file, whole, tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("mine")
    assert train_main(train_argv(toy_file, out)) == FAILURE
    assert one_line(capsys.readouterr().err) == \
        f"prnet-train: error: --out {out} is a file; give a folder"
    assert eval_main(["--checkpoint", str(whole / "best.pt"), "--data", str(toy_test_file),
                      "--out", str(out)]) == FAILURE
    assert one_line(capsys.readouterr().err, "prnet-eval") == \
        f"prnet-eval: error: --out {out} is a file; give a folder"
    assert out.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# --resume: refusals name the setting, a run is extended

def test_a_refused_resume_names_the_setting_and_both_values_and_changes_nothing(
        toy_file, tmp_path, whole, capsys):
    out = tmp_path / "run"
    shutil.copytree(whole, out)
    kept = {p.name: p.read_bytes() for p in out.iterdir()}
    for extra, says in (
            (["--lr", "0.5"], "(lr: 0.001 (started) != 0.5 (now))"),
            (["--input-size", "96"], "(model.input_size: 128 (started) != 96 (now))"),
            (["--no-flips"], "(flips: true (started) != false (now))"),
            (["--train", str(tmp_path / "other.h5")],
             f'(train: "{toy_file}" (started) != "{tmp_path / "other.h5"}" (now))')):
        if extra[0] == "--train":
            shutil.copy(toy_file, tmp_path / "other.h5")
        assert train_main(train_argv(toy_file, out, "--resume", *extra)) == FAILURE
        line = one_line(capsys.readouterr().err)
        assert line == (f"prnet-train: error: {out / 'last.pt'} was trained with other settings "
                        f"{says}; resume with the same ones (only --epochs and --workers may "
                        f"change)"), extra
    assert train_main(train_argv(toy_file, out, "--resume", epochs=1)) == FAILURE
    assert one_line(capsys.readouterr().err) == (
        f"prnet-train: error: {out / 'last.pt'} has finished 2 epochs; --epochs 1 would end "
        f"before them (give at least 2)")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == kept
    assert train_main(train_argv(toy_file, out)) == FAILURE           # no --resume
    assert "is not empty; pass --resume" in one_line(capsys.readouterr().err)


def test_a_cosine_run_cannot_change_its_epochs(toy_file, tmp_path, capsys):
    out = tmp_path / "run"
    cosine = [a for a in train_argv(toy_file, out, epochs=1) if a not in ("--schedule", "constant")]
    assert train_main(cosine) == 0
    longer = [*cosine[:-2], "--epochs", "2", "--quiet", "--resume"]
    assert train_main(longer) == FAILURE
    assert one_line(capsys.readouterr().err) == (
        f"prnet-train: error: {out / 'last.pt'} was trained with other settings (epochs: 1 "
        f"(started) != 2 (now)); a cosine schedule decays over the epochs a run started with, "
        f"so only a run with --schedule constant can change them")


def test_resume_refuses_a_folder_that_is_no_run(toy_file, tmp_path, capsys):
    out = tmp_path / "runs"
    (out / "other-run").mkdir(parents=True)
    assert train_main(train_argv(toy_file, out, "--resume")) == FAILURE
    assert one_line(capsys.readouterr().err) == (
        f"prnet-train: error: {out} has no last.pt to resume and holds files of no prnet-train "
        f"run (other-run); choose another --out")
    assert sorted(p.name for p in out.iterdir()) == ["other-run"]


def test_a_finished_run_extended_with_more_epochs_is_the_longer_run(
        toy_file, tmp_path, uninterrupted, capsys, one_thread):
    longer = uninterrupted(3)
    out = tmp_path / "run"
    assert train_main(train_argv(toy_file, out)) == 0          # finished at EPOCHS = 2
    assert train_main(train_argv(toy_file, out, "--resume")) == 0      # nothing left to do
    assert read_checkpoint(out / "last.pt")["epoch"] == 2
    # more epochs, other loading workers and a moved folder
    moved = tmp_path / "moved"
    out.rename(moved)
    extended = [*train_argv(toy_file, moved, "--resume", epochs=3), "--workers", "1"]
    assert train_main(extended) == 0, capsys.readouterr().err
    assert_same_run(moved, longer)
    saved = json.loads((moved / "config.json").read_text())
    assert saved["config"]["epochs"] == 3 and saved["config"]["out"] == str(moved)
    assert saved["command"].endswith("--resume --workers 1")


# kill -9

def kill_9_after(cmd: list[str], env: dict, path: Path, delay: float,
                 seconds: float = 300) -> None:
    """Start ``cmd`` in a session of its own and SIGKILL its process group ``delay`` seconds after
    ``path`` appears (or once ``seconds`` passed, or at once when it ended): no handler runs, as
    when the machine loses power (tests/kill.py's kill_9_when, with a delay)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            start_new_session=True)
    deadline = time.time() + seconds
    while not path.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(delay)
    with contextlib.suppress(ProcessLookupError):       # the command had ended, its group with it
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


KILLED_EPOCHS = 3
KILLS = {
    # epoch 1's files half written: metrics.csv, not yet curves.png or last.pt
    "between epoch 1's files": ("metrics.csv", 0.0),
    # a moment of epoch 2 drawn at random (seed 43: 0.04 s in; an epoch takes about a second)
    "in epoch 2": ("last.pt", random.Random(43).uniform(0.0, 1.0)),
}


@pytest.mark.parametrize("moment", KILLS)
def test_resume_after_kill_9_is_the_uninterrupted_run(moment, toy_file, tmp_path, uninterrupted):
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "import sys; from prnet.cli import train_main; "
           "sys.exit(train_main(sys.argv[1:]))", *train_argv(toy_file, out, epochs=KILLED_EPOCHS)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}          # as the reference run: one thread
    name, delay = KILLS[moment]
    kill_9_after(cmd, env, out / name, delay)
    last = out / "last.pt"
    assert not last.exists() or read_checkpoint(last)["epoch"] < KILLED_EPOCHS, "it finished"
    # what a kill in the middle of writing last.pt leaves (the moment is too short to hit)
    (out / "last.pt.999999.tmp").write_bytes(b"PK\x03\x04 half a zip")
    assert (tmp_path / "run.lock").exists()               # left by the killed writer, unlocked
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert_same_run(out, uninterrupted(KILLED_EPOCHS))
    assert stray_files(tmp_path) == []
