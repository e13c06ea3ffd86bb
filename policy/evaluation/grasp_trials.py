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

    python -m policy.evaluation.grasp_trials --trials 8 --split all      # per kind table, markdown
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from chid.catalogue import Catalogue, load_catalogue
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


def _override(item: str):
    """``FIELD=VALUE`` -> (field, value of the field's type); tuples as comma-separated values.
    ValueError for an unknown field or a value that is not a number."""
    name, _, value = item.partition("=")
    default = getattr(GraspConfig, name, None)
    if default is None:
        raise ValueError(f"--set {item}: GraspConfig has no field {name!r}")
    try:
        if isinstance(default, tuple):
            return name, tuple(type(d)(float(v)) for d, v in zip(default, value.split(",")))
        return name, type(default)(float(value))
    except ValueError:
        raise ValueError(f"--set {item}: {value!r} is not a value of {name}") from None


def main(argv=None) -> int:
    from chid.cli import OneLineParser, usage_error

    prog = "python -m policy.evaluation.grasp_trials"
    p = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=8, help="per kind (default %(default)s)")
    p.add_argument("--split", choices=("train", "test", "all"), default="all")
    p.add_argument("--kinds", nargs="*", help="only these kinds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override GraspConfig fields, e.g. grip_force=40")
    args = p.parse_args(argv)
    if args.trials < 1:
        return usage_error(prog, f"--trials must be at least 1, got {args.trials}")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    try:
        grasp = GraspConfig(**dict(_override(kv) for kv in args.set))
    except ValueError as e:
        return usage_error(prog, str(e))
    catalogue = load_catalogue(None)
    names = [k.name for k in catalogue.kinds]
    unknown = sorted(set(args.kinds or ()) - set(names))
    if unknown:
        return usage_error(prog, f"unknown kinds {unknown}; choose from {names}")
    kinds = args.kinds or [k.name for k in catalogue.kinds if args.split in ("all", k.split)]
    sim = Simulation()
    env = PushGraspEnv(sim, catalogue, EnvConfig(max_actions=1, grasp=grasp))
    t0, trials = time.perf_counter(), []
    for kind in kinds:
        trials += run_trials(env, kind, args.trials, args.seed)
    sim.close()
    print(markdown(trials), end="")
    for t in trials:
        if t.reason != "ok":
            print(f"  {t.kind}: {t.reason} (scale {t.scale:.3f}, yaw {t.yaw_deg:.0f} deg)", file=sys.stderr)
    print(f"{len(trials)} trials in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
