"""The push-and-grasp environment (paper section III-A) on chid's scenes, maps and push.

``env.reset(root_seed, n, scene)`` builds a seeded scene of ``n`` tightly packed test objects (chid's
``difficult`` scenes); ``env.step(action)`` pushes or grasps, settles and observes. Nothing here
re-implements chid: scenes come from :func:`chid.scenes.sample_scene` (seeded as
:func:`chid.generate.scene_seed`), maps and clearances from :class:`chid.observation.SceneObserver`,
the push from :meth:`chid.sim.Simulation.push`. Pixels are (row, col) of the state maps.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from chid.catalogue import Catalogue
from chid.config import LabelConfig, PushConfig, SceneConfig
from chid.generate import scene_seed
from chid.observation import SceneObserver
from chid.push import direction_angle
from chid.scenes import SceneSpec, sample_scene
from chid.sim import Simulation
from policy.task.actions import PUSH, Action, grasp_angle
from policy.task.grasp import GraspConfig, ParallelJawGripper, plan_grasp
from policy.task.masks import MaskConfig, object_mask, principal_angle
from policy.task.rewards import (RewardConfig, angle_difference, grasp_reward, make_push_reward,
                            push_reward, scene_changed)


@dataclass(frozen=True)
class EnvConfig:
    split: str = "test"                # the paper's evaluation scenes: test kinds ...
    difficulty: str = "difficult"      # ... tightly stacked
    # Episode ends (docs/paper-notes.md "Episode ends"): 25 actions, an empty table, more than
    # 15 actions in a row without change, a push-out.
    max_actions: int = 25
    no_change_limit: int = 15
    # Separated: every object's clearance reaches chid's 2 cm cap, i.e. separation score S = 1
    # (a gripper finger fits beside every object).
    separated_score: float = 1.0
    scene_attempts: int = 100          # invalid scenes are resampled (next attempt's seed)
    catalogue: str | None = None       # manifest path; None = chid's built-in kinds
    push: PushConfig = field(default_factory=PushConfig)     # length and band of every push
    masks: MaskConfig = field(default_factory=MaskConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    # Clearance cap and margin of the observations' separation scores and of the push rewards.
    label: LabelConfig = field(default_factory=LabelConfig)

    def __post_init__(self):
        if self.max_actions < 1 or self.no_change_limit < 0 or self.scene_attempts < 1:
            raise ValueError("need max_actions >= 1, no_change_limit >= 0, scene_attempts >= 1")
        if not 0 < self.separated_score <= 1:
            raise ValueError("separated_score must lie in (0, 1]")

    def scene_config(self, n: int) -> SceneConfig:
        return SceneConfig(objects_min=n, objects_max=n, difficulty=self.difficulty)


@dataclass(frozen=True)
class Observation:
    color: np.ndarray             # (S, S, 3) uint8 color-state-map
    depth: np.ndarray             # (S, S) float32 depth-state-map, m above the table
    seg: np.ndarray               # (S, S) uint8, 0 table, i + 1 object i (simulator truth)
    clearance: np.ndarray         # (n,) m, capped at 2 cm (simulator truth)
    score: float                  # separation score S (simulator truth)
    out: bool                     # an object left the workspace
    num_objects: int


@dataclass(frozen=True)
class StepResult:
    observation: Observation
    reward: float
    done: bool
    info: dict                    # changed, reason (why it ended, or ""), grasp success, dtheta ...


class PushGraspEnv:
    """One episode at a time in ``sim``. ``push_reward``: a function of :data:`policy.task.rewards.PUSH_REWARDS`
    (default: the one ``config.rewards.push`` names, built without a checkpoint)."""

    def __init__(self, sim: Simulation, catalogue: Catalogue, config: EnvConfig = EnvConfig(),
                 push_reward_fn=None):
        self.sim, self.catalogue, self.config = sim, catalogue, config
        self.push_reward_fn = push_reward_fn or make_push_reward(config.rewards.push)
        self.observation: Observation | None = None

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, root_seed: int, num_objects: int, scene: int = 0) -> Observation:
        """Load the first valid scene of seeds ``scene_seed(root_seed, num_objects, scene, attempt)``."""
        cfg, ws = self.config, self.sim.workspace
        for attempt in range(cfg.scene_attempts):
            self.seed = scene_seed(root_seed, num_objects, scene, attempt)
            spec = sample_scene(np.random.default_rng(self.seed), self.catalogue, cfg.split,
                                cfg.scene_config(num_objects), ws.center)
            if self.sim.load_scene(spec, self.catalogue):
                break
        else:
            raise RuntimeError(f"{cfg.scene_attempts} scenes in a row were invalid (seed {root_seed}, "
                               f"n {num_objects}, scene {scene}); check the catalogue")
        self._canonical_start(spec)
        return self._start(spec)

    def reset_to(self, spec: SceneSpec, poses=None) -> Observation:
        """Start an episode on a given scene ``spec``: packed as chid packs it
        (:meth:`chid.sim.Simulation.load_scene`), or with ``poses``, an (n, 3) array-like of
        (x (m), y (m), yaw (rad)) in the robot frame, object i of ``spec`` placed at row i
        upright on the table, then settled; or (n, 7) settled poses (x, y, z (m), quaternion
        xyzw, as :meth:`chid.sim.Simulation.poses` gives them), placed exactly, without settling.
        Every episode, seeded ones too (:meth:`reset`), starts from its objects respawned at
        their settled poses (:meth:`chid.sim.Simulation.respawn`); given settled poses, at
        exactly those, so a scene saved with the poses of its start
        (:meth:`chid.sim.Simulation.respawn_poses`) plays as the episode it came from, bit for
        bit. ValueError for poses of the wrong shape, not finite, off the table or with objects
        overlapping, and for a scene the simulator finds invalid (moving, overlapping or off the
        table)."""
        if poses is None:
            valid = self.sim.load_scene(spec, self.catalogue)
        else:
            poses = np.asarray(poses, float)
            n = len(spec.objects)
            if poses.shape not in ((n, 3), (n, 7)) or not np.isfinite(poses).all():
                raise ValueError(f"poses must be {n} finite (x, y, yaw) rows, or {n} settled "
                                 f"(x, y, z, qx, qy, qz, qw) rows, one per object of the scene; "
                                 f"got shape {poses.shape}")
            if poses.shape[1] == 7:
                norms = np.linalg.norm(poses[:, 3:], axis=1)
                if not np.all(np.abs(norms - 1) < 1e-6):
                    raise ValueError("each settled pose's quaternion must have length 1")
                self.sim.respawn(spec, self.catalogue, poses)
            else:
                self.sim.reset()
                for o, (x, y, yaw) in zip(spec.objects, poses):
                    self.sim.spawn(self.catalogue.kinds[o.kind], o.scale, o.color, (x, y), yaw)
            if self.sim.out_of_workspace().any():          # the one rule, before settling too
                raise ValueError(f"every object's footprint must lie on the mapped table, "
                                 f"{self.sim.physics.footprint_margin} m inside its edges "
                                 f"(chid.workspace.Workspace.holds)")
            if self.sim.overlapping():
                raise ValueError("objects overlap at the given poses")
            valid = (poses.shape[1] == 7 or self.sim.settle()) and self.sim.is_valid()
        if not valid:
            raise ValueError("the scene is invalid (moving, overlapping or off the table)")
        self._canonical_start(spec, poses if poses is not None and poses.shape[1] == 7 else None)
        self.seed = None
        return self._start(spec)

    def _canonical_start(self, spec: SceneSpec, settled=None) -> None:
        """Respawn the scene (:meth:`chid.sim.Simulation.respawn`) at ``settled``, (n, 7) poses
        given exactly (a saved scene's), or else at its own poses read back, again up to 4 times
        while they read back changed. The start is the last respawn, and its poses
        (:meth:`chid.sim.Simulation.respawn_poses`, what a scene file saves) give it exactly.

        The repeats reach no fixed point in general (PyBullet's read-back can differ from what
        it was given in the last bit, back and forth), so they make the start no more exact;
        they stay because every seeded result of the docs was measured with them."""
        if settled is not None:
            self.sim.respawn(spec, self.catalogue, settled)
            return
        for _ in range(4):
            poses = self.sim.poses()
            self.sim.respawn(spec, self.catalogue, poses)
            if np.array_equal(self.sim.poses(), poses):
                return

    def _start(self, spec: SceneSpec) -> Observation:
        cfg, ws = self.config, self.sim.workspace
        self.spec = spec
        self.observer = SceneObserver(self.sim, spec, self.catalogue, ws, cfg.label)
        self.gripper = ParallelJawGripper(self.sim, cfg.grasp)
        self.actions = self.no_change = 0
        self.done = False
        self.observation = self._observe()
        return self.observation

    def _observe(self) -> Observation:
        o = self.observer.observe()
        n = len(self.sim.bodies)
        return Observation(o.maps.color, o.maps.depth, o.maps.seg, o.clearance[:n], o.score, o.out, n)

    def separated(self, obs: Observation | None = None) -> bool:
        """All objects separated: S reaches ``separated_score`` (chid's separation score)."""
        obs = obs or self.observation
        return obs.score >= self.config.separated_score - 1e-9

    def step(self, action: Action) -> StepResult:
        if self.observation is None or self.done:
            raise RuntimeError("step() needs a running episode: call reset() first")
        before = self.observation
        info = self._push(action) if action.kind == PUSH else self._grasp(action)
        after = self.observation
        changed = scene_changed(before.depth, after.depth, self.config.rewards, self.sim.workspace)
        info["changed"] = changed
        if action.kind == PUSH:
            reward = push_reward(self.push_reward_fn, before, after, changed, action, info["pushed"],
                                 self.config.rewards, self.config.label, self.sim.workspace)
        else:
            reward = grasp_reward(info["success"], info["dtheta"], self.config.rewards)
        self.actions += 1
        self.no_change = 0 if changed else self.no_change + 1
        reason = ("push-out" if after.out else "empty" if after.num_objects == 0
                  else "no-change" if self.no_change > self.config.no_change_limit
                  else "budget" if self.actions >= self.config.max_actions else "")
        self.done = bool(reason)
        info["reason"] = reason
        return StepResult(after, float(reward), self.done, info)

    # --- primitives --------------------------------------------------------------------------------
    def nearest_object(self, pixel, within_px: float) -> int | None:
        """0-based index of the object nearest ``pixel`` (map row, col) on the simulator's
        segmentation map, if within ``within_px`` pixels; else None. Privileged: for the
        environment's bookkeeping and recordings, never for a policy's decisions."""
        rows, cols = np.nonzero(self.observation.seg)
        if rows.size == 0:
            return None
        d2 = (rows - pixel[0]) ** 2 + (cols - pixel[1]) ** 2
        k = int(d2.argmin())
        return int(self.observation.seg[rows[k], cols[k]]) - 1 if d2[k] <= within_px ** 2 else None

    def _push(self, action: Action) -> dict:
        ws = self.sim.workspace
        pushed = self.nearest_object(action.pixel, self.config.push.band_outer_px)
        start = ws.pixel_to_world(*action.pixel)
        outcome = self.sim.push(start, float(direction_angle(action.direction)), self.config.push.length)
        self.observation = self._observe()
        return {"outcome": outcome, "pushed": pushed}

    def _grasp(self, action: Action) -> dict:
        ws, g = self.sim.workspace, self.config.grasp
        angle = float(grasp_angle(action.direction))
        depth = self.observation.depth
        plan = plan_grasp(depth, object_mask(depth, self.config.masks), action.pixel, angle,
                          ws.resolution, g)
        target = self.nearest_object(action.pixel, g.open_half_width / ws.resolution)
        obj_deg = None if target is None else principal_angle(self.observation.seg == target + 1)
        dtheta = 0.0 if obj_deg is None else angle_difference(np.degrees(angle), obj_deg)
        outcome = self.gripper.grasp(ws.pixel_to_world(*action.pixel), angle, plan)
        for i in reversed(outcome.lifted):
            self.observer.remove(i)
        self.observation = self._observe()
        return {"success": outcome.success, "lifted": outcome.lifted, "reached": outcome.reached,
                "gripped": outcome.gripped,
                "target": target, "object_angle": obj_deg, "dtheta": dtheta}

