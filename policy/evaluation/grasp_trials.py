"""Isolated-object grasp trials: does the gripper lift every kind when nothing is in the way?

Each trial puts one object of a kind alone at the table's centre, with a random yaw and the
catalogue's per-instance size jitter (drawn as :func:`chid.scenes.sample_scene` draws it), and
grasps it through :meth:`policy.task.env.PushGraspEnv.step` at its grasp-mask centre (the minAreaRect
centre of its contour) with the jaw index nearest its short axis (:func:`policy.task.masks.jaw_axis`;
a random index for a disc). Each failure gets a reason:

* ``landed``: the descent stopped on contact (a finger landed on the object);
* ``missed``: after closing, the fingers did not both touch the object (it was pushed aside, or
  wider than the open jaw);
* ``slipped``: both fingers held it, yet it was not lifted clear at the check.

    policy-grasp-trials --trials 8 --split all      # per kind table, markdown (policy.cli.grasp_trials)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chid.catalogue import Catalogue
from chid.push import NUM_DIRECTIONS
from chid.scenes import ObjectSpec, SceneSpec
from chid.sim import Simulation
from policy.task.actions import GRASP, Action
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.grasp import GraspConfig
from policy.task.masks import contour_centres, jaw_axis

REASONS = ("ok", "landed", "missed", "slipped")


@dataclass(frozen=True)
class Trial:
    kind: str
    scale: float          # the instance's x/y size factor
    yaw_deg: float
    reason: str           # one of REASONS


def isolated_spec(catalogue: Catalogue, kind: str, rng: np.random.Generator, center) -> SceneSpec:
    """One object of ``kind`` at ``center`` with a random yaw and the kind's size jitter."""
    k = catalogue.kinds[catalogue.index(kind)]
    scale = rng.uniform(1 - k.size_jitter, 1 + k.size_jitter, size=3)
    scale[1] = scale[0]                                      # as chid.scenes: x and y together
    obj = ObjectSpec(catalogue.index(kind), tuple(scale.tolist()), k.colors[0],
                     float(rng.uniform(-np.pi, np.pi)), 0.0, 0.0)
    return SceneSpec("easy", tuple(center), (obj,))


def centre_grasp(obs, rng: np.random.Generator) -> Action:
    """The grasp at the (single) contour centre with the jaw nearest the blob's short axis."""
    r, c = np.rint(contour_centres(obs.depth)[0]).astype(int)
    short = jaw_axis(obs.seg == 1)
    step = 180.0 / NUM_DIRECTIONS
    d = int(rng.integers(NUM_DIRECTIONS)) if short is None else int(round(short / step)) % NUM_DIRECTIONS
    return Action(GRASP, (int(r), int(c)), d)


def run_trials(env: PushGraspEnv, kind: str, trials: int, seed: int = 0) -> list[Trial]:
    """``trials`` isolated grasps of ``kind`` in ``env``, each drawn from ``[seed, kind, trial]``."""
    out = []
    for t in range(trials):
        rng = np.random.default_rng([seed, env.catalogue.index(kind), t])
        for _ in range(10):   # an instance still rolling after chid's settle time is redrawn
            spec = isolated_spec(env.catalogue, kind, rng, env.sim.workspace.center)
            try:
                obs = env.reset_to(spec)
                break
            except ValueError:
                continue
        else:
            raise RuntimeError(f"10 isolated {kind} instances in a row did not come to rest")
        info = env.step(centre_grasp(obs, rng)).info
        reason = ("ok" if info["success"] else "landed" if not info["reached"]
                  else "missed" if not info["gripped"] else "slipped")
        out.append(Trial(kind, spec.objects[0].scale[0], float(np.degrees(spec.objects[0].yaw)), reason))
    return out


def markdown(trials: list[Trial]) -> str:
    kinds = list(dict.fromkeys(t.kind for t in trials))
    lines = ["| kind | lifted | " + " | ".join(REASONS[1:]) + " |", "|---" * (len(REASONS) + 1) + "|"]
    for k in kinds:
        ts = [t for t in trials if t.kind == k]
        counts = [sum(t.reason == r for t in ts) for r in REASONS]
        lines.append(f"| {k} | {counts[0]} / {len(ts)} | " + " | ".join(map(str, counts[1:])) + " |")
    ok = sum(t.reason == "ok" for t in trials)
    lines.append(f"| all | {ok} / {len(trials)} ({100.0 * ok / max(1, len(trials)):.1f}%) | "
                 + " | ".join(str(sum(t.reason == r for t in trials)) for r in REASONS[1:]) + " |")
    return "\n".join(lines) + "\n"


def trials_by_kind(catalogue: Catalogue, kinds: list[str], trials: int, seed: int = 0,
                   grasp: GraspConfig = GraspConfig()) -> list[Trial]:
    """:func:`run_trials` for each of ``kinds``, in one simulation with the gripper ``grasp``."""
    sim = Simulation()
    try:
        env = PushGraspEnv(sim, catalogue, EnvConfig(max_actions=1, grasp=grasp))
        return [t for kind in kinds for t in run_trials(env, kind, trials, seed)]
    finally:
        sim.close()
