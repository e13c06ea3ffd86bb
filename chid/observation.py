"""What is observed of a loaded scene: its state maps, poses, clearances and separation score.

The generator observes a scene before and after each push; the policy environment observes it
after every action. Both use :class:`SceneObserver`, so maps and scores are made one way only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.config import LabelConfig
from chid.maps import StateMaps, object_geometry, render_state_maps
from chid.separation import nearest_clearance, separation_score
from chid.sim import Simulation
from chid.workspace import Workspace


@dataclass(frozen=True)
class SceneState:
    """What :meth:`SceneObserver.observe` sees. Per-object rows are padded to ``max_objects``
    with NaN; object i is segmentation id i + 1."""

    maps: StateMaps               # color, depth (m above the table) and segmentation state maps
    pose: np.ndarray              # (M, 7) float32: x, y, z (m, robot frame), quaternion x, y, z, w
    clearance: np.ndarray         # (M,) float32 m, capped at LabelConfig.clearance_cap
    score: float                  # separation score S in [0, 1]
    out: bool                     # an object's centre left the mapped table
    overlap: bool                 # two objects interpenetrate deeper than PhysicsConfig allows


class SceneObserver:
    """Observes the scene ``spec`` loaded into ``sim``; per-object rows are padded to ``max_objects``."""

    def __init__(self, sim: Simulation, spec, catalogue, workspace: Workspace,
                 label: LabelConfig = LabelConfig(), max_objects: int | None = None):
        self.sim, self.workspace, self.label = sim, workspace, label
        kinds = [catalogue.kinds[o.kind] for o in spec.objects]
        self.geoms = [object_geometry(k.parts, k.planes, o.scale) for k, o in zip(kinds, spec.objects)]
        self.colors = [o.color for o in spec.objects]
        self.max_objects = max_objects or len(spec.objects)
        self.kinds = np.full(self.max_objects, -1, np.int16)
        self.kinds[:len(spec.objects)] = [o.kind for o in spec.objects]

    def remove(self, index: int) -> None:
        """Forget object ``index`` (0-based) as :meth:`chid.sim.Simulation.remove` does; later
        objects shift down by one index, and segmentation ids follow."""
        del self.geoms[index], self.colors[index]
        self.kinds[index:-1] = self.kinds[index + 1:].copy()
        self.kinds[-1] = -1

    def observe(self) -> SceneState:
        """The scene as it is now in ``sim``."""
        n, m, cap = len(self.geoms), self.max_objects, self.label.clearance_cap
        poses = self.sim.poses()
        distances = self.sim.distances(cap)
        clearance = nearest_clearance(distances, cap)
        maps = render_state_maps(self.geoms, self.colors, poses, self.workspace)
        pose_pad = np.full((m, 7), np.nan, np.float32)
        pose_pad[:n] = poses
        clear_pad = np.full(m, np.nan, np.float32)
        clear_pad[:n] = clearance
        return SceneState(maps, pose_pad, clear_pad, separation_score(clearance, cap),
                          bool(self.sim.out_of_workspace().any()), self.sim.overlapping(distances))
