"""Generating CHID: the shard plan, one shard as a pure unit of work, the backends, merge, resume.

The job is cut into shards of ``shard_size`` pairs. Shard ``k`` is a pure function of the config
and ``k``: its scenes draw their seeds from ``SeedSequence(seed, spawn_key=(k, scene, attempt))``
and each scene starts from a freshly reset PyBullet world, so the output depends on the seed and
config only, never on how many workers ran or in what order. A shard is written to a temporary
file and renamed when complete; the final file is merged from the shards the same way. Any
process that can call :func:`run_shard` can make the shards: the local pool here, a Ray cluster
in :mod:`chid.ray_backend`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import glob
import io
import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from chid import schema
from chid.catalogue import Catalogue, load_catalogue, with_random_kinds
from chid.config import DIFFICULTIES, GenerateConfig
from chid.files import first_difference, parts_dir, write_bytes, write_text
from chid.observation import SceneObserver
from chid.push import direction_angle, push_candidates
from chid.scenes import sample_scene
from chid.separation import push_label
from chid.sim import Simulation


class GenerateError(RuntimeError):
    """The job cannot start or continue as asked (existing output, changed config ...)."""


def scene_seed(root_seed: int, shard: int, scene: int, attempt: int) -> int:
    """The 64-bit seed of a scene try; the scene and its pushes follow from it alone."""
    lo, hi = np.random.SeedSequence(root_seed, spawn_key=(shard, scene, attempt)).generate_state(2)
    return int(lo) | int(hi) << 32


def scene_id(shard: int, scene: int) -> int:
    return shard * 100_000 + scene


@functools.lru_cache(maxsize=4)
def _catalogue(manifest: str | None, random_kinds: int, seed: int, split: str) -> Catalogue:
    return with_random_kinds(load_catalogue(manifest), random_kinds, seed, split)


def file_catalogue(config: GenerateConfig) -> Catalogue:
    """The catalogue a file of ``config`` draws its objects from: the built-in kinds or the
    manifest's, and ``config.random_kinds`` randomised kinds of its split drawn from its seed
    (:func:`chid.catalogue.with_random_kinds`); the file's ``kinds`` attribute lists its names."""
    return _catalogue(config.catalogue, config.random_kinds, config.seed, config.split)


# --- one shard ---------------------------------------------------------------------------------

@dataclass
class ShardStats:
    pairs: int = 0
    separations: int = 0
    scenes: int = 0
    rejected_scenes: int = 0      # scenes not valid after settling, resampled
    rejected_pushes: int = 0      # pushes after which the scene did not come to rest or overlaps
    blocked_starts: int = 0       # pusher start points overlapping an object, resampled
    physics_steps: int = 0
    renders: int = 0

    def add(self, other: "ShardStats") -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def _pair_record(config, scene, before, after, push, seed, sid, k, n, difficulty) -> dict:
    return {
        "before/depth": schema.depth_to_units(before.maps.depth),
        "before/color": before.maps.color, "before/seg": before.maps.seg,
        "after/depth": schema.depth_to_units(after.maps.depth),
        "after/color": after.maps.color, "after/seg": after.maps.seg,
        "label": push_label(before.score, after.score, after.out, config.label.margin),
        "push/start": np.asarray(push.start, np.float32), "push/direction": np.uint8(push.direction),
        "push/length": np.float32(push.length), "push/target": np.uint8(push.target),
        "separation/before": np.float32(before.score), "separation/after": np.float32(after.score),
        "separation/out_of_workspace": np.uint8(after.out),
        "objects/kind": scene.kinds, "objects/pose_before": before.pose,
        "objects/pose_after": after.pose, "objects/clearance_before": before.clearance,
        "objects/clearance_after": after.clearance,
        "scene/id": np.int64(sid), "scene/seed": np.uint64(seed), "scene/push_index": np.uint8(k),
        "scene/num_objects": np.uint8(n), "scene/difficulty": np.uint8(DIFFICULTIES.index(difficulty)),
    }


