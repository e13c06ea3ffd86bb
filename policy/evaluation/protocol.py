"""The paper's evaluation protocol (section IV, Tables I-II; docs/paper-notes.md "Evaluation
protocol") for any policy, and ``policy-eval``.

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

An interrupted run resumes (``policy-eval --resume``): every finished episode is kept in a folder
beside the output (:func:`keep_episode`, ``OUT.parts``, with the run's settings in ``plan.json``),
and a resumed run plays only the episodes missing there. As episodes do not depend on each other,
the resumed results are those of an uninterrupted run.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import shlex
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chid.config import PAPER_OBJECTS, to_dict
from chid.files import (PartsError, atomic_dir, markdown_table, part_path, read_parts,
                        resume_parts, write_csv, write_json, write_text)
from policy.task.actions import GRASP, PUSH
from policy.task.env import EnvConfig, PushGraspEnv
from policy.task.scenes_file import (BenchmarkScene, ScenesFile, ScenesFileError, scene_from_entry,
                                scene_from_sim, scenes_document)

POLICY_STREAM = 1_000_000   # spawn-key component that keeps policy seeds apart from scene seeds


def policy_rng(seed: int, n: int, scene: int) -> np.random.Generator:
    """The generator a policy is reset with for episode (n, scene) under root ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(n, scene, POLICY_STREAM)))

STOPS = ("oracle", "learned", "q")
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
        """The seeded episodes (n, scene); a scene file has its own (:func:`episode_plan`)."""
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
            obs = env.reset_to(start.spec(env.catalogue), start.poses())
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


def results_title(config: EvalConfig) -> str:
    where = f", scenes of `{config.scenes}`" if config.scenes else ""
    stop = "q stop (Action-PNet's push Q)" if config.stop == "q" else f"{config.stop} stop"
    return f"Policy `{config.policy}`, push phase ended by the {stop}{where}"


def results_table(summary: list[dict]) -> str:
    """The summary laid out like the paper's Tables I-II in Markdown: one column per n."""
    def pooled(s):
        pct = s["grasp_success_pooled_pct"]
        return f"{s['grasped']} / {s['grasp_attempts']}" + ("" if np.isnan(pct) else f" ({pct:.2f})")

    rows = [("success of separation, <= 2n pushes, no push-out (%)",
             lambda s: f"{s['separation_success_pct']:.0f}"),
            ("pushes, mean +- std (population, ddof 0)",
             lambda s: f"{s['pushes_mean']:.2f} +- {s['pushes_std']:.2f}"),
            ("grasp success: mean of the tests' objects / attempts, unlifted = failed (%)",
             lambda s: f"{s['grasp_success_pct']:.2f}"),
            ("grasped / attempts, pooled (%)", pooled),
            ("objects not lifted (each a failed attempt)", lambda s: str(s["unlifted"])),
            ("multi-lift grasps (two or more objects)", lambda s: str(s["multi_lifts"])),
            ("episodes ended by a push-out", lambda s: str(s["push_outs"]))]
    lines = markdown_table(["metric"] + [f"n = {s['n']}" for s in summary],
                           [[name] + [f(s) for s in summary] for name, f in rows])
    return "\n".join(lines) + "\n"


