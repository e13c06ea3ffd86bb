"""Masks and PolicyNMS on hand-made heightmaps with known answers."""
import numpy as np
import pytest

from chid.config import LabelConfig, PhysicsConfig, PushConfig
from chid.workspace import Workspace
from policy.task.actions import GRASP, PUSH
from policy.task.masks import (contour_centres, grasp_mask, jaw_axis, object_mask, principal_angle,
                          push_mask, pusher_band_px)
from policy.task.nms import NMSConfig, box_occupancy, nms_confidence, policy_nms

S = 224
WS = Workspace()


def heightmap(*blocks, h=0.05):
    """(S, S) heights with rectangular blocks (r0, r1, c0, c1), rows and cols exclusive at the end."""
    d = np.zeros((S, S), np.float32)
    for r0, r1, c0, c1 in blocks:
        d[r0:r1, c0:c1] = h
    return d


def test_object_mask_threshold_and_opening():
    d = heightmap((100, 120, 100, 120))
    d[10, 10] = 0.05          # a one-pixel speck is opened away
    d[50:60, 50:60] = 0.012   # below the 1.3 cm threshold
    m = object_mask(d)
    # the 3 x 3 ellipse (a cross) trims the four corner pixels only
    assert m[100:120, 100:120].sum() == 396 and m.sum() == 396


def test_push_mask_starts_where_the_pusher_fits():
    m = push_mask(heightmap((100, 120, 100, 120)))
    # the pusher's half-diagonal is 1.6 cm = 4.6 px (+ 0.5): dilate(19) - dilate(11), 6..9 px out
    assert pusher_band_px() == (11, 19)
    assert m[110, 100 - 6] and m[110, 100 - 9] and not m[110, 100 - 5] and not m[110, 100 - 10]
    assert not m[100:120, 100:120].any()
    assert m.sum() == 38 ** 2 - 30 ** 2
    # the band keeps chid's push config's width: (5, 11) is 3 px wide, 6..8 px out
    narrow = push_mask(heightmap((100, 120, 100, 120)), push=PushConfig(band_inner_px=5,
                                                                        band_outer_px=11))
    assert narrow.sum() == 36 ** 2 - 30 ** 2
    # a bigger pusher starts farther out; a finer map counts more pixels
    assert pusher_band_px(physics=PhysicsConfig(pusher_half_extents=(0.02, 0.02, 0.03))) == (17, 25)
    assert pusher_band_px(workspace=Workspace(size=448)) == (19, 27)
    # the dataset's band is chid's and stays the released one
    assert PushConfig().band_inner_px == 7 and PushConfig().band_outer_px == 15


def test_grasp_mask_circles_at_contour_centres():
    d = heightmap((100, 120, 100, 130), (30, 32, 30, 34))   # the second blob is 8 px < 10: no point
    centres = contour_centres(d)
    np.testing.assert_allclose(centres, [[109.5, 114.5]], atol=0.5)
    m = grasp_mask(d)
    assert m.sum() == 13 and m[110, 114]     # a filled r = 2 circle


def test_principal_angle_is_the_short_axis():
    long_x = np.zeros((S, S), bool)
    long_x[100:110, 80:140] = True           # long along +x (cols): the jaw closes along +y
    assert principal_angle(long_x) == pytest.approx(90.0, abs=1)
    assert principal_angle(long_x.T) == pytest.approx(0.0, abs=1) or \
        principal_angle(long_x.T) == pytest.approx(180.0, abs=1)
    disc = np.hypot(*np.mgrid[-50:50, -50:50]) < 20
    assert principal_angle(disc) is None


def test_vessel_insides_are_part_of_the_object_mask():
    depth = np.zeros((40, 40), np.float32)
    rr, cc = np.ogrid[:40, :40]
    r2 = (rr - 20) ** 2 + (cc - 20) ** 2
    depth[r2 <= 100] = 0.005                         # a tumbler's floor, 5 mm up ...
    depth[(r2 <= 100) & (r2 > 81)] = 0.1             # ... inside a 1 px wall, 10 cm tall
    mask = object_mask(depth)
    assert mask[20, 20] and mask.sum() == np.count_nonzero(r2 <= 100)
    assert len(contour_centres(depth)) == 1 and np.allclose(contour_centres(depth)[0], 20, atol=0.5)


