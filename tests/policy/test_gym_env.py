"""The Gymnasium environments (policy.task.gym_env, policy.task.gym_config); they need the ``rl``
extra (``pip install -e ".[rl]"``) and skip without it."""
import json
from pathlib import Path

import numpy as np
import pytest

from policy.task.actions import GRASP, PUSH, Action

gym = pytest.importorskip("gymnasium",
                          reason="the rl extra is not installed: pip install -e '.[rl]'")
gym_env = pytest.importorskip("policy.task.gym_env")

from chid.catalogue import load_catalogue  # noqa: E402
from chid.scenes import ObjectSpec, SceneSpec  # noqa: E402
from chid.sim import Simulation  # noqa: E402
from policy.task.env import PushGraspEnv  # noqa: E402
from policy.task.gym_config import GymEnvConfig  # noqa: E402
from policy.task.masks import grasp_mask, push_mask  # noqa: E402
from policy.task.rewards import make_push_reward  # noqa: E402
from policy.task.scenes_file import SAMPLE, load_scenes  # noqa: E402

IDS = list(gym_env.ENV_IDS)
SMALL = {"map_size": 64, "action_grid": 16}


@pytest.fixture(scope="module")
def plain():
    """A PushGraspEnv to compare with (the simulator's push reward; no PR-Net)."""
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), GymEnvConfig(reward="ground_truth").env_config(),
                       make_push_reward("ground_truth"))
    sim.close()


def make(env_id="chid/PushGrasp-v0", **kwargs):
    return gym.make(env_id, **{"reward": "ground_truth", **kwargs}).unwrapped


def scene(*objects):
    """A hand-made scene of (kind, (x, y) offset from the table's centre in m) objects: the spec
    and its poses."""
    from chid.workspace import Workspace

    cat, centre = load_catalogue(None), Workspace().center
    spec = SceneSpec("easy", tuple(centre), tuple(
        ObjectSpec(cat.index(kind), (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), 0.0, 0.0, 0.0)
        for kind, _ in objects))
    return {"scene_spec": spec, "poses": [(*(centre + np.asarray(off)), 0.0) for _, off in objects]}


def test_importing_registers_the_three_ids_with_their_spaces():
    assert all(i in gym.registry for i in IDS)
    push, grasp, both = (make(i, **SMALL) for i in IDS)
    assert push.action_space.n == grasp.action_space.n == 16 * 16 * 16
    assert both.action_space.n == 2 * 16 * 16 * 16 and both.codec.shape == (2, 16, 16, 16)
    spaces = both.observation_space.spaces
    assert set(spaces) == {"color", "depth", "phase"} and set(push.observation_space.spaces) == {
        "color", "depth"}
    assert spaces["color"].shape == (64, 64, 3) and spaces["color"].dtype == np.uint8
    assert spaces["depth"].shape == (64, 64) and spaces["depth"].dtype == np.float32
    assert spaces["depth"].high.max() == pytest.approx(0.4)     # m above the table
    assert push.config.split == "train" and push.config.objects == (3, 6)
    assert both.config.split == "test" and both.config.objects == (3, 8)
    for env in (push, grasp, both):
        env.close()


def test_keywords_are_json_and_rebuild_the_environment():
    env = gym.make("chid/Push-v0", reward="ground_truth", objects=[4, 5], difficulty="easy",
                   task_config={"rewards": {"no_change": -0.5}}, **SMALL)
    kwargs = json.loads(json.dumps(env.spec.kwargs))
    again = gym.make("chid/Push-v0", **kwargs)
    assert again.unwrapped.config == env.unwrapped.config
    assert env.unwrapped.task.config.rewards.no_change == -0.5
    assert env.unwrapped.task.config.split == "train"
    env.close(), again.close()
    with pytest.raises(ValueError, match="unknown keywords \\['rewrad'\\]; known: .*'reward'"):
        gym.make("chid/Push-v0", rewrad="final")
    with pytest.raises(ValueError, match="unknown reward 'local'.*unknown stop 'learned'"):
        gym.make("chid/Push-v0", reward="local", stop="learned")
    with pytest.raises(ValueError, match="may not set \\['max_actions'\\]"):
        gym.make("chid/Push-v0", task_config={"max_actions": 3})


