"""The parallel-jaw grasp primitive: a simulated two-finger gripper descends, closes, lifts.

The gripper is a real PyBullet body in the scene's client: a palm held by a fixed constraint
(moved kinematically, as :meth:`chid.sim.Simulation.push` moves the pusher) and two fingers
(grids of box cells, ridged pads) on prismatic joints coupled by a gear and driven by
force-limited motors, so it holds an object by friction alone: nothing attaches it to the object.
The grasp is planned from the depth-state-map only (:func:`plan_grasp`): how wide to open, how
deep to go.
Like :mod:`chid.sim`, this module passes the simulation's client id with every call.

Frames: robot frame, meters; the jaw heading ``angle`` (rad, from +x towards +y) is the axis
along which the fingers close.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.geometry import quat_yaw
from chid.sim import Simulation, pb
from policy.task.masks import within

PARKED = (0.0, 1.0, 5.0)  # where the gripper waits: far above the table, apart from the pusher


@dataclass(frozen=True)
class GraspConfig:
    """Gripper geometry, pad material and motion. Meters, seconds, newtons, kilograms."""

    # Stroke: inner finger faces up to 7 cm from the centre, a 14 cm stroke (a Robotiq 2F-140
    # class gripper): the widest short side of any kind is the tissue box's 11.5 cm, 12.65 cm at
    # +10% size jitter, and the fingers need room either side of it.
    open_half_width: float = 0.07
    # The jaw opens only to the object's extent along the jaw line seen in the depth map, plus
    # this much each side (3 px of map resolution and the fingers' approach), as a real gripper
    # pre-shapes: narrower fingers meet fewer neighbours. Never less than min_open_half_width.
    open_margin: float = 0.015
    min_open_half_width: float = 0.03
    # Fingers 1 cm thick, 2.5 cm wide pads (a 2F-140's are 2.7 cm), 10 cm long: long enough that
    # the fingertips reach the lower, widest part of a 10 cm rubber duck or pear while the palm
    # stays above its top.
    finger_half_extents: tuple[float, float, float] = (0.005, 0.0125, 0.05)
    palm_half_extents: tuple[float, float, float] = (0.085, 0.02, 0.01)   # spans the open fingers
    # Each finger is a grid of box cells, 5 across its width and 5 along its length (see
    # ParallelJawGripper._finger_shape): several contact points on any object, not one. With
    # 3 across, a carrot (tapered, grasped 2.5 cm off its centre of mass) slipped in 3 of 20
    # isolated trials; with 5, in none.
    pad_cells: tuple[int, int] = (5, 5)
    palm_mass: float = 0.8            # the parts of a 2F-140 are about 1 kg in all
    finger_mass: float = 0.1
    # Pads: Bullet multiplies the two bodies' friction coefficients, so 2.0 against the kinds'
    # 0.4-0.9 gives 0.8-1.8, rubber on household items.
    finger_friction: float = 2.0
    # Depth: the fingertips go as deep as the fingers allow below the object's top (its highest
    # point on the jaw line) with the palm kept palm_clearance above it, so the flat pads span
    # the object's widest part (the lower body of a duck or pear, a cup's rim, a box's side) ...
    palm_clearance: float = 0.01
    tip_clearance: float = 0.003      # ... but never lower than this above the table
    approach_clearance: float = 0.01  # the descent starts this far above the highest point in reach
    descend_speed: float = 0.5        # m/s
    # Closing: velocity-limited fingers squeezing with at most grip_force each (a stalled motor
    # holds with its force limit: position control while closing, force control once in
    # contact), coupled so that they close symmetrically about the grasp point.
    close_speed: float = 0.15         # m/s per finger: 7 cm in under 0.5 s (half the speed
                                      # let the sponge drift out in the longer squeeze, at 25 N)
    # N per finger: 2 x 15 N x (0.8 .. 1.8) holds 24-54 N, at least 3.6x the weight of the
    # heaviest instance (a 0.67 kg jam jar) with the lift's acceleration; a 2F-140 grips with
    # 10-125 N. 25 N squeezed the fingers through a 15 g sponge (the solver yields first).
    grip_force: float = 15.0
    close_s: float = 0.5              # time given to closing before the lift
    lift_height: float = 0.15         # how far the gripper rises
    lift_speed: float = 0.25          # m/s on average; the lift accelerates smoothly
                                      # (smoothstep), at most 1.5x this speed, no jerk at the start
    hold_s: float = 0.25              # after the lift, before the check (a slipping object drops)
    success_height: float = 0.05      # lifted when the object's lowest point is this above the table
    max_force: float = 500.0          # N, of the palm's constraint: it follows its path under load
    # Solver iterations while the gripper acts, restored after: chid's 10 (PhysicsConfig, which
    # defines the dataset and must not change) let the finger motors squeeze through light
    # objects (a 15 g sponge); 50 keep the contacts stiff. Pushes are untouched.
    solver_iterations: int = 50

    def __post_init__(self):
        if min(self.open_half_width, self.grip_force, self.lift_height, self.descend_speed,
               self.close_speed, self.lift_speed, self.close_s) <= 0:
            raise ValueError("widths, forces, heights, speeds and times must be positive")
        if not 0 < self.min_open_half_width <= self.open_half_width:
            raise ValueError("need 0 < min_open_half_width <= open_half_width")
        if not 0 < self.success_height < self.lift_height:
            raise ValueError("need 0 < success_height < lift_height")
        if self.solver_iterations < 1:
            raise ValueError("solver_iterations must be at least 1")

    @property
    def finger_reach(self) -> float:
        """How far below an object's top the fingertips may go, the palm staying clear of it."""
        return 2 * self.finger_half_extents[2] - self.palm_clearance


