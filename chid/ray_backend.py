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

A worker that dies (killed, out of memory, a lost node) makes Ray run the task again, up to
``max_retries`` times. A shard is written under its final name only once complete, and the merge
reads each shard index once, so a retried shard is never duplicated. An exception raised by the
shard itself is not retried: shards are pure functions of the config, so it would only repeat.

Ray is imported when a run connects, never when this module is imported: chid works without it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from chid import generate as gen
from chid.config import GenerateConfig
from chid.files import atomic_path

INSTALL = 'pip install -e ".[ray]"'
TRANSFERS = ("object-store", "shared-fs")


def import_ray():
    """The ``ray`` module, or a :class:`~chid.generate.GenerateError` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise gen.GenerateError(f"the Ray backend needs Ray, which is not installed; install it "
                                f"with {INSTALL}") from None
    return ray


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

def _reason(error: Exception) -> str:
    """One line for a failed task: the shard's own exception, or Ray's first line."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, Exception):
        return f"{type(cause).__name__}: {cause}"
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"


@dataclass(frozen=True)
class RayCluster:
    """Run the shards as Ray tasks, one CPU each.

    ``address``: as ``ray.init``'s: None connects to the cluster of ``RAY_ADDRESS`` or of a
    ``ray start`` on this machine, else starts a local one for the run; ``"auto"`` needs a
    running cluster; ``"HOST:PORT"`` is a head node's GCS address. A process that has called
    ``ray.init`` itself keeps its connection, and ``address`` is not used.
    """

    address: str | None = None
    transfer: str = "object-store"
    max_retries: int = 3          # reruns of a shard whose worker died (Ray's own retry)

    def __post_init__(self):
        if self.transfer not in TRANSFERS:
            raise ValueError(f"unknown transfer {self.transfer!r}; choose from {TRANSFERS}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be non-negative, got {self.max_retries}")

    @contextlib.contextmanager
    def connect(self) -> Iterator[Callable[..., Iterator[gen.ShardStats]]]:
        ray = import_ray()
        started = not ray.is_initialized()
        if started:
            try:
                # Workers' output stays in the session logs of their node: pybullet's banners
                # would otherwise interleave with the progress bar.
                ray.init(address=self.address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                where = f"at {self.address}" if self.address else "(none running, none started)"
                raise gen.GenerateError(f"cannot connect to a Ray cluster {where}: "
                                        f"{_reason(e)}") from None
        try:
            yield self.run
        finally:
            if started:
                ray.shutdown()

    def run(self, config: GenerateConfig, parts: Path, todo: list[int]) -> Iterator[gen.ShardStats]:
        ray = import_ray()
        options = dict(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)
        text = config.to_json()
        if self.transfer == "shared-fs":
            task = ray.remote(shard_into_folder).options(**options)
            pending = {task.remote(text, k, str(parts)): k for k in todo}
        else:
            task = ray.remote(shard_as_bytes).options(**options)
            pending = {task.remote(text, k): k for k in todo}
        try:
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                k = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as e:
                    raise gen.GenerateError(
                        f"shard {k} failed on the Ray cluster ({_reason(e)}); finished shards are "
                        f"kept, rerun with --resume") from None
                if self.transfer == "shared-fs":
                    stats = result
                else:
                    stats, data = result
                    with atomic_path(gen.shard_path(parts, k)) as tmp:
                        tmp.write_bytes(data)
                yield gen.ShardStats(**stats)
        finally:
            if ray.is_initialized():  # a failure or Ctrl-C: what is still queued is not wanted
                for ref in pending:
                    ray.cancel(ref, force=True)
