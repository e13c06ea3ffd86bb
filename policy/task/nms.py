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
from policy.task.actions import PUSH, action_angle

Box = tuple[tuple[int, int], tuple[int, int]]  # ((u_min, u_max), (v_min, v_max)), pixels


@dataclass(frozen=True)
class NMSConfig:
    push_box: Box = ((-4, 4), (11, 20))             # released: ahead of the pusher
    # A finger's box, from its inner face outwards (v >= 0 away from the grasp centre). The
    # release puts the two boxes at a fixed v = +-(10..16) px, 3.5-5.6 cm out; our gripper opens
    # to the object's extent (policy.task.grasp.plan_grasp), so the boxes go where the fingers go:
    # from the planned inner face ``open`` to ``open + 6`` px, on either side. Without a planned
    # opening, ``open_px`` = 10 px gives the released boxes.
    finger_box: Box = ((-6, 6), (0, 6))
    open_px: float = 10.0
    # Eq. (3) averages K boxes shifted along the action direction; the paper gives no K and the
    # release uses one box (K = 1). We take K = 3 boxes 2 px (7 mm) apart, centred on the
    # released box, which evens out the pixel aliasing of a rotated box.
    shifts: int = 3
    shift_px: float = 2.0
    q_offset: float = 0.1     # added to Q before masking so a masked-in pixel never ties with 0

    def __post_init__(self):
        if self.shifts < 1 or self.shift_px < 0:
            raise ValueError("need shifts >= 1 and shift_px >= 0")
        for (u0, u1), (v0, v1) in (self.push_box, self.finger_box):
            if u0 > u1 or v0 > v1:
                raise ValueError("box ranges need min <= max")

    def shift_offsets(self) -> np.ndarray:
        """(K,) shifts in pixels along the action axis, centred on 0."""
        return (np.arange(self.shifts) - (self.shifts - 1) / 2) * self.shift_px


def box_occupancy(object_mask: np.ndarray, pixels, angles, box: Box, shifts,
                  offset=0.0) -> np.ndarray:
    """Object fraction P_k^d of the box ``box`` at each pixel, heading and shift.

    object_mask: (S, S) bool; pixels: (N, 2) (row, col); angles: (D,) rad shared by the pixels
    or (N, D) per pixel; shifts: (K,) pixels along the action axis; offset: scalar or (N, D)
    pixels added to the box's v (e.g. a finger's planned opening). Box pixels off the map count
    as free. Returns (N, D, K) in [0, 1].
    """
    (u0, u1), (v0, v1) = box
    px = np.asarray(pixels, float).reshape(-1, 2)
    n = len(px)
    u, v = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1), indexing="ij")
    u, v = u.ravel().astype(float), v.ravel().astype(float)                      # (O,)
    v = v[None, :] + np.asarray(shifts, float)[:, None]                           # (K, O)
    th = np.broadcast_to(np.asarray(angles, float), (n, np.shape(angles)[-1]))    # (N, D)
    off = np.broadcast_to(np.asarray(offset, float), th.shape)[..., None, None]   # (N, D, 1, 1)
    th = th[..., None, None]
    vv = v + off                                                                  # (N, D, K, O)
    dc = vv * np.cos(th) - u * np.sin(th)
    dr = vv * np.sin(th) + u * np.cos(th)
    rows = np.rint(px[:, 0, None, None, None] + dr).astype(np.int64)              # (N, D, K, O)
    cols = np.rint(px[:, 1, None, None, None] + dc).astype(np.int64)
    h, w = object_mask.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    hit = np.zeros(rows.shape, bool)
    hit[inside] = object_mask[rows[inside], cols[inside]]
    return hit.mean(axis=-1)


def finger_boxes(config: NMSConfig = NMSConfig()) -> tuple[Box, Box]:
    """The two finger boxes for an opening of 0 px: the one ahead (+v) and the one behind (-v)
    of the grasp centre; :func:`nms_confidence` moves them out by the opening."""
    (u0, u1), (v0, v1) = config.finger_box
    return ((u0, u1), (v0, v1)), ((u0, u1), (-v1, -v0))


