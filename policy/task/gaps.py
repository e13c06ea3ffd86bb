"""Whether a scene is separated, read from the gaps between its objects in the state maps: a
stop that reads geometry any object has, not the kinds a net was trained on (not in the paper;
docs/experiments/gap-stop.md measures it).

The simulator calls a scene separated when every object has chid's clearance (2 cm,
:class:`chid.config.LabelConfig`) of 3-D room to its nearest neighbour (separation score S = 1,
:mod:`chid.separation`). Read from the maps alone, without the simulator's segmentation:

1. **Object pixels**: heights above ``GapConfig.height_min`` (lower than the action masks'
   13 mm, :class:`policy.task.masks.MaskConfig`, so that thin parts such as a spoon's handle
   count).
2. **Regions of one colour**: the color-state-map is an object's colour times the Lambert shade
   of its top face (:func:`chid.maps.render_state_maps`), so along one object the direction of
   the RGB vector stays put while its length varies with the shade, smoothly on curved faces.
   Two 4-neighbours belong together when their colour directions lie within
   ``GapConfig.chroma_deg`` (plus what uint8 rounding moves a dark colour's direction) and their
   brightness within ``GapConfig.shade_ratio``; one pixel of every other pair is cut, and the
   4-connected parts left are the regions (specks below ``min_area_px`` dropped).
3. **Height steps**: a region of one colour is split where its heights step by more than
   ``GapConfig.step_m`` between neighbours into parts side by side that are each thicker than
   ``core_px`` (two touching objects of one colour and different heights). A thin part (the
   steep edge of a round object, a tumbler's rim) or one inside another's outline (a vessel's
   floor inside its rim, a flat top inside its bevel) splits nothing. The pixels cut between
   two regions then join one of them, so that touching objects read 0 apart.
4. **Gaps**: each region's top-view clearance is the distance from its pixels to the nearest
   pixel of another region (a distance transform), less one pixel (a footprint's edge lies
   within half a pixel outside its pixel centres), capped at ``GapConfig.cap``. The scene reads
   separated when every region's clearance reaches ``GapConfig.clearance``.

The top view's gap never exceeds the 3-D one (a projection shortens distances), so the reader
errs towards "separated" where it merges two touching objects into one region (one colour and
one height) and by the pixel (a gap read in whole pixels is off by up to 3.5 mm either way),
and towards "not separated" where it splits one object. Its angle, step and clearance were
chosen on scenes of fresh seeds, never the protocol's (docs/experiments/gap-stop.md).

Maps as :class:`policy.task.env.Observation`: color (S, S, 3) uint8 RGB, depth (S, S) float32
heights in m above the table, pixel (row, col) of :class:`chid.workspace.Workspace` (rows
along +y, cols along +x) at ``Workspace.resolution`` m per pixel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from chid.maps import AMBIENT
from chid.workspace import Workspace


@dataclass(frozen=True)
class GapConfig:
    height_min: float = 0.003        # m above the table: an object pixel (the table renders at 0)
    # Two neighbours of one object: colour directions within this angle, in degrees, plus the
    # rounding allowance below.
    chroma_deg: float = 1.0
    # uint8 rounding moves each channel by up to half a level: a colour of length |c| (levels)
    # turns by up to about rounding / |c| rad, so dark colours get that much more angle.
    rounding: float = 0.5
    # Lambert shades lie in [AMBIENT, 1] (chid.maps), so two pixels of one object differ in
    # brightness by at most 1 / AMBIENT; 10% above it for the rounding of dark colours.
    shade_ratio: float = 1.1 / AMBIENT
    # m: a height step between same-coloured neighbours that may split a region. Steps of 1-2 cm
    # split the test kinds' many-level objects (a duck's head, a bottle's cap) too often.
    step_m: float = 0.03
    core_px: int = 2                 # px: a height part splits only if it survives this erosion
    min_area_px: int = 12            # px: smaller regions (specks at colour edges) are dropped
    # m: the gap every region needs. chid's clearance is 2 cm (LabelConfig.clearance_cap); a
    # gap read in whole pixels is off by up to a pixel (3.5 mm) either way, and 1.95 cm scored
    # best on scenes of fresh seeds. The chosen angle, step and clearance:
    # docs/experiments/gap-stop.md.
    clearance: float = 0.0195
    cap: float = 0.03                # m: gaps are reported up to this

    def __post_init__(self):
        if self.height_min < 0 or self.chroma_deg < 0 or self.rounding < 0:
            raise ValueError("need height_min >= 0 m, chroma_deg >= 0 and rounding >= 0")
        if self.shade_ratio < 1 or self.step_m <= 0:
            raise ValueError(f"need shade_ratio >= 1 and step_m > 0 m, got {self.shade_ratio} "
                             f"and {self.step_m}")
        if self.core_px < 0 or self.min_area_px < 1:
            raise ValueError("need core_px >= 0 and min_area_px >= 1")
        if not 0 < self.clearance <= self.cap:
            raise ValueError(f"need 0 < clearance <= cap, got {self.clearance} and {self.cap} m")


class GapReading(NamedTuple):
    """What :func:`read_gaps` sees: ``labels`` (S, S) int32 in map pixels, 0 for the table and
    the pixels no region holds, k for region k (1-based); ``gaps`` (K,) float64, region k's
    top-view clearance in m at index k - 1, capped at ``GapConfig.cap``; ``separated``: every
    gap reaches ``GapConfig.clearance`` (True for an empty table, as S = 1 is)."""
    labels: np.ndarray
    gaps: np.ndarray
    separated: bool

    @property
    def min_gap(self) -> float:
        """The smallest gap in m (inf on an empty table)."""
        return float(self.gaps.min()) if self.gaps.size else math.inf


def _pairs():
    """Index pairs (a, b) of the 4-neighbours along rows and along cols of a 2-D map."""
    yield (slice(None), slice(0, -1)), (slice(None), slice(1, None))
    yield (slice(0, -1), slice(None)), (slice(1, None), slice(None))


def _cut_and_label(keep: np.ndarray, apart) -> tuple[int, np.ndarray, np.ndarray]:
    """4-connected parts of ``keep`` (bool map) once one pixel of every 4-neighbour pair that
    ``apart(a, b)`` (bool over the pair slices) calls apart is removed: (count incl. 0, labels
    int32, areas)."""
    cut = np.zeros(keep.shape, bool)
    for a, b in _pairs():
        cut[a] |= keep[a] & keep[b] & apart(a, b)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(
        (keep & ~cut).astype(np.uint8), connectivity=4, ltype=cv2.CV_32S)
    return count, labels, stats[:, cv2.CC_STAT_AREA]


def colour_regions(color: np.ndarray, depth: np.ndarray,
                   config: GapConfig = GapConfig()) -> np.ndarray:
    """(S, S) int32 regions of one colour (module docstring, steps 1-2): 0 for the table, the cut
    pixels and the specks; k for region k. ``color`` (S, S, 3) uint8, ``depth`` (S, S) m."""
    mask = np.asarray(depth) > config.height_min
    r, g, b = np.moveaxis(np.asarray(color, np.float32), -1, 0)
    length = np.sqrt(r * r + g * g + b * b) + 1e-6                 # levels
    r, g, b = r / length, g / length, b / length                   # the colour's direction
    slack = config.rounding / length                               # rad of rounding per pixel
    log_len = np.log(length + 1.0)
    chroma = math.radians(config.chroma_deg)
    max_log_ratio = math.log(config.shade_ratio)

    def apart(i, j):
        cos = np.clip(r[i] * r[j] + g[i] * g[j] + b[i] * b[j], -1.0, 1.0)
        return ((np.arccos(cos) > chroma + slack[i] + slack[j])
                | (np.abs(log_len[i] - log_len[j]) > max_log_ratio))

    _, labels, areas = _cut_and_label(mask, apart)
    small = areas < config.min_area_px
    small[0] = True
    labels[small[labels]] = 0
    return labels


def split_steps(labels: np.ndarray, depth: np.ndarray,
                config: GapConfig = GapConfig()) -> np.ndarray:
    """``labels`` ((S, S) int32 regions of one colour, :func:`colour_regions`) with each region
    that height steps of more than ``config.step_m`` cut into two or more thick parts side by
    side (module docstring, step 3) split into those parts, each of its pixels going to the
    nearest part; relabelled 1..K. ``depth`` (S, S) m."""
    depth = np.asarray(depth, np.float32)
    keep = labels > 0
    _, parts, areas = _cut_and_label(
        keep, lambda a, b: (np.abs(depth[a] - depth[b]) > config.step_m)
        | (labels[a] != labels[b]))
    kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    core = cv2.erode((parts > 0).astype(np.uint8), kernel, iterations=config.core_px) > 0
    thick = np.unique(parts[core])
    thick = thick[(thick > 0) & (areas[thick] >= config.min_area_px)]
    owner = np.zeros(len(areas), np.int32)          # the colour region of each part
    owner[parts[keep]] = labels[keep]
    out = labels.copy()
    next_label = int(labels.max()) + 1
    for region in np.unique(owner[thick]):
        mine_parts = thick[owner[thick] == region]
        if len(mine_parts) < 2:
            continue
        mine_parts = [p for p in mine_parts if not _nested(parts, p, mine_parts)]
        if len(mine_parts) < 2:
            continue
        seeds = np.isin(parts, mine_parts)
        _, nearest = cv2.distanceTransformWithLabels(
            (~seeds).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        part_of_seed = np.zeros(int(nearest.max()) + 1, np.int32)
        part_of_seed[nearest[seeds]] = parts[seeds]
        new_label = np.zeros(len(areas), np.int32)
        new_label[mine_parts] = next_label + np.arange(len(mine_parts), dtype=np.int32)
        mine = labels == region
        out[mine] = new_label[part_of_seed[nearest[mine]]]
        next_label += len(mine_parts)
    present = np.unique(out[out > 0])
    relabel = np.zeros(next_label, np.int32)
    relabel[present] = np.arange(1, len(present) + 1, dtype=np.int32)
    return relabel[out]


def _filled(mask: np.ndarray) -> np.ndarray:
    """``mask`` (bool) with its holes filled."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(out, contours, -1, 1, thickness=-1)
    return out > 0


