"""The paper's evaluation protocol (section IV, Tables I-II; docs/paper-notes.md "Evaluation
protocol") for any policy: its configuration, one episode, and the metrics per n.

For each n in [3, 8], ``scenes_per_n`` seeded scenes of n tightly stacked test objects. An
episode has two phases in one environment:

1. push: the policy is asked for pushes until the scene is separated (chid's separation score
   S = 1, :meth:`policy.task.env.PushGraspEnv.separated`: with ``stop="oracle"`` the evaluator checks
   this, so every policy is stopped by the same rule; with ``stop="learned"`` only the policy
   decides), the policy declines (``None``), ``max_pushes`` pushes were made, or the episode ends
   (a push-out, more than 15 actions without change).
2. grasp: then grasps until the table is empty, ``grasps_per_object * n`` attempts, or the end.

Metrics per n (section IV; docs/policy.md "Evaluation protocol" states each rule):

* success of separation: S = 1 within 2n pushes, and no object pushed off the table (a test that
  ends in a push-out is a separation failure; its pushes count);
* pushes: mean and standard deviation over the tests, the paper's "standard variance" read as the
  population standard deviation of the tests (:data:`PUSHES_STD_DDOF` = 0);
* grasp success: the mean over the tests of each test's ratio objects / grasp attempts
  (:func:`grasp_ratio`), with every object the test did not lift (pushed out, or left on the
  table) charged as one failed attempt. A grasp that lifts several touching objects counts each
  (objects per attempt, as the paper), so a ratio can exceed 1; ``multi_lifts`` counts such
  grasps. The pooled figure (all objects lifted / all attempts) is reported beside it.

Episode (n, scene) uses the seeds ``chid.generate.scene_seed(seed, n, scene, attempt)`` for its
scene and ``SeedSequence(seed, spawn_key=(n, scene, POLICY_STREAM))`` for the policy, so results
depend on the seed alone, never on the number of workers. With a benchmark scene file
(``EvalConfig.scenes``, :mod:`policy.task.scenes_file`) the scenes come from the file instead: scene j
of those with n objects, in file order, is episode (n, j), placed at the file's poses and settled.

Running the episodes (in this process, a pool or on a Ray cluster, and resuming an interrupted
run) is :mod:`policy.evaluation.runner`'s; a run's files and printed table are
:mod:`policy.evaluation.report`'s; the command, ``policy-eval``, is :mod:`policy.cli.evaluate`.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from chid.config import PAPER_OBJECTS
from policy.task.actions import GRASP, PUSH
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.scenes_file import BenchmarkScene, ScenesFile, ScenesFileError, scene_from_sim

POLICY_STREAM = 1_000_000   # spawn-key component that keeps policy seeds apart from scene seeds


def policy_rng(seed: int, n: int, scene: int) -> np.random.Generator:
    """The generator a policy is reset with for episode (n, scene) under root ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(n, scene, POLICY_STREAM)))

STOPS = ("oracle", "learned", "gaps", "q")
# The paper reports "the mean and standard variance of pushing times in 25 tests" (section IV)
# without an estimator; we describe the tests themselves: the population standard deviation
# (numpy's default, ddof = 0; the sample estimate, ddof = 1, is sqrt(T / (T - 1)) times larger,
# 2% for T = 25). The reference rows of docs/policy.md were computed so.
PUSHES_STD_DDOF = 0