@pytest.mark.slow
def test_a_prnet_checkpoint_of_ones_own_is_the_push_reward(one_thread):
    from prnet.shipped import shipped_checkpoint

    path = str(shipped_checkpoint())      # any prnet-train checkpoint; the shipped one is at hand
    env = gym.make("chid/Push-v0", prnet_checkpoint=path, **SMALL).unwrapped
    assert env.task.push_reward_fn.net.checkpoint == path
    assert json.loads(json.dumps(env.spec.kwargs))["prnet_checkpoint"] == path
    env.close()
    with pytest.raises(ValueError, match="prnet_checkpoint is read by reward 'prnet' only"):
        gym.make("chid/Push-v0", reward="final", prnet_checkpoint=path)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes_with_the_shipped_prnet(env_id, one_thread):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, render_mode="rgb_array", **SMALL)
    assert env.unwrapped.resources()["push_reward"] == "PRNetPushReward"
    check_env(env.unwrapped)
    env.close()


def test_a_seed_and_options_reproduce_pushgraspenv_map_for_map(plain):
    env = make()
    obs, info = env.reset(seed=11, options={"num_objects": 4, "scene": 2})
    ref = plain.reset(11, 4, 2)
    assert np.array_equal(obs["color"], ref.color) and np.array_equal(obs["depth"], ref.depth)
    assert obs["depth"].dtype == np.float32 and info["scene"] == 2
    # seed alone: scene 0, 1, ... of the seed, n drawn from np_random
    obs, info = env.reset(seed=11)
    n0 = info["num_objects"]
    obs1, info1 = env.reset()
    assert info1["scene"] == 1 and 3 <= info1["num_objects"] <= 8
    assert np.array_equal(obs1["depth"], plain.reset(11, info1["num_objects"], 1).depth)
    again, info = env.reset(seed=11)
    assert info["num_objects"] == n0
    assert np.array_equal(again["depth"], plain.reset(11, n0, 0).depth)
    # at a smaller map size the observation is the task's maps area-resized
    small = make(map_size=56)
    obs, _ = small.reset(seed=11, options={"num_objects": 4, "scene": 2})
    ref = plain.reset(11, 4, 2)
    assert obs["depth"].shape == (56, 56)
    assert np.allclose(obs["depth"], ref.depth.reshape(56, 4, 56, 4).mean(axis=(1, 3)), atol=1e-6)
    env.close(), small.close()


def test_a_scene_file_scene_plays_from_its_poses(plain):
    env = make()
    scenes = load_scenes(SAMPLE).scenes
    obs, info = env.reset(options={"scene_spec": scenes[1]})
    ref = plain.reset_to(scenes[1].spec(plain.catalogue), scenes[1].poses())
    assert np.array_equal(obs["depth"], ref.depth) and info["num_objects"] == 4
    assert info["scene"] == -1
    entry = json.loads(SAMPLE.read_text())["scenes"][1]        # a file's entry, as JSON
    assert np.array_equal(env.reset(options={"scene_spec": entry})[0]["depth"], ref.depth)
    with pytest.raises(ValueError, match="choose a seeded scene"):
        env.reset(options={"scene_spec": entry, "scene": 0})
    with pytest.raises(ValueError, match="unknown reset options \\['n'\\]"):
        env.reset(options={"n": 3})
    env.close()


def test_simulator_truth_only_when_asked():
    env = make(privileged_info=True)
    obs, info = env.reset(seed=2, options={"num_objects": 3, "scene": 0})
    assert np.array_equal(obs["seg"], env.task.observation.seg)
    assert obs["score"].dtype == np.float32 and obs["score"][0] == pytest.approx(info["score"])
    assert obs in env.observation_space
    plain_obs, _ = make().reset(seed=2, options={"num_objects": 3, "scene": 0})
    assert set(plain_obs) == {"color", "depth", "phase"}
    env.close()


