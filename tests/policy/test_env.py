"""The environment in PyBullet: small scenes, few steps (the grasp primitive alone:
test_grasp.py)."""
import numpy as np
import pytest

from chid.catalogue import load_catalogue
from chid.scenes import ObjectSpec, SceneSpec
from chid.sim import Simulation
from policy.task.actions import GRASP, PUSH, Action
from policy.task.env import EnvConfig, PushGraspEnv
from policy.cli.grasp_trials import grasp_trials_main
from policy.task.masks import object_mask
from policy.task.nms import nms_confidence


@pytest.fixture(scope="module")
def env():
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), EnvConfig(max_actions=3))
    sim.close()


def scene(env, *objects):
    """A hand-made scene of (kind name, xy offset from the centre (m), yaw) objects: its spec and
    the (x, y, yaw) poses for ``env.reset_to``."""
    cat, ws = env.catalogue, env.sim.workspace
    spec = SceneSpec("easy", tuple(ws.center), tuple(
        ObjectSpec(cat.index(name), (1.0, 1.0, 1.0), (0.5, 0.5, 0.5), yaw, 0.0, 0.0)
        for name, _, yaw in objects))
    return spec, [(*(ws.center + np.asarray(off)), yaw) for _, off, yaw in objects]


def load(env, *objects):
    """Start an episode on a hand-made scene (see :func:`scene`)."""
    return env.reset_to(*scene(env, *objects))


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


def test_reset_to_places_objects_at_given_poses(env):
    obs = load(env, ("juice_box", (0.1, -0.05), 0.0), ("tuna_can", (-0.1, 0.0), 0.0))
    poses = env.sim.poses()
    centre = env.sim.workspace.center
    np.testing.assert_allclose(poses[:, :2], [centre + (0.1, -0.05), centre + (-0.1, 0.0)], atol=1e-3)
    assert obs.num_objects == 2 and obs.score == 1.0 and env.seed is None and not env.done
    spec, _ = scene(env, ("juice_box", (0.0, 0.0), 0.0))
    with pytest.raises(ValueError, match="poses must be 1"):
        env.reset_to(spec, [(0.5, 0.0, 0.0), (0.6, 0.0, 0.0)])
    with pytest.raises(ValueError, match="mapped table"):
        env.reset_to(spec, [(2.0, 0.0, 0.0)])
    two, _ = scene(env, ("juice_box", (0.0, 0.0), 0.0), ("juice_box", (0.0, 0.0), 0.0))
    with pytest.raises(ValueError, match="overlap"):           # one inside the other
        env.reset_to(two, [(*centre, 0.0), (*centre, 0.0)])


def test_a_push_from_a_free_start_moves_the_object(env):
    obs = load(env, ("tissue_box", (0.0, 0.0), 0.0))
    rows, cols = np.nonzero(obs.seg == 1)
    left = (int(rows.mean()), int(cols.min()) - 6)   # 6 px (2.1 cm) left of the box, in the band
    x0 = env.sim.poses()[0, 0]
    step = env.step(Action(PUSH, left, 0))           # along +x, into the box
    assert step.info["outcome"] == "done" and step.info["pushed"] == 0 and step.info["changed"]
    # the pusher's front starts 1.1 cm from the box and travels 15 cm; the box slides on a little
    assert 0.10 < env.sim.poses()[0, 0] - x0 < 0.17
    assert step.reward == -0.5      # changed, but a lone object's S is 1 already: it cannot rise
    assert not step.done and step.info["reason"] == ""


def test_a_small_object_pushed_away_is_a_change(env):
    """A juice box (18 x 12 px) moved by 14 cm changes about 430 px: the released rule (more
    than 580 px) read it as no change; the area rule (more than 65 px) sees it."""
    obs = load(env, ("juice_box", (0.0, 0.0), 0.0))
    rows, cols = np.nonzero(obs.seg == 1)
    x0 = env.sim.poses()[0, 0]
    step = env.step(Action(PUSH, (int(rows.mean()), int(cols.min()) - 6), 0))
    assert step.info["outcome"] == "done" and 0.10 < env.sim.poses()[0, 0] - x0 < 0.17
    changed = np.abs(step.observation.depth - obs.depth)
    assert 65 < np.count_nonzero((changed >= 0.02) & (changed <= 0.3)) < 580
    assert step.info["changed"] and step.reward == -0.5   # a lone object's S cannot rise


