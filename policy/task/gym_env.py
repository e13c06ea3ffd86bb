"""The task as Gymnasium environments, for any RL library (docs/environment.md).

Importing this module registers three ids, one class that differs only in its keyword
arguments (:data:`ENV_IDS`):

* ``chid/Push-v0``: push episodes on training scenes, as ``policy-train``'s push phase plays them
  (n in [3, 6], 2n pushes, the stop one push after the scene is separated);
* ``chid/Grasp-v0``: grasp episodes on training scenes, as its grasp phase plays them (2n grasps);
* ``chid/PushGrasp-v0``: the evaluation protocol's episode (section IV-B,
  :func:`policy.evaluation.protocol.play_episode`): test scenes, n in [3, 8], pushes until the
  scene is separated or 25 were made, then up to 2n grasps.

:class:`PushGraspGymEnv` is an adapter: every step is one :meth:`policy.task.env.PushGraspEnv.step`,
whose observation and reward it passes on, so the environment of ``policy-train`` and
``policy-eval`` is the one implementation of the task. The adapter adds what Gymnasium asks for:
spaces, flat actions (:class:`policy.task.action_codec.ActionCodec`), the eq. (1) masks
(:mod:`policy.task.masks`) as ``info["action_mask"]`` and :meth:`PushGraspGymEnv.action_masks`,
``terminated`` and ``truncated``, seeding through ``np_random``, ``render`` and ``close``.

Its stop (``stop="separated"``) is the simulator's separation check, S = 1
(:meth:`policy.task.env.PushGraspEnv.separated`), the check both ``policy-train`` and the protocol's
oracle stop make; ``stop="none"`` leaves the push phase to its budget and, in ``PushGrasp``, to
the agent, whose first grasp ends it. A learned stop reads a trained net and so belongs to the
agent (:mod:`policy.agents`), not to the task.

Every keyword is JSON-serialisable (:class:`policy.task.gym_config.GymEnvConfig`), so that
``gymnasium.make``, vector environments and remote workers rebuild the environment from
``env.spec``.
"""
from __future__ import annotations

import os
import sys

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from chid.config import PAPER_OBJECTS
from chid.scenes import SceneSpec
from policy.task.action_codec import ActionCodec
from policy.task.actions import GRASP, PUSH, Action, action_angle
from policy.task.env import PushGraspEnv
from policy.task.gym_config import make_config
from policy.task.masks import grasp_mask, push_mask
from policy.task.scenes_file import BenchmarkScene, scene_from_entry

PHASES = (PUSH, GRASP)                       # the observation's "phase": 0 push, 1 grasp
TERMINAL_REASONS = ("push-out", "empty")     # PushGraspEnv's ends that are terminal states
RESET_OPTIONS = ("num_objects", "scene", "scene_spec", "poses")


def _resized(a: np.ndarray, size: int, interpolation: int) -> np.ndarray:
    """A copy of map ``a`` ((S, S) or (S, S, C)) at ``size`` x ``size``."""
    if a.shape[0] == size:
        return a.copy()
    return cv2.resize(a, (size, size), interpolation=interpolation)