def simulate_shard(config: GenerateConfig, index: int, sim: Simulation) -> tuple[dict, ShardStats]:
    """Make shard ``index``'s pairs in ``sim``: stacked arrays of the schema, and counts."""
    if not 0 <= index < config.num_shards:
        raise ValueError(f"shard {index} does not exist; the plan has shards 0..{config.num_shards - 1}")
    catalogue = file_catalogue(config)
    want, stats, records = config.shard_pairs(index), ShardStats(), []
    steps0 = sim.steps
    local = 0
    while len(records) < want:
        for attempt in range(1000):
            seed = scene_seed(config.seed, index, local, attempt)
            rng = np.random.default_rng(seed)
            spec = sample_scene(rng, catalogue, config.split, config.scene, config.workspace.center)
            if sim.load_scene(spec, catalogue):
                break
            stats.rejected_scenes += 1
        else:
            raise GenerateError(f"shard {index}: 1000 scenes in a row were invalid; check the catalogue")
        stats.scenes += 1
        scene = SceneObserver(sim, spec, catalogue, config.workspace, config.label,
                               config.scene.objects_max)
        before = scene.observe()
        stats.renders += 1
        for k in range(config.pushes_per_scene):
            if len(records) >= want:
                break
            outcome = None
            for push in push_candidates(rng, before.maps.seg, config.workspace, config.push):
                outcome = sim.push(push.start, float(direction_angle(push.direction)), push.length)
                if outcome != "blocked":
                    break
                stats.blocked_starts += 1
            if outcome == "moving":
                stats.rejected_pushes += 1  # the scene never came to rest: the chain is spoiled
            if outcome != "done":
                break
            after = scene.observe()
            stats.renders += 1
            if after.overlap:
                stats.rejected_pushes += 1  # objects left interpenetrating: not a valid state
                break
            records.append(_pair_record(config, scene, before, after, push, seed,
                                        scene_id(index, local), k, len(spec.objects), spec.difficulty))
            if after.out:
                break  # an object is gone from the table; start a new scene
            before = after
        local += 1
    arrays = {name: np.stack([r[name] for r in records]) for name in records[0]}
    stats.pairs = len(records)
    stats.separations = int(arrays["label"].sum())
    stats.physics_steps = sim.steps - steps0
    return arrays, stats


def write_pairs(path: Path, arrays: dict, config: GenerateConfig, catalogue_names, attrs: dict) -> None:
    write_bytes(path, pairs_image(arrays, config, catalogue_names, attrs).getbuffer())


def pairs_image(arrays: dict, config: GenerateConfig, catalogue_names, attrs: dict) -> io.BytesIO:
    """The HDF5 file of the pairs ``arrays``, built in memory (:func:`chid.files.write_bytes`
    writes it: a full disk is then an OSError, never an HDF5 write that fails)."""
    n = schema.validate_arrays(arrays, config.workspace.size, config.scene.objects_max)
    buffer = io.BytesIO()
    with schema.create_file(
            buffer, n=n, size=config.workspace.size, max_objects=config.scene.objects_max,
            split=config.split, config_json=config.to_json(),
            workspace_json=config.workspace.to_json(), kinds=catalogue_names,
            extra_attrs=attrs) as f:
        for name, a in arrays.items():
            f[name][...] = a
    return buffer


def shard_path(directory: Path, index: int) -> Path:
    return Path(directory) / f"shard-{index:05d}.h5"


def run_shard(config: GenerateConfig, index: int, directory: str | os.PathLike,
              sim: Simulation | None = None) -> ShardStats:
    """Config + shard index -> a complete shard file in ``directory`` (atomic). Returns its counts."""
    own = sim is None
    sim = sim or Simulation(config.workspace, config.physics)
    try:
        arrays, stats = simulate_shard(config, index, sim)
    finally:
        if own:
            sim.close()
    names = file_catalogue(config).names
    write_pairs(shard_path(directory, index), arrays, config, names,
           {"shard_index": index, "stats": json.dumps(dataclasses.asdict(stats)),
            schema.SOFTWARE_ATTR: json.dumps(schema.software_versions())})
    return stats


# --- backends: who runs the shards -----------------------------------------------------------
#
# A backend has ``connect()``: a context manager that yields ``run(config, parts, todo)``, an
# iterator over the counts of the shards ``todo`` as they complete, each shard file complete under
# its final name (``shard_path(parts, k)``) by the time its counts come. :func:`generate` enters
# ``connect()`` before it writes anything, so a backend that cannot start leaves no trace.
# Here: :class:`LocalPool`; on a cluster: :class:`chid.ray_backend.RayCluster`.

_worker_sim: Simulation | None = None


def _pool_run(config_json: str, index: int, directory: str) -> tuple[int, dict]:
    global _worker_sim  # one PyBullet client per worker process, reused across its shards
    config = GenerateConfig.from_json(config_json)
    if _worker_sim is None:
        _worker_sim = Simulation(config.workspace, config.physics)
    return index, dataclasses.asdict(run_shard(config, index, directory, _worker_sim))


@dataclass(frozen=True)
class LocalPool:
    """Shards in processes of this machine; ``workers`` 1 runs them in this process."""

    workers: int = 1

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")

    @contextlib.contextmanager
    def connect(self) -> Iterator[Callable[..., Iterator[ShardStats]]]:
        yield self.run

    def run(self, config: GenerateConfig, parts: Path, todo: list[int]) -> Iterator[ShardStats]:
        if self.workers == 1:
            sim = Simulation(config.workspace, config.physics)
            try:
                for k in todo:
                    yield run_shard(config, k, parts, sim)
            finally:
                sim.close()
            return
        # The platform's default start method: fork on Linux, where workers inherit the
        # catalogue built by generate() (the parent never opens a PyBullet client), spawn elsewhere.
        ctx = multiprocessing.get_context()
        with ProcessPoolExecutor(self.workers, mp_context=ctx) as pool:
            futures = [pool.submit(_pool_run, config.to_json(), k, str(parts)) for k in todo]
            for fut in as_completed(futures):
                _, s = fut.result()
                yield ShardStats(**s)


