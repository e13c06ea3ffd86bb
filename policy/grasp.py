"""The parallel-jaw grasp primitive: a simulated two-finger gripper descends, closes, lifts.

The gripper is a real PyBullet body in the scene's client: a palm held by a fixed constraint
(moved kinematically, as :meth:`chid.sim.Simulation.push` moves the pusher) and two box fingers
on prismatic joints driven by force-limited motors, so it holds an object by friction alone.
Like :mod:`chid.sim`, this module passes the simulation's client id with every call.

Frames: robot frame, meters; the jaw heading ``angle`` (rad, from +x towards +y) is the axis
along which the fingers close.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.sim import Simulation, _quat_yaw, pb

PARKED = (0.0, 1.0, 5.0)  # where the gripper waits: far above the table, apart from the pusher


@dataclass(frozen=True)
class GraspConfig:
    """Gripper geometry and motion. Meters, seconds, newtons."""

    # Fingers 1 cm thick, 2 cm wide, 6 cm long. Open, their inner faces are 5 cm from the centre,
    # inside the released finger boxes (10-16 px = 3.5-5.6 cm): a 10 cm stroke, wider than a
    # Robotiq-85's 8.5 cm, so that cups and tumblers of the test kinds fit between the fingers.
    open_half_width: float = 0.05
    finger_half_extents: tuple[float, float, float] = (0.005, 0.01, 0.03)
    palm_half_extents: tuple[float, float, float] = (0.055, 0.015, 0.01)
    # Bullet multiplies the two bodies' friction coefficients: 3.0 against the kinds' 0.3-0.8
    # gives 0.9-2.4, rubber finger pads on household items.
    finger_friction: float = 3.0
    grip_depth: float = 0.05          # fingertips this far below the object's top at the grasp
    tip_clearance: float = 0.003      # ... but never lower than this above the table
    approach_clearance: float = 0.01  # start above the highest point within reach of the fingers
    descend_speed: float = 0.5        # m/s
    close_speed: float = 0.25         # m/s per finger
    close_force: float = 80.0         # N per finger
    close_s: float = 0.25             # time given to closing
    lift_height: float = 0.15         # how far the gripper rises
    lift_speed: float = 0.4           # m/s
    hold_s: float = 0.1               # after the lift, before the check (a slipping object drops)
    success_height: float = 0.05      # lifted when the object's lowest point is this above the table
    max_force: float = 200.0          # of the palm's constraint

    def __post_init__(self):
        if min(self.open_half_width, self.close_force, self.lift_height, self.descend_speed,
               self.close_speed, self.lift_speed) <= 0:
            raise ValueError("widths, forces, heights and speeds must be positive")
        if not 0 < self.success_height < self.lift_height:
            raise ValueError("need 0 < success_height < lift_height")


@dataclass(frozen=True)
class GraspOutcome:
    success: bool
    lifted: tuple[int, ...]   # object indices (Simulation.bodies order before removal) lifted clear
    reached: bool             # the fingertips reached the grasp height (False: landed on something)
    steps: int                # physics steps taken


def grasp_heights(depth: np.ndarray, pixel, angle: float, half_width_px: float,
                  reach_px: float) -> tuple[float, float]:
    """Heights (m above the table) that set a grasp's descent, from a depth-state-map.

    depth: (S, S) heights in meters; pixel: (row, col), fractional allowed; angle: jaw heading
    (rad). Returns ``top``, the highest point on the jaw's line between the open fingers
    (``half_width_px`` each side: what the fingers close on), and ``approach``, the highest point
    within ``reach_px`` of the pixel (what the open gripper must clear on its way down).
    """
    depth = np.asarray(depth)
    h, w = depth.shape
    t = np.arange(-np.ceil(half_width_px), np.ceil(half_width_px) + 1)
    rows = np.clip(np.rint(pixel[0] + t * np.sin(angle)).astype(int), 0, h - 1)
    cols = np.clip(np.rint(pixel[1] + t * np.cos(angle)).astype(int), 0, w - 1)
    rr, cc = np.ogrid[:h, :w]
    near = (rr - pixel[0]) ** 2 + (cc - pixel[1]) ** 2 <= reach_px ** 2
    return float(depth[rows, cols].max()), float(depth[near].max(initial=0.0))


class ParallelJawGripper:
    """A two-finger gripper in ``sim``'s world. Build one after every ``sim.load_scene`` (a reset
    empties the world, gripper included)."""

    def __init__(self, sim: Simulation, config: GraspConfig = GraspConfig()):
        self.sim, self.config = sim, config
        c, g = sim.client, config
        palm = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=g.palm_half_extents, physicsClientId=c)
        finger = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=g.finger_half_extents,
                                         physicsClientId=c)
        fx, fz = g.open_half_width + g.finger_half_extents[0], g.palm_half_extents[2] + g.finger_half_extents[2]
        self.body = pb.createMultiBody(
            0.5, palm, -1, basePosition=PARKED,
            linkMasses=[0.05, 0.05], linkCollisionShapeIndices=[finger, finger],
            linkVisualShapeIndices=[-1, -1], linkPositions=[[fx, 0, -fz], [-fx, 0, -fz]],
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2, linkJointAxis=[[-1, 0, 0], [1, 0, 0]],
            physicsClientId=c)  # joint q > 0 moves a finger inwards; q = 0 is open
        for link in (-1, 0, 1):
            pb.changeDynamics(self.body, link, lateralFriction=g.finger_friction, physicsClientId=c)
        self._joint = pb.createConstraint(self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                          PARKED, physicsClientId=c)
        # the base's origin is the palm centre; fingertips are this far below it
        self.tip_below = fz + g.finger_half_extents[2]
        self._fingers(0.0, reset=True)

    def _fingers(self, target: float, reset: bool = False) -> None:
        c, g = self.sim.client, self.config
        for j in (0, 1):
            if reset:
                pb.resetJointState(self.body, j, target, 0.0, physicsClientId=c)
            pb.setJointMotorControl2(self.body, j, pb.POSITION_CONTROL, targetPosition=target,
                                     force=g.close_force, maxVelocity=g.close_speed, physicsClientId=c)

    def _place(self, xyz, yaw: float, teleport: bool = False) -> None:
        c, orn = self.sim.client, _quat_yaw(yaw)
        if teleport:
            pb.resetBasePositionAndOrientation(self.body, list(xyz), orn, physicsClientId=c)
            pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        pb.changeConstraint(self._joint, list(xyz), orn, maxForce=self.config.max_force,
                            physicsClientId=c)

    def _touching(self) -> bool:
        c = self.sim.client
        return any(pb.getContactPoints(self.body, b, physicsClientId=c) for b in self.sim.bodies)

    def _park(self) -> None:
        self._place(PARKED, 0.0, teleport=True)
        self._fingers(0.0, reset=True)

    def grasp(self, xy, angle: float, top: float, approach_top: float) -> GraspOutcome:
        """Grasp at robot-frame ``xy`` (m) with the jaw closing along ``angle`` (rad).

        ``top``: height (m above the table) of the surface at the grasp point; the fingertips go
        to ``top - grip_depth`` (not lower than ``tip_clearance``). ``approach_top``: the highest
        point under the open gripper; the descent starts above it. The descent stops early on
        contact (fingers landing on an object), then the jaw closes and lifts; objects lifted
        clear of the table are removed from the simulation. The rest stay where physics puts them.
        """
        sim, g = self.sim, self.config
        z0, steps0 = sim.workspace.z_min, sim.steps
        tip_goal = z0 + max(top - g.grip_depth, g.tip_clearance)
        tip_start = max(z0 + approach_top + g.approach_clearance, tip_goal)
        x, y = float(xy[0]), float(xy[1])
        self._fingers(0.0, reset=True)
        self._place((x, y, tip_start + self.tip_below), angle, teleport=True)
        n = max(1, int(np.ceil((tip_start - tip_goal) / g.descend_speed / sim.physics.time_step)))
        reached, z = True, tip_start
        for k in range(1, n + 1):
            z = tip_start + (tip_goal - tip_start) * k / n
            self._place((x, y, z + self.tip_below), angle)
            sim.step()
            if k < n and self._touching():
                reached = False   # a finger landed on something: close from here
                break
        self._fingers(g.open_half_width)
        sim.step(max(1, int(round(g.close_s / sim.physics.time_step))))
        n = max(1, int(np.ceil(g.lift_height / g.lift_speed / sim.physics.time_step)))
        for k in range(1, n + 1):
            self._place((x, y, z + g.lift_height * k / n + self.tip_below), angle)
            sim.step()
        sim.step(max(1, int(round(g.hold_s / sim.physics.time_step))))
        lifted = tuple(i for i, b in enumerate(sim.bodies)
                       if pb.getAABB(b, physicsClientId=sim.client)[0][2] > z0 + g.success_height)
        for i in reversed(lifted):
            sim.remove(i)
        self._park()
        sim.settle()
        return GraspOutcome(bool(lifted), lifted, reached, sim.steps - steps0)