def plot_pushes(summary: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ns = [s["n"] for s in summary]
    ax.errorbar(ns, [s["pushes_mean"] for s in summary], yerr=[s["pushes_std"] for s in summary],
                marker="o", capsize=4, label=summary[0]["policy"])
    ax.plot(ns, [2 * n for n in ns], "k--", lw=1, label="2n (success budget)")
    ax.set_xlabel("objects n")
    ax.set_ylabel("pushes per scene")
    ax.set_xticks(ns)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- running episodes, in this process or a pool ------------------------------------------------

_worker: tuple | None = None   # (config, (env, policy)) of this worker process


def _make_runner(config: EvalConfig):
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.agents.registry import make_policy
    from policy.task.rewards import make_push_reward

    env_cfg = config.env_config()
    sim = Simulation()
    env = PushGraspEnv(sim, load_catalogue(env_cfg.catalogue), env_cfg,
                       make_push_reward(config.reward, config.prnet))
    return env, make_policy(config.policy, env=env_cfg, workspace=sim.workspace,
                            **policy_arguments(config))


def policy_arguments(config: EvalConfig) -> dict:
    """The registry's extra arguments for ``config.policy``: a learned policy's checkpoint, and
    whether its own stop ends the push phase (``config.stop``: with the oracle stop only the
    simulator's separation check does, as for every policy)."""
    from policy.agents.registry import NAMES, agent_class

    arguments = {} if config.checkpoint is None else {"checkpoint": config.checkpoint}
    # an unknown name: make_policy says so
    if config.policy in NAMES and agent_class(config.policy).learned_stop:
        arguments["stop"] = config.stop != "oracle"
        if config.stop == "q":
            arguments["separation"] = False
    return arguments


def _pool_episode(config: EvalConfig, n: int, scene: int, start: BenchmarkScene | None
                  ) -> tuple[dict, BenchmarkScene]:
    global _worker  # one simulation and policy per worker process, reused across episodes
    if _worker is None or _worker[0] != config:   # a Ray worker may serve several runs
        if _worker is not None:
            _worker[1][0].sim.close()
        if config.reward == "prnet" or config.checkpoint is not None:
            import torch
            torch.set_num_threads(1)
        _worker = (config, _make_runner(config))
    return play_episode(*_worker[1], config, n, scene, start)


def episode_plan(config: EvalConfig, scenes: ScenesFile | None = None
                 ) -> list[tuple[int, int, BenchmarkScene | None]]:
    """(n, scene, start) of every episode: the seeded (n, scene) of :meth:`EvalConfig.episodes`
    with no start, or for a scene file its scenes in file order, the j-th scene of n objects as
    episode (n, j)."""
    if scenes is None:
        return [(n, k, None) for n, k in config.episodes()]
    counts: dict[int, int] = {}
    plan = []
    for s in scenes.scenes:
        plan.append((s.n, counts.get(s.n, 0), s))
        counts[s.n] = counts.get(s.n, 0) + 1
    return plan


def config_for_scenes(config: EvalConfig, path: str, scenes: ScenesFile) -> EvalConfig:
    """``config`` playing the scene file ``path`` (loaded as ``scenes``): its catalogue, its
    range of n, the most scenes of one n."""
    ns = [s.n for s in scenes.scenes]
    return dataclasses.replace(config, scenes=str(path), objects=(min(ns), max(ns)),
                               scenes_per_n=max(ns.count(n) for n in set(ns)),
                               env=dataclasses.replace(config.env, catalogue=scenes.catalogue))


def keep_episode(parts: Path, i: int, result: tuple[dict, BenchmarkScene]) -> None:
    """Keep episode ``i`` of the plan (its row and settled scene) in the folder ``parts`` as
    ``episode-I.json``, atomically."""
    row, scene = result
    write_json(part_path(parts, i, ".json"),
               {"row": {k: v.item() if isinstance(v, np.generic) else v for k, v in row.items()},
                "scene": scenes_document([scene])["scenes"][0]})


def kept_episodes(parts: Path, plan: list) -> dict[int, tuple[dict, BenchmarkScene]]:
    """The episodes :func:`keep_episode` kept in ``parts``, by their index in ``plan``
    (:func:`episode_plan`); :class:`chid.files.PartsError` for a file that is not one of them."""
    def read(path, i):
        doc = json.loads(path.read_text())
        row, scene = doc["row"], scene_from_entry(doc["scene"])
        n, k, _ = plan[i]
        if (row["n"], row["scene"]) != (n, k):
            raise ValueError(f"it holds n = {row['n']}, scene {row['scene']}, not the plan's "
                             f"n = {n}, scene {k}")
        return row, scene
    return read_parts(parts, ".json", len(plan), read)


def evaluate_episodes(config: EvalConfig, workers: int = 1, progress: bool = True,
                      scenes: ScenesFile | None = None, backend=None, parts: Path | None = None,
                      kept: dict | None = None) -> list[tuple[dict, BenchmarkScene]]:
    """Every episode's row and its scene after the initial settle, in :func:`episode_plan`'s
    order. ``scenes``: the loaded ``config.scenes`` (read here when not given). ``backend``:
    None for this process (``workers`` 1) or a pool of ``workers`` processes, or a
    :class:`chid.ray_tasks.RayTasks`, each episode a task on a Ray cluster. The rows do not
    depend on which, apart from their ``wall_s``. ``parts``: a folder (existing) in which each
    finished episode is kept (:func:`keep_episode`); ``kept``: the episodes already finished
    ({plan index: result}, :func:`kept_episodes` of that folder), not played again."""
    from tqdm import tqdm

    from chid.catalogue import load_catalogue
    from policy.agents.registry import make_policy
    from policy.task.scenes_file import load_scenes

    if backend is not None and workers != 1:
        raise ValueError("workers is the local pool's; a Ray backend runs an episode per CPU")
    if config.scenes is not None and scenes is None:
        scenes = load_scenes(config.scenes)
    if scenes is not None and (config.scenes is None or scenes.catalogue != config.env.catalogue):
        raise ValueError("scenes need config.scenes and the file's catalogue "
                         "(policy.evaluation.protocol.config_for_scenes)")
    make_policy(config.policy, **policy_arguments(config))   # fail on a bad policy before any work
    load_catalogue(config.env.catalogue)             # mesh caches built once, before workers fork
    plan = episode_plan(config, scenes)
    results = dict(kept or {})
    todo = {i: episode for i, episode in enumerate(plan) if i not in results}
    bar = tqdm(total=len(plan), initial=len(results), unit="scene", disable=not progress,
               desc=f"policy-eval {config.policy}")

    def finished(i, result):
        results[i] = result
        if parts is not None:
            keep_episode(parts, i, result)
        bar.update()

    try:
        if backend is not None:
            _ray_episodes(backend, config, todo, finished)
        elif workers == 1:
            env, policy = _make_runner(config)
            try:
                for i, (n, k, start) in todo.items():
                    finished(i, play_episode(env, policy, config, n, k, start))
            finally:
                env.sim.close()
        else:
            # fork on Linux (workers inherit the catalogue; the parent holds no PyBullet client)
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context()) as pool:
                futures = {i: pool.submit(_pool_episode, config, n, k, start)
                           for i, (n, k, start) in todo.items()}
                try:
                    for i, fut in futures.items():
                        finished(i, fut.result())
                except BaseException:
                    pool.shutdown(cancel_futures=True)   # a bad scene stops the run at once
                    raise
    finally:
        bar.close()
    return [results[i] for i in range(len(plan))]


