"""Recording the pushes that scripted policies make as a CHID file (``policy-record``,
:mod:`policy.cli.record`).

PR-Net is trained and tested on the generator's pushes (``chid-generate``); as a reward it judges
the policy's. This records the push phase of ``policy-eval``'s episodes (:mod:`policy.evaluation.protocol`)
and writes every push as a CHID pair, labelled by the simulator with chid's rule
(:func:`chid.separation.push_label`, the environment's margin), so that ``prnet-eval --data
FILE`` reports on-policy accuracy.

Episodes: the i-th policy of ``policies`` plays the episodes of ``policy-eval --policy NAME
--seed SEED+i --max-pushes PUSHES`` (scene (n, k) from ``chid.generate.scene_seed(SEED+i, n, k,
attempt)``, the policy's random stream from ``SeedSequence(SEED+i, spawn_key=(n, k,
POLICY_STREAM))``); the seeds differ per policy because the file's scenes must have distinct
seeds. A push is recorded unless its start was blocked (nothing moved; the scene stays as it
was and the episode goes on). The scene's chain of pairs ends, as the generator's does, at a push
after which the scene did not come to rest or objects overlap, at a pair equal to an earlier one
of the scene, and after a push-out. The output depends on the options alone, never on
``workers``.

The file is a CHID file of schema version 1 (``chid-validate`` passes): its ``config`` attribute
is a :class:`chid.config.GenerateConfig` holding the workspace, scenes (test kinds, difficult,
n from ``objects``), push, label and physics that made the pairs (its ``seed`` is the root seed,
``pushes_per_scene`` the push budget), and the root attribute ``policy_record`` holds the
:class:`RecordConfig` and the command line. All pairs are held in memory until written: about
0.6 MB per pair at 224 px.

An interrupted run resumes (``policy-record --resume``): every finished episode's pairs are kept in
``OUT.parts`` (:func:`keep_episode`), and a resumed run records only the episodes missing there;
the file's pairs are those of an uninterrupted run.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chid import schema
from chid.config import (DIFFICULTIES, PAPER_OBJECTS, GenerateConfig, SceneConfig, field_default,
                         to_dict)
from chid.files import atomic_path, part_path, read_parts, write_bytes
from chid.generate import pairs_image, scene_id
from chid.separation import push_label
from policy.task.actions import PUSH
from policy.agents.registry import SCRIPTED, make_policy
from policy.task.env import EnvConfig, Observation, PushGraspEnv
from policy.evaluation.protocol import EvalConfig, policy_rng

RECORD_ATTR = "policy_record"     # root attribute: JSON {"command", "config"} of the recording


@dataclass(frozen=True)
class RecordConfig:
    """What policy-record records; stored in the file's ``policy_record`` attribute."""

    policies: tuple[str, ...] = ("random", "heuristic")
    objects: tuple[int, int] = PAPER_OBJECTS["test"]
    scenes_per_n: int = field_default(EvalConfig, "scenes_per_n")
    seed: int = 0
    pushes: int = field_default(EvalConfig, "max_pushes")      # per episode, policy-eval's budget
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self):
        unknown = sorted(set(self.policies) - set(SCRIPTED))
        if not self.policies or unknown:
            raise ValueError(f"unknown policies {unknown}; choose from {sorted(SCRIPTED)}")
        if len(set(self.policies)) != len(self.policies):
            raise ValueError(f"a policy is named twice in {list(self.policies)}")
        lo, hi = self.objects
        if not 1 <= lo <= hi <= 255:
            raise ValueError(f"need 1 <= objects min <= max <= 255, got {lo} {hi}")
        if self.scenes_per_n < 1 or self.pushes < 1 or self.seed < 0:
            raise ValueError("need scenes_per_n >= 1, pushes >= 1 and seed >= 0")

    def eval_config(self, i: int) -> EvalConfig:
        """The policy-eval run whose push phases the i-th policy's episodes are."""
        return EvalConfig(policy=self.policies[i], objects=self.objects,
                          scenes_per_n=self.scenes_per_n, seed=self.seed + i,
                          max_pushes=self.pushes, env=self.env)

    def episodes(self) -> list[tuple[int, int, int]]:
        """(policy index, n, scene) of every episode, in the file's order."""
        return [(i, n, k) for i in range(len(self.policies))
                for n, k in self.eval_config(i).episodes()]

    def generate_config(self, pairs: int, workspace, physics) -> GenerateConfig:
        """The CHID config that describes the recorded pairs."""
        env = self.env
        scene = SceneConfig(objects_min=self.objects[0], objects_max=self.objects[1],
                            difficulty=env.difficulty)
        return GenerateConfig(split=env.split, pairs=pairs, seed=self.seed,
                              pushes_per_scene=self.pushes, catalogue=env.catalogue, scene=scene,
                              push=env.push, label=env.label, physics=physics, workspace=workspace)


