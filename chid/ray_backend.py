"""Generating CHID on a Ray cluster: each shard a Ray task, merged here as the local pool's shards.

:class:`RayCluster` is a backend of :func:`chid.generate.generate`. Each shard of the plan is one
Ray task that calls :func:`chid.generate.run_shard` with a PyBullet world of its own; the driver
gathers the shard files into ``FILE.parts/`` and merges them exactly as for the local pool, so
the file is byte-identical to the local backend's (``tests/chid/test_ray.py``).

How a shard file reaches ``FILE.parts/`` (``transfer``):

- ``object-store`` (default, works on any cluster): the task writes its shard into a scratch
  folder of its node's temporary directory, and its bytes travel back through Ray's object
  store; the driver writes them under the final name atomically. A shard is about 12 KB per
  pair on the default config, so a shard of 100 pairs is a 1.2 MB object; the store must hold
  the shards finished but not yet fetched, at most one per CPU of the cluster.
- ``shared-fs``: every node sees ``FILE.parts/`` at the same path (NFS, a cluster file system)
  and the task writes its shard there directly; nothing large crosses the object store.

Connecting and Ray's retries are :class:`chid.ray_tasks.RayTasks`'s, shared with policy-eval. A
worker that dies (killed, out of memory, a lost node) makes Ray run the task again, up to
``max_retries`` times. A shard is written under its final name only once complete, and the merge
reads each shard index once, so a retried shard is never duplicated. An exception raised by the
shard itself is not retried: shards are pure functions of the config, so it would only repeat.

Ray is imported when a run connects, never when this module is imported: chid works without it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from chid import generate as gen
from chid.config import GenerateConfig
from chid.files import atomic_path
from chid.ray_tasks import ClusterError, RayTasks, TaskFailed

TRANSFERS = ("object-store", "shared-fs")


# --- the tasks (run on the cluster's workers) -------------------------------------------------

def shard_into_folder(config_json: str, index: int, parts: str) -> dict:
    """Ray task for ``shared-fs``: shard ``index`` written straight into ``parts``. Its counts."""
    if not (Path(parts) / "plan.json").is_file():
        raise gen.GenerateError(f"{parts} is not visible on node {socket.gethostname()}; put --out "
                                f"on storage that every node mounts at the same path, or use "
                                f"--ray-transfer object-store")
    config = GenerateConfig.from_json(config_json)
    return dataclasses.asdict(gen.run_shard(config, index, parts))


def shard_as_bytes(config_json: str, index: int) -> tuple[dict, bytes]:
    """Ray task for ``object-store``: shard ``index`` made in a scratch folder of this node.
    Its counts and the bytes of its file."""
    config = GenerateConfig.from_json(config_json)
    with tempfile.TemporaryDirectory(prefix=f"chid-shard-{index:05d}-") as scratch:
        stats = gen.run_shard(config, index, scratch)
        data = gen.shard_path(scratch, index).read_bytes()
    return dataclasses.asdict(stats), data


# --- the driver ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class RayCluster:
    """Run the shards as Ray tasks, one CPU each.

    ``address``: the cluster, as :class:`chid.ray_tasks.RayTasks`'s (None: ``RAY_ADDRESS``, else
    a ``ray start`` on this machine, else a new local one; ``"auto"``; ``"HOST:PORT"``).
    """

    address: str | None = None
    transfer: str = "object-store"
    max_retries: int = 3          # reruns of a shard whose worker died (Ray's own retry)

    def __post_init__(self):
        if self.transfer not in TRANSFERS:
            raise ValueError(f"unknown transfer {self.transfer!r}; choose from {TRANSFERS}")
        RayTasks(self.address, self.max_retries)  # checks max_retries

    @contextlib.contextmanager
    def connect(self) -> Iterator[Callable[..., Iterator[gen.ShardStats]]]:
        with contextlib.ExitStack() as stack:
            try:
                tasks = stack.enter_context(RayTasks(self.address, self.max_retries).connect())
            except ClusterError as e:
                raise gen.GenerateError(str(e)) from None
            yield functools.partial(self.run, tasks)

    def run(self, tasks: RayTasks, config: GenerateConfig, parts: Path, todo: list[int]
            ) -> Iterator[gen.ShardStats]:
        text = config.to_json()
        if self.transfer == "shared-fs":
            finished = tasks.run(shard_into_folder, {k: (text, k, str(parts)) for k in todo})
        else:
            finished = tasks.run(shard_as_bytes, {k: (text, k) for k in todo})
        try:
            for k, result in finished:
                if self.transfer == "shared-fs":
                    stats = result
                else:
                    stats, data = result
                    with atomic_path(gen.shard_path(parts, k)) as tmp:
                        tmp.write_bytes(data)
                yield gen.ShardStats(**stats)
        except TaskFailed as e:
            raise gen.GenerateError(f"shard {e.key} failed on the Ray cluster ({e.reason}); "
                                    f"finished shards are kept, rerun with --resume") from None
        finally:
            finished.close()  # cancels the queued shards where this generator is closed early
