"""policy-train on tiny budgets: it runs end to end and learns, resumes exactly, refuses bad
arguments in one line, and its default preset is the shipped weights' configuration;
DQNPolicy loads its checkpoints and acts inside the masks."""
import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

from chid.config import from_dict, to_dict
from policy.task.actions import GRASP, PUSH
from policy.agents.learned import DQNPolicy
from policy.nets.checkpoint import CheckpointError, load_nets, read_checkpoint, save_checkpoint
from policy.learning.dqn import batch_target, executed_q, to_tensors
from policy.config import DEFAULT_TRAIN_PRESET, PRESETS, TRAIN_PRESETS, DQNConfig, TrainConfig
from policy.task.env import Observation
from policy.task.masks import grasp_mask, push_mask
from policy.nets.qnet import QNet
from policy.cli.train import config_from_args, get_args_parser, train_main
from policy.learning.trainer import Trainer, train

S = 224


def tiny(push_steps, grasp_steps, **kw) -> TrainConfig:
    """The cpu preset with a few steps on a tiny scene set, ground-truth push reward."""
    p = PRESETS["cpu"]
    preset = dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, push_steps=push_steps,
                                                            grasp_steps=grasp_steps))
    return TrainConfig(**{**dict(preset=preset, reward="ground_truth", objects=(3, 3),
                                 train_scenes=2, eval_scenes=1, eval_objects=3,
                                 checkpoint_every=1000, eval_every=1000), **kw})


def replay_td(trainer, online_state, kind=PUSH) -> float:
    """Mean |TD error| over every stored transition, one at a time as the update sees it, for
    the online weights ``online_state`` against the trainer's target net."""
    net = QNet(trainer.config.preset.qnet)
    net.load_state_dict(online_state)
    net.train()                     # as in the update (BatchNorm on the batch); a copy
    angles = torch.as_tensor(trainer.angles[kind], dtype=torch.float32)
    errors = []
    with torch.no_grad():
        for i in range(len(trainer.replay)):
            batch = {k: v[i:i + 1] for k, v in trainer.replay.data.items()}
            batch["depth"] = batch["depth"] * np.float32(1e-4)
            batch["next_depth"] = batch["next_depth"] * np.float32(1e-4)
            b = to_tensors(batch, "cpu")
            y = batch_target(net, trainer.targets[kind], b, trainer.config.preset.dqn, angles)
            q = executed_q(net, b, angles)[0, 0, b["action"][0, 1], b["action"][0, 2]]
            errors.append(float((y - q).abs()))
    return float(np.mean(errors))


@pytest.mark.slow
def test_a_short_training_run_ends_to_end_and_its_td_error_falls(tmp_path, one_thread):
    # 10x the paper's learning rate, so that 80 steps show it (at 1e-4, 60 steps: -10%). At 40
    # steps the fall ranged over 0.52-0.84x of the start across seeds and thread counts, at 80
    # over 0.42-0.80x; this seed on one thread: 0.63x
    steps = 80
    config = tiny(steps, 0)
    config = dataclasses.replace(config, preset=dataclasses.replace(
        config.preset, dqn=dataclasses.replace(config.preset.dqn, lr=1e-3)))
    trainer = Trainer(config, tmp_path)
    initial = copy.deepcopy(trainer.nets[PUSH].state_dict())
    try:
        while trainer.state.phase_step < steps:         # the push phase, by hand, to keep its replay
            trainer.state.rows.append(trainer.episode(PUSH))
        # no target sync within these updates: the target is the initial net, so the TD error on
        # the stored transitions measures the online net's fit alone
        # (updates start once learning_starts transitions are stored)
        first = config.preset.dqn.learning_starts - 1
        assert trainer.state.updates[PUSH] == steps - first < config.preset.dqn.target_update
        before = replay_td(trainer, initial)
        after = replay_td(trainer, trainer.nets[PUSH].state_dict())
        assert after < 0.8 * before, (before, after)
    finally:
        trainer.close()
    # the whole loop: both phases, the files, loadable checkpoints
    out = tmp_path / "run"
    config = tiny(8, 4)
    state = train(config, out, progress=False).state
    assert state.step == 12 and state.phase == 1 and state.phase_step == 4   # kept: the grasp phase
    assert state.updates == {PUSH: 8 - first, GRASP: 4 - first}     # a replay per phase
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "curves.png", "last.pt", "metrics.csv"]
    rows = state.rows
    assert {r["phase"] for r in rows if r["row"] == "episode"} == {PUSH, GRASP}
    assert [r["row"] for r in rows].count("eval") == 1            # at the start (eval_every 1000)
    saved, nets = load_nets(out / "last.pt")
    assert saved == config and set(nets) == {PUSH, GRASP}
    full = torch.load(out / "last.pt", weights_only=True)        # the plain format, no code
    assert full["run"]["step"] == 12 and full["format"] == "policy-dqn-checkpoint"
    best = read_checkpoint(out / "best.pt")
    assert set(best) == {"format", "version", "config", "nets"}