@dataclass(frozen=True)
class EvalConfig:
    policy: str = "heuristic"
    objects: tuple[int, int] = PAPER_OBJECTS["test"]
    scenes_per_n: int = 25                 # the paper: 25 tests per n
    seed: int = 0
    success_pushes_per_object: int = 2     # separated within 2n pushes
    max_pushes: int = 25                   # the action budget (docs/paper-notes.md "Episode ends")
    # The paper gives no grasp budget; two attempts per object lets each object fail once.
    grasps_per_object: int = 2
    reward: str = "ground_truth"           # push reward summed per episode (reported only)
    prnet: str | None = None               # PR-Net checkpoint for reward "prnet" (None: shipped)
    checkpoint: str | None = None          # policy-train checkpoint, for policy "dqn"
    # Who ends the push phase: "oracle", the simulator's separation check (the same rule for
    # every policy), or "learned", the policy itself (declining a push: for the DQN, its
    # checkpoint's stop, SeparationNet where it has one, else its push Q below stop_q), or "q",
    # for the DQN only, its push Q below stop_q even where a SeparationNet is present (the
    # paper's reading). policy-eval's default is "learned" for learned policies.
    stop: str = "oracle"
    # A benchmark scene file (policy.task.scenes_file) to play instead of seeded scenes; policy-eval
    # then sets ``objects`` to the file's range of n, ``scenes_per_n`` to the most scenes of one
    # n, and ``env.catalogue`` to the file's catalogue.
    scenes: str | None = None
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self):
        lo, hi = self.objects
        if not 1 <= lo <= hi:
            raise ValueError(f"need 1 <= objects min <= max, got {lo} {hi}")
        if self.scenes_per_n < 1 or self.max_pushes < 0 or self.grasps_per_object < 0:
            raise ValueError("need scenes_per_n >= 1, max_pushes >= 0, grasps_per_object >= 0")
        if self.stop not in STOPS:
            raise ValueError(f"unknown stop {self.stop!r}; choose from {STOPS}")

    def episodes(self) -> list[tuple[int, int]]:
        """The seeded episodes (n, scene); a scene file has its own
        (:func:`policy.evaluation.runner.episode_plan`)."""
        return [(n, k) for n in range(self.objects[0], self.objects[1] + 1)
                for k in range(self.scenes_per_n)]

    def env_config(self) -> EnvConfig:
        """The environment with room for both phases (the push budget plus the grasp budget)."""
        budget = self.max_pushes + self.grasps_per_object * self.objects[1]
        rewards = dataclasses.replace(self.env.rewards, push=self.reward)
        return dataclasses.replace(self.env, max_actions=max(1, budget), rewards=rewards)


EPISODE_FIELDS = ("policy", "n", "scene", "name", "seed", "score_start", "score_end", "separated",
                  "success", "pushes", "blocked_pushes", "grasp_attempts", "grasped", "multi_lifts",
                  "unlifted", "objects_out", "grasp_ratio", "push_reward", "grasp_reward", "end",
                  "physics_steps", "wall_s")


def grasp_ratio(n: int, attempts: int, grasped: int) -> float:
    """The paper's grasp ratio of one test, objects / grasp attempts (section IV), for a test of
    ``n`` objects that lifted ``grasped`` of them in ``attempts`` grasps.

    The paper grasps until the table is empty, so every object is lifted and the ratio is
    n / attempts. Here a test can end with objects not lifted (pushed off the table, left when a
    push-out ended the episode, or when the grasp budget ran out or the policy declined): each
    counts as one failed attempt, the fewest the paper's protocol could have added, so that
    pushing objects away or giving up never raises the ratio. A grasp lifting two objects counts
    both (objects per attempt), so the ratio exceeds 1 only through such grasps.
    """
    unlifted = n - grasped
    if not 0 <= grasped <= n or attempts < 0 or attempts + unlifted == 0:
        raise ValueError(f"need n >= 1, 0 <= grasped <= n, attempts >= 0; got {n}, {grasped}, "
                         f"{attempts}")
    return grasped / (attempts + unlifted)


