"""Every bench/ script runs to the end on a tiny input and prints its measurements.

The scripts are imported by nothing else, so without this they would break silently. Each one
runs as a script (``python bench/NAME.py``), as its users run it; its numbers are not asserted
(timings are noise here), only that it finishes and reports what its docstring promises.
"""
import importlib.util

import pytest

from tests.scripts import run_script, scripts

SCRIPTS = scripts("bench")

# Tiny inputs per script and a phrase its report must contain. ``{file}`` is a 24-pair CHID file,
# ``{tmp}`` a fresh directory for what a script writes.
CASES = {
    "dqn_step.py": (["--push-steps", 6, "--grasp-steps", 3], "training steps/s"),
    "footprint_check.py": (["--protocol-seeds", 0, "--chid-scenes", 2], "footprint off the map"),
    "generate_rate.py": (["--pairs", 16, "--shard-size", 8, "--scenes", 1, "--steps", 40], "pairs/s"),
    "gym_step.py": (["--episodes", 1, "--ids", "chid/Push-v0"], "all ids: ratio"),
    "label_balance.py": (["--pairs", 16, "--workers", 1], "label 1 overall"),
    "label_ceiling.py": (["--file", "{file}", "--pairs", 12], "right"),
    "label_noise.py": (["--file", "{file}", "--pairs", 3, "--repeats", 2, "--png", "{tmp}/noise.png",
                        "--json", "{tmp}/noise.json"],
                       "implied accuracy ceiling"),
    "loading.py": (["--file", "{file}", "--workers", 0, 1, "--epochs", 1, "--batch-size", 8,
                    "--lz4", "--parts"], "threads=1, threads, units"),
    "physics_fidelity.py": (["--scenes", 2], "agree"),
    "policy_step.py": (["--episodes", 1, "--objects", 3], "episodes/s"),
    "prnet_rate.py": (["--file", "{file}", "--size", 96, "--batch", 2, "--steps", 1, "--wait-steps", 3],
                      "reward latency"),
    "qnet_rate.py": (["--batch", 1, 2, "--repeats", 1], "ms per state"),
    "ray_overhead.py": (["--episodes", 2, "--max-pushes", 1, "--pairs", 8, "--shard-size", 4,
                         "--repeats", 1], "ray / local"),
    "scene_roundtrip.py": (["--seeds", 1, "--scenes-per-n", 1, "--objects", 3, 3],
                           "replayed episodes have the seeded episode's outcomes"),
    "storage.py": (["--file", "{file}"], "identical"),
}


def test_every_script_has_a_case():
    assert sorted(CASES) == SCRIPTS


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_bench_script_runs(name, small_file, tmp_path):
    if name == "ray_overhead.py" and importlib.util.find_spec("ray") is None:
        pytest.skip('Ray is not installed: pip install -e ".[ray]"')
    if name == "gym_step.py" and importlib.util.find_spec("gymnasium") is None:
        pytest.skip('Gymnasium is not installed: pip install -e ".[rl]"')
    args, phrase = CASES[name]
    out = run_script("bench", name, *(str(a).format(file=small_file, tmp=tmp_path) for a in args))
    assert phrase in out.lower(), f"{name} printed no {phrase!r}:\n{out}"
