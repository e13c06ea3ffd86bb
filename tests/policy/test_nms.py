"""PolicyNMS (eqs. 2-4) on hand-made heightmaps with known answers (policy/task/nms.py)."""
import numpy as np
import pytest

from policy.task.actions import GRASP, PUSH, grasp_angle
from policy.task.grasp import GraspConfig, opening_px
from policy.task.masks import grasp_mask, object_mask, push_mask
from policy.task.nms import NMSConfig, box_occupancy, nms_confidence, policy_nms
from tests.policy.heightmaps import WS, S, heightmap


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
    # mixed signs: a positive masked Q beats a negative one at equal pi (both 1 here)
    q[0, 115, 124], q[1, 115, 124] = -0.4, 0.3
    mixed = policy_nms(PUSH, q, mask, object_mask(d))
    assert mixed.pi[0] == mixed.pi[1] == 1.0
    assert (mixed.pixel, mixed.direction) == ((115, 124), 1)
    assert mixed.score == pytest.approx(0.3 + 3.1)
    q2 = np.full((16, S, S), -1.0)
    q2[0, 115, 124], q2[0, 112, 124] = 0.3, -0.4
    assert policy_nms(PUSH, q2, mask, object_mask(d)).pixel == (115, 124)


def test_policy_nms_rejects_an_empty_mask():
    with pytest.raises(ValueError, match="empty"):
        policy_nms(PUSH, np.zeros((16, S, S)), np.zeros((S, S), bool), np.zeros((S, S), bool))


def test_finger_boxes_go_where_the_planned_fingers_go():
    # a tissue box (11.5 cm square = 33 px) alone: the released boxes, 10-16 px from the centre,
    # lie on the box itself at every angle; the fingers open to its extent and stand free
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
