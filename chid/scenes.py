"""Seeded scene specifications: which objects, what size and colour, how they are packed.

A :class:`SceneSpec` is drawn from an ``np.random.Generator`` alone, so a scene is reproducible
from its seed; :meth:`chid.sim.Simulation.load_scene` turns it into a settled PyBullet scene.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.catalogue import Catalogue
from chid.schema import DIFFICULTIES

SCENE_MODES = (*DIFFICULTIES, "mixed")


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn. Distances in meters.

    The paper's curriculum has easy scenes "with clear gaps between objects" and difficult ones
    "packed tightly"; the gaps below are our reading of that.
    """

    objects_min: int = 3
    objects_max: int = 6                    # paper: n in [3, 6] train, [3, 8] test
    difficulty: str = "mixed"               # "easy", "difficult" or "mixed"
    easy_share: float = 0.5                 # share of easy scenes in "mixed"
    easy_gap: tuple[float, float] = (0.005, 0.03)      # clear gaps, 1.5-9 px, up to 1.5 finger widths
    difficult_gap: tuple[float, float] = (0.0, 0.002)  # touching or nearly
    center_jitter: float = 0.08             # cluster centre within +-this of the workspace centre

    def __post_init__(self):
        if not 1 <= self.objects_min <= self.objects_max:
            raise ValueError(f"need 1 <= objects min <= max, got {self.objects_min}, {self.objects_max}")
        if self.difficulty not in SCENE_MODES:
            raise ValueError(f"unknown difficulty {self.difficulty!r}; choose from {SCENE_MODES}")
        if not 0.0 <= self.easy_share <= 1.0:
            raise ValueError(f"easy_share must lie in [0, 1], got {self.easy_share}")
        for lo, hi in (self.easy_gap, self.difficult_gap):
            if not 0.0 <= lo <= hi:
                raise ValueError("gap ranges need 0 <= low <= high")


@dataclass(frozen=True)
class ObjectSpec:
    kind: int                               # index into the catalogue
    scale: tuple[float, float, float]       # per-axis factor on the kind's nominal size
    color: tuple[float, float, float]       # RGB in [0, 1]
    yaw: float                              # heading on the table, rad
    bearing: float                          # direction it is packed in from, rad, robot frame
    gap: float                              # distance to its nearest neighbour when packed, m


@dataclass(frozen=True)
class SceneSpec:
    difficulty: str
    center: tuple[float, float]             # robot frame, m
    objects: tuple[ObjectSpec, ...]


def sample_scene(rng: np.random.Generator, catalogue: Catalogue, split: str, config: SceneConfig,
                 center: np.ndarray) -> SceneSpec:
    """Draw a scene of ``split`` kinds around ``center`` (the workspace centre, robot frame, m).

    Kinds are distinct within a scene whenever the split has enough of them.
    """
    kinds = [catalogue.index(k.name) for k in catalogue.in_split(split)]
    if not kinds:
        raise ValueError(f"the catalogue has no {split!r} objects")
    n = int(rng.integers(config.objects_min, config.objects_max + 1))
    if config.difficulty == "mixed":
        difficulty = "easy" if rng.random() < config.easy_share else "difficult"
    else:
        difficulty = config.difficulty
    gap_lo, gap_hi = config.easy_gap if difficulty == "easy" else config.difficult_gap
    chosen = rng.choice(kinds, size=n, replace=n > len(kinds))
    objects = []
    for k in chosen:
        kind = catalogue.kinds[int(k)]
        j = kind.size_jitter
        scale = rng.uniform(1 - j, 1 + j, size=3)
        scale[1] = scale[0]  # keep round things round: x and y scale together
        base = np.asarray(kind.colors[int(rng.integers(len(kind.colors)))])
        color = np.clip(base + rng.normal(0.0, 0.04, size=3), 0.0, 1.0)
        objects.append(ObjectSpec(kind=int(k), scale=tuple(scale.tolist()),
                                  color=tuple(color.tolist()), yaw=float(rng.uniform(-np.pi, np.pi)),
                                  bearing=float(rng.uniform(-np.pi, np.pi)),
                                  gap=float(rng.uniform(gap_lo, gap_hi))))
    offset = rng.uniform(-config.center_jitter, config.center_jitter, size=2)
    return SceneSpec(difficulty=difficulty, center=tuple((np.asarray(center) + offset).tolist()),
                     objects=tuple(objects))