@dataclass(frozen=True)
class GraspOutcome:
    success: bool
    lifted: tuple[int, ...]   # object indices (Simulation.bodies order before removal) lifted clear
    reached: bool             # the fingertips reached the grasp height (False: landed on something)
    gripped: bool             # after closing, both fingers touched the same object
    steps: int                # physics steps taken


@dataclass(frozen=True)
class GraspPlan:
    top: float               # m above the table: the object's highest point on the jaw line
    approach_top: float      # m above the table: the highest point under the opening gripper
    open_half_width: float   # m: how far each finger's inner face opens from the centre


def _first_run(line: np.ndarray) -> int:
    """Index of the last True of the first run of True in ``line`` (-1 if none): how far the
    object seen along a ray from the grasp point reaches (the grasp point may be off it)."""
    hits = np.flatnonzero(line)
    if hits.size == 0:
        return -1
    gaps = np.flatnonzero(~line[hits[0]:])
    return int(hits[0] + gaps[0] - 1) if gaps.size else line.size - 1


def _jaw_line(depth: np.ndarray, objects: np.ndarray, pixel, angle: float, resolution: float,
              config: GraspConfig) -> tuple[float, float]:
    """(open half width in m, the object's top in m) along the jaw line: the object is the first
    run of mask pixels each side of ``pixel`` up to the full stroke (a neighbour across a gap is
    not included), and the jaw opens to its farther end plus ``open_margin``."""
    h, w = objects.shape
    t = np.arange(int(np.ceil(config.open_half_width / resolution)) + 1)
    reach, top = 0, 0.0
    for sign in (1, -1):
        rows = np.rint(pixel[0] + sign * t * np.sin(angle)).astype(int)
        cols = np.rint(pixel[1] + sign * t * np.cos(angle)).astype(int)
        on = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        rows, cols = np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)
        end = _first_run(on & objects[rows, cols])
        if end >= 0:
            reach = max(reach, end)
            if depth is not None:
                top = max(top, float(depth[rows[:end + 1], cols[:end + 1]].max()))
    half = float(np.clip((reach + 0.5) * resolution + config.open_margin, config.min_open_half_width,
                         config.open_half_width))
    return half, top


def opening_px(objects: np.ndarray, pixels, angles, resolution: float,
               config: GraspConfig = GraspConfig()) -> np.ndarray:
    """How far (px) each finger's inner face opens from the grasp centre, for each (pixel,
    heading) pair: the opening :func:`plan_grasp` plans. pixels: (N, 2) (row, col); angles:
    (N,) rad; returns (N,) float. PolicyNMS (:func:`policy.task.nms.nms_confidence`) puts the finger
    boxes there."""
    return np.array([_jaw_line(None, objects, p, float(a), resolution, config)[0] / resolution
                     for p, a in zip(np.asarray(pixels).reshape(-1, 2), np.ravel(angles))])


