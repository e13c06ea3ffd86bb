"""The grasp primitive (policy/task/grasp.py): the plan from the depth-state-map on known
geometry, the config's checks, and the simulated gripper lifting every test kind."""
import numpy as np
import pytest

from chid.catalogue import load_catalogue
from chid.sim import Simulation
from policy.evaluation.grasp_trials import run_trials
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.grasp import GraspConfig, opening_px, plan_grasp

RES = 0.0035                                        # m per pixel, the default workspace's
CFG = GraspConfig()
MARGIN_PX = CFG.open_margin / RES                   # 1.5 cm = 4.29 px each side


def block(depth, r0, r1, c0, c1, h):
    """``depth`` with a block ``h`` m tall over rows r0..r1-1 and cols c0..c1-1; its object mask."""
    depth = depth.copy()
    depth[r0:r1, c0:c1] = h
    return depth, depth > 0.013


BAR, BAR_MASK = block(np.zeros((60, 60), np.float32), 20, 40, 25, 35, 0.1)  # 10 x 20 px, 10 cm tall


def test_grasp_plan_opens_to_the_object_and_reaches_below_its_top():
    plan = plan_grasp(BAR, BAR_MASK, (30, 30), 0.0, RES, CFG)   # jaw along +x (cols)
    assert plan.top == pytest.approx(0.1) and plan.approach_top == pytest.approx(0.1)
    assert plan.open_half_width == pytest.approx(5.5 * RES + CFG.open_margin)
    assert CFG.finger_reach == pytest.approx(0.09)   # the fingertips go to 1 cm above the table
    wide = plan_grasp(BAR, BAR_MASK, (30, 30), np.pi / 2, RES, CFG)  # along the 7 cm side
    assert wide.open_half_width == pytest.approx(10.5 * RES + CFG.open_margin)


def test_the_opening_reaches_the_farther_end_of_the_object_along_the_jaw_line():
    # a 21 px square centred on the pixel: 10 px to each face, its half diagonal 10 sqrt(2) =
    # 14.1 px, whose last mask pixel on the ray (rounded to the grid) is 14 px out
    _, square = block(np.zeros((61, 61), np.float32), 20, 41, 20, 41, 0.05)
    angles = np.array([0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4])
    np.testing.assert_allclose(opening_px(square, [(30, 30)] * 4, angles, RES),
                               np.array([10.5, 14.5, 10.5, 14.5]) + MARGIN_PX)
    # the bar's centre is half a pixel off: 4 px to one face along x, 5 to the other
    assert opening_px(BAR_MASK, [(30, 30)], [0.0], RES) == pytest.approx(5.5 + MARGIN_PX)
    # a grasp point 3 px off the bar: the jaw opens across the gap and the whole bar (t = 3..12)
    assert opening_px(BAR_MASK, [(30, 22)], [0.0], RES) == pytest.approx(12.5 + MARGIN_PX)
    # opening_px is the opening plan_grasp plans, for each (pixel, heading) pair
    pixels, headings = [(30, 30), (30, 30), (30, 22)], [0.0, np.pi / 2, 0.0]
    planned = [plan_grasp(BAR, BAR_MASK, p, a, RES, CFG).open_half_width / RES
               for p, a in zip(pixels, headings)]
    np.testing.assert_allclose(opening_px(BAR_MASK, pixels, headings, RES, CFG), planned)


def test_the_opening_stays_within_the_stroke():
    small = np.zeros((60, 60), bool)
    small[29:32, 29:32] = True                       # 1.5 px + 1.5 cm: less than the 3 cm minimum
    assert opening_px(small, [(30, 30)], [0.0], RES) == pytest.approx(
        CFG.min_open_half_width / RES)
    wall = np.ones((60, 60), bool)                   # wider than the stroke: the full 7 cm = 20 px
    assert opening_px(wall, [(30, 30)], [0.0], RES) == pytest.approx(CFG.open_half_width / RES)
    assert opening_px(BAR_MASK, [(30, 18)], [0.0], RES) == pytest.approx(20.0)   # 16.5 px + margin


def test_a_neighbour_across_a_gap_widens_nothing_but_is_cleared_on_the_way_down():
    # a 15 cm neighbour 2 px beyond the bar's +x face: not on the bar's run of mask pixels, so the
    # opening and the top are the bar's; it lies within the open fingers' reach, so the descent
    # starts above it
    apart, apart_mask = block(BAR, 20, 40, 37, 45, 0.15)
    plan = plan_grasp(apart, apart_mask, (30, 30), 0.0, RES, CFG)
    assert plan.open_half_width == pytest.approx(5.5 * RES + CFG.open_margin)
    assert plan.top == pytest.approx(0.1) and plan.approach_top == pytest.approx(0.15)
    # touching it, the two are one run: the jaw opens over both (to col 44, 14 px out) and the
    # top is the neighbour's
    touching, touching_mask = block(BAR, 20, 40, 35, 45, 0.15)
    plan = plan_grasp(touching, touching_mask, (30, 30), 0.0, RES, CFG)
    assert plan.open_half_width == pytest.approx(14.5 * RES + CFG.open_margin)
    assert plan.top == pytest.approx(0.15)
    # across the bar (along y) the neighbour is off the jaw line but within reach: it sets only
    # the approach
    across = plan_grasp(apart, apart_mask, (30, 30), np.pi / 2, RES, CFG)
    assert across.top == pytest.approx(0.1) and across.approach_top == pytest.approx(0.15)
    assert across.open_half_width == pytest.approx(10.5 * RES + CFG.open_margin)


@pytest.mark.parametrize("field, value, message", [
    ("open_half_width", 0.0, "must be positive"),
    ("grip_force", -1.0, "must be positive"),
    ("min_open_half_width", 0.08, "min_open_half_width <= open_half_width"),
    ("success_height", 0.2, "success_height < lift_height"),
    ("solver_iterations", 0, "solver_iterations must be at least 1"),
])
def test_grasp_config_refuses_impossible_values(field, value, message):
    with pytest.raises(ValueError, match=message):
        GraspConfig(**{field: value})


@pytest.fixture(scope="module")
def env():
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), EnvConfig(max_actions=3))
    sim.close()


@pytest.mark.slow
@pytest.mark.parametrize("kind", [k.name for k in load_catalogue(None).in_split("test")] + ["sponge"])
def test_isolated_objects_of_every_test_kind_are_lifted(env, kind):
    """Two random yaws and sizes per kind, grasped at the mask centre across the short axis."""
    assert [t.reason for t in run_trials(env, kind, trials=2)] == ["ok", "ok"]