def _ray_episodes(backend, config: EvalConfig, todo: dict, finished) -> None:
    """``todo``'s episodes ({plan index: (n, scene, start)}) as tasks of ``backend`` (a
    :class:`chid.ray_tasks.RayTasks`), ``finished(i, result)`` called as each one ends. Each
    worker keeps one simulation and policy (:func:`_pool_episode`); an episode whose worker died
    runs again from its seeds, and only its one result is kept."""
    from chid.ray_tasks import ClusterError, TaskFailed

    with backend.connect() as tasks:
        try:
            for i, result in tasks.run(_pool_episode, {i: (config, n, k, start)
                                                       for i, (n, k, start) in todo.items()}):
                finished(i, result)
        except TaskFailed as e:
            if e.cause is not None:
                raise e.cause from e             # the episode's own error, as the local pool's
            n, k, _ = todo[e.key]
            raise ClusterError(f"episode n = {n}, scene {k} failed on the Ray cluster "
                               f"({e.reason})") from None


def evaluate(config: EvalConfig, workers: int = 1, progress: bool = True,
             scenes: ScenesFile | None = None, backend=None) -> list[dict]:
    """Every episode's row, in :func:`episode_plan`'s order ((n, scene) for seeded scenes)."""
    return [row for row, _ in evaluate_episodes(config, workers, progress, scenes, backend)]


def write_results(rows: list[dict], out: Path, config: EvalConfig, command: str,
                  provenance: dict | None = None) -> list[dict]:
    """results.csv, table.md, pushes.png, episodes.csv and config.json (``config``, the
    ``command`` line and any ``provenance`` entries, e.g. the scene file's SHA-256) into a new
    directory ``out``, atomically (written beside it, then renamed)."""
    summary = summarize(rows)
    with atomic_dir(out) as tmp:             # out: new or empty, checked by the caller
        write_json(tmp / "config.json", {"command": command, "config": to_dict(config),
                                         **(provenance or {})})
        write_csv(tmp / "episodes.csv", rows, EPISODE_FIELDS)
        write_csv(tmp / "results.csv", summary)
        write_text(tmp / "table.md", results_title(config) + "\n\n" + results_table(summary))
        plot_pushes(summary, tmp / "pushes.png")
    return summary


# --- policy-eval ---------------------------------------------------------------------------------