@dataclass
class RecordStats:
    episodes: int = 0
    pairs: int = 0
    separations: int = 0
    blocked_pushes: int = 0       # starts overlapping an object: not recorded, nothing moved
    moving_pushes: int = 0        # the scene did not come to rest: the chain ends there
    overlapping_pushes: int = 0   # objects left interpenetrating: the chain ends there
    repeated_pairs: int = 0       # a pair equal to an earlier one of its scene: the chain ends

    def add(self, other: "RecordStats") -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def _state(obs: Observation, poses: np.ndarray, m: int) -> dict:
    """One side of a pair: maps, and poses and clearances padded to ``m`` objects with NaN."""
    n = obs.num_objects
    pose = np.full((m, 7), np.nan, np.float32)
    pose[:n] = poses
    clearance = np.full(m, np.nan, np.float32)
    clearance[:n] = obs.clearance
    return {"depth": schema.depth_to_units(obs.depth), "color": obs.color, "seg": obs.seg,
            "pose": pose, "clearance": clearance, "score": np.float32(obs.score)}


def _pair(before: dict, after: dict, out: bool, start, direction: int, target: int, length: float,
          kinds: np.ndarray, difficulty: str, seed: int, sid: int, k: int, margin: float) -> dict:
    record = {f"{when}/{name}": side[name] for when, side in (("before", before), ("after", after))
              for name in ("depth", "color", "seg")}
    n = int(np.count_nonzero(kinds >= 0))
    record.update({
        # the label of the scores as stored (float32), so that relabelling the file agrees
        "label": push_label(before["score"], after["score"], out, margin),
        "push/start": np.asarray(start, np.float32), "push/direction": np.uint8(direction),
        "push/length": np.float32(length), "push/target": np.uint8(target),
        "separation/before": before["score"], "separation/after": after["score"],
        "separation/out_of_workspace": np.uint8(out),
        "objects/kind": kinds, "objects/pose_before": before["pose"],
        "objects/pose_after": after["pose"], "objects/clearance_before": before["clearance"],
        "objects/clearance_after": after["clearance"],
        "scene/id": np.int64(sid), "scene/seed": np.uint64(seed), "scene/push_index": np.uint8(k),
        "scene/num_objects": np.uint8(n),
        "scene/difficulty": np.uint8(DIFFICULTIES.index(difficulty)),
    })
    return record


def record_episode(env: PushGraspEnv, policy, config: RecordConfig, i: int, n: int,
                   scene: int) -> tuple[list[dict], RecordStats]:
    """The pairs of episode (policy i, n, scene): policy-eval's push phase, recorded."""
    ev = config.eval_config(i)
    m, ws, margin = config.objects[1], env.sim.workspace, env.config.label.margin
    env.reset(ev.seed, n, scene)
    policy.reset(policy_rng(ev.seed, n, scene))
    kinds = np.full(m, -1, np.int16)
    kinds[:n] = [o.kind for o in env.spec.objects]
    sid = scene_id(i * (config.objects[1] + 1) + n, scene)
    before = _state(env.observation, env.sim.poses(), m)
    stats, records, seen, pushes = RecordStats(episodes=1), [], set(), 0
    # policy-eval's push loop (policy.evaluation.protocol.run_episode)
    while not env.separated() and pushes < ev.max_pushes and not env.done:
        action = policy.select(env.observation, PUSH)
        if action is None:
            break
        target = env.nearest_object(action.pixel, np.inf)   # the object the push starts beside
        step = env.step(action)
        pushes += 1
        outcome = step.info["outcome"]
        if outcome == "blocked":
            stats.blocked_pushes += 1
            continue
        if outcome == "moving":
            stats.moving_pushes += 1
            break
        if env.sim.overlapping():
            stats.overlapping_pushes += 1
            break
        after = _state(step.observation, env.sim.poses(), m)
        key = (before["depth"].tobytes(), after["depth"].tobytes(), action.pixel, action.direction)
        if key in seen:
            stats.repeated_pairs += 1
            break
        seen.add(key)
        records.append(_pair(before, after, step.observation.out, ws.pixel_to_world(*action.pixel),
                             action.direction, target, env.config.push.length, kinds,
                             env.spec.difficulty, env.seed, sid, len(records), margin))
        if step.observation.out:
            break
        before = after
    stats.pairs = len(records)
    stats.separations = int(sum(r["label"] for r in records))
    return records, stats


# --- running episodes, in this process or a pool --------------------------------------------------

_worker: tuple | None = None


def _make_runner(config: RecordConfig):
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation

    env_cfg = config.eval_config(0).env_config()      # the same for every policy
    sim = Simulation()
    env = PushGraspEnv(sim, load_catalogue(env_cfg.catalogue), env_cfg)
    policies = [make_policy(name, env=env_cfg, workspace=sim.workspace) for name in config.policies]
    return env, policies


