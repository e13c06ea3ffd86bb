"""The gap reader (policy.task.gaps): hand-drawn maps with known gaps, then states of the
simulator whose separation is known."""
import numpy as np
import pytest

from chid.catalogue import load_catalogue
from chid.maps import AMBIENT, DIFFUSE, LIGHT
from chid.scenes import ObjectSpec, SceneSpec
from chid.sim import Simulation
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.gaps import (GapConfig, colour_regions, gaps_separated, object_regions,
                              read_gaps, region_gaps)
from tests.policy.heightmaps import WS, S

RES = WS.resolution          # 3.5 mm per pixel
TABLE = (115, 110, 102)      # chid.geometry.TABLE_COLOR in levels (never read: depth 0 there)


def maps(*boxes):
    """Colour and depth maps of boxes (r0, r1, c0, c1, height m, (R, G, B) in [0, 1]) with flat
    tops, shaded as chid.maps shades an upward face."""
    color = np.empty((S, S, 3), np.uint8)
    color[:] = TABLE
    depth = np.zeros((S, S), np.float32)
    up = AMBIENT + DIFFUSE * LIGHT[2]
    for r0, r1, c0, c1, h, rgb in boxes:
        depth[r0:r1, c0:c1] = h
        color[r0:r1, c0:c1] = np.round(np.asarray(rgb) * up * 255)
    return color, depth


RED, BLUE = (0.8, 0.15, 0.1), (0.15, 0.25, 0.7)


def test_two_boxes_3_cm_apart_read_separated_with_their_gap():
    gap_px = 9                                        # 9 empty pixels: 3.15 cm
    color, depth = maps((100, 130, 60, 90, 0.05, RED),
                        (100, 130, 90 + gap_px, 120 + gap_px, 0.05, BLUE))
    reading = read_gaps(color, depth, GapConfig(cap=0.05))
    assert reading.separated and len(reading.gaps) == 2
    np.testing.assert_allclose(reading.gaps, gap_px * RES)
    assert reading.min_gap == pytest.approx(0.0315)
    np.testing.assert_allclose(read_gaps(color, depth).gaps, GapConfig().cap)   # 3 cm, capped
    # each region is one box, whole
    assert {int(np.count_nonzero(reading.labels == k)) for k in (1, 2)} == {900}
    assert gaps_separated(color, depth)


def test_two_boxes_1_cm_apart_do_not():
    color, depth = maps((100, 130, 60, 90, 0.05, RED), (100, 130, 93, 123, 0.05, BLUE))
    reading = read_gaps(color, depth)
    assert not reading.separated
    np.testing.assert_allclose(reading.gaps, 3 * RES)          # 1.05 cm


def test_touching_boxes_of_two_colours_are_two_regions_0_apart():
    color, depth = maps((100, 130, 60, 90, 0.05, RED), (100, 130, 90, 120, 0.05, BLUE))
    reading = read_gaps(color, depth)
    assert not reading.separated and len(reading.gaps) == 2
    np.testing.assert_array_equal(reading.gaps, [0.0, 0.0])


def test_touching_boxes_of_one_colour_and_two_heights_split_at_the_step():
    color, depth = maps((100, 130, 60, 90, 0.03, RED), (100, 130, 90, 120, 0.08, RED))
    split = read_gaps(color, depth, GapConfig(step_m=0.02))
    assert not split.separated and len(split.gaps) == 2
    np.testing.assert_array_equal(split.gaps, [0.0, 0.0])
    # a step below the threshold leaves one object: what the top view cannot tell apart
    assert read_gaps(color, depth, GapConfig(step_m=0.06)).separated


def test_a_shaded_ball_is_one_region():
    """A ball of 3 cm radius on the table, its colour Lambert-shaded by its normals as
    chid.maps shades a face: the brightness varies from AMBIENT to 1, the colour's direction
    does not."""
    radius_px, centre = 3.0 / 0.35, (112, 112)
    rows, cols = np.mgrid[:S, :S].astype(float)
    x, y = (cols - centre[1]) / radius_px, (rows - centre[0]) / radius_px
    inside = x * x + y * y < 1
    z = np.sqrt(np.clip(1 - x * x - y * y, 0, 1))
    shade = AMBIENT + DIFFUSE * np.clip(x * LIGHT[0] + y * LIGHT[1] + z * LIGHT[2], 0, 1)
    depth = np.where(inside, 0.03 * (1 + z), 0).astype(np.float32)
    color = np.empty((S, S, 3), np.uint8)
    color[:] = TABLE
    color[inside] = np.round(np.asarray(RED) * shade[inside, None] * 255)
    assert np.ptp(color[inside].sum(-1)) > 100                 # the shading is real
    reading = read_gaps(color, depth, GapConfig(step_m=0.01))
    assert reading.separated and len(reading.gaps) == 1
    assert np.count_nonzero(reading.labels) == np.count_nonzero(inside)


def test_a_vessel_with_a_thick_rim_is_one_region():
    """A cup seen from above: a 4 px rim 8 cm up around its floor 1 cm up, one colour. The
    floor lies inside the rim, so the 7 cm step splits nothing."""
    rows, cols = np.mgrid[:S, :S]
    r = np.hypot(rows - 112, cols - 112)
    color, depth = maps()
    depth[r < 14] = 0.08
    depth[r < 10] = 0.01
    up = AMBIENT + DIFFUSE * LIGHT[2]
    color[r < 14] = np.round(np.asarray(BLUE) * up * 255)
    reading = read_gaps(color, depth, GapConfig(step_m=0.01))
    assert reading.separated and len(reading.gaps) == 1