def plan_grasp(depth: np.ndarray, objects: np.ndarray, pixel, angle: float, resolution: float,
               config: GraspConfig = GraspConfig()) -> GraspPlan:
    """The heights and the opening of a grasp, from a depth-state-map and its object mask.

    depth: (S, S) heights in meters above the table; objects: (S, S) bool object mask
    (:func:`policy.task.masks.object_mask`); pixel: (row, col); angle: jaw heading (rad, from +x
    towards +y); resolution: m/px. Along the jaw line, each side of the pixel up to the full
    stroke, the object is the first run of mask pixels (a neighbour across a gap is not
    included): the jaw opens to its farther end plus ``open_margin``, and ``top`` is its highest
    point. ``approach_top`` is the highest point within the open fingers' reach of the pixel.
    """
    depth = np.asarray(depth)
    half, top = _jaw_line(depth, objects, pixel, angle, resolution, config)
    out_px = (half + 2 * config.finger_half_extents[0]) / resolution + 1
    near = within(depth.shape, pixel, out_px)
    return GraspPlan(top, float(depth[near].max(initial=0.0)), half)


class ParallelJawGripper:
    """A two-finger gripper in ``sim``'s world. Build one after every ``sim.load_scene`` (a reset
    empties the world, gripper included)."""

    def __init__(self, sim: Simulation, config: GraspConfig = GraspConfig()):
        self.sim, self.config = sim, config
        c, g = sim.client, config
        palm = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=g.palm_half_extents, physicsClientId=c)
        finger = self._finger_shape()
        fx, fz = g.open_half_width + g.finger_half_extents[0], g.palm_half_extents[2] + g.finger_half_extents[2]
        self.body = pb.createMultiBody(
            g.palm_mass, palm, -1, basePosition=PARKED,
            linkMasses=[g.finger_mass] * 2, linkCollisionShapeIndices=[finger, finger],
            linkVisualShapeIndices=[-1, -1], linkPositions=[[fx, 0, -fz], [-fx, 0, -fz]],
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2, linkJointAxis=[[-1, 0, 0], [1, 0, 0]],
            physicsClientId=c)  # joint q > 0 moves a finger inwards; q = 0 is fully open
        pb.changeDynamics(self.body, -1, lateralFriction=g.finger_friction, physicsClientId=c)
        for link in (0, 1):
            pb.changeDynamics(self.body, link, lateralFriction=g.finger_friction,
                              frictionAnchor=1,
                              jointLowerLimit=0.0, jointUpperLimit=g.open_half_width,
                              physicsClientId=c)
        # one actuator drives both fingers in a real parallel jaw: a gear keeps q0 = q1
        gear = pb.createConstraint(self.body, 0, self.body, 1, pb.JOINT_GEAR, [1, 0, 0], [0, 0, 0],
                                   [0, 0, 0], physicsClientId=c)
        pb.changeConstraint(gear, gearRatio=-1, maxForce=4 * g.grip_force, erp=0.2, physicsClientId=c)
        self._joint = pb.createConstraint(self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                          PARKED, physicsClientId=c)
        # the base's origin is the palm centre; fingertips are this far below it
        self.tip_below = fz + g.finger_half_extents[2]
        self._open(g.open_half_width)

    def _finger_shape(self) -> int:
        """A finger: a grid of ``pad_cells`` (across, along its length) box cells, each its own
        convex child, so that a line contact (a carrot lying, a can standing) touches several
        cells and is held at several points, as a ridged rubber pad; one box would touch a
        cylinder at one point, about which the object swings free."""
        g, (hx, hy, hz) = self.config, self.config.finger_half_extents
        nu, nv = g.pad_cells
        cy, cz = (np.arange(nu) + 0.5) / nu * 2 * hy - hy, (np.arange(nv) + 0.5) / nv * 2 * hz - hz
        cells = [[0.0, float(y), float(z)] for y in cy for z in cz]
        return pb.createCollisionShapeArray([pb.GEOM_BOX] * len(cells),
                                            halfExtents=[[hx, hy / nu, hz / nv]] * len(cells),
                                            collisionFramePositions=cells,
                                            physicsClientId=self.sim.client)

    def _open(self, half_width: float) -> None:
        """Set the fingers, at rest, with inner faces ``half_width`` from the centre."""
        c, q = self.sim.client, self.config.open_half_width - half_width
        for j in (0, 1):
            pb.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
            pb.setJointMotorControl2(self.body, j, pb.POSITION_CONTROL, targetPosition=q,
                                     force=self.config.grip_force, physicsClientId=c)

    def _squeeze(self) -> None:
        """Close at ``close_speed``, pushing with at most ``grip_force``; a stall holds that force."""
        c, g = self.sim.client, self.config
        for j in (0, 1):
            pb.setJointMotorControl2(self.body, j, pb.VELOCITY_CONTROL, targetVelocity=g.close_speed,
                                     force=g.grip_force, physicsClientId=c)

    def _place(self, xyz, yaw: float, teleport: bool = False) -> None:
        c, orn = self.sim.client, quat_yaw(yaw)
        if teleport:
            pb.resetBasePositionAndOrientation(self.body, list(xyz), orn, physicsClientId=c)
            pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        pb.changeConstraint(self._joint, list(xyz), orn, maxForce=self.config.max_force,
                            physicsClientId=c)

    def _touching(self) -> bool:
        c = self.sim.client
        return any(pb.getContactPoints(self.body, b, physicsClientId=c) for b in self.sim.bodies)

    def _gripped(self) -> bool:
        """Both fingers touch the same object."""
        c = self.sim.client
        return any(all(pb.getContactPoints(self.body, b, j, -1, physicsClientId=c) for j in (0, 1))
                   for b in self.sim.bodies)

    def _park(self) -> None:
        self._place(PARKED, 0.0, teleport=True)
        self._open(self.config.open_half_width)

    def _solver_iterations(self, n: int) -> None:
        pb.setPhysicsEngineParameter(numSolverIterations=n, physicsClientId=self.sim.client)

    def grasp(self, xy, angle: float, plan: GraspPlan) -> GraspOutcome:
        """Grasp at robot-frame ``xy`` (m) with the jaw closing along ``angle`` (rad), as ``plan``
        (:func:`plan_grasp`) says: opened to ``plan.open_half_width``, the descent starting above
        ``plan.approach_top`` and the fingertips going ``finger_reach`` below ``plan.top`` (not
        lower than ``tip_clearance``). The descent stops early on contact (a finger landing on
        an object), then the jaw squeezes and lifts; objects lifted clear of the table are
        removed from the simulation. The rest stay where physics puts them.
        """
        sim, g = self.sim, self.config
        self._solver_iterations(g.solver_iterations)
        try:
            outcome = self._grasp(xy, angle, plan)
        finally:
            self._solver_iterations(sim.physics.solver_iterations)
        sim.settle()
        return outcome

    def _grasp(self, xy, angle: float, plan: GraspPlan) -> GraspOutcome:
        sim, g = self.sim, self.config
        dt, z0, steps0 = sim.physics.time_step, sim.workspace.z_min, sim.steps
        tip_goal = z0 + max(plan.top - g.finger_reach, g.tip_clearance)
        tip_start = max(z0 + plan.approach_top + g.approach_clearance, tip_goal)
        x, y = float(xy[0]), float(xy[1])
        self._open(plan.open_half_width)
        self._place((x, y, tip_start + self.tip_below), angle, teleport=True)
        n = max(1, int(np.ceil((tip_start - tip_goal) / g.descend_speed / dt)))
        reached, z = True, tip_start
        for k in range(1, n + 1):
            z = tip_start + (tip_goal - tip_start) * k / n
            self._place((x, y, z + self.tip_below), angle)
            sim.step()
            if k < n and self._touching():
                reached = False   # a finger landed on something: close from here
                break
        self._squeeze()
        sim.step(max(1, int(round(g.close_s / dt))))
        gripped = self._gripped()
        n = max(1, int(np.ceil(1.5 * g.lift_height / g.lift_speed / dt)))
        for k in range(1, n + 1):
            s = k / n
            self._place((x, y, z + g.lift_height * s * s * (3 - 2 * s) + self.tip_below), angle)
            sim.step()
        sim.step(max(1, int(round(g.hold_s / dt))))
        lifted = tuple(i for i, b in enumerate(sim.bodies)
                       if pb.getAABB(b, physicsClientId=sim.client)[0][2] > z0 + g.success_height)
        for i in reversed(lifted):
            sim.remove(i)
        self._park()
        return GraspOutcome(bool(lifted), lifted, reached, gripped, sim.steps - steps0)