def assert_same_run(a: Trainer, b: Trainer):
    for k in (PUSH, GRASP):
        for (name, x), y in zip(a.nets[k].state_dict().items(), b.nets[k].state_dict().values()):
            assert torch.equal(x, y), name
        for x, y in zip(a.targets[k].state_dict().values(), b.targets[k].state_dict().values()):
            assert torch.equal(x, y)
    for name, x in a.replay.data.items():
        np.testing.assert_array_equal(x, b.replay.data[name], err_msg=name)
    np.testing.assert_array_equal(a.replay.tree.nodes, b.replay.tree.nodes)
    drop = ("steps_per_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in a.state.rows] == \
        [{k: v for k, v in r.items() if k not in drop} for r in b.state.rows]
    assert a.state.updates == b.state.updates and a.state.step == b.state.step
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert set(a.averages) == set(b.averages)
    for k in a.averages:
        for x, y in zip(a.averages[k].state_dict().values(), b.averages[k].state_dict().values()):
            assert torch.equal(x, y)


def with_ema(config: TrainConfig, decay: float) -> TrainConfig:
    dqn = dataclasses.replace(config.preset.dqn, ema_decay=decay)
    return dataclasses.replace(config, preset=dataclasses.replace(config.preset, dqn=dqn))


@pytest.mark.slow
def test_resume_after_an_interruption_is_the_uninterrupted_run(tmp_path):
    config = with_ema(tiny(14, 6, checkpoint_every=5), 0.9)     # the weight averages resume too
    whole = train(config, tmp_path / "whole", progress=False)
    # interrupted right after its first checkpoint past step 5, as a kill -9 leaves it, then resumed
    part = train(config, tmp_path / "cut", progress=False, stop_after=5)
    assert 5 <= part.state.step < 20 and part.state.phase == 0
    resumed = train(config, tmp_path / "cut", resume=True, progress=False)
    assert resumed.state.step == 20
    assert_same_run(whole, resumed)


def test_checkpoints_are_refused_when_foreign_or_missing(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        read_checkpoint(tmp_path / "missing.pt")
    torch.save({"format": "prnet-checkpoint", "version": 1}, tmp_path / "prnet.pt")
    with pytest.raises(CheckpointError, match="not a policy DQN checkpoint"):
        read_checkpoint(tmp_path / "prnet.pt")
    (tmp_path / "junk.pt").write_text("not torch")
    with pytest.raises(CheckpointError, match="refused|not a readable"):
        read_checkpoint(tmp_path / "junk.pt")


def observation():
    depth = np.zeros((S, S), np.float32)
    depth[100:120, 100:114] = 0.06
    depth[100:120, 114:126] = 0.05                  # two touching boxes
    depth[40:60, 150:170] = 0.08
    color = np.random.default_rng(0).integers(0, 255, (S, S, 3), dtype=np.uint8)
    return Observation(color, depth, np.zeros((S, S), np.uint8), np.zeros(0), 0.0, False, 3)


def test_dqn_policy_loads_a_checkpoint_and_acts_inside_the_masks(tmp_path):
    config = tiny(1, 1)
    nets = {k: QNet(config.preset.qnet).eval() for k in (PUSH, GRASP)}
    save_checkpoint(tmp_path / "best.pt", config, nets)
    obs = observation()
    # a stop threshold below every Q: it always pushes; above: the learned stop declines
    for stop_q, pushes in ((-1e9, True), (1e9, False)):
        cfg = dataclasses.replace(config, preset=dataclasses.replace(
            config.preset, dqn=dataclasses.replace(config.preset.dqn, stop_q=stop_q)))
        save_checkpoint(tmp_path / "p.pt", cfg, nets)
        policy = DQNPolicy(checkpoint=tmp_path / "p.pt")
        assert policy.q_maps(obs, PUSH).shape == (16, S, S)
        push = policy.select(obs, PUSH)
        assert (push is not None) == pushes
        # without its stop (an oracle-stop evaluation) it pushes whatever the threshold
        assert DQNPolicy(checkpoint=tmp_path / "p.pt", stop=False).select(obs, PUSH) is not None
        if push is not None:
            assert push_mask(obs.depth)[push.pixel] and 0 <= push.direction < 16
        grasp = policy.select(obs, GRASP)                   # the stop is for pushes only
        assert grasp.kind == GRASP and grasp_mask(obs.depth)[grasp.pixel]
    always = dataclasses.replace(config, preset=dataclasses.replace(
        config.preset, dqn=dataclasses.replace(config.preset.dqn, stop_q=-1e9)))
    no_nms = DQNPolicy(nets=nets, config=dataclasses.replace(always, nms=False))
    assert not no_nms.use_nms and push_mask(obs.depth)[no_nms.select(obs, PUSH).pixel]


@pytest.fixture
def cli_files(tmp_path):
    """The files the refused command lines name: a PR-Net checkpoint, a foreign checkpoint, a
    plain file and a folder that is not empty."""
    from prnet.checkpoint import save_checkpoint as save_prnet
    from prnet.model import PRNet, PRNetConfig

    save_prnet(tmp_path / "prnet.pt", PRNet(PRNetConfig(backbone="compact", input_size=128,
                                                          head_channels=32)))
    torch.save({"format": "something-else"}, tmp_path / "foreign.pt")
    (tmp_path / "file").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    return tmp_path


# (argv after --out TMP/run, with {tmp} for the fixture's folder; exit status; the message)
REFUSED = [
    (["--prnet", "{tmp}/missing.pt"], 1, "no such checkpoint"),
    (["--prnet", "{tmp}/foreign.pt"], 1, "not a PR-Net checkpoint"),
    (["--reward", "ground_truth", "--prnet", "{tmp}/prnet.pt"], 2, "--prnet is for --reward prnet"),
    (["--reward", "final", "--push-steps", "-1"], 2, "--push-steps"),
    (["--reward", "final", "--seed", "-3"], 2, "seed"),
    (["--reward", "final", "--threads", "0"], 2, "--threads must be at least 1"),
    (["--reward", "final", "--eval-objects", "0"], 2, "--eval-objects"),
    (["--reward", "final", "--gamma", "1"], 2, "--gamma must lie in [0, 1)"),
    (["--reward", "final", "--gamma", "-0.1"], 2, "--gamma must lie in [0, 1)"),
    (["--reward", "final", "--after-separation", "-1"], 2, "--after-separation"),
    (["--reward", "final", "--no-change-reward", "0.1"], 2,
     "--no-change-reward must be a number at most 0"),
    (["--reward", "final", "--push-out-reward", "nan"], 2,
     "--push-out-reward must be a number at most 0"),
    (["--reward", "final", "--completion-reward", "-1"], 2,
     "--completion-reward must be a number at least 0"),
    (["--reward", "local", "--method", "supervised"], 2, "supervised method"),
    (["--reward", "final", "--objects", "0", "3"], 2, "objects"),
    (["--reward", "final", "--resume"], 1, "does not exist"),
    (["--preset", "paper", "--reward", "final", "--pretrained", "{tmp}/none.pth"], 1,
     "do not exist"),
    (["--reward", "final", "--pretrained", "{tmp}/prnet.pt"], 2,
     "no ImageNet weights"),          # the shipped preset's compact trunk
    (["--reward", "final", "--out", "{tmp}/full"], 1, "choose a new one"),
    (["--reward", "final", "--out", "{tmp}/file/run"], 1, "cannot write"),
]


@pytest.mark.parametrize("argv,status,message", REFUSED, ids=[m for _, _, m in REFUSED])
def test_cli_refuses_in_one_line_and_writes_nothing(cli_files, capsys, argv, status, message):
    tmp = cli_files
    argv = ["--out", str(tmp / "run"), *(a.format(tmp=tmp) for a in argv)]   # a later --out wins
    assert train_main(argv) == status
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("policy-train: error:"), err
    assert not (tmp / "run").exists() and not (tmp / "file" / "run").exists()
    assert (tmp / "full" / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in (tmp / "full").iterdir()) == ["keep.txt"]


def test_cli_says_when_the_shipped_prnet_is_missing(tmp_path, capsys, monkeypatch):
    import prnet.shipped

    # the default push reward is the shipped PR-Net: an install without it says so
    monkeypatch.setattr(prnet.shipped, "SHIPPED_NAME", "absent.pt")
    assert train_main(["--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "shipped PR-Net weights are missing" in err and err.count("\n") == 1
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit) as e:
        train_main(["--out", str(tmp_path / "run"), "--preset", "gpu"])
    assert e.value.code == 2 and capsys.readouterr().err.count("\n") == 1


def test_an_interrupted_run_exits_130_and_keeps_its_last_checkpoint(tmp_path, capsys,
                                                                     monkeypatch):
    import policy.cli.train as command

    def interrupted(config, out, checkpointed, **kw):
        if checkpointed:                  # as after the run's first checkpoint
            (out / "last.pt").write_bytes(b"kept")
        raise KeyboardInterrupt

    for name, checkpointed in (("kept", True), ("early", False)):
        monkeypatch.setattr(command, "train",
                            lambda config, out, c=checkpointed, **kw: interrupted(config, out, c))
        assert train_main(["--out", str(tmp_path / name), "--reward", "final"]) == 130
        err = capsys.readouterr().err
        if checkpointed:                  # chid.cli.stopped_keeping's rule
            assert "rerun with --resume" in err and (tmp_path / name / "last.pt").is_file()
        else:
            assert "nothing finished, nothing kept" in err and not (tmp_path / name).exists()


def config_of(*argv) -> TrainConfig:
    """The TrainConfig that policy-train builds from ``argv`` (after ``--out run``)."""
    return config_from_args(get_args_parser().parse_args(["--out", "run", *argv]))


def differing_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The dotted names of the fields in which two configs (as dicts) differ."""
    out = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out += differing_fields(x, y, f"{prefix}{key}.")
        elif x != y:
            out.append(f"{prefix}{key}: {x!r} != {y!r}")
    return out


def test_the_default_preset_is_the_shipped_weights_configuration():
    from policy.nets.checkpoint import shipped_checkpoint

    # the config stored in policy/nets/weights/dqn-cpu.pt, field by field, the seed included;
    # fields added since the file was written are absent from it and read as their defaults,
    # which are what the run did (separation_terminal False, table_frame False, norm "batch")
    stored = read_checkpoint(shipped_checkpoint())["config"]
    later = {"separation_terminal", "completion_reward", "preset.qnet.table_frame",
             "preset.qnet.norm"}
    assert [d for d in differing_fields(stored, to_dict(TRAIN_PRESETS["dqn-cpu"]))
            if d.split(":")[0] not in later] == []
    assert from_dict(TrainConfig, stored) == TRAIN_PRESETS["dqn-cpu"]
    assert DEFAULT_TRAIN_PRESET == "dqn-cpu" and config_of() == TRAIN_PRESETS["dqn-cpu"]
    # each option changes its field of the preset and nothing else
    assert config_of("--seed", "4") == dataclasses.replace(TRAIN_PRESETS["dqn-cpu"], seed=4)
    assert config_of("--preset", "cpu") == TrainConfig()      # the nets' presets: the defaults


def test_every_dqn_preset_is_a_train_preset_of_the_papers_reward_values():
    for name, preset in PRESETS.items():
        assert TRAIN_PRESETS[name] == TrainConfig(preset=preset, preset_name=name)
        assert config_of("--preset", name) == TRAIN_PRESETS[name]


def dqn_of(*argv) -> DQNConfig:
    """The DQNConfig that policy-train builds from ``argv``."""
    return config_of(*argv).preset.dqn


def test_the_td_target_follows_the_preset_unless_given():
    assert not PRESETS["cpu"].dqn.double and not PRESETS["paper"].dqn.double
    assert dqn_of().double is False and dqn_of("--preset", "paper").double is False
    assert dqn_of("--target", "double").double is True
    assert dqn_of("--preset", "paper", "--target", "max").double is False


def test_separation_ends_the_push_phase_where_the_preset_or_the_option_says():
    assert config_of().separation_terminal is False                   # the shipped run's
    field = config_of("--preset", "dqn-cpu-field")
    assert field.separation_terminal is True and field.completion_reward == 1.0
    given = config_of("--preset", "dqn-cpu-field", "--no-separation-terminal",
                      "--completion-reward", "2")
    assert given.separation_terminal is False and given.completion_reward == 2.0


def test_the_norm_follows_the_preset_unless_given():
    assert config_of().preset.qnet.norm == "batch"                     # the shipped run's
    given = config_of("--norm", "group")
    assert given.preset.qnet.norm == "group" and given.preset.qnet.input_size == 112


def test_gamma_follows_the_preset_unless_given():
    assert dqn_of().gamma == PRESETS["cpu-112"].dqn.gamma == 0.5
    assert dqn_of("--preset", "paper").gamma == 0.5
    assert dqn_of("--gamma", "0").gamma == 0.0
    assert dqn_of("--preset", "cpu-112", "--gamma", "0.9").gamma == 0.9


def test_the_push_reward_values_follow_the_preset_unless_given(tmp_path):
    shipped = config_of()                               # the shipped policy's values
    assert (shipped.no_change_reward, shipped.push_out_reward) == (-0.5, -0.5)
    plain = config_of("--preset", "cpu-112")
    assert (plain.no_change_reward, plain.push_out_reward) == (-0.1, -5.0)    # section III-C
    given = config_of("--preset", "cpu", "--no-change-reward", "-0.5", "--push-out-reward", "-0.25")
    assert (given.no_change_reward, given.push_out_reward) == (-0.5, -0.25)
    trainer = Trainer(tiny(1, 0, no_change_reward=-0.5, push_out_reward=-0.25), tmp_path)
    try:                         # what the environments pay (policy.task.rewards.push_reward reads it)
        assert {(e.config.rewards.no_change, e.config.rewards.push_out)
                for e in trainer.envs.values()} == {(-0.5, -0.25)}
    finally:
        trainer.close()


@pytest.mark.slow
def test_cli_runs_writes_its_files_and_resume_checks_the_settings(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--out", str(out), "--preset", "cpu", "--reward", "final", "--push-steps", "4",
            "--grasp-steps", "2", "--no-nms", "--no-angle-reward", "--eval-objects", "3",
            "--after-separation", "2", "--no-progress"]
    assert train_main(argv) == 0
    assert capsys.readouterr().err.startswith("6 steps in ")          # chid.cli.closing_line
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "config.json", "curves.png",
                                                     "last.pt", "metrics.csv"]
    written = json.loads((out / "config.json").read_text())
    config = from_dict(TrainConfig, written["config"])
    assert config.reward == "final" and not config.nms and not config.angle_reward
    assert config.eval_objects == 3 and config.after_separation == 2
    assert config.preset.dqn.push_steps == 4 and written["command"].startswith("policy-train --out")
    assert train_main(argv[:-1] + ["--seed", "5", "--resume"]) == 1
    assert "other settings (seed: 0 (started) != 5 (now))" in capsys.readouterr().err
    assert train_main(argv + ["--resume"]) == 0          # finished: nothing left to do
    assert capsys.readouterr().err.startswith("0 steps in ")


@pytest.mark.slow
def test_resume_after_kill_9_gives_the_uninterrupted_run(tmp_path):
    import subprocess
    import sys

    from tests.kill import kill_9_when

    out = tmp_path / "killed"
    argv = ["--out", str(out), "--preset", "cpu", "--reward", "ground_truth", "--push-steps", "10",
            "--grasp-steps", "2", "--no-progress", "--threads", "1"]
    cmd = [sys.executable, "-m", "policy.cli.train", *argv]
    kill_9_when(cmd, out / "last.pt", 300)
    killed_at = read_checkpoint(out / "last.pt")["run"]["step"]
    assert killed_at < 12, "the run finished before it could be killed"
    refused = subprocess.run(cmd, capture_output=True, text=True)
    assert refused.returncode == 1 and "--resume" in refused.stderr
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    resumed = read_checkpoint(out / "last.pt")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                   # as the command runs: the sums' order depends on it
    try:
        whole = train(config_from_args(get_args_parser().parse_args(argv)), tmp_path / "whole",
                      progress=False)
    finally:
        torch.set_num_threads(threads)
    assert resumed["run"]["step"] == whole.state.step == 12
    for k in (PUSH, GRASP):
        for name, x in whole.nets[k].state_dict().items():
            assert torch.equal(x, resumed["nets"][k][name]), name


@pytest.mark.slow
def test_the_local_reward_reads_the_push_nets_q_near_the_push_point(tmp_path):
    from policy.task.actions import Action
    from policy.task.rewards import RewardConfig

    trainer = Trainer(tiny(1, 0, reward="local"), tmp_path)
    try:
        before, after = observation(), observation()
        q = {id(before): np.zeros((16, S, S), np.float32),
             id(after): np.zeros((16, S, S), np.float32)}
        q[id(after)][5, 50, 50 + 43] = 0.3      # 43 px from the push point: the push's 15 cm
        trainer.policy.q_maps = lambda obs, kind: q[id(obs)]
        push, farther = Action(PUSH, (50, 50), 0), Action(PUSH, (50, 49), 0)
        args = (None, RewardConfig(), trainer.envs["easy"].config.label, trainer.sim.workspace)
        assert trainer.local_push_reward(before, after, push, *args) == 0.5
        assert trainer.local_push_reward(after, before, push, *args) == -0.5
        assert trainer.local_push_reward(before, after, farther, *args) == -0.5   # 44 px: outside
        # the environment calls it: a training step's push reward is one of the push rewards
        trainer.policy.q_maps = DQNPolicy.q_maps.__get__(trainer.policy)
        trainer.run(progress=False)
        episode = [r for r in trainer.state.rows if r["row"] == "episode"]
        assert trainer.state.step == 1 and len(episode) == 1
        assert episode[0]["return"] in (-5.0, -0.1, -0.5, 0.5)
        trainer.state.phase = 1        # as after a grasp step: the held-out episodes' pushes
        seen, env = [], trainer.envs["difficult"]     # reach the reward with their own action
        assert trainer.policy.stop_q == -np.inf      # held-out evaluations: no learned stop
        env.separated = lambda: False                 # so that they push
        real = env.push_reward_fn
        env.push_reward_fn = lambda *a: seen.append(a[2]) or real(*a)
        assert trainer.evaluate()["row"] == "eval"
        assert seen and all(isinstance(a, Action) and a.kind == PUSH for a in seen)
    finally:
        trainer.close()


@pytest.mark.slow
def test_the_supervised_method_trains_the_push_net_by_cross_entropy(tmp_path):
    trainer = train(tiny(4, 0, method="supervised"), tmp_path / "run", progress=False)
    state = trainer.state
    assert state.step == 4 and state.updates[PUSH] == 3       # from the 2nd transition on
    losses = [r["loss"] for r in state.rows if r["row"] == "episode" and r["loss"] != ""]
    assert losses and all(0 < v < 5 for v in losses)          # cross-entropies of logits near 0
    saved, _ = load_nets(tmp_path / "run" / "last.pt")
    assert saved.method == "supervised"


def test_best_pt_holds_each_net_at_its_own_phases_best_evaluation(tmp_path):
    import math

    from policy.learning.trainer import _best_scores

    assert _best_scores(0.5) == {PUSH: 0.5, GRASP: -math.inf}     # a checkpoint's old float
    assert _best_scores({PUSH: 0.2, GRASP: 0.9}) == {PUSH: 0.2, GRASP: 0.9}
    trainer = Trainer(tiny(2, 2), tmp_path)
    try:
        best_push = {k: torch.full_like(v, 0.5) if v.is_floating_point() else v
                     for k, v in trainer.nets[PUSH].state_dict().items()}
        trainer.best_nets[PUSH] = best_push
        trainer.save_best()
        saved = read_checkpoint(tmp_path / "best.pt")["nets"]
        assert all(torch.equal(saved[PUSH][k], v) for k, v in best_push.items())
        # the grasp net has no best yet: it is saved as it is now
        assert all(torch.equal(saved[GRASP][k], v)
                   for k, v in trainer.nets[GRASP].state_dict().items())
    finally:
        trainer.close()


@pytest.mark.slow
def test_heuristic_exploration_takes_the_heuristics_action_inside_the_mask(tmp_path):
    from policy.agents.scripted import SeparationHeuristic

    assert Trainer(tiny(1, 0), tmp_path / "plain").guide is None     # the paper: random
    trainer = Trainer(tiny(1, 0, explore="heuristic"), tmp_path / "guided")
    try:
        env = trainer.envs["difficult"]
        obs = env.reset(0, 4, 0)
        mask = trainer.mask(obs, PUSH)
        expected = SeparationHeuristic(env.config, trainer.sim.workspace).select(obs, PUSH)
        assert expected is not None and mask[expected.pixel]
        trainer.guide.reset(trainer.rng)
        assert trainer.act(obs, PUSH, eps=1.0) == expected          # every action explores
        greedy = trainer.act(obs, PUSH, eps=0.0)
        assert greedy == trainer.policy.choose(obs, PUSH, trainer.policy.q_maps(obs, PUSH), mask)
        # no heuristic action (it sees nothing crowded), or one outside the mask: a random one
        for other in (None, dataclasses.replace(expected, pixel=(0, 0))):
            trainer.guide.select = lambda o, k, a=other: a
            picks = {trainer.act(obs, PUSH, eps=1.0) for _ in range(5)}
            assert len(picks) > 1 and all(mask[a.pixel] for a in picks)
    finally:
        trainer.close()
    with pytest.raises(ValueError, match="unknown exploration"):
        tiny(1, 0, explore="expert")


@pytest.mark.slow
def test_ema_pt_holds_the_moving_average_of_each_nets_weights(tmp_path, monkeypatch):
    import policy.learning.trainer as train_module

    decay = 0.5
    seen = {PUSH: [], GRASP: []}            # each net's weights after each of its updates
    update = train_module.update

    def spy(online, *args):
        out = update(online, *args)
        kind = PUSH if online is trainer_nets[PUSH] else GRASP
        seen[kind].append({k: v.detach().double() for k, v in online.state_dict().items()
                           if v.is_floating_point()})
        return out

    trainer_nets = {}
    real_init = Trainer.__init__

    def init(self, *args, **kw):
        real_init(self, *args, **kw)
        trainer_nets.update(self.nets)

    monkeypatch.setattr(train_module, "update", spy)
    monkeypatch.setattr(Trainer, "__init__", init)
    out = tmp_path / "run"
    train(with_ema(tiny(6, 4), decay), out, progress=False)
    assert (out / "ema.pt").is_file() and len(seen[PUSH]) == 5 and len(seen[GRASP]) == 3
    saved, nets = load_nets(out / "ema.pt")
    for kind in (PUSH, GRASP):
        expected = seen[kind][0]
        for w in seen[kind][1:]:            # e_1 = w_1, e_t = decay e_(t-1) + (1 - decay) w_t
            expected = {k: decay * expected[k] + (1 - decay) * w[k] for k in w}
        averaged = nets[kind].state_dict()
        weights = list(expected)            # the float parameters and buffers
        for name in weights:
            torch.testing.assert_close(averaged[name].double(), expected[name], rtol=1e-5,
                                       atol=1e-6, msg=name)
        assert any(not torch.allclose(averaged[k].double(), seen[kind][-1][k]) for k in weights)
    _, online = load_nets(out / "last.pt")  # last.pt keeps the online nets
    last = online[PUSH].state_dict()
    assert all(torch.equal(last[k].double(), v) for k, v in seen[PUSH][-1].items())
    assert not (tmp_path / "plain").exists()
    train(tiny(2, 0), tmp_path / "plain", progress=False)
    assert not (tmp_path / "plain" / "ema.pt").exists()         # no average unless asked


def test_reaching_separation_is_a_terminal_transition_with_the_completion_reward(tmp_path):
    """TrainConfig.separation_terminal: the push that reaches S = 1 is stored terminal with
    completion_reward added, a push made in a separated scene terminal with its own reward, and
    every other push as the environment pays it, terminal only at a push-out or an empty table."""
    trainer = Trainer(tiny(60, 0, separation_terminal=True, completion_reward=0.75,
                           objects=(3, 3), train_scenes=6, easy_share=0.2), tmp_path)
    stored, seen = [], []
    add = trainer.replay.add

    def record_add(color, depth, action, reward, done, *rest):
        stored.append((reward, done))
        return add(color, depth, action, reward, done, *rest)

    for env in trainer.envs.values():
        def record_step(action, env=env, step=env.step):
            before = env.separated()
            result = step(action)
            seen.append((before, env.separated(), result.info["reason"], result.reward))
            return result
        env.step = record_step
    trainer.replay.add = record_add
    try:
        while trainer.state.phase_step < 60:
            trainer.episode(PUSH)
    finally:
        trainer.close()
    assert len(stored) == len(seen) == 60
    kinds = set()
    for (reward, done), (before, after, reason, paid) in zip(stored, seen):
        if before:
            kinds.add("in a separated scene")
            assert done and reward == paid
        elif after and reason != "push-out":
            kinds.add("completes")
            assert done and reward == pytest.approx(paid + 0.75)
        else:
            kinds.add("other")
            assert done == (reason in ("push-out", "empty")) and reward == paid
    assert kinds == {"in a separated scene", "completes", "other"}
