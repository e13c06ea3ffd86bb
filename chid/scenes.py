"""Seeded scene specifications: which objects, what size and colour, how they are packed.

A :class:`SceneSpec` is drawn from an ``np.random.Generator`` alone, so a scene is reproducible
from its seed; :meth:`chid.sim.Simulation.load_scene` turns it into a settled PyBullet scene.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from chid.config import SceneConfig

if TYPE_CHECKING:
    from chid.catalogue import Catalogue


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
