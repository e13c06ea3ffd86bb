"""Every experiments/ script, a one-off study kept with its log entry (docs/experiments/), still
runs to the end on a tiny input and prints what its docstring promises.

As the bench/ scripts (tests/bench/test_bench.py), each runs as a script and its numbers are not
asserted, only that it finishes and reports its measurement.
"""
import re

import pytest

from tests.scripts import ROOT, run_script, scripts

SCRIPTS = scripts("experiments")

# Tiny inputs per script and a phrase its report must contain. ``{file}`` is a 24-pair CHID file,
# ``{tmp}`` a fresh directory for what a script writes.
CASES = {
    "corridor_guard.py": (["--objects", 3, 3, "--scenes-per-n", 1, "--grasps", 0, "--guards",
                           "corridor:0.01", "chain:0.02", "pusher"], "| chain:0.02 |"),
    "gap_stop.py": (["--per-n", 1, 1, 0, 0, "--objects", 3, 3, "--random-kinds", 2, "--save",
                     "{tmp}/gaps.npz"], "chosen on the choose sets"),
    "object_window.py": (["--file", "{file}", "--pairs", 12], "of the pairs whole"),
    "q_bias.py": (["--scenes", 1], "bias q(s, a) - g"),
    "replay_fit.py": (["--checkpoint", "{tmp}/last.pt", "--held-out", 12, "--steps", 4,
                       "--settings", "adam-s4"], "roc-auc"),
    "separation_transfer.py": (["--scenes", 6, "--fit-scenes", 2, "--transfer-scenes", 2,
                                "--epochs", 1, "--threads", 1], "b states right"),
    "stop_rules.py": (["--scenes-per-n", 1, "--fit-scenes", 3, "--save", "{tmp}/stats.npz"],
                      "p over the last 3 states"),
}


def replay_checkpoint(path):
    """A DQN checkpoint whose push replay holds 40 random transitions, half of them paid +0.5."""
    import numpy as np
    import torch

    from policy.config import PRESETS, TrainConfig
    from policy.learning.replay import PrioritizedReplay
    from policy.nets.checkpoint import save_checkpoint
    from policy.nets.qnet import QNet

    p = PRESETS["cpu"]
    replay = PrioritizedReplay(p.replay)
    rng = np.random.default_rng(0)
    s = p.replay.size
    for i in range(40):
        color = rng.integers(0, 255, (s, s, 3), dtype=np.uint8)
        depth = rng.uniform(0, 0.1, (s, s)).astype(np.float32)
        replay.add(color, depth, (i % 16, 30, 30), 0.5 if i % 2 else -0.5, False, color, depth)
    torch.manual_seed(0)
    save_checkpoint(path, TrainConfig(preset=p), {k: QNet(p.qnet) for k in ("push", "grasp")},
                    replay=replay.state_dict())


def test_every_script_has_a_case():
    assert sorted(CASES) == SCRIPTS


def test_every_script_cites_its_log_entry():
    for name in SCRIPTS:
        doc = (ROOT / "experiments" / name).read_text().split('"""')[1]
        cited = re.findall(r"docs/experiments/[\w-]+\.md", doc)
        assert cited, f"{name}'s docstring cites no log entry"
        assert all((ROOT / entry).is_file() for entry in cited), (name, cited)


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_experiment_script_runs(name, small_file, tmp_path):
    if name == "replay_fit.py":
        replay_checkpoint(tmp_path / "last.pt")
    args, phrase = CASES[name]
    out = run_script("experiments", name,
                     *(str(a).format(file=small_file, tmp=tmp_path) for a in args))
    assert phrase in out.lower(), f"{name} printed no {phrase!r}:\n{out}"


@pytest.mark.slow
def test_replay_fit_takes_the_pushes_of_a_chid_file(small_file):
    out = run_script("experiments", "replay_fit.py", "--chid", small_file, "--pairs", 24,
                     "--size", 32, "--held-out", 8, "--steps", 4, "--settings", "adam-s4")
    assert "24 transitions (8 held out)" in out and "roc-auc" in out.lower()


@pytest.mark.slow
def test_stop_rules_reports_the_same_table_from_its_saved_statistics(tmp_path):
    recorded = run_script("experiments", "stop_rules.py", "--scenes-per-n", 1, "--fit-scenes", 3,
                          "--save", tmp_path / "stats.npz")
    loaded = run_script("experiments", "stop_rules.py", "--load", tmp_path / "stats.npz")
    table = [line for line in recorded.splitlines() if line.startswith("|")]
    assert len(table) == 10 and table == [line for line in loaded.splitlines()
                                          if line.startswith("|")]
    assert "(policy-eval --seed 1)" in loaded and "oracle stop on the evaluation episodes" in loaded