def get_args_parser():
    from chid.cli import OneLineParser
    from chid.config import field_default
    from policy.agents.registry import NAMES
    from policy.task.rewards import PUSH_REWARD_NAMES

    def default(name):
        return field_default(EvalConfig, name)

    p = OneLineParser(prog="policy-eval", description="Score a policy with the paper's protocol "
                      "(Tables I-II): separation success, pushes, grasp success per n.")
    p.add_argument("--policy", required=True, choices=NAMES)
    lo, hi = default("objects")
    p.add_argument("--objects", nargs=2, type=int, metavar=("MIN", "MAX"),
                   help=f"n from MIN to MAX (default {lo} {hi}; not with --scenes)")
    p.add_argument("--scenes-per-n", type=int,
                   help=f"seeded scenes per n (default {default('scenes_per_n')}; not with --scenes)")
    p.add_argument("--scenes", type=Path, metavar="FILE",
                   help="play the fixed scenes of a benchmark scene file (policy/task/scenes_file.py) "
                        "instead of seeded ones; each scene's n is its number of objects")
    p.add_argument("--save-scenes", type=Path, metavar="FILE",
                   help="also write the run's scenes, as they stood after their initial settle, "
                        "as a new scene file (replayed by --scenes FILE)")
    p.add_argument("--seed", type=int, default=default("seed"), help="root seed (default %(default)s)")
    p.add_argument("--max-pushes", type=int, default=default("max_pushes"),
                   help="pushes per scene at most (default %(default)s)")
    p.add_argument("--grasps-per-object", type=int, default=default("grasps_per_object"),
                   help="grasp attempts per object at most (default %(default)s)")
    p.add_argument("--reward", choices=PUSH_REWARD_NAMES, default=default("reward"),
                   help="push reward summed per episode (reported; the metrics do not use it; "
                        "default %(default)s)")
    p.add_argument("--prnet", metavar="CHECKPOINT",
                   help="PR-Net checkpoint for --reward prnet (default: the shipped weights)")
    p.add_argument("--checkpoint", help="policy-train checkpoint for --policy dqn (default: the "
                   "shipped weights)")
    p.add_argument("--stop", choices=STOPS, help="who ends the push phase: the simulator's "
                   "separation check (oracle), the policy (learned: for dqn its checkpoint's "
                   "stop), or for dqn its push Q threshold even where the checkpoint has a "
                   "SeparationNet (q); default: learned for learned policies (dqn), oracle for "
                   "the scripted ones")
    p.add_argument("--workers", type=int, help="processes of the local backend (default 1)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="this machine's processes (--workers) or an episode per task on a Ray "
                        "cluster (pip install -e \".[ray]\"); the results are the same "
                        "(default %(default)s)")
    p.add_argument("--address", metavar="auto|HOST:PORT",
                   help="--backend ray's cluster: auto (the one this machine belongs to) or a "
                        "head's HOST:PORT (default: RAY_ADDRESS, else a cluster on this machine, "
                        "else a new local one)")
    p.add_argument("--out", required=True, type=Path, help="new directory for the results")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same command: play only the episodes "
                        "missing from OUT.parts")
    p.add_argument("--no-progress", action="store_true")
    return p


