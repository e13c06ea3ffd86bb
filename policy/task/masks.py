"""Dynamic action masks M(s_t, type) from object contours (paper eq. 1; docs/paper-notes.md
"Action masks").

All functions take a depth-state-map ``depth``: (S, S) float heights in meters above the table,
pixel (row, col) as :class:`chid.workspace.Workspace` (rows along +y, cols along +x). Masks are
(S, S) bool arrays in the same frame. Pixel sizes are the released simulation's, at 0.0035 m/px;
the push band is as wide as chid's (:class:`chid.config.PushConfig`, the one the dataset's
pushes start in) but starts where the pusher fits (:func:`pusher_band_px`).
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import cv2
import numpy as np

from chid.config import PhysicsConfig, PushConfig
from chid.push import push_band_mask
from chid.workspace import Workspace


@dataclass(frozen=True)
class MaskConfig:
    object_threshold: float = 0.013   # m above the table: the released sim's object threshold
    inside_threshold: float = 0.002   # m: a hole in the object mask higher than this is a vessel's inside
    open_px: int = 3                  # ellipse of the opening that removes specks (released: small)
    grasp_min_area_px: int = 10       # contours smaller than this get no grasp point
    grasp_radius_px: int = 2          # grasp mask: filled circles at the contour centres
    # Not in the paper: the Q-map policies (eq. 2's choice, policy.agents.base.QMapPolicy) push in
    # direction d from pixel p only when the pusher's end, p + the push length along d, stays
    # this far inside the map (:func:`push_edge_mask`), so that a push cannot carry its object
    # off the table (which ends the episode). 5 cm: the pushed object rides ahead of the pusher
    # by its half-extent, so its centre stays about as far in as the heuristic's 8 cm rule
    # keeps it. 0: off. Learned Q cannot see the edge well at 64 px and learns it from rare
    # push-outs only.
    push_edge_margin: float = 0.05
    # Not in the paper: which edge guard the Q-map policies use. "corridor" (the default):
    # a push is kept only when every blob of the object mask that it carries stays
    # ``corridor_margin`` inside the map (:func:`push_corridor_mask`): the blob the pusher's
    # swept strip meets first, moved on by the rest of the push, and with ``corridor_chain``
    # each blob that a carried blob meets, moved on by what is left of its ride; a footprint
    # partly off the map is a push-out (chid's footprint rule). corridor_chain False carries
    # the first blob alone. "pusher": the pusher's end alone, ``push_edge_margin`` inside
    # (:func:`push_edge_mask`). "off": none. The chain and its 3 cm margin were chosen on
    # scenes of fresh seeds (docs/experiments/chain-guard.md; the first blob alone at 2 cm:
    # docs/experiments/corridor-guard.md).
    edge_guard: str = "corridor"
    corridor_margin: float = 0.03
    corridor_chain: bool = True

    def __post_init__(self):
        if self.object_threshold <= 0 or self.open_px < 1 or self.grasp_radius_px < 0:
            raise ValueError("need object_threshold > 0, open_px >= 1, grasp_radius_px >= 0")
        if self.push_edge_margin < 0 or self.corridor_margin < 0:
            raise ValueError(f"push_edge_margin and corridor_margin must be >= 0 m, got "
                             f"{self.push_edge_margin} and {self.corridor_margin}")
        if self.edge_guard not in EDGE_GUARDS:
            raise ValueError(f"edge_guard must be one of {EDGE_GUARDS}, got {self.edge_guard!r}")


EDGE_GUARDS = ("corridor", "pusher", "off")

def to_pixels(meters: float, workspace: Workspace) -> int:
    """The nearest whole number of pixels of a distance in meters at ``workspace``'s resolution."""
    return int(round(meters / workspace.resolution))


def within(shape: tuple[int, int], pixel, radius_px: float) -> np.ndarray:
    """(H, W) bool of a map of ``shape``: the pixels within ``radius_px`` (Euclidean, the edge
    included) of ``pixel`` (row, col)."""
    rows, cols = np.ogrid[:shape[0], :shape[1]]
    return (rows - pixel[0]) ** 2 + (cols - pixel[1]) ** 2 <= radius_px ** 2


