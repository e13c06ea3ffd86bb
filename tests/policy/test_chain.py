"""The dqn model card's chain at tiny size, end to end through the package's entry points
([project.scripts]): policy-train with the shipped preset, policy-fit-stop with the shipped
stop's defaults on its last.pt, policy-eval on its stop.pt, policy-export with the card. Each
step reads the previous step's output; the exported file loads as the "dqn" agent and the card
gives the chain."""
import dataclasses
import importlib
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def entry_point(command: str):
    """The function ``[project.scripts]`` of pyproject.toml runs for ``command``."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module, function = scripts[command].split(":")
    return getattr(importlib.import_module(module), function)


def run(command: str, *args) -> str:
    """Run ``command`` with ``args`` in this process, assert it exits 0; its command line."""
    argv = [str(a) for a in args]
    assert entry_point(command)(argv) == 0, command
    return shlex.join([command, *argv])


@pytest.mark.slow
def test_the_dqn_cards_chain_runs_end_to_end_at_tiny_size(tmp_path, capsys):
    from policy.agents.learned import DQNPolicy
    from policy.agents.registry import make_policy
    from policy.config import TRAIN_PRESETS
    from policy.stop_config import StopFitConfig
    from policy.nets.checkpoint import load_nets, read_checkpoint

    run_dir, shipped, card = tmp_path / "run", tmp_path / "dqn-cpu.pt", tmp_path / "dqn-cpu.md"
    chain = [
        # the shipped preset (the default), a few steps and small held-out evaluations
        run("policy-train", "--out", run_dir, "--push-steps", 4, "--grasp-steps", 2,
            "--eval-objects", 2, "--threads", 1, "--no-progress"),
        # the shipped stop's defaults (contact head, held-out kinds, randomised kinds, the
        # window), on a few scenes and one epoch
        run("policy-fit-stop", "--checkpoint", run_dir / "last.pt", "--out", run_dir / "stop.pt",
            "--scenes", 2, "--separation-scenes", 2, "--separation-epochs", 1),
        run("policy-eval", "--policy", "dqn", "--checkpoint", run_dir / "stop.pt",
            "--objects", 3, 3, "--scenes-per-n", 1, "--no-progress", "--out", run_dir / "eval"),
        run("policy-export", "--checkpoint", run_dir / "stop.pt", "--run", run_dir,
            "--eval", run_dir / "eval", "--out", shipped, "--card", card),
    ]
    capsys.readouterr()

    # the run is the shipped preset's, but for the budgets the chain shrank
    preset = TRAIN_PRESETS["dqn-cpu"]
    dqn = dataclasses.replace(preset.preset.dqn, push_steps=4, grasp_steps=2)
    expected = dataclasses.replace(preset, preset=dataclasses.replace(preset.preset, dqn=dqn),
                                   eval_objects=2)
    assert load_nets(shipped)[0] == load_nets(run_dir / "last.pt")[0] == expected
    state = read_checkpoint(shipped)
    fit = state["stop_fit"]
    assert fit["statistic"] == "1 - p(separated)" and not fit["refit"]
    assert fit["window"] == StopFitConfig().window == state["separation_net"]["window"]
    assert len(fit["held_kinds"]) == 5 and fit["random_kinds"] == StopFitConfig().random_kinds
    assert state["training"]["push"]["steps"] == 4 and [r["n"] for r in state["evaluation"]] == [3]

    policy = make_policy("dqn", checkpoint=shipped)
    assert isinstance(policy, DQNPolicy) and policy.separation is not None

    # the card gives the chain, each command as it ran, in order
    text = card.read_text()
    made = text.split("```bash\n")[1].split("\n```")[0].splitlines()
    assert made == chain
    assert "Made by one chain, each step reading the previous step's output:" in text