def cli(argv=None) -> int:
    from chid.cli import check_out, closing_line, fail, stopped_keeping, usage_error
    from chid.config import field_default

    prog = "policy-eval"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        return usage_error(prog, f"--workers must be at least 1, got {args.workers}")
    if args.backend == "ray" and args.workers is not None:
        return usage_error(prog, "--workers is for --backend local; on Ray every CPU of the "
                                 "cluster runs an episode")
    if args.backend != "ray" and args.address is not None:
        return usage_error(prog, "--address needs --backend ray")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    from policy.agents.registry import agent_class

    learned = agent_class(args.policy).learned_stop
    if learned and args.checkpoint is None:
        from policy.nets.checkpoint import CheckpointError
        from policy.release.shipped import shipped_checkpoint
        try:
            args.checkpoint = str(shipped_checkpoint())
        except CheckpointError as e:
            return fail(prog, f"--policy {args.policy} without --checkpoint: {e}")
    elif not learned and args.checkpoint is not None:
        return usage_error(prog, f"--checkpoint is for learned policies; --policy {args.policy} "
                                 f"takes none")
    if not learned and args.stop == "q":
        return usage_error(prog, f"--stop q reads a DQN's push Q; --policy {args.policy} has "
                                 f"none (use oracle or learned)")
    seeded_flags = [f for f, v in (("--objects", args.objects), ("--scenes-per-n", args.scenes_per_n))
                    if v is not None]
    if args.scenes is not None and seeded_flags:
        return usage_error(prog, f"{' and '.join(seeded_flags)} choose seeded scenes; --scenes "
                                 f"{args.scenes} has its own (drop one)")
    try:
        config = EvalConfig(policy=args.policy,
                            objects=tuple(args.objects or field_default(EvalConfig, "objects")),
                            scenes_per_n=(field_default(EvalConfig, "scenes_per_n")
                                          if args.scenes_per_n is None else args.scenes_per_n),
                            seed=args.seed,
                            max_pushes=args.max_pushes, grasps_per_object=args.grasps_per_object,
                            reward=args.reward, prnet=args.prnet, checkpoint=args.checkpoint,
                            stop=args.stop or ("learned" if learned else "oracle"))
    except ValueError as e:
        return usage_error(prog, str(e))
    for flag, path in (("--prnet", args.prnet), ("--checkpoint", args.checkpoint)):
        if path is not None and not Path(path).is_file():
            return fail(prog, f"{flag} {path}: no such file")
    provenance = {}
    if args.checkpoint is not None:
        from chid.card import file_sha256
        from policy.nets.checkpoint import CheckpointError, load_nets
        try:
            load_nets(args.checkpoint)          # the nets rebuild from it, or one line
        except CheckpointError as e:
            return fail(prog, f"--checkpoint {e}")
        provenance["checkpoint_sha256"] = file_sha256(args.checkpoint)
    problem = check_out("--out", args.out, "folder")
    if problem:
        return fail(prog, problem)
    save = args.save_scenes
    if save is not None:
        if save.exists() or save.is_symlink():
            return fail(prog, f"--save-scenes {save} exists; choose a new file name")
        if not save.parent.is_dir():
            return fail(prog, f"--save-scenes {save}: its folder does not exist")
    scenes = None
    if args.scenes is not None:
        from policy.task.scenes_file import load_scenes
        try:
            scenes = load_scenes(args.scenes)
        except ScenesFileError as e:
            return fail(prog, f"--scenes {e}")
        config = config_for_scenes(config, str(args.scenes), scenes)
        provenance["scenes_sha256"] = scenes.sha256
    from chid.ray_tasks import ClusterError, RayTasks, import_ray
    backend, ran_on = None, f"{args.workers or 1} workers"
    if args.backend == "ray":
        try:
            import_ray()
        except ClusterError as e:
            return fail(prog, str(e))
        backend, ran_on = RayTasks(address=args.address), "on the Ray cluster"
    try:
        parts = resume_parts(args.out, {"config": to_dict(config), **provenance}, args.resume)
    except (PartsError, OSError) as e:
        return fail(prog, str(e))
    try:
        kept = kept_episodes(parts, episode_plan(config, scenes))
    except ValueError as e:
        return fail(prog, str(e))
    if kept:
        print(f"{prog}: resuming {args.out}: {len(kept)} finished episodes kept in {parts}",
              file=sys.stderr)
    t0 = time.perf_counter()
    try:
        results = evaluate_episodes(config, args.workers or 1, progress=not args.no_progress,
                                    scenes=scenes, backend=backend, parts=parts, kept=kept)
    except KeyboardInterrupt:
        return stopped_keeping(prog, parts, "episode-*.json")
    except ScenesFileError as e:                 # a scene the simulator finds invalid once settled
        shutil.rmtree(parts, ignore_errors=True)   # it fails again: nothing to resume
        return fail(prog, f"--scenes {e}")
    except (ClusterError, OSError) as e:         # no cluster at --address, a task Ray gave up
        return stopped_keeping(prog, parts, "episode-*.json", str(e))   # on, a disk error
    rows = [row for row, _ in results]
    if save is not None:
        from policy.task.scenes_file import write_scenes
        try:
            write_scenes(save, [scene for _, scene in results], config.env.catalogue)
        except OSError as e:
            return fail(prog, f"cannot write --save-scenes {save}: {e}")
    try:
        summary = write_results(rows, args.out, config, shlex.join([prog, *argv]), provenance)
    except OSError as e:
        if save is not None:
            save.unlink(missing_ok=True)         # no half of the run's output stays behind
        return stopped_keeping(prog, parts, "episode-*.json",
                               f"cannot write the results to {args.out}: {e}")
    shutil.rmtree(parts)
    wall = time.perf_counter() - t0
    print(results_title(config) + "\n\n" + results_table(summary), end="")
    print(closing_line(len(rows), "episodes", wall, args.out, ran_on)
          + (f", scenes -> {save}" if save is not None else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