def test_jaw_axis_crosses_a_square_at_its_faces():
    square = np.zeros((60, 60), bool)
    square[20:40, 20:40] = True                      # PCA finds no axis in a square
    assert principal_angle(square) is None and jaw_axis(square) % 90 == pytest.approx(0)
    bar = np.zeros((60, 60), bool)
    bar[25:35, 10:50] = True                         # long along x: the jaw closes along y
    assert jaw_axis(bar) == pytest.approx(principal_angle(bar)) == pytest.approx(90)


def test_heuristic_distances_come_from_the_configs():
    from policy.agents.scripted import SeparationHeuristic
    from policy.task.env import EnvConfig

    h = SeparationHeuristic()
    # chid's clearance cap 0.02 m, the push length 0.15 m and the 8 cm edge margin at 0.0035 m/px
    assert (h.ring_px, h.travel_px, h.edge_px) == (6, 43, 23)
    wide = SeparationHeuristic(EnvConfig(push=PushConfig(length=0.1),
                                         label=LabelConfig(clearance_cap=0.035)),
                               Workspace(x_min=0.1, x_max=0.9, y_min=-0.4, y_max=0.4, size=400))
    assert (wide.ring_px, wide.travel_px, wide.edge_px) == (18, 50, 40)   # 2 mm per pixel


def test_heuristic_pushes_away_from_the_crowd_but_not_off_the_table():
    from policy.agents.scripted import SeparationHeuristic

    h = SeparationHeuristic()
    away = np.array([0.0, 1.0])                      # +col, +x
    assert np.allclose(h.push_heading((112, 112), away, (224, 224)), away)
    near_edge = h.push_heading((112, 180), away, (224, 224))   # 43 px on would be 1 px from the edge
    assert near_edge[1] < np.cos(np.radians(22.5)) + 1e-9 and 180 + 43 * near_edge[1] <= 223 - 23


def test_push_box_meets_an_object_or_empty_space():
    obj = object_mask(heightmap((100, 130, 130, 160)))
    start = [(115, 115)]                     # 15 px left of the block, in its push band
    occ = box_occupancy(obj, start, np.array([0.0, np.pi]), NMSConfig().push_box, [0.0])
    assert occ[0, 0, 0] == pytest.approx(0.6)  # box v 11..20 = cols 126..135: 6 of 10 on the block
    assert occ[0, 1, 0] == 0.0                      # pushing away from it: empty space
    pi = nms_confidence(PUSH, obj, start)
    assert pi.shape == (1, 16) and pi[0, 8] == 0.0 and pi[0, 0] > 0.5


def test_policy_nms_push_prefers_the_push_that_meets_an_object():
    d = heightmap((100, 130, 130, 160))
    mask = push_mask(d)
    q = np.zeros((16, S, S))
    assert mask[115, 124]                    # 6 px left of the block: in its push band
    q[:, 115, 124] = 1.0                     # the best Q in every direction at one start pixel
    choice = policy_nms(PUSH, q, mask, object_mask(d))
    assert choice.pixel == (115, 124) and choice.direction == 0 and not choice.fallback
    assert choice.score == pytest.approx(1.1)   # (Q + 0.1) x pi_NMS with the box all on the block
    assert choice.pi[8] == 0.0               # a push from there into empty space scores 0


def test_policy_nms_falls_back_when_every_push_meets_nothing():
    d = np.zeros((S, S), np.float32)
    mask = np.zeros((S, S), bool)
    mask[10, 10] = True
    choice = policy_nms(PUSH, np.ones((16, S, S)), mask, object_mask(d))
    assert choice.fallback and choice.score == 0.0 and choice.pixel == (10, 10)


def test_grasp_with_a_finger_on_a_neighbour_is_suppressed():
    # two touching 14 x 14 px blocks side by side along x; grasp the left one at its centre
    d = heightmap((103, 117, 103, 117), (103, 117, 117, 131))
    obj = object_mask(d)
    pi = nms_confidence(GRASP, obj, [(110, 110)])[0]
    assert pi[0] < 0.5                       # jaw along x: the right finger lands on the neighbour
    alone = nms_confidence(GRASP, object_mask(heightmap((103, 117, 103, 117))), [(110, 110)])[0]
    assert alone[0] == 1.0 and alone[8] == 1.0
    q = np.zeros((16, S, S))
    mask = np.zeros((S, S), bool)
    mask[110, 110] = True
    choice = policy_nms(GRASP, q, mask, obj)
    assert choice.direction == 8 and choice.pi[8] == 1.0   # jaw along y: both fingers free