def test_a_grasp_of_a_small_object_is_a_change(env):
    obs = load(env, ("juice_box", (0.0, 0.0), 0.0))
    step = env.step(Action(GRASP, centre_pixel(obs, 0), 8))      # jaw along y, across its 4 cm
    assert step.info["success"] and step.info["changed"]


@pytest.mark.slow
def test_push_mask_starts_are_not_blocked_on_packed_scenes(env):
    """Starts drawn from the policy's push mask, turned to random directions, on packed scenes
    of 6 training objects: the pusher placed there (as chid.sim.Simulation.push places it)
    overlaps no object (measured: 3 of 200, residue not traced to the band's distance: an inner
    edge 1 px farther out blocks as often); from chid's released band (4-7 px out) about one
    start in eight does (26 of 200)."""
    from chid.push import push_band_mask
    from chid.sim import pb
    from policy.task.actions import action_angle
    from policy.task.masks import push_mask

    sim, rng = env.sim, np.random.default_rng(0)
    train = PushGraspEnv(sim, env.catalogue, EnvConfig(split="train"))
    z = sim.workspace.z_min + sim.physics.pusher_clearance + sim.physics.pusher_half_extents[2]
    blocked = {"policy": 0, "released": 0}
    for scene_index in range(4):
        obs = train.reset(3, 6, scene_index)
        bands = {"policy": push_mask(obs.depth),
                 "released": push_band_mask(object_mask(obs.depth), 7, 15)}
        for name, band in bands.items():
            starts = np.argwhere(band)
            for r, c in starts[rng.choice(len(starts), 50)]:
                x, y = sim.workspace.pixel_to_world(r, c)
                yaw = float(action_angle(PUSH, rng.integers(16)))
                pb.resetBasePositionAndOrientation(sim.pusher, [x, y, z], pb.getQuaternionFromEuler(
                    [0, 0, yaw]), physicsClientId=sim.client)
                pb.performCollisionDetection(physicsClientId=sim.client)
                blocked[name] += any(pb.getClosestPoints(sim.pusher, b, 0.0, physicsClientId=sim.client)
                                     for b in sim.bodies)
        pb.resetBasePositionAndOrientation(sim.pusher, [0, 0, 5], [0, 0, 0, 1],
                                           physicsClientId=sim.client)
    assert blocked["policy"] <= 4 and blocked["released"] >= 16, blocked   # of 200 starts each


def test_a_push_starting_inside_an_object_is_blocked(env):
    obs = load(env, ("juice_box", (0.0, 0.0), 0.0))
    before = env.sim.poses()
    step = env.step(Action(PUSH, centre_pixel(obs, 0), 0))
    assert step.info["outcome"] == "blocked" and step.info["pushed"] == 0
    assert not step.info["changed"] and step.reward == -0.1
    np.testing.assert_allclose(env.sim.poses(), before, atol=1e-6)


def test_push_steps_and_the_action_budget(env):
    env.reset(0, 3, 0)
    for _ in range(2):
        step = env.step(Action(PUSH, (5, 5), 0))     # far from everything: no change
        assert step.info["outcome"] == "done" and step.info["pushed"] is None
        assert step.reward == -0.1 and not step.done
    last = env.step(Action(PUSH, (5, 5), 0))
    assert last.reward == -0.1 and last.done and last.info["reason"] == "budget"
    with pytest.raises(RuntimeError):
        env.step(Action(PUSH, (5, 5), 0))
    with pytest.raises(ValueError):
        Action("poke", (0, 0), 0)


def test_grasp_trials_cli(capsys):
    assert grasp_trials_main(["--trials", "1", "--kinds", "orange"]) == 0
    out = capsys.readouterr().out
    assert "| orange | 1 / 1 |" in out and "| all | 1 / 1 (100.0%) |" in out


@pytest.mark.parametrize("argv, message", [
    (["--trials", "0"], "--trials"),
    (["--seed", "-1"], "--seed"),
    (["--kinds", "anvil"], "unknown kinds ['anvil']"),
    (["--set", "grip_strength=40"], "no field 'grip_strength'"),
    (["--set", "grip_force=strong"], "not a value of grip_force"),
])
def test_grasp_trials_bad_arguments_exit_2(capsys, argv, message):
    assert grasp_trials_main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