class PushGraspGymEnv(gym.Env):
    """A :class:`policy.task.env.PushGraspEnv` behind Gymnasium's interface; keywords:
    :class:`policy.task.gym_config.GymEnvConfig`. One PyBullet client and one push reward (one
    PR-Net) per instance.

    Observation: a Dict of ``color`` ((M, M, 3) uint8 color-state-map), ``depth`` ((M, M)
    float32 depth-state-map, m above the table), in ``PushGrasp`` ``phase`` (0 push, 1 grasp),
    and with ``privileged_info`` the simulator's ``seg`` ((M, M) uint8, 0 table, i + 1 object i)
    and ``score`` ((1,) float32, separation score S). M is ``map_size``; the task's maps are
    224 px (:class:`chid.workspace.Workspace`), area-resized for smaller M.

    Action: a flat index of :attr:`codec` ((kinds, 16, G, G), G = ``action_grid``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **kwargs):
        from chid.catalogue import load_catalogue
        from chid.sim import Simulation
        from policy.task.rewards import make_push_reward

        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; choose from "
                             f"{self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.config = cfg = make_config(kwargs)
        if cfg.torch_threads is not None:
            import torch
            torch.set_num_threads(cfg.torch_threads)
        self.sim = Simulation()
        catalogue = load_catalogue(cfg.catalogue)
        self.task = PushGraspEnv(self.sim, catalogue, cfg.env_config(),
                                 make_push_reward(cfg.reward, cfg.prnet_checkpoint, cfg.device))
        ws = self.sim.workspace
        self.codec = ActionCodec(cfg.kinds, ws.size, cfg.action_grid or cfg.map_size)
        m = cfg.map_size
        obs = {"color": spaces.Box(0, 255, (m, m, 3), np.uint8),
               "depth": spaces.Box(0.0, ws.z_max - ws.z_min, (m, m), np.float32)}
        if cfg.task == "push_grasp":
            obs["phase"] = spaces.Discrete(len(PHASES))
        if cfg.privileged_info:
            obs["seg"] = spaces.Box(0, 255, (m, m), np.uint8)
            obs["score"] = spaces.Box(0.0, 1.0, (1,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Discrete(self.codec.n)
        self._root: int | None = None     # the root seed of the scenes (PushGraspEnv.reset's)
        self._episode = 0                 # resets since the last seed: the next scene index
        self._running = False
        self._last_action: Action | None = None
        # the last PushGraspEnv step (its info: the push's outcome, the grasp's success, dTheta ...)
        self.last_result = None

    # --- episodes --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``seed`` seeds ``np_random`` and makes ``seed`` the root seed of the
        scenes; scene k of n objects is then ``PushGraspEnv.reset(seed, n, k)``, k counting the
        resets since the seed (or cycling through ``scenes``), n drawn from ``np_random``.

        ``options``: ``num_objects`` and ``scene`` fix n and k (with ``seed``: exactly
        ``PushGraspEnv.reset(seed, n, k)``); or ``scene_spec`` (a chid
        :class:`chid.scenes.SceneSpec`, a :class:`policy.task.scenes_file.BenchmarkScene` or a
        scene file's entry as a dict) with optional ``poses`` ((n, 3) x, y, yaw; a scene file's
        scene has its own) starts from those poses (:meth:`PushGraspEnv.reset_to`)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; known: {list(RESET_OPTIONS)}")
        if seed is not None:
            self._root, self._episode = int(seed), 0
        elif self._root is None:
            self._root = int(self.np_random.integers(2 ** 31))
        cfg = self.config
        if "scene_spec" in options:
            clash = sorted({"num_objects", "scene"} & set(options))
            if clash:
                raise ValueError(f"reset options {clash} choose a seeded scene; scene_spec "
                                 f"gives the scene itself")
            spec, poses = self._scene(options["scene_spec"], options.get("poses"))
            self.task.reset_to(spec, poses)
            scene = None
        else:
            if "poses" in options:
                raise ValueError("reset option poses places the objects of a scene_spec: give both")
            n = options.get("num_objects")
            lo, hi = cfg.objects
            n = int(self.np_random.integers(lo, hi + 1)) if n is None else int(n)
            scene = options.get("scene")
            scene = (self._episode % cfg.scenes if cfg.scenes else self._episode) if scene is None \
                else int(scene)
            if n < 1 or scene < 0:
                raise ValueError(f"need num_objects >= 1 and scene >= 0, got {n} and {scene}")
            self.task.reset(self._root, n, scene)
        self._episode += 1
        self._n = self.task.observation.num_objects
        self._pushes = self._grasps = self._after = 0
        self._last_action = None
        self._running = True
        self.phase = GRASP if cfg.task == "grasp" else PUSH
        if cfg.task != "grasp":
            # a separated start counts, as policy-train and the protocol count it; a push
            # episode makes one push all the same (a Gymnasium episode cannot end at its reset)
            stop = self._stop()
            if cfg.task == "push_grasp" and (stop or cfg.push_budget(self._n) == 0):
                self.phase = GRASP
        self._masks()
        info = self._info("")
        info["scene"] = -1 if scene is None else scene
        return self._observation(), info

    def _scene(self, scene, poses):
        """(SceneSpec, poses or None) of a reset's ``scene_spec`` and ``poses`` options."""
        if isinstance(scene, dict):
            scene = scene_from_entry(scene)
        if isinstance(scene, BenchmarkScene):
            return scene.spec(self.task.catalogue), scene.poses() if poses is None else poses
        if isinstance(scene, SceneSpec):
            return scene, poses
        raise ValueError(f"scene_spec must be a chid.scenes.SceneSpec, a "
                         f"policy.task.scenes_file.BenchmarkScene or a scene file's entry (dict), "
                         f"got {type(scene).__name__}")

    def _stop(self) -> bool:
        """The push phase's stop, checked before each push as ``policy-train`` and the protocol
        check it: True when the scene is separated and ``after_separation`` pushes were already
        made in separated scenes; otherwise a push about to be made in a separated scene counts."""
        if self.config.stop != "separated" or not self.task.separated():
            return False
        if self._after >= self.config.after_separation:
            return True
        self._after += 1
        return False

    def step(self, action):
        """One push or grasp of flat index ``action``. An index outside the mask runs all the
        same (``info["outside_mask"]``), unless ``strict_masks``: then ValueError, nothing run."""
        if not self._running:
            raise RuntimeError("step() needs a running episode: call reset() first")
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"an action is one integer index of Discrete({self.codec.n}), "
                             f"got {action!r}")
        index = int(a)
        kind = self.codec.unravel(index)[0]
        outside = not self._mask[index]
        if outside and self.config.strict_masks:
            raise ValueError(f"action {index} ({self.codec.unravel(index)}) lies outside the "
                             f"action mask of phase {self.phase} (strict_masks=True)")
        act = self.decode(index)
        result = self.last_result = self.task.step(act)
        self._last_action = act
        if kind == PUSH:
            self._pushes += 1
        else:
            self._grasps += 1
        reason = result.info["reason"]
        terminated = reason in TERMINAL_REASONS
        truncated = bool(reason) and not terminated
        if not reason:
            reason = self._advance(kind)
            truncated = bool(reason)
        self._running = not (terminated or truncated)
        self._masks()
        info = self._info(reason)
        info.update(outside_mask=outside, action=act, changed=bool(result.info["changed"]),
                    lifted=len(result.info.get("lifted", ())))
        return self._observation(), result.reward, terminated, truncated, info

    def _advance(self, kind: str) -> str:
        """After a step that did not end PushGraspEnv's episode: the adapter's end ("budget",
        "stop") or "", the phase moved on where the push phase ended."""
        cfg = self.config
        if cfg.task == "push":
            if self._pushes >= cfg.push_budget(self._n):
                return "budget"
            return "stop" if self._stop() else ""
        if self.phase == PUSH and (kind == GRASP or self._pushes >= cfg.push_budget(self._n)
                                   or self._stop()):
            self.phase = GRASP
        if self.phase == GRASP and self._grasps >= cfg.grasp_budget(self._n):
            return "budget"
        return ""

    # --- masks -----------------------------------------------------------------------------------
    def _masks(self) -> None:
        """The current observation's flat action mask (never empty) and its per-kind masks."""
        self._kind_masks = {}
        kinds = (PUSH, GRASP) if self.phase == PUSH and self.config.task == "push_grasp" \
            else (self.phase,)
        mask = self.codec.flat_mask({k: self._kind_mask(k) for k in kinds})
        self._mask_fallback = not mask.any()
        if self._mask_fallback:     # nothing the masks allow: every action of the phase
            mask = self.codec.flat_mask({k: np.ones((self.codec.size,) * 2, bool) for k in kinds})
        self._mask = mask

    def _kind_mask(self, kind: str) -> np.ndarray:
        """M(s_t, kind) of eq. (1) on the task's maps: (S, S) bool, as the Q-map policies mask
        (:meth:`policy.agents.base.QMapPolicy.action_mask`)."""
        if kind not in self._kind_masks:
            t, depth = self.task, self.task.observation.depth
            self._kind_masks[kind] = (push_mask(depth, t.config.masks, t.config.push,
                                                workspace=self.sim.workspace)
                                      if kind == PUSH else grasp_mask(depth, t.config.masks))
        return self._kind_masks[kind]

    def decode(self, index: int) -> Action:
        """The :class:`Action` flat ``index`` runs in the current state (on a coarser grid: the
        pixel of its cell that the kind's mask allows nearest the cell's centre)."""
        return self.codec.decode(index, self._kind_mask(self.codec.unravel(index)[0]))

    def encode(self, action: Action) -> int:
        """The flat index of ``action`` (:meth:`policy.task.action_codec.ActionCodec.encode`)."""
        return self.codec.encode(action)

    def action_masks(self) -> np.ndarray:
        """(n,) bool: the actions the eq. (1) masks allow now (sb3-contrib's convention)."""
        return self._mask.astype(bool)

    # --- observations ----------------------------------------------------------------------------
    def _observation(self) -> dict:
        o, m = self.task.observation, self.config.map_size
        obs = {"color": _resized(o.color, m, cv2.INTER_AREA),
               "depth": _resized(o.depth, m, cv2.INTER_AREA)}
        if self.config.task == "push_grasp":
            obs["phase"] = np.int64(PHASES.index(self.phase))
        if self.config.privileged_info:
            obs["seg"] = _resized(o.seg, m, cv2.INTER_NEAREST)
            obs["score"] = np.array([o.score], np.float32)
        return obs

    def _info(self, reason: str) -> dict:
        o = self.task.observation
        separated = bool(self.task.separated())
        done = o.num_objects == 0 and not o.out
        success = separated and not o.out if self.config.task == "push" else done
        return {"action_mask": self._mask.copy(), "mask_fallback": self._mask_fallback,
                "reason": reason, "score": float(o.score), "separated": separated,
                "phase": self.phase, "is_success": bool(success), "pushes": self._pushes,
                "grasps": self._grasps, "num_objects": o.num_objects}

    # --- rendering and resources -----------------------------------------------------------------
    def render(self):
        """rgb_array: the task's color-state-map at 2x (448 px; smaller maps by a larger whole
        factor), the last action drawn on it: a push as an arrow of the push's length from its
        start, a grasp as the open jaw across its centre. None without a render mode."""
        if self.render_mode != "rgb_array" or self.task.observation is None:
            return None
        color = self.task.observation.color
        f = max(1, 448 // color.shape[0])
        image = np.ascontiguousarray(np.repeat(np.repeat(color, f, axis=0), f, axis=1))
        a = self._last_action
        if a is not None:
            ws, cfg = self.sim.workspace, self.task.config
            centre = (np.array(a.pixel[::-1], float) + 0.5) * f            # (x, y) image px
            angle = float(action_angle(a.kind, a.direction))
            along = np.array([np.cos(angle), np.sin(angle)])              # cols along +x, rows +y
            if a.kind == PUSH:
                end = centre + along * cfg.push.length / ws.resolution * f
                cv2.arrowedLine(image, _pt(centre), _pt(end), (255, 40, 40), max(1, f),
                                tipLength=0.2)
            else:
                half = along * cfg.grasp.open_half_width / ws.resolution * f
                side = np.array([-along[1], along[0]]) * 3 * f
                cv2.line(image, _pt(centre - half), _pt(centre + half), (255, 220, 0), max(1, f))
                for tip in (centre - half, centre + half):
                    cv2.line(image, _pt(tip - side), _pt(tip + side), (255, 220, 0), max(1, f))
        return image

    def resources(self) -> dict:
        """What this environment holds in its process: pid, PyBullet client id, torch threads
        (None where torch is not loaded) and the push reward's type; for checking that each
        worker of a vector environment has its own."""
        torch = sys.modules.get("torch")
        return {"pid": os.getpid(), "pybullet_client": self.sim.client,
                "torch_threads": torch.get_num_threads() if torch is not None else None,
                "push_reward": type(self.task.push_reward_fn).__name__}

    def close(self) -> None:
        """Disconnect the PyBullet client; calling it again does nothing."""
        self._running = False
        self.sim.close()


def _pt(xy) -> tuple[int, int]:
    return int(round(float(xy[0]))), int(round(float(xy[1])))


# --- registration --------------------------------------------------------------------------------
# Each id's keywords beyond GymEnvConfig's defaults (which are PushGrasp's, the protocol's). Push
# and Grasp are policy-train's phases (policy.config.TrainConfig): training kinds, n in [3, 6],
# 2n pushes, the stop one push after separation (after_separation), 2n grasps.
ENV_IDS = {
    "chid/Push-v0": {"task": "push", "split": "train", "objects": list(PAPER_OBJECTS["train"]),
                     "max_pushes": None, "pushes_per_object": 2, "after_separation": 1},
    "chid/Grasp-v0": {"task": "grasp", "split": "train", "objects": list(PAPER_OBJECTS["train"])},
    "chid/PushGrasp-v0": {"task": "push_grasp"},
}

for _id, _kwargs in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(_id, entry_point=f"{__name__}:PushGraspGymEnv", kwargs=_kwargs)