def test_nms_config_validation():
    with pytest.raises(ValueError):
        NMSConfig(shifts=0)
    assert np.allclose(NMSConfig().shift_offsets(), [-2, 0, 2])


@pytest.mark.parametrize("kind", [PUSH, GRASP])
def test_policy_nms_never_picks_outside_the_mask_when_q_is_negative(kind):
    # every Q below -0.1: the released (Q + 0.1) x mask made the masked-out pixels the best (0)
    d = heightmap((100, 130, 130, 160))
    mask = push_mask(d) if kind == PUSH else grasp_mask(d)
    rng = np.random.default_rng(0)
    q = rng.uniform(-5.0, -0.2, (16, S, S))
    choice = policy_nms(kind, q, mask, object_mask(d))
    assert mask[choice.pixel]
    # every pi 0 (an empty object mask): the fallback is the masked global argmax, inside the mask
    fallback = policy_nms(kind, q, mask, np.zeros((S, S), bool))
    masked = np.where(mask[None], q, -np.inf)
    assert mask[fallback.pixel] and (fallback.direction, *fallback.pixel) == np.unravel_index(
        masked.argmax(), masked.shape)


def test_policy_nms_ranks_negative_q_by_q_and_pi():
    d = heightmap((100, 130, 130, 160))
    mask = push_mask(d)
    q = np.full((16, S, S), -3.0)
    q[:, 115, 124] = -0.5                    # the least bad start, 6 px left of the block
    q[:, 60, 60] = 2.0                       # far better, but outside the mask
    choice = policy_nms(PUSH, q, mask, object_mask(d))
    assert choice.pixel == (115, 124) and choice.direction == 0 and not choice.fallback
    assert choice.score == pytest.approx((-0.5 + 3.1) * 1.0)   # shifted by -min(Q) + 0.1
    # mixed signs: a positive masked Q beats a negative one at equal pi
    q[0, 115, 124], q[1, 115, 124] = -0.4, 0.3
    assert policy_nms(PUSH, q, mask, object_mask(d)).direction in range(16)
    q2 = np.full((16, S, S), -1.0)
    q2[0, 115, 124], q2[0, 112, 124] = 0.3, -0.4
    assert policy_nms(PUSH, q2, mask, object_mask(d)).pixel == (115, 124)


def test_policy_nms_rejects_an_empty_mask():
    with pytest.raises(ValueError, match="empty"):
        policy_nms(PUSH, np.zeros((16, S, S)), np.zeros((S, S), bool), np.zeros((S, S), bool))


def test_finger_boxes_go_where_the_planned_fingers_go():
    # a tissue box (11.5 cm square = 33 px) alone: the released boxes, 10-16 px from the centre,
    # lie on the box itself at every angle; the fingers open to its extent and stand free
    from policy.task.grasp import GraspConfig, opening_px
    from policy.task.actions import grasp_angle
    d = heightmap((96, 129, 96, 129), h=0.125)
    obj = object_mask(d)
    centre = [(112, 112)]
    assert nms_confidence(GRASP, obj, centre).max() < 0.01           # released: always suppressed
    dirs = np.arange(16)
    open_px = opening_px(obj, np.repeat(centre, 16, axis=0), grasp_angle(dirs), WS.resolution,
                         GraspConfig())
    # 16.5 px to the box's edge + 1.5 cm margin exceeds the stroke: the full 7 cm = 20 px
    assert open_px[0] == pytest.approx(GraspConfig().open_half_width / WS.resolution)
    pi = nms_confidence(GRASP, obj, centre, openings=open_px[None])[0]
    assert pi.max() == 1.0 and pi[0] == 1.0 and pi[8] == 1.0         # across either pair of faces
    # the opening of 10 px reproduces the released boxes exactly
    np.testing.assert_array_equal(nms_confidence(GRASP, obj, centre, openings=np.full((1, 16), 10.0)),
                                  nms_confidence(GRASP, obj, centre))
    # and policy_nms with the openings takes a grasp that is not the fallback
    mask = grasp_mask(d)
    choice = policy_nms(GRASP, np.zeros((16, S, S)), mask, obj,
                        openings=lambda p, k: opening_px(obj, p, grasp_angle(k), WS.resolution))
    assert not choice.fallback and choice.pi.max() == 1.0


