"""PolicyNMS (paper section III-B, eqs. 2-4): suppress pushes into empty space and grasps whose
fingers would land on a neighbour.

Frames. Pixels are (row, col) of a state map (:class:`chid.workspace.Workspace`: rows along +y,
cols along +x). An action at pixel p with heading theta (rad, from +x towards +y) has its own box
frame: ``v`` along the action axis (the push direction; the jaw's closing axis for a grasp) and
``u`` across it, both in pixels: a box offset (u, v) lies at
``col = p_col + v cos(theta) - u sin(theta)``, ``row = p_row + v sin(theta) + u cos(theta)``.
Boxes are the released ones (docs/paper-notes.md "PolicyNMS"), given as inclusive (u, v) pixel
ranges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.push import NUM_DIRECTIONS
from policy.actions import PUSH, action_angle

Box = tuple[tuple[int, int], tuple[int, int]]  # ((u_min, u_max), (v_min, v_max)), pixels


@dataclass(frozen=True)
class NMSConfig:
    push_box: Box = ((-4, 4), (11, 20))             # released: ahead of the pusher
    finger_boxes: tuple[Box, Box] = (((-6, 6), (-16, -10)), ((-6, 6), (10, 16)))  # released
    # Eq. (3) averages K boxes shifted along the action direction; the paper gives no K and the
    # release uses one box (K = 1). We take K = 3 boxes 2 px (7 mm) apart, centred on the
    # released box, which evens out the pixel aliasing of a rotated box.
    shifts: int = 3
    shift_px: float = 2.0
    q_offset: float = 0.1     # added to Q before masking so a masked-in pixel never ties with 0

    def __post_init__(self):
        if self.shifts < 1 or self.shift_px < 0:
            raise ValueError("need shifts >= 1 and shift_px >= 0")
        for (u0, u1), (v0, v1) in (self.push_box, *self.finger_boxes):
            if u0 > u1 or v0 > v1:
                raise ValueError("box ranges need min <= max")

    def shift_offsets(self) -> np.ndarray:
        """(K,) shifts in pixels along the action axis, centred on 0."""
        return (np.arange(self.shifts) - (self.shifts - 1) / 2) * self.shift_px


def box_occupancy(object_mask: np.ndarray, pixels, angles, box: Box, shifts) -> np.ndarray:
    """Object fraction P_k^d of the box ``box`` at each pixel, heading and shift.

    object_mask: (S, S) bool; pixels: (N, 2) (row, col); angles: (D,) rad; shifts: (K,) pixels
    along the action axis. Box pixels off the map count as free. Returns (N, D, K) in [0, 1].
    """
    (u0, u1), (v0, v1) = box
    u, v = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1), indexing="ij")
    u, v = u.ravel().astype(float), v.ravel().astype(float)                      # (O,)
    v = v[None, :] + np.asarray(shifts, float)[:, None]                           # (K, O)
    th = np.asarray(angles, float)[:, None, None]                                 # (D, 1, 1)
    dc = v * np.cos(th) - u * np.sin(th)                                          # (D, K, O)
    dr = v * np.sin(th) + u * np.cos(th)
    px = np.asarray(pixels, float).reshape(-1, 2)
    rows = np.rint(px[:, 0, None, None, None] + dr).astype(np.int64)              # (N, D, K, O)
    cols = np.rint(px[:, 1, None, None, None] + dc).astype(np.int64)
    h, w = object_mask.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    hit = np.zeros(rows.shape, bool)
    hit[inside] = object_mask[rows[inside], cols[inside]]
    return hit.mean(axis=-1)


def nms_confidence(kind: str, object_mask: np.ndarray, pixels, config: NMSConfig = NMSConfig()):
    """pi_NMS (eq. 4) at each pixel for the 16 directions: (N, 16).

    Push: P^d, the mean object fraction of the K shifted push boxes (a push that meets an object
    is good). Grasp: 1 - P^d with P_k^d the fuller of the two finger boxes (room for both fingers).
    """
    angles = action_angle(kind, np.arange(NUM_DIRECTIONS))
    shifts = config.shift_offsets()
    if kind == PUSH:
        return box_occupancy(object_mask, pixels, angles, config.push_box, shifts).mean(axis=-1)
    fingers = [box_occupancy(object_mask, pixels, angles, b, shifts) for b in config.finger_boxes]
    return 1.0 - np.maximum(*fingers).mean(axis=-1)


@dataclass(frozen=True)
class NMSChoice:
    pixel: tuple[int, int]        # (row, col)
    direction: int                # 0..15
    score: float                  # (Q + offset) x pi_NMS of the chosen action
    pi: np.ndarray                # (16,) pi_NMS at each direction's masked argmax pixel
    fallback: bool                # every score was 0: the masked global argmax was taken


def policy_nms(kind: str, q: np.ndarray, action_mask: np.ndarray, object_mask: np.ndarray,
               config: NMSConfig = NMSConfig()) -> NMSChoice:
    """The final action of eq. (2) from Q maps of one action type.

    q: (16, S, S) Q values, direction d's map in the state map's frame (a DQN's rotated outputs
    rotated back). action_mask: (S, S) bool, the dynamic mask of eq. (1). For each direction the
    masked argmax pixel is scored (Q + offset) x pi_NMS; the best direction wins, and when all
    scores are 0 the masked global argmax is taken.
    """
    q = np.asarray(q, float)
    if q.shape != (NUM_DIRECTIONS, *action_mask.shape):
        raise ValueError(f"q must be (16, {action_mask.shape[0]}, {action_mask.shape[1]}), got {q.shape}")
    masked = (q + config.q_offset) * action_mask[None]
    flat = masked.reshape(NUM_DIRECTIONS, -1).argmax(axis=1)
    pixels = np.stack(np.unravel_index(flat, action_mask.shape), axis=1)          # (16, 2)
    pi_all = nms_confidence(kind, object_mask, pixels, config)                    # (16, 16)
    pi = pi_all[np.arange(NUM_DIRECTIONS), np.arange(NUM_DIRECTIONS)]
    scores = masked.reshape(NUM_DIRECTIONS, -1)[np.arange(NUM_DIRECTIONS), flat] * pi
    if scores.max() > 0:
        d = int(scores.argmax())
        return NMSChoice(tuple(int(x) for x in pixels[d]), d, float(scores[d]), pi, False)
    d, r, c = np.unravel_index(int(masked.argmax()), masked.shape)
    return NMSChoice((int(r), int(c)), int(d), 0.0, pi, True)
