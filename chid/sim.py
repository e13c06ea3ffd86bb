"""A PyBullet client's life: connect, build a scene, push, settle, read poses and distances.

This is the only module of :mod:`chid` that simulates with PyBullet (mesh processing borrows its
V-HACD: :func:`chid.meshes.convex_decomposition`). Every call passes the client id of its own
:class:`Simulation`, so several simulations can live in one process.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from chid.bullet import import_pybullet
from chid.config import PhysicsConfig
from chid.geometry import TABLE_COLOR, quat_yaw
from chid.workspace import Camera, Workspace

if TYPE_CHECKING:
    from chid.scenes import SceneSpec

pb = import_pybullet()

PARKED = (0.0, 0.0, 5.0)  # where the pusher waits, far above the table and out of every view
# PyBullet wraps every convex mesh part in a 1 mm collision margin: bodies touch when their
# margins meet, and distances are measured between the margin surfaces.
COLLISION_MARGIN = 0.001


class Simulation:
    """One PyBullet DIRECT client holding at most one scene at a time.

    ``visuals=True`` also creates visual shapes so that :meth:`render_rgbd` can take camera
    pictures; the dataset's state maps do not need them (see :mod:`chid.maps`).
    """

    def __init__(self, workspace: Workspace = Workspace(), physics: PhysicsConfig = PhysicsConfig(),
                 visuals: bool = False):
        self.workspace, self.physics, self.visuals = workspace, physics, visuals
        self.client = pb.connect(pb.DIRECT)
        self.bodies: list[int] = []
        self.hulls: list[np.ndarray] = []   # each body's collision vertices, (V, 3) m, body frame
        self.steps = 0  # physics steps taken by this client, for benchmarks
        # the (n, 7) poses of the last respawn while nothing has moved since, else None
        self._respawned: np.ndarray | None = None
        self.reset()

    # --- lifecycle -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Empty the world: table plane and parked pusher only. Fresh state, hence reproducible."""
        c, ph = self.client, self.physics
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -ph.gravity, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=ph.time_step,
                                     numSolverIterations=ph.solver_iterations,
                                     enableConeFriction=int(ph.cone_friction),
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        table_vis = -1
        if self.visuals:
            table_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[2, 2, 1e-3],
                                             visualFramePosition=[0, 0, -1e-3],
                                             rgbaColor=[*TABLE_COLOR, 1.0], physicsClientId=c)
        self.table = pb.createMultiBody(0, plane, table_vis, basePosition=[0, 0, self.workspace.z_min],
                                        physicsClientId=c)
        box = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=ph.pusher_half_extents,
                                      physicsClientId=c)
        self.pusher = pb.createMultiBody(1.0, box, basePosition=PARKED, physicsClientId=c)
        pb.changeDynamics(self.pusher, -1, lateralFriction=0.5, physicsClientId=c)
        self._pusher_joint = pb.createConstraint(self.pusher, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0],
                                                 [0, 0, 0], PARKED, physicsClientId=c)
        self.bodies, self.hulls = [], []
        self._respawned = None

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- building scenes -----------------------------------------------------------------------
    def spawn(self, kind, scale, color, xy, yaw: float) -> int:
        """Add one object resting on the table at robot-frame ``xy`` (m) with heading ``yaw`` (rad)."""
        c, self._respawned = self.client, None
        scale = [float(s) for s in scale]
        col = pb.createCollisionShape(pb.GEOM_MESH, fileName=kind.collision_file, meshScale=scale,
                                      physicsClientId=c)
        vis = -1
        if self.visuals:
            vis = pb.createVisualShape(pb.GEOM_MESH, vertices=(kind.visual_vertices * scale).tolist(),
                                       indices=kind.visual_faces.ravel().tolist(),
                                       rgbaColor=[*color, 1.0], physicsClientId=c)
        mass = kind.mass_kg * float(np.prod(scale))
        body = pb.createMultiBody(mass, col, vis, basePosition=[xy[0], xy[1], self.workspace.z_min
                                                                + 5e-4],
                                  baseOrientation=quat_yaw(yaw), physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=kind.friction, rollingFriction=1e-4,
                          spinningFriction=1e-3, physicsClientId=c)
        self.bodies.append(body)
        self.hulls.append(np.concatenate(kind.parts) * np.asarray(scale))
        return body

    def _move(self, body: int, xy, yaw: float) -> None:
        self._respawned = None
        pb.resetBasePositionAndOrientation(body, [xy[0], xy[1], self.workspace.z_min + 5e-4],
                                           quat_yaw(yaw), physicsClientId=self.client)

    def _closer_than(self, body: int, others, gap: float) -> bool:
        for other in others:
            if pb.getClosestPoints(body, other, gap, physicsClientId=self.client):
                return True
        return False

    def load_scene(self, spec: SceneSpec, catalogue) -> bool:
        """Build ``spec`` packed around its centre, settle, and say whether the result is valid.

        Packing: the first object sits at the centre; each next one comes in from far away along
        its own bearing towards the centroid of those placed, and stops where its collision
        geometry is ``gap`` from the nearest placed object (bisection to 0.1 mm).
        """
        self.reset()
        placed: list[int] = []
        for obj in spec.objects:
            kind = catalogue.kinds[obj.kind]
            if not placed:
                self.spawn(kind, obj.scale, obj.color, spec.center, obj.yaw)
                placed.append(self.bodies[-1])
                continue
            anchor = np.mean([self.position(b)[:2] for b in placed], axis=0)
            bearing = np.array([np.cos(obj.bearing), np.sin(obj.bearing)])
            body = self.spawn(kind, obj.scale, obj.color, anchor + bearing, obj.yaw)
            far = 0.1 + max(np.linalg.norm(self.position(b)[:2] - anchor) for b in placed) \
                + float(np.max(kind.extents[:2] * obj.scale[:2]))
            good, step = far, 0.01
            self._move(body, anchor + bearing * good, obj.yaw)
            while good > 0:
                r = max(good - step, 0.0)
                self._move(body, anchor + bearing * r, obj.yaw)
                if self._closer_than(body, placed, obj.gap):
                    break
                good = r
            bad = max(good - step, 0.0)
            if good > 0:
                for _ in range(7):
                    mid = (good + bad) / 2
                    self._move(body, anchor + bearing * mid, obj.yaw)
                    if self._closer_than(body, placed, obj.gap):
                        bad = mid
                    else:
                        good = mid
            self._move(body, anchor + bearing * good, obj.yaw)
            placed.append(body)
        return self.settle() and self.is_valid()

    def respawn(self, spec: SceneSpec, catalogue, poses) -> None:
        """Empty the world (:meth:`reset`) and place ``spec``'s objects, in its order, at exactly
        ``poses`` ((n, 7): x, y, z in m and quaternion xyzw, robot frame, as :meth:`poses`
        gives them), at rest and without settling. Two respawns of the same spec and poses give
        the same simulator state, whatever came before: the canonical start of an episode.

        The poses read back afterwards (:meth:`poses`) can differ from ``poses`` in the last bit
        (PyBullet stores a rotation matrix and converts it back to a quaternion), and a respawn at
        those need not give this state again: :meth:`respawn_poses` gives the poses that do."""
        poses = np.array(poses, float)
        self.reset()
        for o, pose in zip(spec.objects, poses):
            body = self.spawn(catalogue.kinds[o.kind], o.scale, o.color, pose[:2], 0.0)
            pb.resetBasePositionAndOrientation(body, pose[:3].tolist(), pose[3:].tolist(),
                                               physicsClientId=self.client)
        self._respawned = poses

    def remove(self, index: int) -> None:
        """Take object ``index`` (0-based, order of :attr:`bodies`) out of the world, e.g. after
        a grasp lifted it; later objects shift down by one index."""
        pb.removeBody(self.bodies.pop(index), physicsClientId=self.client)
        self.hulls.pop(index)
        self._respawned = None

    # --- state ---------------------------------------------------------------------------------
    def position(self, body: int) -> np.ndarray:
        return np.array(pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])

    def poses(self) -> np.ndarray:
        """(n, 7) float64 object poses: x, y, z (m, robot frame), quaternion x, y, z, w."""
        out = np.empty((len(self.bodies), 7))
        for i, b in enumerate(self.bodies):
            pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=self.client)
            out[i, :3], out[i, 3:] = pos, orn
        return out

    def respawn_poses(self) -> np.ndarray:
        """(n, 7) poses as :meth:`poses`, from which :meth:`respawn` rebuilds the current scene
        bit for bit: those of the last respawn while nothing has moved since (no step, spawn,
        removal, move of an object or of the pusher), else the poses read back (:meth:`poses`),
        which rebuild it only to within rounding."""
        return self.poses() if self._respawned is None else self._respawned.copy()

    def distances(self, cap: float) -> np.ndarray:
        """(n, n) closest distance in meters between objects' collision surfaces, capped at ``cap``.

        Surfaces as PyBullet simulates them, i.e. with :data:`COLLISION_MARGIN` around each part,
        so touching objects are 0 apart. Negative entries are penetration; the diagonal is ``cap``.
        """
        n = len(self.bodies)
        d = np.full((n, n), float(cap))
        for i in range(n):
            for j in range(i + 1, n):
                pts = pb.getClosestPoints(self.bodies[i], self.bodies[j], cap,
                                          physicsClientId=self.client)
                if pts:
                    d[i, j] = d[j, i] = min(cap, min(p[8] for p in pts))
        return d

    def is_static(self) -> bool:
        ph = self.physics
        for b in self.bodies:
            lin, ang = pb.getBaseVelocity(b, physicsClientId=self.client)
            if max(map(abs, lin)) > ph.static_linear or max(map(abs, ang)) > ph.static_angular:
                return False
        return True

    def footprints(self) -> list[np.ndarray]:
        """Each object's footprint: its collision vertices at its current pose, projected on the
        table, (V, 2) robot-frame x, y in m."""
        out = []
        for body, hull in zip(self.bodies, self.hulls):
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
            rot = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            out.append((hull @ rot.T)[:, :2] + np.asarray(pos[:2]))
        return out

    def out_of_workspace(self) -> np.ndarray:
        """(n,) bool: the object's footprint is not on the mapped table, ``footprint_margin``
        inside its edges (:meth:`chid.workspace.Workspace.holds`, the one validity rule of a
        scene), or the object fell below the table."""
        margin = self.physics.footprint_margin
        z = self.poses()[:, 2] if self.bodies else np.zeros(0)
        return np.array([not self.workspace.holds(f, margin) for f in self.footprints()],
                        dtype=bool) | (z < self.workspace.z_min - 0.05)

    def overlapping(self, distances: np.ndarray | None = None) -> bool:
        """Two objects overlap deeper than ``max_penetration``; ``distances`` as :meth:`distances`
        gives them (computed here when not given)."""
        d = self.distances(0.0) if distances is None else distances
        return bool(-d.min(initial=0.0) > self.physics.max_penetration)

    def is_valid(self) -> bool:
        """At rest, no two objects overlapping deeper than allowed, everything on the table."""
        return self.is_static() and not self.out_of_workspace().any() and not self.overlapping()

    # --- dynamics ------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        self._respawned = None
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
        self.steps += n

    def settle(self) -> bool:
        """Step until every object is at rest; False if still moving after ``settle_max_s``."""
        ph = self.physics
        for _ in range(int(np.ceil(ph.settle_max_s / ph.time_step / ph.settle_check_every))):
            self.step(ph.settle_check_every)
            if self.is_static():
                return True
        return False

    def _place_pusher(self, xyz, yaw: float) -> None:
        orn, self._respawned = quat_yaw(yaw), None
        pb.resetBasePositionAndOrientation(self.pusher, xyz, orn, physicsClientId=self.client)
        pb.resetBaseVelocity(self.pusher, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        pb.changeConstraint(self._pusher_joint, list(xyz), orn, maxForce=self.physics.pusher_max_force,
                            physicsClientId=self.client)

    def push(self, start_xy, angle: float, length: float) -> str:
        """Push from ``start_xy`` (m) along heading ``angle`` (rad, from +x towards +y) for ``length`` m.

        The pusher appears at the start (returns False, touching nothing, if it would overlap an
        object there), moves at constant speed, is withdrawn, and the scene settles.

        Returns "done", "blocked" (start overlaps an object; nothing moved) or "moving" (the
        scene did not come to rest within ``settle_max_s``).
        """
        ph = self.physics
        z = self.workspace.z_min + ph.pusher_clearance + ph.pusher_half_extents[2]
        start = np.asarray(start_xy, float)
        self._place_pusher([start[0], start[1], z], angle)
        if self._closer_than(self.pusher, self.bodies, 0.0):
            self._place_pusher(PARKED, 0.0)
            return "blocked"
        heading = np.array([np.cos(angle), np.sin(angle)])
        n = max(1, int(round(length / ph.pusher_speed / ph.time_step)))
        orn = quat_yaw(angle)
        for k in range(1, n + 1):
            x, y = start + heading * (length * k / n)
            pb.changeConstraint(self._pusher_joint, [x, y, z], orn, maxForce=ph.pusher_max_force,
                                physicsClientId=self.client)
            self.step()
        self._place_pusher(PARKED, 0.0)
        return "done" if self.settle() else "moving"

    # --- cameras -------------------------------------------------------------------------------
    def render_rgbd(self, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A pinhole RGB-D picture of the scene (needs ``visuals=True``).

        Returns color (H, W, 3) uint8 and depth (H, W) float32: z-distance along the optical axis
        in meters, as a RealSense/Kinect driver gives it.
        """
        if not self.visuals:
            raise RuntimeError("render_rgbd needs Simulation(visuals=True)")
        cam = camera or self.workspace.camera
        view = pb.computeViewMatrix(cam.position, cam.target, cam.up, physicsClientId=self.client)
        proj = pb.computeProjectionMatrixFOV(cam.fov_y_deg, cam.width / cam.height, cam.near, cam.far,
                                             physicsClientId=self.client)
        _, _, rgba, zbuf, _ = pb.getCameraImage(cam.width, cam.height, view, proj, shadow=0,
                                                renderer=pb.ER_TINY_RENDERER,
                                                flags=pb.ER_NO_SEGMENTATION_MASK,
                                                physicsClientId=self.client)
        rgba = np.asarray(rgba, np.uint8).reshape(cam.height, cam.width, 4)
        zbuf = np.asarray(zbuf, np.float64).reshape(cam.height, cam.width)
        depth = cam.far * cam.near / (cam.far - (cam.far - cam.near) * zbuf)
        return rgba[..., :3].copy(), depth.astype(np.float32)
