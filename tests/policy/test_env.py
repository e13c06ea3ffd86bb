"""The environment and the grasp primitive in PyBullet: small scenes, few steps."""
import numpy as np
import pytest

from chid.catalogue import load_catalogue
from chid.scenes import ObjectSpec, SceneSpec
from chid.sim import Simulation
from policy.actions import GRASP, PUSH, Action
from policy.env import EnvConfig, PushGraspEnv
from policy.grasp import GraspConfig, plan_grasp
from policy.grasp_trials import run_trials
from policy.masks import object_mask
from policy.nms import nms_confidence


@pytest.fixture(scope="module")
def env():
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), EnvConfig(max_actions=3))
    sim.close()


def load(env, *objects):
    """Load a hand-made scene of (kind name, xy offset from the centre (m), yaw) objects."""
    cat, ws = env.catalogue, env.sim.workspace
    spec = SceneSpec("easy", tuple(ws.center), tuple(
        ObjectSpec(cat.index(name), (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), yaw, 0.0, 0.0)
        for name, _, yaw in objects))
    env.sim.reset()
    for o, (_, off, _) in zip(spec.objects, objects):
        env.sim.spawn(cat.kinds[o.kind], o.scale, o.color, ws.center + np.asarray(off), o.yaw)
    assert env.sim.settle()
    from chid.observation import SceneObserver
    from policy.grasp import ParallelJawGripper
    env.spec, env.observer = spec, SceneObserver(env.sim, spec, cat, ws)
    env.gripper = ParallelJawGripper(env.sim, env.config.grasp)
    env.actions = env.no_change = 0
    env.done = False
    env.observation = env._observe()
    return env.observation


def centre_pixel(obs, i):
    return tuple(int(v) for v in np.rint(np.argwhere(obs.seg == i + 1).mean(axis=0)))


def test_reset_is_reproducible_from_seeds(env):
    a = env.reset(7, 3, 1)
    seed = env.seed
    b = env.reset(7, 3, 1)
    assert env.seed == seed and np.array_equal(a.depth, b.depth) and a.num_objects == 3
    c = env.reset(7, 3, 2)
    assert not np.array_equal(a.depth, c.depth)


def test_grasp_of_an_isolated_object_succeeds_and_removes_it(env):
    obs = load(env, ("juice_box", (0.0, 0.0), 0.0), ("tuna_can", (0.2, 0.0), 0.0))
    # the juice box is 6.3 x 4 cm, long along x: the jaw closes along y (index 8 = 90 deg)
    step = env.step(Action(GRASP, centre_pixel(obs, 0), 8))
    assert step.info["success"] and step.info["lifted"] == (0,)
    assert step.reward == pytest.approx(1.5 - 0.02 * step.info["dtheta"]) and step.info["dtheta"] < 5
    assert step.observation.num_objects == 1 and len(env.sim.bodies) == 1
    assert not (step.observation.seg == 2).any()     # the tuna can is object 0 now


def test_grasp_with_a_neighbour_under_a_finger_fails(env):
    obs = load(env, ("juice_box", (0.0, -0.03), 0.0), ("tissue_box", (0.0, 0.0575), 0.0))
    # 1 cm apart along y; the jaw along y at the juice box's centre opens to its extent plus
    # 1.5 cm, so one finger comes down on the 12.5 cm tissue box, 2 cm above the juice box
    pixel = centre_pixel(obs, 0)
    pi = nms_confidence(GRASP, object_mask(obs.depth), [pixel])[0]
    assert pi[8] < 0.5 < pi[0]                       # PolicyNMS suppresses it ...
    step = env.step(Action(GRASP, pixel, 8))
    assert not step.info["success"] and not step.info["reached"] and step.reward <= 0
    assert step.observation.num_objects == 2         # ... and executed, it fails


@pytest.mark.parametrize("kind", [k.name for k in load_catalogue(None).in_split("test")] + ["sponge"])
def test_isolated_objects_of_every_test_kind_are_lifted(env, kind):
    """Two random yaws and sizes per kind, grasped at the mask centre across the short axis."""
    assert [t.reason for t in run_trials(env, kind, trials=2)] == ["ok", "ok"]


def test_grasp_plan_opens_to_the_object_and_reaches_below_its_top():
    depth = np.zeros((60, 60), np.float32)
    depth[20:40, 25:35] = 0.1                        # 10 px (3.5 cm) wide along cols, 10 cm tall
    cfg = GraspConfig()
    plan = plan_grasp(depth, depth > 0.013, (30, 30), 0.0, 0.0035, cfg)   # jaw along +x (cols)
    assert plan.top == pytest.approx(0.1) and plan.approach_top == pytest.approx(0.1)
    assert plan.open_half_width == pytest.approx(5.5 * 0.0035 + cfg.open_margin)
    assert cfg.finger_reach == pytest.approx(0.09)   # the fingertips go to 1 cm above the table
    wide = plan_grasp(depth, depth > 0.013, (30, 30), np.pi / 2, 0.0035, cfg)  # along the 7 cm side
    assert wide.open_half_width == pytest.approx(10.5 * 0.0035 + cfg.open_margin)


def test_push_steps_and_the_action_budget(env):
    obs = env.reset(0, 3, 0)
    rows, cols = np.nonzero(obs.seg == 1)
    left = (int(rows.mean()), int(cols.min()) - 6)      # in the push band, pushing along +x
    step = env.step(Action(PUSH, left, 0))
    assert step.info["outcome"] in ("done", "blocked", "moving") and not step.done
    assert step.reward in (-0.1, 0.5, -0.5, -5.0)
    env.step(Action(PUSH, (5, 5), 0))                    # far from everything: no change
    last = env.step(Action(PUSH, (5, 5), 0))
    assert last.reward == -0.1 and last.done and last.info["reason"] == "budget"
    with pytest.raises(RuntimeError):
        env.step(Action(PUSH, (5, 5), 0))
    with pytest.raises(ValueError):
        Action("poke", (0, 0), 0)
