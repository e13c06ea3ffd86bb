"""Every bench/ script runs to the end on a tiny input and prints its measurements.

The scripts are imported by nothing else, so without this they would break silently. Each one
runs as a script (``python bench/NAME.py``), as its users run it; its numbers are not asserted
(timings are noise here), only that it finishes and reports what its docstring promises.
"""
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = sorted(p.name for p in (ROOT / "bench").glob("*.py"))


def run_bench(name: str, *args, timeout: float = 300) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(ROOT / "bench" / name), *map(str, args)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{name} exited {done.returncode}:\n{done.stderr[-3000:]}"
    return done.stdout


# Tiny inputs per script and a phrase its report must contain. ``{file}`` is a 24-pair CHID file,
# ``{tmp}`` a fresh directory for what a script writes.
CASES = {
    "dqn_step.py": (["--push-steps", 6, "--grasp-steps", 3], "training steps/s"),
    "generate_rate.py": (["--pairs", 16, "--shard-size", 8, "--scenes", 1, "--steps", 40], "pairs/s"),
    "label_balance.py": (["--pairs", 16, "--workers", 1], "label 1 overall"),
    "label_ceiling.py": (["--file", "{file}", "--pairs", 12], "right"),
    "label_noise.py": (["--file", "{file}", "--pairs", 3, "--repeats", 2, "--png", "{tmp}/noise.png",
                        "--json", "{tmp}/noise.json"],
                       "implied accuracy ceiling"),
    "loading.py": (["--file", "{file}", "--workers", 0, 1, "--epochs", 1, "--batch-size", 8,
                    "--lz4", "--parts"], "threads=1, threads, units"),
    "object_window.py": (["--file", "{file}", "--pairs", 12], "of the pairs whole"),
    "physics_fidelity.py": (["--scenes", 2], "agree"),
    "policy_step.py": (["--episodes", 1, "--objects", 3], "episodes/s"),
    "prnet_rate.py": (["--file", "{file}", "--size", 96, "--batch", 2, "--steps", 1, "--wait-steps", 3],
                      "reward latency"),
    "replay_fit.py": (["--checkpoint", "{tmp}/last.pt", "--held-out", 12, "--steps", 4,
                       "--settings", "adam-s4"], "roc-auc"),
    "q_bias.py": (["--scenes", 1], "bias q(s, a) - g"),
    "ray_overhead.py": (["--episodes", 2, "--max-pushes", 1, "--pairs", 8, "--shard-size", 4,
                         "--repeats", 1], "ray / local"),
    "separation_transfer.py": (["--scenes", 6, "--fit-scenes", 2, "--transfer-scenes", 2,
                                "--epochs", 1, "--threads", 1], "b states right"),
    "storage.py": (["--file", "{file}"], "identical"),
    "stop_rules.py": (["--scenes-per-n", 1, "--fit-scenes", 3, "--save", "{tmp}/stats.npz"],
                      "p over the last 3 states"),
}


def replay_checkpoint(path):
    """A DQN checkpoint whose push replay holds 40 random transitions, half of them paid +0.5."""
    import numpy as np
    import torch

    from policy.nets.checkpoint import save_checkpoint
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet
    from policy.learning.replay import PrioritizedReplay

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


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_bench_script_runs(name, small_file, tmp_path):
    if name == "ray_overhead.py" and importlib.util.find_spec("ray") is None:
        pytest.skip('Ray is not installed: pip install -e ".[ray]"')
    if name == "replay_fit.py":
        replay_checkpoint(tmp_path / "last.pt")
    args, phrase = CASES[name]
    out = run_bench(name, *(str(a).format(file=small_file, tmp=tmp_path) for a in args))
    assert phrase in out.lower(), f"{name} printed no {phrase!r}:\n{out}"


@pytest.mark.slow
def test_replay_fit_takes_the_pushes_of_a_chid_file(small_file):
    out = run_bench("replay_fit.py", "--chid", small_file, "--pairs", 24, "--size", 32,
                    "--held-out", 8, "--steps", 4, "--settings", "adam-s4")
    assert "24 transitions (8 held out)" in out and "roc-auc" in out.lower()


@pytest.mark.slow
def test_stop_rules_reports_the_same_table_from_its_saved_statistics(tmp_path):
    recorded = run_bench("stop_rules.py", "--scenes-per-n", 1, "--fit-scenes", 3,
                         "--save", tmp_path / "stats.npz")
    loaded = run_bench("stop_rules.py", "--load", tmp_path / "stats.npz")
    table = [line for line in recorded.splitlines() if line.startswith("|")]
    assert len(table) == 10 and table == [line for line in loaded.splitlines()
                                          if line.startswith("|")]
    assert "(policy-eval --seed 1)" in loaded and "oracle stop on the evaluation episodes" in loaded