def _nested(parts: np.ndarray, p: int, others) -> bool:
    """Whether part ``p`` of ``parts`` lies in a hole of another of the parts ``others``: a
    vessel's floor inside its rim, a flat top inside its bevel. Two objects side by side never
    enclose each other."""
    mine = parts == p
    return any(_filled(parts == q)[mine].all() for q in others if q != p)


def region_gaps(labels: np.ndarray, resolution: float = Workspace().resolution,
                cap: float = GapConfig().cap) -> np.ndarray:
    """(K,) float64 top-view clearance in m of each region k = 1..K of ``labels`` ((S, S) int,
    0 for none) at index k - 1: the distance from its pixel centres to the nearest pixel centre
    of another region less one pixel (each footprint's edge lies within half a pixel outside its
    pixel centres), capped at ``cap``; the cap for a region with no other within it."""
    k = int(labels.max()) if labels.size else 0
    gaps = np.full(k, cap)
    reach = int(math.ceil(cap / resolution)) + 2           # px: farther neighbours are capped
    boxes = [None] * k
    rows, cols = np.nonzero(labels)
    ids = labels[rows, cols] - 1
    for i in range(k):
        r, c = rows[ids == i], cols[ids == i]
        if r.size:
            boxes[i] = (max(r.min() - reach, 0), r.max() + reach + 1,
                        max(c.min() - reach, 0), c.max() + reach + 1)
    for i, box in enumerate(boxes):
        if box is None:
            continue
        window = labels[box[0]:box[1], box[2]:box[3]]
        others = (window > 0) & (window != i + 1)
        if not others.any():
            continue
        dist = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        gaps[i] = min(cap, max(0.0, (float(dist[window == i + 1].min()) - 1.0) * resolution))
    return gaps


