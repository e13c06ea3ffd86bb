"""What is observed of a loaded scene: its state maps, poses, clearances and separation score.

The generator observes a scene before and after each push; the policy environment observes it
after every action. Both use :class:`SceneObserver`, so maps and scores are made one way only.
"""
from __future__ import annotations

import numpy as np

from chid.maps import object_geometry, render_state_maps
from chid.separation import LabelConfig, nearest_clearance, separation_score
from chid.sim import Simulation
from chid.workspace import Workspace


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

    def observe(self) -> dict:
        """maps (StateMaps), pose (M, 7) and clearance (M,) padded with NaN, score S, out, overlap."""
        n, m, cap = len(self.geoms), self.max_objects, self.label.clearance_cap
        poses = self.sim.poses()
        distances = self.sim.distances(cap)
        clearance = nearest_clearance(distances, cap)
        maps = render_state_maps(self.geoms, self.colors, poses, self.workspace)
        pose_pad = np.full((m, 7), np.nan, np.float32)
        pose_pad[:n] = poses
        clear_pad = np.full(m, np.nan, np.float32)
        clear_pad[:n] = clearance
        return {"maps": maps, "pose": pose_pad, "clearance": clear_pad,
                "score": separation_score(clearance, cap),
                "out": bool(self.sim.out_of_workspace().any()),
                "overlap": self.sim.overlapping(distances)}