def test_masks_are_eq1_masks_over_every_heading():
    env = make()
    _, info = env.reset(seed=3, options={"num_objects": 4, "scene": 0})
    depth, cfg = env.task.observation.depth, env.task.config
    pushes = push_mask(depth, cfg.masks, cfg.push, workspace=env.sim.workspace)
    grasps = grasp_mask(depth, cfg.masks)
    mask = info["action_mask"]
    assert mask.dtype == np.int8 and mask.shape == (env.action_space.n,)
    assert np.array_equal(env.action_masks(), mask.astype(bool))
    layout = mask.reshape(env.codec.shape)
    # in the push phase both kinds: the first grasp ends it
    assert info["phase"] == PUSH and (layout[0] == pushes).all() and (layout[1] == grasps).all()
    index = int(np.flatnonzero(layout[1].ravel())[0]) + layout[0].size
    _, _, _, _, info = env.step(index)
    assert info["phase"] == GRASP and info["grasps"] == 1
    layout = info["action_mask"].reshape(env.codec.shape)
    assert not layout[0].any() and (layout[1] == grasp_mask(env.task.observation.depth,
                                                            cfg.masks)).all()
    env.close()


def test_an_action_outside_the_mask_runs_and_is_flagged_unless_strict():
    for strict in (False, True):
        env = make("chid/Push-v0", strict_masks=strict)
        _, info = env.reset(seed=4, options={"num_objects": 3, "scene": 0})
        outside = int(np.flatnonzero(info["action_mask"] == 0)[0])
        inside = int(np.flatnonzero(info["action_mask"])[0])
        if strict:
            with pytest.raises(ValueError, match="outside the action mask"):
                env.step(outside)
            assert env.task.actions == 0        # nothing ran
            assert not env.step(inside)[4]["outside_mask"]
        else:
            _, _, _, _, info = env.step(outside)
            assert info["outside_mask"] and info["action"] == env.codec.decode(outside)
            assert env.task.actions == 1
        env.close()


def test_terminated_for_an_empty_table_and_the_mask_never_empty():
    env = make("chid/Grasp-v0")
    _, info = env.reset(options=scene(("tuna_can", (0.0, 0.0))))
    assert info["phase"] == GRASP and not info["is_success"]
    row, col = np.argwhere(env.task.observation.seg == 1).mean(axis=0).round().astype(int)
    _, reward, terminated, truncated, info = env.step(env.encode(Action(GRASP, (row, col), 0)))
    assert env.last_result.info["success"] and info["lifted"] == 1 and reward > 1.0
    assert terminated and not truncated and info["reason"] == "empty" and info["is_success"]
    # nothing left to mask: every grasp is allowed rather than none
    assert info["mask_fallback"] and info["action_mask"].all()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.close()


def test_terminated_for_a_push_out():
    env = make("chid/Push-v0")
    env.reset(options=scene(("tuna_can", (0.34, 0.0))))      # 5 cm from the table's +x edge
    start = env.sim.workspace.world_to_pixel(env.sim.workspace.center + [0.28, 0.0])
    _, reward, terminated, truncated, info = env.step(env.encode(Action(PUSH, tuple(start), 0)))
    assert terminated and not truncated and info["reason"] == "push-out" and reward == -5.0
    assert not info["is_success"]
    env.close()


def test_truncated_by_the_budget_the_stop_and_no_change():
    far = scene(("tuna_can", (-0.2, 0.0)), ("tuna_can", (0.0, 0.0)), ("tuna_can", (0.2, 0.0)))
    nowhere = Action(PUSH, (5, 5), 0)         # a push far from every object
    # separated from the start: policy-train's stop lets one push through, then ends the episode
    env = make("chid/Push-v0")
    _, info = env.reset(options=far)
    assert info["separated"] and info["is_success"]
    _, reward, terminated, truncated, info = env.step(env.encode(nowhere))
    assert truncated and not terminated and info["reason"] == "stop" and reward == -0.1
    env.close()
    # the protocol's episode: the push phase is over before it starts
    env = make()
    assert env.reset(options=far)[1]["phase"] == GRASP
    env.close()
    # no stop: the budget (2 pushes per object)
    env = make("chid/Push-v0", stop="none")
    env.reset(options=far)
    ends = [env.step(env.encode(nowhere))[2:4] for _ in range(6)]
    assert ends == [(False, False)] * 5 + [(False, True)]
    env.close()
    # PushGraspEnv's no-change limit
    env = make("chid/Push-v0", stop="none", task_config={"no_change_limit": 1})
    env.reset(options=far)
    assert env.step(env.encode(nowhere))[3] is False
    _, _, terminated, truncated, info = env.step(env.encode(nowhere))
    assert truncated and not terminated and info["reason"] == "no-change"
    env.close()


