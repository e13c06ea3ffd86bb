"""prnet-train's processes under torchrun: where a process stands, the process group, and the
few collective steps the trainer takes.

``torchrun --nproc_per_node N --no-python prnet-train ...`` starts N processes, one per GPU
(NCCL) or CPU process (gloo), and describes the job in the environment (WORLD_SIZE, RANK,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT). :func:`processes_from_env` reads it and
:func:`process_group` joins the group it describes. Without torchrun, or with one process,
every function here is the single process's no-op, so the trainer has one code path.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class Processes:
    """Where this process stands in a torchrun job; the defaults are a single process."""
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    backend: str | None = None          # "nccl" on GPUs, "gloo" on CPUs; None: no process group

    @property
    def main(self) -> bool:
        """Rank 0: the process that evaluates and writes."""
        return self.rank == 0


SINGLE = Processes()


def processes_from_env() -> Processes:
    """The job torchrun describes in WORLD_SIZE, RANK and LOCAL_RANK (an initialised process
    group wins); one process without them. A job of one process is a single process."""
    if initialised():
        return Processes(dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)),
                         dist.get_world_size(), dist.get_backend())
    world = int(os.environ.get("WORLD_SIZE", 1))
    if world < 2:
        return SINGLE
    return Processes(int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", 0)), world,
                     "nccl" if torch.cuda.is_available() else "gloo")


def initialised() -> bool:
    """Whether this process is in a process group."""
    return dist.is_available() and dist.is_initialized()


def per_process_batch(cfg, procs: Processes) -> int:
    """The batch of one process: the global ``cfg.batch_size`` (a
    :class:`prnet.config.TrainConfig`) over the processes."""
    if cfg.batch_size % procs.world_size:
        raise ValueError(f"--batch-size {cfg.batch_size} is the global batch and must divide "
                         f"evenly over the {procs.world_size} processes")
    return cfg.batch_size // procs.world_size


@contextlib.contextmanager
def process_group(procs: Processes):
    """Join the process group that ``procs`` describes for the ``with`` block, and leave it
    after: NCCL with each process on the GPU of its local rank, or gloo; the address comes
    from the environment (env://). Nothing for a single process or a group joined already."""
    owns_group = procs.world_size > 1 and not dist.is_initialized()
    if owns_group:
        if procs.backend == "nccl":
            torch.cuda.set_device(procs.local_rank)
        dist.init_process_group(procs.backend)    # env://: MASTER_ADDR, MASTER_PORT, RANK, ...
    try:
        yield
    finally:
        if owns_group:
            dist.destroy_process_group()


class TrainForward(nn.Module):
    """PR-Net's training forward, logits or, with ``heads``, (logits, dense maps or None, dS or
    None) (:meth:`prnet.model.PRNet.forward_heads`), as one module's forward: DDP reduces the
    gradients of what runs through the forward of the module it wraps, and ``forward_heads`` is
    not ``PRNet.forward``."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, before, after, heads: bool = False):
        return self.model.forward_heads(before, after) if heads else self.model(before, after)


def wrap(model, procs: Processes, device: torch.device, sync_batchnorm: bool):
    """(the model, the module that training calls, whether its BatchNorm is synchronised): in a
    distributed run the model (with SyncBatchNorm on GPUs when ``sync_batchnorm``) inside
    DistributedDataParallel, which starts every process from rank 0's weights and buffers; the
    model itself, twice, in a single one."""
    if procs.world_size < 2:
        return model, model, False
    sync_bn = sync_batchnorm and device.type == "cuda"
    if sync_bn:
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    net = DistributedDataParallel(TrainForward(model),
                                  device_ids=[device.index] if device.type == "cuda" else None)
    return model, net, sync_bn


def unwrap(model):
    """The PRNet inside a DDP-wrapped :class:`TrainForward` (or the PRNet itself)."""
    return model.module.model if isinstance(model, DistributedDataParallel) else model


def is_wrapped(model) -> bool:
    return isinstance(model, DistributedDataParallel)


def barrier(procs: Processes) -> None:
    """Wait for every process of a distributed run (no-op in a single one)."""
    if procs.world_size > 1:
        dist.barrier()


def all_sum(values: list[float], device) -> list[float]:
    """``values`` summed over the processes of a distributed run (unchanged in a single one)."""
    if not initialised():
        return values
    t = torch.tensor(values, dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return t.tolist()


def average_batchnorm(norms: list[nn.Module]) -> None:
    """Average the running statistics of ``norms`` over the processes of a distributed run: the
    means and second moments (variance + mean^2), so that every process ends with the
    statistics of all their batches together (of equal sizes). No-op in a single one."""
    if not (initialised() and dist.get_world_size() > 1):
        return
    world = dist.get_world_size()
    for m in norms:
        moments = torch.stack([m.running_mean, m.running_var + m.running_mean ** 2])
        dist.all_reduce(moments)
        mean, square = moments / world
        m.running_mean.copy_(mean)
        m.running_var.copy_(square - mean ** 2)


def gather(procs: Processes, value) -> list | None:
    """Every process's ``value``, in rank order, on every process; None in a single one."""
    if procs.world_size < 2:
        return None
    values = [None] * procs.world_size
    dist.all_gather_object(values, value)
    return values


def from_main(procs: Processes, values: list) -> list:
    """Rank 0's ``values`` (a list of picklable objects) on every process."""
    if procs.world_size < 2:
        return values
    shared = list(values)
    dist.broadcast_object_list(shared, src=0)
    return shared