def play_episode(env: PushGraspEnv, policy, config: EvalConfig, n: int, scene: int,
                 start: BenchmarkScene | None = None) -> tuple[dict, BenchmarkScene]:
    """One evaluation episode of ``policy`` on scene (n, scene): the seeded scene, or ``start``
    (a scene of a benchmark file with n objects). Returns a row of :data:`EPISODE_FIELDS` and the
    scene as it stood after its initial settle (for ``--save-scenes``)."""
    t0, steps0 = time.perf_counter(), env.sim.steps
    if start is None:
        obs = env.reset(config.seed, n, scene)
        name = f"n{n}-scene{scene}"
        source = (f"policy-eval --seed {config.seed}: n {n}, scene {scene} (scene seed {env.seed}, "
                  f"chid.generate.scene_seed)")
    else:
        if start.n != n:
            raise ValueError(f"scene {start.name!r} has {start.n} objects, not {n}")
        try:
            obs = env.reset_to(start.spec(env.catalogue), start.start_poses())
        except ValueError as e:
            raise ScenesFileError(f"{config.scenes}: scene {start.name!r}: {e}") from None
        name, source = start.name, start.source
    settled = scene_from_sim(env.sim, env.spec, env.catalogue, name, source)
    policy.reset(policy_rng(config.seed, n, scene))
    row = {"policy": policy.name, "n": n, "scene": scene, "name": name, "seed": env.seed,
           "score_start": obs.score, "pushes": 0, "blocked_pushes": 0, "grasp_attempts": 0,
           "grasped": 0, "multi_lifts": 0, "push_reward": 0.0, "grasp_reward": 0.0, "end": ""}
    oracle = config.stop == "oracle"
    while (not oracle or not env.separated()) and row["pushes"] < config.max_pushes and not env.done:
        action = policy.select(env.observation, PUSH)
        if action is None:
            break
        step = env.step(action)
        row["pushes"] += 1
        row["blocked_pushes"] += step.info["outcome"] == "blocked"
        row["push_reward"] += step.reward
        row["end"] = step.info["reason"]
    # a push-out is a separation failure, whatever S of the objects left on the table reads
    row["separated"] = env.separated() and not env.observation.out
    row["success"] = row["separated"] and row["pushes"] <= config.success_pushes_per_object * n
    row["score_end"] = env.observation.score
    while (not env.done and env.observation.num_objects > 0
           and row["grasp_attempts"] < config.grasps_per_object * n):
        action = policy.select(env.observation, GRASP)
        if action is None:
            break
        step = env.step(action)
        row["grasp_attempts"] += 1
        row["grasped"] += len(step.info["lifted"])
        row["multi_lifts"] += len(step.info["lifted"]) > 1
        row["grasp_reward"] += step.reward
        row["end"] = step.info["reason"]
    row["unlifted"] = n - row["grasped"]
    row["objects_out"] = int(np.count_nonzero(env.sim.out_of_workspace()))
    row["grasp_ratio"] = grasp_ratio(n, row["grasp_attempts"], row["grasped"])
    row["physics_steps"] = env.sim.steps - steps0
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row, settled


def run_episode(env: PushGraspEnv, policy, config: EvalConfig, n: int, scene: int,
                start: BenchmarkScene | None = None) -> dict:
    """:func:`play_episode`'s row alone."""
    return play_episode(env, policy, config, n, scene, start)[0]


def summarize(rows: list[dict]) -> list[dict]:
    """Per n, from the episode rows: separation success (%), pushes mean and population standard
    deviation (ddof :data:`PUSHES_STD_DDOF`), grasp success (%: the mean of the tests'
    :func:`grasp_ratio`), the pooled grasp success (%: all lifted / all attempts), and the counts
    behind them (attempts, lifted, unlifted objects, multi-lift grasps, push-outs)."""
    out = []
    for n in sorted({r["n"] for r in rows}):
        rs = [r for r in rows if r["n"] == n]
        pushes = np.array([r["pushes"] for r in rs], float)
        attempts = sum(r["grasp_attempts"] for r in rs)
        grasped = sum(r["grasped"] for r in rs)
        ratios = [grasp_ratio(r["n"], r["grasp_attempts"], r["grasped"]) for r in rs]
        out.append({"policy": rs[0]["policy"], "n": n, "scenes": len(rs),
                    "separation_success_pct": 100.0 * np.mean([r["success"] for r in rs]),
                    "pushes_mean": float(pushes.mean()),
                    "pushes_std": float(pushes.std(ddof=PUSHES_STD_DDOF)),
                    "grasp_success_pct": 100.0 * float(np.mean(ratios)),
                    "grasp_success_pooled_pct": (100.0 * grasped / attempts if attempts
                                                 else float("nan")),
                    "grasp_attempts": attempts, "grasped": grasped,
                    "unlifted": sum(r["n"] - r["grasped"] for r in rs),
                    "multi_lifts": sum(r["multi_lifts"] for r in rs),
                    "push_outs": sum(r["end"] == "push-out" for r in rs),
                    "objects_out": sum(r["objects_out"] for r in rs)})
    return out


def config_for_scenes(config: EvalConfig, path: str, scenes: ScenesFile) -> EvalConfig:
    """``config`` playing the scene file ``path`` (loaded as ``scenes``): its catalogue, its
    range of n, the most scenes of one n."""
    ns = [s.n for s in scenes.scenes]
    return dataclasses.replace(config, scenes=str(path), objects=(min(ns), max(ns)),
                               scenes_per_n=max(ns.count(n) for n in set(ns)),
                               env=dataclasses.replace(config.env, catalogue=scenes.catalogue))