def test_render_draws_the_last_action_and_close_twice():
    env = make("chid/Push-v0", render_mode="rgb_array")
    env.reset(seed=5, options={"num_objects": 3, "scene": 0})
    first = env.render()
    assert first.shape == (448, 448, 3) and first.dtype == np.uint8
    assert np.array_equal(first[::2, ::2], env.task.observation.color)   # nothing drawn yet
    env.step(env.encode(Action(PUSH, (5, 5), 0)))
    drawn = env.render()
    under = env.task.observation.color[4:7, 5:45].repeat(2, 0).repeat(2, 1)
    assert (drawn[8:14, 10:90] != under).any()          # the arrow along row 5 from col 5
    assert make("chid/Push-v0").render() is None
    env.close()
    env.close()


@pytest.mark.slow
def test_two_async_workers_each_with_their_own_client_and_prnet(one_thread):
    import os

    kwargs = {"torch_threads": 1, **SMALL}
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("policy.task.gym_env:chid/Push-v0", **kwargs)] * 2)
    try:
        workers = envs.call("resources")
        assert len({w["pid"] for w in workers} | {os.getpid()}) == 3
        assert all(w["torch_threads"] == 1 and w["push_reward"] == "PRNetPushReward"
                   for w in workers)
        obs, infos = envs.reset(seed=0)
        assert obs["color"].shape == (2, 64, 64, 3) and infos["action_mask"].shape == (2, 4096)
        # worker 0 plays what one environment seeded 0 plays
        single = gym.make("chid/Push-v0", **kwargs).unwrapped
        one, one_info = single.reset(seed=0)
        assert np.array_equal(obs["depth"][0], one["depth"])
        rng, ended = np.random.default_rng(0), np.zeros(2, bool)
        for _ in range(4):
            actions = np.array([rng.choice(np.flatnonzero(m)) for m in infos["action_mask"]])
            assert np.array_equal(infos["action_mask"][0], one_info["action_mask"])
            obs, rewards, terminated, truncated, infos = envs.step(actions)
            one, reward, *_, one_info = single.step(int(actions[0]))
            assert rewards.shape == (2,) and rewards[0] == reward
            ended |= terminated | truncated
            if ended[0]:
                break
        single.close()
    finally:
        envs.close()


@pytest.mark.slow
@pytest.mark.parametrize("n, k", [(4, 0), (6, 1)])
def test_a_seeded_episode_plays_as_policy_eval_plays_it(n, k, one_thread):
    """The protocol's episode (n, k) through policy-eval's episode function and through the
    adapter, the heuristic agent choosing: the same actions, observations and rewards."""
    from policy.agents.registry import make_policy
    from policy.evaluation.protocol import EvalConfig, play_episode, policy_rng

    config = EvalConfig(policy="heuristic", objects=(n, n), scenes_per_n=1, seed=5, reward="prnet")
    evaluated = []

    class Recording(PushGraspEnv):
        def step(self, action):
            result = super().step(action)
            o = result.observation
            evaluated.append((action, o.color, o.depth, result.reward))
            return result

    sim = Simulation()
    env_cfg = config.env_config()
    reference = Recording(sim, load_catalogue(None), env_cfg, make_push_reward("prnet"))
    row, _ = play_episode(reference, make_policy("heuristic", env=env_cfg, workspace=sim.workspace),
                          config, n, k)
    sim.close()

    env = gym.make("chid/PushGrasp-v0", max_pushes=config.max_pushes,
                   grasps_per_object=config.grasps_per_object).unwrapped
    _, info = env.reset(seed=config.seed, options={"num_objects": n, "scene": k})
    agent = make_policy("heuristic", env=env.task.config, workspace=env.sim.workspace)
    agent.reset(policy_rng(config.seed, n, k))
    played, done = [], False
    while not done:
        action = agent.select(env.task.observation, info["phase"])
        if action is None and info["phase"] == PUSH:    # the agent declines: on to the grasps
            action = agent.select(env.task.observation, GRASP)
        if action is None:
            break
        obs, reward, terminated, truncated, info = env.step(env.encode(action))
        assert not info["outside_mask"]
        played.append((action, obs["color"], obs["depth"], reward))
        done = terminated or truncated
    env.close()

    assert len(played) == len(evaluated) == row["pushes"] + row["grasp_attempts"] > n
    for (a, color, depth, reward), (b, color_b, depth_b, reward_b) in zip(played, evaluated):
        assert a == b and reward == reward_b
        assert np.array_equal(color, color_b) and np.array_equal(depth, depth_b)
    pushes = [r for a, *_, r in played if a.kind == PUSH]
    assert info["pushes"] == row["pushes"] and sum(pushes) == pytest.approx(row["push_reward"])
    assert info["separated"] == row["separated"]
    assert info["reason"] == (row["end"] or "budget")    # the grasp budget is the adapter's own end