def nms_confidence(kind: str, object_mask: np.ndarray, pixels, config: NMSConfig = NMSConfig(),
                   directions=None, openings=None):
    """pi_NMS (eq. 4) at each pixel for the 16 directions: (N, 16); with ``directions`` ((N,)
    indices) only for each pixel's own direction: (N,).

    Push: P^d, the mean object fraction of the K shifted push boxes (a push that meets an object
    is good). Grasp: 1 - P^d with P_k^d the fuller of the two finger boxes (room for both
    fingers), each box starting at the finger's inner face ``openings`` px from the centre
    ((N, 16) or, with ``directions``, (N,): the planned jaw opening,
    :func:`policy.task.grasp.opening_px`; None: ``config.open_px``).
    """
    one = directions is not None
    d = np.asarray(directions if one else np.arange(NUM_DIRECTIONS))
    angles = action_angle(kind, d)[:, None] if one else action_angle(kind, d)
    shifts = config.shift_offsets()
    if kind == PUSH:
        pi = box_occupancy(object_mask, pixels, angles, config.push_box, shifts).mean(axis=-1)
    else:
        o = config.open_px if openings is None else np.asarray(openings, float)
        o = o[:, None] if one and np.ndim(o) == 1 else o
        ahead, behind = finger_boxes(config)
        fingers = (box_occupancy(object_mask, pixels, angles, ahead, shifts, o),
                   box_occupancy(object_mask, pixels, angles, behind, shifts, -np.asarray(o)))
        pi = 1.0 - np.maximum(*fingers).mean(axis=-1)
    return pi[:, 0] if one else pi


@dataclass(frozen=True)
class NMSChoice:
    pixel: tuple[int, int]        # (row, col)
    direction: int                # 0..15
    score: float                  # (Q + offset) x pi_NMS of the chosen action
    pi: np.ndarray                # (16,) pi_NMS at each direction's masked argmax pixel
    fallback: bool                # every score was 0: the masked global argmax was taken


def policy_nms(kind: str, q: np.ndarray, action_mask: np.ndarray, object_mask: np.ndarray,
               config: NMSConfig = NMSConfig(), openings=None) -> NMSChoice:
    """The final action of eq. (2) from Q maps of one action type.

    q: (16, S, S) Q values, direction d's map in the state map's frame (a DQN's rotated outputs
    rotated back). action_mask: (S, S) bool, the dynamic mask of eq. (1), with at least one
    pixel, or (16, S, S) with one mask per direction (e.g. :func:`policy.task.masks.push_edge_mask`);
    a direction without a pixel is never chosen. openings (grasps only): a function ``(pixels (N, 2), directions (N,)) -> (N,)`` of
    the planned jaw openings in pixels (:func:`nms_confidence`); None: ``config.open_px``.

    Pixels outside the mask are -inf, so they are never chosen whatever the sign of Q (a DQN's
    Q is often negative: -0.1, -0.5, -5). For each direction the masked argmax pixel is scored
    (Q - min(Q_min, 0) + offset) x pi_NMS: the shift keeps every masked score positive, so eq.
    (2)'s product ranks by pi_NMS and Q alike (for Q >= 0 it is the released (Q + 0.1) x pi).
    The best direction wins; when every pi_NMS is 0, the masked global argmax is taken.
    """
    q = np.asarray(q, float)
    action_mask = np.asarray(action_mask, bool)
    shape = action_mask.shape[-2:]
    if q.shape != (NUM_DIRECTIONS, *shape) or action_mask.shape not in (shape, q.shape):
        raise ValueError(f"q must be (16, S, S) and the mask (S, S) or (16, S, S), got "
                         f"{q.shape} and {action_mask.shape}")
    if not action_mask.any():
        raise ValueError("the action mask is empty: there is no action to choose")
    full = np.broadcast_to(action_mask, q.shape)
    masked = np.where(full, q, -np.inf).reshape(NUM_DIRECTIONS, -1)
    flat = masked.argmax(axis=1)
    best = masked[np.arange(NUM_DIRECTIONS), flat]                    # (16,), -inf: no pixel
    pixels = np.stack(np.unravel_index(flat, shape), axis=1)                      # (16, 2)
    directions = np.arange(NUM_DIRECTIONS)
    open_px = None if openings is None or kind == PUSH else openings(pixels, directions)
    pi = nms_confidence(kind, object_mask, pixels, config, directions=directions, openings=open_px)
    shift = config.q_offset - min(float(q[full].min()), 0.0)
    allowed = np.isfinite(best)
    scores = np.where(allowed, (np.where(allowed, best, 0.0) + shift) * pi, -np.inf)
    if scores.max() > 0:
        d = int(scores.argmax())
        return NMSChoice(tuple(int(x) for x in pixels[d]), d, float(scores[d]), pi, False)
    d = int(best.argmax())
    return NMSChoice(tuple(int(x) for x in pixels[d]), d, 0.0, pi, True)