# --- the edge guard of the Q-map policies ----------------------------------------------------

def test_push_edge_mask_keeps_pushes_whose_pusher_ends_inside_the_margin():
    from chid.push import direction_angle
    from policy.task.masks import push_edge_mask

    ws = Workspace()
    mask = np.zeros((ws.size, ws.size), bool)
    mask[112, 200] = mask[112, 112] = True            # near the +x edge, and the centre
    guarded = push_edge_mask(mask, 0.15, 0.05, ws)
    assert guarded.shape == (16, ws.size, ws.size)
    assert guarded[:, 112, 112].all()                 # 43 px from the centre stays 14 px inside
    travel, edge = 0.15 / ws.resolution, 0.05 / ws.resolution
    theta = direction_angle(np.arange(16))
    end_col = 200 + travel * np.cos(theta)
    np.testing.assert_array_equal(guarded[:, 112, 200], end_col <= ws.size - 1 - edge)
    assert not guarded[0, 112, 200] and guarded[8, 112, 200]     # +x out, -x back in
    assert not (guarded & ~mask[None]).any()          # never adds a start


def test_policy_nms_with_a_mask_per_direction_never_picks_an_excluded_direction():
    size = 32
    q = np.zeros((16, size, size))
    q[0, 16, 16] = 5.0                                # the best Q, direction 0
    q[4, 16, 16] = 1.0
    objects = np.zeros((size, size), bool)
    objects[:, :] = True                              # pi > 0 everywhere
    mask = np.zeros((16, size, size), bool)
    mask[:, 16, 16] = True
    assert policy_nms(PUSH, q, mask[0], objects).direction == 0
    mask[0] = False                                   # direction 0 excluded
    choice = policy_nms(PUSH, q, mask, objects)
    assert choice.direction == 4 and choice.pixel == (16, 16) and not choice.fallback
    with pytest.raises(ValueError, match="mask"):
        policy_nms(PUSH, q, mask[:3], objects)


def test_q_map_policies_do_not_repeat_an_action_that_changed_nothing():
    from policy.agents.learned import DQNPolicy
    from policy.agents.base import QMapPolicy
    from policy.task.env import Observation

    rows, cols = np.mgrid[:S, :S]
    q = np.stack([0.01 * d - 1e-4 * np.hypot(rows - 110, cols - 95) for d in range(16)])

    class Fixed(QMapPolicy):
        use_nms = False              # the masked argmax alone: known answers

        def q_maps(self, obs, kind):
            return q

    depth = heightmap((100, 120, 100, 114), (100, 120, 114, 126))
    color = np.zeros((S, S, 3), np.uint8)
    scene = Observation(color, depth, np.zeros((S, S), np.uint8), np.zeros(0), 0.0, False, 2)
    policy = Fixed()
    policy.reset(np.random.default_rng(0))
    radius = policy.retry_radius_m / WS.resolution
    first = policy.select(scene, PUSH)
    assert first.direction == 15
    second = policy.select(scene, PUSH)             # the same depth: the push changed nothing
    assert second.direction == 15 and np.hypot(*np.subtract(second.pixel, first.pixel)) > radius
    mask = push_mask(depth, workspace=WS)
    assert mask[first.pixel] and mask[second.pixel]
    moved = Observation(color, np.roll(depth, 12, axis=1), scene.seg, np.zeros(0), 0.0, False, 2)
    again = policy.select(moved, PUSH)              # the scene changed: every action is open
    assert again == Fixed().select(moved, PUSH)
    # when every action has been tried on an unchanged scene, the first choice comes back
    policy.retry_radius_m = 1.0                     # one try clears a whole heading
    picks = [policy.select(moved, PUSH) for _ in range(16)]
    assert [a.direction for a in picks[:15]] == list(range(14, -1, -1))   # next best headings
    assert picks[15] == again                       # none left untried: eq. (2) as it is

    # the DQN policy (the shipped nets) moves on the same way
    dqn = DQNPolicy(stop=False)
    dqn.reset(np.random.default_rng(0))
    a, b = dqn.select(scene, PUSH), dqn.select(scene, PUSH)
    assert a.direction != b.direction or np.hypot(*np.subtract(a.pixel, b.pixel)) > radius