@pytest.mark.slow
def test_maskable_ppo_gets_the_rewards_and_masks_the_env_returns(one_thread):
    """A few hundred steps of sb3-contrib's MaskablePPO on chid/Push-v0 with the shipped PR-Net:
    what it stores and acts on is what the environment returned."""
    sb3_contrib = pytest.importorskip("sb3_contrib", reason="the rl extra is not installed")
    from stable_baselines3.common.callbacks import BaseCallback

    class Returned(gym.Wrapper):
        """Each step's reward and end, and the mask of the state each action was chosen in."""

        def __init__(self, env):
            super().__init__(env)
            self.rewards, self.masks, self.truncated, self.outside = [], [], [], []

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self.mask = info["action_mask"]
            return obs, info

        def step(self, action):
            self.masks.append(self.mask)
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.rewards.append(reward)
            self.truncated.append(truncated and not terminated)
            self.outside.append(info["outside_mask"])
            self.mask = info["action_mask"]
            return obs, reward, terminated, truncated, info

    class Received(BaseCallback):
        """What MaskablePPO got from its VecEnv at each step, and its rollout buffers."""

        def _on_training_start(self):
            self.rewards, self.masks, self.buffers = [], [], []

        def _on_step(self):
            self.rewards.append(float(self.locals["rewards"][0]))
            self.masks.append(np.asarray(self.locals["action_masks"][0], bool))
            return True

        def _on_rollout_end(self):
            b = self.model.rollout_buffer
            self.buffers.append((b.rewards[:, 0].copy(), b.action_masks[:, 0].astype(bool)))

    env = Returned(gym.make("chid/Push-v0", map_size=64, action_grid=8))
    received = Received()
    model = sb3_contrib.MaskablePPO("MultiInputPolicy", env, n_steps=64, batch_size=32,
                                    n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=256, callback=received)
    steps = len(env.rewards)
    assert steps == len(received.rewards) == 256 and len(received.buffers) == 4
    assert np.array_equal(received.rewards, np.float32(env.rewards))   # VecEnvs hold float32
    assert all(np.array_equal(m, e.astype(bool)) for m, e in zip(received.masks, env.masks))
    assert not any(env.outside)                                        # it acted inside them
    stored_rewards = np.concatenate([r for r, _ in received.buffers])
    stored_masks = np.concatenate([m for _, m in received.buffers])
    assert np.array_equal(stored_masks, np.stack(env.masks).astype(bool))
    # a truncated step's stored reward also holds SB3's bootstrap, gamma * V(last state)
    kept = ~np.array(env.truncated)
    assert np.array_equal(stored_rewards[kept], np.float32(env.rewards)[kept])
    assert len(set(env.rewards)) >= 3 and any(env.truncated)      # PR-Net's +-0.5 and -0.1
    env.close()


# --- the page ----------------------------------------------------------------------------------

DOC = Path(__file__).parents[2] / "docs" / "environment.md"


def test_the_page_names_every_keyword():
    import dataclasses

    table = DOC.read_text().split("### Keywords", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip(" `") for line in table.splitlines() if line.startswith("| `")}
    assert rows == {f.name for f in dataclasses.fields(GymEnvConfig)}


@pytest.mark.slow
@pytest.mark.parametrize("block", range(2))
def test_the_pages_examples_run_as_written(block, tmp_path):
    """Each ```python block of docs/environment.md, verbatim, in a fresh interpreter."""
    import os
    import re
    import subprocess
    import sys

    pytest.importorskip("sb3_contrib", reason="the rl extra is not installed")
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 2
    done = subprocess.run([sys.executable, "-c", blocks[block]], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert re.fullmatch(r"\d+ pushes, .*\n", done.stdout)