def test_a_dark_object_with_a_lit_and_a_shaded_face_is_one_region():
    dark = np.array((0.12, 0.1, 0.09))
    color, depth = maps((100, 130, 60, 90, 0.05, dark))
    color[100:130, 75:90] = np.round(dark * AMBIENT * 255)    # the face in the shade
    assert len(read_gaps(color, depth).gaps) == 1
    # but a brightness ratio beyond what shading makes is another object
    color[100:130, 75:90] = np.round(dark * 4 * 255)
    assert colour_regions(color, depth).max() == 2 and len(read_gaps(color, depth).gaps) == 2


def test_an_empty_table_reads_separated():
    color, depth = maps()
    reading = read_gaps(color, depth)
    assert reading.separated and reading.gaps.shape == (0,) and not reading.labels.any()


def test_region_gaps_are_capped_and_count_pixels_between_regions():
    labels = np.zeros((S, S), np.int32)
    labels[10:20, 10:20] = 1
    labels[10:20, 25:35] = 2                          # 5 empty pixels after region 1
    labels[150:160, 150:160] = 3                      # far from both
    np.testing.assert_allclose(region_gaps(labels, RES, cap=0.03), [5 * RES, 5 * RES, 0.03])


def test_specks_are_no_region():
    color, depth = maps((100, 130, 60, 90, 0.05, RED), (100, 103, 92, 95, 0.05, BLUE))
    assert object_regions(color, depth).max() == 1   # the 3 x 3 speck is below min_area_px


@pytest.mark.parametrize("bad", [dict(chroma_deg=-1), dict(shade_ratio=0.5), dict(step_m=0),
                                 dict(core_px=-1), dict(min_area_px=0),
                                 dict(clearance=0.04, cap=0.03)])
def test_config_refuses_impossible_values(bad):
    with pytest.raises(ValueError):
        GapConfig(**bad)


# --- the simulator's states -------------------------------------------------------------------

@pytest.fixture(scope="module")
def env():
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), EnvConfig(max_actions=3))
    sim.close()


def place(env, *objects):
    """Start an episode on (kind, x offset from the centre (m), RGB) objects in a row, yaw 0."""
    ws = env.sim.workspace
    spec = SceneSpec("easy", tuple(ws.center), tuple(
        ObjectSpec(env.catalogue.index(kind), (1.0, 1.0, 1.0), rgb, 0.0, 0.0, 0.0)
        for kind, _, rgb in objects))
    return env.reset_to(spec, [(ws.center[0] + dx, ws.center[1], 0.0) for _, dx, _ in objects])


@pytest.mark.parametrize("half", [0.06, 0.0475, 0.04525])
def test_two_boxes_read_as_far_apart_as_the_simulator_measures(env, half):
    """A juice box and a tissue box side by side, about 3 cm (the simulator's clearance: its 2 cm
    cap), 0.4 cm and 0 apart: the top view of two upright boxes reads the gap within a pixel."""
    obs = place(env, ("juice_box", -half, RED), ("tissue_box", half, BLUE))
    reading = read_gaps(obs.color, obs.depth)
    assert len(reading.gaps) == 2
    assert reading.separated == (obs.score == 1.0)
    if obs.score < 1:
        np.testing.assert_allclose(reading.gaps, obs.clearance, atol=RES)


@pytest.mark.parametrize("n", [3, 5, 8])
def test_packed_seeded_scenes_read_not_separated(env, n):
    obs = env.reset(9, n, 0)                          # a fresh seed's tightly packed test scene
    assert obs.score < 1
    reading = read_gaps(obs.color, obs.depth)
    assert not reading.separated and reading.min_gap < 0.005


def test_the_dqn_policys_gap_stop_declines_a_push_once_the_gaps_read_separated():
    import dataclasses

    from policy.agents.learned import DQNPolicy
    from policy.config import PRESETS, TrainConfig
    from policy.nets.qnet import QNet
    from policy.task.actions import PUSH
    from policy.task.env import Observation

    p = PRESETS["cpu"]      # Q never stops (stop_q below every Q): only the gaps can
    config = TrainConfig(preset=dataclasses.replace(p, dqn=dataclasses.replace(p.dqn, stop_q=-1e9)))
    nets = {k: QNet(p.qnet).eval() for k in ("push", "grasp")}
    policy = DQNPolicy(nets=nets, config=config, gaps=True)
    assert policy.gaps == GapConfig() and policy.separation is None
    policy.reset(np.random.default_rng(0))

    def observation(*boxes):
        color, depth = maps(*boxes)
        return Observation(color, depth, np.zeros((S, S), np.uint8), np.zeros(2), 0.0, False, 2)

    apart = observation((100, 130, 60, 90, 0.05, RED), (100, 130, 99, 129, 0.05, BLUE))
    touching = observation((100, 130, 60, 90, 0.05, RED), (100, 130, 90, 120, 0.05, BLUE))
    assert policy.select(apart, PUSH) is None
    assert policy.last_gap == pytest.approx(GapConfig().cap)
    action = policy.select(touching, PUSH)
    assert action is not None and action.kind == PUSH and policy.last_gap == 0.0
    # without the gap stop the same net pushes the separated scene too
    assert DQNPolicy(nets=nets, config=config).select(apart, PUSH) is not None
