"""Running the evaluation protocol's episodes (:mod:`policy.evaluation.protocol`) for
``policy-eval``: in this process, in a pool of worker processes, or each episode a task on a Ray
cluster (:class:`chid.ray_tasks.RayTasks`); every worker keeps one simulation and policy across
its episodes. As each episode has seeds of its own (:func:`policy.evaluation.protocol.policy_rng`),
the rows do not depend on who plays them, apart from their ``wall_s``.

An interrupted run resumes (``policy-eval --resume``): every finished episode is kept in a folder
beside the output (:func:`keep_episode`, ``OUT.parts``, with the run's settings in ``plan.json``,
:func:`chid.files.resume_parts`), and a resumed run plays only the episodes missing there
(:func:`kept_episodes`). As episodes do not depend on each other, the resumed results are those
of an uninterrupted run.
"""
from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from chid.files import part_path, read_parts, write_json
from policy.evaluation.protocol import EvalConfig, play_episode
from policy.task.env import PushGraspEnv
from policy.task.scenes_file import BenchmarkScene, ScenesFile, scene_from_entry, scenes_document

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
        if config.stop in ("q", "gaps"):
            arguments["separation"] = False
        if config.stop != "learned":      # learned: the checkpoint's stop, gaps where it records them
            arguments["gaps"] = config.stop == "gaps"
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

