"""The keywords of the Gymnasium environments (:mod:`policy.task.gym_env`), checked in one place.

:class:`GymEnvConfig` holds every keyword of ``gymnasium.make("chid/...", **kwargs)``; all are
JSON values, so that ``env.spec`` rebuilds the environment in another process. The module does
not import gymnasium: a config is built and checked without the ``rl`` extra.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from chid.catalogue import SPLITS
from chid.config import DIFFICULTIES, PAPER_OBJECTS, from_dict, to_dict
from chid.workspace import Workspace
from policy.task.actions import GRASP, PUSH
from policy.task.env import EnvConfig
from policy.task.rewards import PUSH_REWARD_NAMES

TASKS = ("push", "grasp", "push_grasp")
STOPS = ("separated", "none")
# The adapter's budgets and stop end its episodes; PushGraspEnv's own action budget is set out of
# their way (its no-change limit and terminal ends still apply).
INNER_MAX_ACTIONS = 2 ** 31 - 1
# EnvConfig fields that are keywords of their own, never task_config entries
OWN_KEYWORDS = ("split", "difficulty", "catalogue", "max_actions")


@dataclass(frozen=True)
class GymEnvConfig:
    """The keywords of :class:`policy.task.gym_env.PushGraspGymEnv`. The defaults are
    ``chid/PushGrasp-v0``'s (the protocol's, :class:`policy.evaluation.protocol.EvalConfig`);
    :data:`policy.task.gym_env.ENV_IDS` gives the other ids' keywords."""

    task: str = "push_grasp"                 # one of TASKS
    # The push reward (section III-C, policy.task.rewards.PUSH_REWARDS): PR-Net (the paper's),
    # the simulator's label ("ground_truth"), the reward only at separation ("final", the paper's
    # Model 1) or the segmentation proxy "ring".
    reward: str = "prnet"
    prnet_checkpoint: str | None = None      # a PR-Net checkpoint of one's own; None: shipped
    device: str = "cpu"                      # where PR-Net runs
    split: str = "test"                      # the catalogue's kinds the scenes draw from
    difficulty: str = "difficult"            # chid's tightly packed scenes, or "easy"
    # n is drawn uniformly from [lo, hi] at each reset; an int n stands for [n, n]
    objects: tuple[int, int] = PAPER_OBJECTS["test"]
    scenes: int = 0                          # 0: a new scene every episode; k: cycle through k
    map_size: int = Workspace().size         # side of the observed maps (the task's, area-resized)
    action_grid: int | None = None           # side of the action grid; None: map_size
    # Budgets: the push phase ends after min(max_pushes, pushes_per_object * n) pushes (None: not
    # that bound), the grasp phase after grasps_per_object * n grasps.
    max_pushes: int | None = 25
    pushes_per_object: int | None = None
    grasps_per_object: int = 2
    stop: str = "separated"                  # one of STOPS
    after_separation: int = 0                # pushes allowed in a separated scene before the stop
    privileged_info: bool = False            # also observe the simulator's segmentation and S
    strict_masks: bool = False               # an action outside the mask raises instead of running
    catalogue: str | None = None             # manifest path; None: chid's built-in kinds
    # Other fields of policy.task.env.EnvConfig, nested as JSON: {"rewards": {"no_change": -0.5}}
    task_config: dict | None = None
    torch_threads: int | None = None         # torch.set_num_threads in this process; None: as it is

    def __post_init__(self):
        if isinstance(self.objects, (int, np.integer)):
            object.__setattr__(self, "objects", (int(self.objects), int(self.objects)))
        object.__setattr__(self, "objects", tuple(int(v) for v in self.objects))
        errors = []
        for name, value, valid in (("task", self.task, TASKS),
                                   ("reward", self.reward, PUSH_REWARD_NAMES),
                                   ("split", self.split, SPLITS),
                                   ("difficulty", self.difficulty, DIFFICULTIES),
                                   ("stop", self.stop, STOPS)):
            if value not in valid:
                errors.append(f"unknown {name} {value!r}; choose from {valid}")
        if self.prnet_checkpoint is not None and self.reward != "prnet":
            errors.append(f"prnet_checkpoint is read by reward 'prnet' only, not {self.reward!r}")
        if len(self.objects) != 2 or not 1 <= self.objects[0] <= self.objects[1]:
            errors.append(f"objects must be n >= 1 or [lo, hi] with 1 <= lo <= hi, "
                          f"got {self.objects}")
        size = Workspace().size
        if not 8 <= self.map_size <= size:
            errors.append(f"map_size must lie in [8, {size}] (the task's maps), "
                          f"got {self.map_size}")
        if self.action_grid is not None and not 1 <= self.action_grid <= size:
            errors.append(f"action_grid must lie in [1, {size}], got {self.action_grid}")
        for name in ("max_pushes", "pushes_per_object"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                errors.append(f"{name} must be >= 0 or None")
        if self.task != "grasp" and self.max_pushes is None and self.pushes_per_object is None:
            errors.append("a task with pushes needs a push budget: max_pushes or pushes_per_object")
        if self.task == "push" and 0 in (self.max_pushes, self.pushes_per_object):
            errors.append("push episodes need a push budget of at least one push")
        if self.task != "push" and self.grasps_per_object < 1:
            errors.append("a task with grasps needs grasps_per_object >= 1")
        if self.scenes < 0 or self.after_separation < 0:
            errors.append("need scenes >= 0 and after_separation >= 0")
        if self.torch_threads is not None and self.torch_threads < 1:
            errors.append("torch_threads must be >= 1 or None")
        bad = sorted(set(self.task_config or {}) & {*OWN_KEYWORDS})
        if bad:
            errors.append(f"task_config may not set {bad}: they are keywords of their own "
                          f"(max_actions: the budgets)")
        if "push" in (self.task_config or {}).get("rewards", {}):
            errors.append("task_config may not set rewards.push: use the reward keyword")
        if errors:
            raise ValueError("; ".join(errors))

    @property
    def kinds(self) -> tuple[str, ...]:
        """The action kinds of the task's action space, in index order."""
        return {"push": (PUSH,), "grasp": (GRASP,), "push_grasp": (PUSH, GRASP)}[self.task]

    def push_budget(self, n: int) -> int:
        bounds = [b for b in (self.max_pushes, None if self.pushes_per_object is None
                              else self.pushes_per_object * n) if b is not None]
        return min(bounds) if bounds else 0

    def grasp_budget(self, n: int) -> int:
        return self.grasps_per_object * n

    def env_config(self) -> EnvConfig:
        """The :class:`policy.task.env.EnvConfig` of the adapted environment."""
        base = to_dict(EnvConfig(split=self.split, difficulty=self.difficulty,
                                 catalogue=self.catalogue, max_actions=INNER_MAX_ACTIONS))
        base["rewards"]["push"] = self.reward
        return from_dict(EnvConfig, _merged(base, self.task_config or {}))


def _merged(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` written over it, nested dicts merged key by key."""
    out = dict(base)
    for key, value in overrides.items():
        nested = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = _merged(out[key], value) if nested else value
    return out


def make_config(kwargs: dict) -> GymEnvConfig:
    """:class:`GymEnvConfig` of ``gymnasium.make``'s keywords; an unknown one is a ValueError
    that lists the known ones."""
    known = [f.name for f in dataclasses.fields(GymEnvConfig)]
    unknown = sorted(set(kwargs) - set(known))
    if unknown:
        raise ValueError(f"unknown keywords {unknown}; known: {known}")
    return GymEnvConfig(**kwargs)