def _run(runner, config: RecordConfig, i: int, n: int, k: int):
    env, policies = runner
    return record_episode(env, policies[i], config, i, n, k)


def _pool_episode(config: RecordConfig, i: int, n: int, k: int):
    global _worker  # one simulation and its policies per worker process, reused across episodes
    if _worker is None:
        _worker = _make_runner(config)
    return _run(_worker, config, i, n, k)


def keep_episode(parts: Path, i: int, arrays: dict, stats: RecordStats) -> None:
    """Keep episode ``i`` (of :meth:`RecordConfig.episodes`), its pairs' stacked ``arrays`` and
    its counts, in the folder ``parts`` as ``episode-I.npz``, atomically."""
    with atomic_path(part_path(parts, i, ".npz")) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, stats=json.dumps(dataclasses.asdict(stats)), **arrays)


def kept_episodes(parts: Path, episodes: int) -> dict[int, tuple[dict, RecordStats]]:
    """The episodes :func:`keep_episode` kept in ``parts``, by index (of ``episodes``), read
    without pickle; :class:`chid.files.PartsError` for a file that is not one of them."""
    def read(path, i):
        with np.load(path, allow_pickle=False) as data:
            return ({k: data[k] for k in data.files if k != "stats"},
                    RecordStats(**json.loads(str(data["stats"]))))
    return read_parts(parts, ".npz", episodes, read)


def record(config: RecordConfig, workers: int = 1, progress: bool = True,
           parts: Path | None = None, kept: dict | None = None) -> tuple[dict, RecordStats]:
    """Every episode's pairs as stacked schema arrays, in episode order, and the counts.
    ``parts``: a folder (existing) in which each finished episode is kept (:func:`keep_episode`);
    ``kept``: the episodes already finished ({index: (arrays, counts)}, :func:`kept_episodes` of
    that folder), not recorded again."""
    from tqdm import tqdm

    from chid.catalogue import load_catalogue

    load_catalogue(config.env.catalogue)             # mesh caches built once, before workers fork
    episodes = config.episodes()
    results = dict(kept or {})
    todo = {i: task for i, task in enumerate(episodes) if i not in results}
    bar = tqdm(total=len(episodes), initial=len(results), unit="episode", disable=not progress,
               desc="policy-record")

    def finished(i, result):
        records, stats = result
        results[i] = ({name: np.stack([r[name] for r in records]) for name in records[0]}
                      if records else {}, stats)
        if parts is not None:
            keep_episode(parts, i, *results[i])
        bar.update()

    try:
        if workers == 1:
            runner = _make_runner(config)
            try:
                for i, task in todo.items():
                    finished(i, _run(runner, config, *task))
            finally:
                runner[0].sim.close()
        else:
            # fork on Linux (workers inherit the catalogue; the parent holds no PyBullet client)
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context()) as pool:
                futures = {i: pool.submit(_pool_episode, config, *task) for i, task in todo.items()}
                try:
                    for i, fut in futures.items():
                        finished(i, fut.result())
                except BaseException:
                    pool.shutdown(cancel_futures=True)
                    raise
    finally:
        bar.close()
    stats, arrays = RecordStats(), []
    for i in range(len(episodes)):
        stats.add(results[i][1])
        if results[i][0]:
            arrays.append(results[i][0])
    if not arrays:
        raise RuntimeError("the episodes made no push that could be recorded")
    return {name: np.concatenate([a[name] for a in arrays]) for name in arrays[0]}, stats


def write_record(path, arrays: dict, stats: RecordStats, config: RecordConfig,
                 command: str | None = None) -> GenerateConfig:
    """Write the pairs as a CHID file at ``path`` (atomic, with checksums); return its config.
    A failed write (a full disk) raises an OSError naming ``path`` and leaves no file."""
    from chid.catalogue import load_catalogue
    from chid.config import PhysicsConfig
    from chid.workspace import Workspace

    # policy-record's Simulation() has the default workspace and physics
    gen = config.generate_config(stats.pairs, Workspace(), PhysicsConfig())
    attrs = {"stats": json.dumps(dataclasses.asdict(stats)),
             schema.SOFTWARE_ATTR: json.dumps(schema.software_versions()),
             RECORD_ATTR: json.dumps({"command": command, "config": to_dict(config)}, sort_keys=True)}
    # built in memory with its checksums, then written with plain I/O: a full disk is an
    # OSError naming the file (chid.files.write_bytes), never an HDF5 write that fails
    image = pairs_image(arrays, gen, load_catalogue(gen.catalogue).names, attrs)
    schema.add_checksums(image)
    write_bytes(path, image.getbuffer())
    return gen