def _shard_stats(path: Path) -> ShardStats:
    with schema.open_pairs(path) as f:
        return ShardStats(**json.loads(f.attrs["stats"]))


def merge_shards(config: GenerateConfig, directory: Path, out: Path, stats: ShardStats) -> None:
    """Concatenate the shards into ``out`` (atomic; built in memory and written by :func:`chid.files.write_bytes`); image
    chunks are copied still compressed.

    The root attribute ``checksums`` (:func:`chid.schema.add_checksums`) is written last."""
    names = file_catalogue(config).names
    buffer = io.BytesIO()
    _merge_into(buffer, config, directory, names, stats)
    # Checksums as a separate step on the closed file, so that adding them to a file merged
    # before they existed gives exactly this file.
    schema.add_checksums(buffer)
    write_bytes(out, buffer.getbuffer())


def _merge_into(tmp, config: GenerateConfig, directory: Path, names, stats: ShardStats) -> None:
    size, m = config.workspace.size, config.scene.objects_max
    software = []
    with schema.create_file(tmp, n=config.pairs, size=size, max_objects=m, split=config.split,
                            config_json=config.to_json(), workspace_json=config.workspace.to_json(),
                            kinds=names, extra_attrs={"stats": json.dumps(dataclasses.asdict(stats))}) as f:
        offset = 0
        for k in range(config.num_shards):
            with schema.open_pairs(shard_path(directory, k)) as s:
                n = int(s.attrs["num_pairs"])
                if schema.SOFTWARE_ATTR in s.attrs:
                    software.append(json.loads(s.attrs[schema.SOFTWARE_ATTR]))
                for fld in schema.FIELDS:
                    src, dst = s[fld.name], f[fld.name]
                    if fld.image:
                        zeros = (0,) * (src.ndim - 1)
                        for i in range(n):
                            mask, chunk = src.id.read_direct_chunk((i, *zeros))
                            dst.id.write_direct_chunk((offset + i, *zeros), chunk, mask)
                    else:
                        dst[offset:offset + n] = src[...]
                offset += n
        if offset != config.pairs:
            raise GenerateError(f"shards hold {offset} pairs, expected {config.pairs}")
        if software:
            f.attrs[schema.SOFTWARE_ATTR] = json.dumps(schema.merge_software(software))


def generate(config: GenerateConfig, out: str | os.PathLike, workers: int = 1, resume: bool = False,
             progress: bool = True, backend=None) -> ShardStats:
    """Make ``out`` from ``config``; ``resume`` finishes a killed run.

    ``backend`` runs the shards: by default a :class:`LocalPool` of ``workers`` processes, or a
    :class:`chid.ray_backend.RayCluster`. The file does not depend on which."""
    from tqdm import tqdm

    if backend is None:
        backend = LocalPool(workers)
    elif workers != 1:
        raise ValueError("workers is the local pool's; pass LocalPool(workers) as the backend")
    out = Path(out)
    parts = parts_dir(out)
    plan = parts / "plan.json"
    if out.exists():
        if not resume:
            raise GenerateError(f"{out} exists; pass --resume to finish an interrupted run, "
                                f"or remove it")
        with schema.open_pairs(out) as f:
            if f.attrs["config"] != config.to_json():
                differs = first_difference(json.loads(f.attrs["config"]), json.loads(config.to_json()))
                raise GenerateError(f"{out} was made with a different configuration ({differs})")
            stats = ShardStats(**json.loads(f.attrs["stats"]))
        shutil.rmtree(parts, ignore_errors=True)
        return stats
    if parts.exists():
        if not resume:
            raise GenerateError(f"{parts} holds an unfinished run; pass --resume to continue it, "
                                f"or remove it")
        if not plan.exists() or plan.read_text() != config.to_json():
            try:
                differs = first_difference(json.loads(plan.read_text()), json.loads(config.to_json()))
            except (OSError, ValueError):
                differs = "its plan.json cannot be read"
            raise GenerateError(f"{parts} was started with a different configuration ({differs}); "
                                f"rerun with the same arguments or remove it")
    with backend.connect() as run:
        if not parts.exists():
            parts.mkdir(parents=True)
            write_text(plan, config.to_json())
        # What a killed run left half-written (chid.files.atomic_path's temporaries): shards, the
        # plan, the merged file.
        for stale in [*parts.glob("*.tmp"), *out.parent.glob(glob.escape(out.name) + ".*.tmp")]:
            stale.unlink()
        file_catalogue(config)  # build mesh caches once, before the workers need them
        todo = [k for k in range(config.num_shards) if not shard_path(parts, k).exists()]
        stats = ShardStats()
        for k in set(range(config.num_shards)) - set(todo):
            stats.add(_shard_stats(shard_path(parts, k)))
        bar = tqdm(total=config.pairs, initial=stats.pairs, unit="pair", disable=not progress,
                   desc=f"chid {config.split}", smoothing=0.1)
        try:
            for s in run(config, parts, todo):
                stats.add(s)
                bar.update(s.pairs)
        finally:
            bar.close()
    merge_shards(config, parts, out, stats)
    shutil.rmtree(parts)
    return stats