def object_mask(depth: np.ndarray, config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Pixels higher than the object threshold, the insides of vessels filled, opened with a
    small ellipse."""
    depth = np.asarray(depth)
    raw = (depth > config.object_threshold).astype(np.uint8)
    # A hole in the mask whose pixels are above the table is the inside of a cup, tumbler or
    # bowl (its floor, 5-10 mm up): part of the object. Left open, the opening below erases a
    # tumbler's 3 mm (1 px) wall and the object falls apart into arcs.
    filled = raw.copy()
    contours, _ = cv2.findContours(raw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(filled, contours, -1, 1, thickness=-1)
    raw |= (filled > 0) & (depth > config.inside_threshold)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.open_px, config.open_px))
    return cv2.morphologyEx(raw, cv2.MORPH_OPEN, kernel) > 0


def push_edge_mask(mask: np.ndarray, length_m: float, margin_m: float,
                   workspace: Workspace = Workspace()) -> np.ndarray:
    """(16, S, S) bool: ``mask`` ((S, S) push starts) for each push direction d
    (:func:`chid.push.direction_angle`), keeping the starts p whose pusher end p + length * (cos,
    sin)(theta_d) lies at least ``margin_m`` inside the map on every side. Pixels (row, col) of
    ``workspace``'s maps; lengths in m."""
    from chid.push import NUM_DIRECTIONS, direction_angle

    mask = np.asarray(mask, bool)
    size = mask.shape[0]
    travel = length_m / workspace.resolution
    edge = margin_m / workspace.resolution
    theta = direction_angle(np.arange(NUM_DIRECTIONS))
    rows, cols = np.arange(size, dtype=float), np.arange(mask.shape[1], dtype=float)
    end_r = rows[None, :] + travel * np.sin(theta)[:, None]                     # (16, S)
    end_c = cols[None, :] + travel * np.cos(theta)[:, None]
    ok_r = (end_r >= edge) & (end_r <= size - 1 - edge)
    ok_c = (end_c >= edge) & (end_c <= mask.shape[1] - 1 - edge)
    return mask[None] & ok_r[:, :, None] & ok_c[:, None, :]


def blob_contacts(blobs: np.ndarray, count: int, u: np.ndarray) -> np.ndarray:
    """(count, count) float: how far (px) blob a of the label map ``blobs`` (0: background,
    1..count-1 the blobs) travels along the unit vector ``u`` (row, col per px) before it meets
    blob b; inf where a, so moved, never meets b, 0 on the diagonal. Pixels are binned by their
    offset across ``u`` (1 px bins, a's front widened by a bin on each side); in each bin b is
    met where its rear lies ahead of a's front, one pixel of gap being contact."""
    rows, cols = np.nonzero(blobs)
    label = blobs[rows, cols]
    along = rows * u[0] + cols * u[1]
    across = np.rint(cols * u[0] - rows * u[1]).astype(int)
    across -= across.min() - 1                                   # bins 1 .. B, 0 and B+1 empty
    bins = across.max() + 2
    front = np.full((count, bins), -np.inf)
    rear = np.full((count, bins), np.inf)
    np.maximum.at(front, (label, across), along)
    np.minimum.at(rear, (label, across), along)
    front[:, 1:-1] = np.maximum(front[:, 1:-1], np.maximum(front[:, :-2], front[:, 2:]))
    gap = rear[None, :, :] - front[:, None, :]                   # (a, b, bin)
    gap = np.where(gap > 0, gap, np.inf).min(axis=2)
    contact = np.maximum(gap - 1.0, 0.0)
    np.fill_diagonal(contact, 0.0)
    contact[0, :] = contact[:, 0] = np.inf
    contact[0, 0] = 0.0
    return contact


def push_corridor_mask(mask: np.ndarray, objects: np.ndarray, length_m: float, margin_m: float,
                       reach_m: float, workspace: Workspace = Workspace(), chain: bool = True
                       ) -> np.ndarray:
    """(16, S, S) bool: ``mask`` ((S, S) push starts) for each push direction d, keeping the
    pushes whose corridor stays on the table: the pusher's centre travels ``length_m`` from p
    along u = (cos, sin)(theta_d); where it first comes within ``reach_m`` (the pusher's half
    diagonal) of a pixel of ``objects`` (the object mask), that pixel's blob (8-connected; a
    packed cluster is one) is carried the rest of the push, s. With ``chain``, each blob that a
    carried blob meets on its way (:func:`blob_contacts`) is carried in turn for what is left of
    s, and so on. Each carried blob's bounding box, moved along u by its ride, must lie
    ``margin_m`` inside the map on every side. A push that meets nothing is kept. Pixels
    (row, col) of ``workspace``'s maps; lengths in m.

    Objects that turn, slip sideways or slide on after the pusher stops are left to the
    margin."""
    from chid.push import NUM_DIRECTIONS, direction_angle

    mask, objects = np.asarray(mask, bool), np.asarray(objects, bool)
    rows_n, cols_n = mask.shape
    travel = length_m / workspace.resolution
    edge = margin_m / workspace.resolution
    out = np.zeros((NUM_DIRECTIONS, rows_n, cols_n), bool)
    starts = np.argwhere(mask)
    if not starts.size:
        return out
    if not objects.any():
        out[:, mask] = True
        return out
    count, blobs, stats, _ = cv2.connectedComponentsWithStats(objects.astype(np.uint8), connectivity=8)
    lo_c, lo_r = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    hi_c, hi_r = lo_c + stats[:, cv2.CC_STAT_WIDTH] - 1, lo_r + stats[:, cv2.CC_STAT_HEIGHT] - 1
    # each pixel's distance (px) to the nearest object pixel, and that pixel's blob
    dist, nearest = cv2.distanceTransformWithLabels((~objects).astype(np.uint8), cv2.DIST_L2,
                                                    cv2.DIST_MASK_PRECISE,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
    object_px = np.argwhere(objects)       # DIST_LABEL_PIXEL labels the object pixels 1..K in
    order = np.argsort(np.ravel_multi_index(object_px.T, objects.shape))   # row-major order
    blob_of_label = np.concatenate([[0], blobs[tuple(object_px[order].T)]])
    reach = reach_m / workspace.resolution
    # the centre's positions along the push, at most a pixel apart where the reach is small and
    # two where it is not (a 2-px step cannot pass a blob grown by a reach of 1 px or more)
    spacing = 2.0 if reach >= 1.0 else 1.0
    steps = np.append(np.arange(0.0, travel, spacing), travel)
    k = np.arange(len(starts))
    for d, theta in enumerate(direction_angle(np.arange(NUM_DIRECTIONS))):
        u = np.array([np.sin(theta), np.cos(theta)])                    # (row, col) per px
        path = starts[:, None, :] + steps[None, :, None] * u            # (N, K, 2)
        r = np.clip(np.rint(path[..., 0]).astype(int), 0, rows_n - 1)
        c = np.clip(np.rint(path[..., 1]).astype(int), 0, cols_n - 1)
        hit = dist[r, c] <= reach                                       # (N, K)
        met = hit.any(axis=1)
        first = hit.argmax(axis=1)
        blob = blob_of_label[nearest[r[k, first], c[k, first]]]
        ride = travel - steps[first]                                    # the first blob's
        if chain:                   # the shortest way (px of the first blob's ride) to each blob
            way = blob_contacts(blobs, count, u)
            for via in range(1, count):
                way = np.minimum(way, way[:, via:via + 1] + way[via:via + 1, :])
        else:                                                           # the first blob alone
            way = np.where(np.eye(count, dtype=bool), 0.0, np.inf)
        rides = ride[:, None] - way[blob]                               # (N, blobs)
        rides[:, 0] = -np.inf                                           # the background
        carried = rides >= 0
        s = np.where(carried, rides, 0.0)
        ok = ((lo_r + s * u[0] >= edge) & (hi_r + s * u[0] <= rows_n - 1 - edge)
              & (lo_c + s * u[1] >= edge) & (hi_c + s * u[1] <= cols_n - 1 - edge))
        keep = ~met | (ok | ~carried).all(axis=1)
        out[d, starts[keep, 0], starts[keep, 1]] = True
    return out


def pusher_band_px(push: PushConfig = PushConfig(), physics: PhysicsConfig = PhysicsConfig(),
                   workspace: Workspace = Workspace()) -> tuple[int, int]:
    """(inner, outer) square-dilation sizes of the policy's push band (:func:`push_mask`).

    The inner edge is the first whole pixel farther from every object pixel than the pusher's
    half-diagonal (``physics.pusher_half_extents``, 1.6 cm = 4.6 px at 0.0035 m/px) plus half a
    pixel (the object pixel's own extent), so a pusher turned to any of the 16 directions stands
    clear of the objects: 6 px (2.1 cm) at the defaults, where chid's released band starts at
    4 px (1.4 cm) and 11% of its starts were blocked (0.4% from 6 px; 240 starts on 6 packed
    scenes of 6 training objects). The band keeps chid's width, ``band_outer_px -
    band_inner_px``: 6-9 px out. The dataset's band (chid.push) is unchanged.
    """
    hx, hy = physics.pusher_half_extents[:2]
    inner = 2 * math.floor(math.hypot(hx, hy) / workspace.resolution + 0.5) + 1
    return inner, inner + push.band_outer_px - push.band_inner_px


def push_mask(depth: np.ndarray, config: MaskConfig = MaskConfig(),
              push: PushConfig = PushConfig(), physics: PhysicsConfig = PhysicsConfig(),
              workspace: Workspace = Workspace()) -> np.ndarray:
    """Where a push may start: a band around the object mask where the pusher fits
    (:func:`pusher_band_px`; dilate(19 x 19) minus dilate(11 x 11), 6-9 px, about 2.1-3.2 cm, out
    at the defaults)."""
    return push_band_mask(object_mask(depth, config), *pusher_band_px(push, physics, workspace))


def contour_centres(depth: np.ndarray, config: MaskConfig = MaskConfig()) -> np.ndarray:
    """(k, 2) float (row, col) pixel centres of the minAreaRect of each object contour with area
    above ``grasp_min_area_px``; one per blob of the object mask (touching objects make one blob)."""
    m = object_mask(depth, config).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    centres = [cv2.minAreaRect(c)[0] for c in contours if cv2.contourArea(c) > config.grasp_min_area_px]
    return np.array([(y, x) for x, y in centres], float).reshape(-1, 2)


def grasp_mask(depth: np.ndarray, config: MaskConfig = MaskConfig()) -> np.ndarray:
    """Filled circles of radius ``grasp_radius_px`` at the contour centres."""
    out = np.zeros(np.shape(depth), np.uint8)
    for r, c in contour_centres(depth, config):
        cv2.circle(out, (int(round(c)), int(round(r))), config.grasp_radius_px, 1, thickness=-1)
    return out > 0


def principal_angle(mask: np.ndarray, round_ratio: float = 1.15) -> float | None:
    """Heading in degrees, [0, 180), of the SHORT axis of a blob (the way a jaw closes on it),
    robot frame (from +x towards +y), by PCA of its pixel coordinates.

    None for a blob with fewer than 3 pixels or a nearly round one (long/short standard deviation
    below ``round_ratio``): it has no principal angle and any jaw angle fits it.
    """
    rows, cols = np.nonzero(mask)
    if rows.size < 3:
        return None
    pts = np.stack([cols, rows], axis=1).astype(float)     # (x, y) in the robot frame's axes
    evals, evecs = np.linalg.eigh(np.cov(pts, rowvar=False))
    if np.sqrt(max(evals[1], 0.0)) < round_ratio * np.sqrt(max(evals[0], 1e-12)):
        return None
    short = evecs[:, 0]                                     # eigh sorts ascending
    return float(np.degrees(np.arctan2(short[1], short[0])) % 180.0)


def jaw_axis(mask: np.ndarray, round_ratio: float = 1.15) -> float | None:
    """Heading in degrees, [0, 180), along which a jaw should close on a blob: its short axis
    (:func:`principal_angle`), or for a blob round by that measure, the direction of a side of its
    minimum-area rectangle (a square box is grasped across its faces, not its 1.41x longer
    diagonal; for a disc any heading does). None for a blob with fewer than 3 pixels."""
    short = principal_angle(mask, round_ratio)
    if short is not None or np.count_nonzero(mask) < 3:
        return short
    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    (_, _), (w, h), deg = cv2.minAreaRect(max(contours, key=cv2.contourArea))
    return float((deg + (90.0 if w > h else 0.0)) % 180.0)   # across the shorter side
