"""Pure functions as Ray tasks: the connection to a cluster and Ray's retries, in one place.

Two commands use it: ``chid-generate --backend ray`` runs shards (:mod:`chid.ray_backend`) and
``policy-eval --backend ray`` runs episodes (:mod:`policy.evaluation.runner`). Both units of work are pure
functions of their arguments, so a task that runs twice gives the same result, and the caller
keeps one result per key however often a task ran.

A worker that dies (killed, out of memory, a lost node) makes Ray run its task again, up to
``max_retries`` times. An exception raised by the function itself is not retried: a pure function
would only raise it again. Either way the first failure stops the run (:class:`TaskFailed`) and
cancels the tasks still queued.

Ray is imported when a run connects, never when this module is imported: chid works without it.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Iterator, Mapping

INSTALL = 'pip install -e ".[ray]"'


class ClusterError(RuntimeError):
    """Ray is not installed, the cluster cannot be reached, or a task failed; one line."""


class TaskFailed(ClusterError):
    """The task of ``key`` failed: ``reason`` in one line, and ``cause``, the function's own
    exception, or None where Ray gave up on it (its worker died more than ``max_retries``
    times, its node was lost)."""

    def __init__(self, key: Hashable, reason: str, cause: BaseException | None):
        super().__init__(f"task {key!r} failed on the Ray cluster ({reason})")
        self.key, self.reason, self.cause = key, reason, cause


def import_ray():
    """The ``ray`` module, or a :class:`ClusterError` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ClusterError(f"the Ray backend needs Ray, which is not installed; install it "
                           f"with {INSTALL}") from None
    return ray


def _reason(error: Exception) -> str:
    """One line for a failed task: the function's own exception, or Ray's first line."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, Exception):
        return f"{type(cause).__name__}: {cause}"
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"


@dataclass(frozen=True)
class RayTasks:
    """Functions run as Ray tasks of one CPU each.

    ``address``: as ``ray.init``'s: None connects to the cluster of ``RAY_ADDRESS`` or of a
    ``ray start`` on this machine, else starts a local one for the run; ``"auto"`` needs a
    running cluster; ``"HOST:PORT"`` is a head node's GCS address. A process that has called
    ``ray.init`` itself keeps its connection, and ``address`` is not used.
    """

    address: str | None = None
    max_retries: int = 3          # reruns of a task whose worker died (Ray's own retry)

    def __post_init__(self):
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be non-negative, got {self.max_retries}")

    @contextlib.contextmanager
    def connect(self) -> Iterator["RayTasks"]:
        """Connected for the ``with`` block (disconnected after, if this call connected)."""
        ray = import_ray()
        started = not ray.is_initialized()
        if started:
            try:
                # Workers' output stays in the session logs of their node: pybullet's banners
                # would otherwise interleave with the progress bar.
                ray.init(address=self.address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                where = f"at {self.address}" if self.address else "(none running, none started)"
                raise ClusterError(f"cannot connect to a Ray cluster {where}: "
                                   f"{_reason(e)}") from None
        try:
            yield self
        finally:
            if started:
                ray.shutdown()

    def run(self, fn: Callable, calls: Mapping[Hashable, tuple]) -> Iterator[tuple[Hashable, Any]]:
        """``fn(*args)`` for each ``key: args`` of ``calls``, each a task; ``(key, result)`` in
        the order the tasks finish. Inside :meth:`connect`. ``fn`` must be importable on the
        workers (a module-level function), and its arguments and result picklable."""
        ray = import_ray()
        task = ray.remote(fn).options(num_cpus=1, max_retries=self.max_retries,
                                      retry_exceptions=False)
        pending = {task.remote(*args): key for key, args in calls.items()}
        try:
            while pending:
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                key = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as e:
                    cause = e.cause if isinstance(e, ray.exceptions.RayTaskError) else None
                    raise TaskFailed(key, _reason(e), cause) from None
                yield key, result
        finally:
            if ray.is_initialized():  # a failure or Ctrl-C: what is still queued is not wanted
                for ref in pending:
                    ray.cancel(ref, force=True)