def object_regions(color: np.ndarray, depth: np.ndarray,
                   config: GapConfig = GapConfig()) -> np.ndarray:
    """(S, S) int32 regions of one object each, read from the state maps (module docstring,
    steps 1-3): 0 for the table and the pixels no region holds (specks), k for region k; the
    pixels cut between two regions join one of them."""
    labels = split_steps(colour_regions(color, depth, config), depth, config)
    return _grow_into(labels, np.asarray(depth) > config.height_min)


def _grow_into(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``labels`` with each pixel of ``mask`` that no region holds but that 4-neighbours one
    given that region's label (the largest of its neighbours'): the pixels cut between two
    touching regions, so that those read 0 apart rather than one pixel."""
    grown = labels.copy()
    for a, b in _pairs():
        grown[a] = np.maximum(grown[a], labels[b])
        grown[b] = np.maximum(grown[b], labels[a])
    return np.where(mask & (labels == 0), grown, labels)


def read_gaps(color: np.ndarray, depth: np.ndarray, config: GapConfig = GapConfig(),
              workspace: Workspace = Workspace()) -> GapReading:
    """The :class:`GapReading` of one state: its regions (:func:`object_regions`), each
    region's top-view clearance (:func:`region_gaps`) and whether every one reaches
    ``config.clearance``. ``color`` (S, S, 3) uint8 RGB and ``depth`` (S, S) float32 heights
    in m above the table, as :class:`policy.task.env.Observation` holds them; the maps are
    cropped to the objects first (work in the objects' box, not the table's)."""
    color, depth = np.asarray(color), np.asarray(depth)
    labels = np.zeros(depth.shape, np.int32)
    rows, cols = np.nonzero(depth > config.height_min)
    if not rows.size:
        return GapReading(labels, np.zeros(0), True)
    margin = 1
    r0, r1 = max(rows.min() - margin, 0), rows.max() + margin + 1
    c0, c1 = max(cols.min() - margin, 0), cols.max() + margin + 1
    labels[r0:r1, c0:c1] = object_regions(color[r0:r1, c0:c1], depth[r0:r1, c0:c1], config)
    gaps = region_gaps(labels, workspace.resolution, config.cap)
    return GapReading(labels, gaps, bool(np.all(gaps >= config.clearance - 1e-9)))


def gaps_separated(color: np.ndarray, depth: np.ndarray, config: GapConfig = GapConfig(),
                   workspace: Workspace = Workspace()) -> bool:
    """Whether the state maps read separated (:func:`read_gaps`)."""
    return read_gaps(color, depth, config, workspace).separated
