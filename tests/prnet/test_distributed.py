"""prnet-train under torchrun: two gloo processes on the CPU against one process.

The comparison is exact in arithmetic only where nothing depends on how the global batch is cut:
the model uses GroupNorm (``norm="group"``) instead of BatchNorm, whose per-process statistics
would make two batches of 16 normalise differently from one batch of 32 (torch has no
SyncBatchNorm on CPUs); dropout is off and there are no flips, whose random draws are per
process; and every epoch is one step over all 32 training pairs, so the one process's shuffle
and the distributed sampler's feed the same pairs to each step. The processes' gradients are
then averages over 16 pairs each, which DDP averages into the one process's gradient over 32;
what remains is the order of floating-point sums. A BatchNorm model is run too: its processes
must end with identical weights and, after PreciseBN's reduction, identical statistics.
"""
import dataclasses
import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from prnet.checkpoint import read_checkpoint
from prnet.model import PRNet, PRNetConfig
from prnet.cli import train_main
from prnet.config import TrainConfig
from prnet.train import main

WORLD = 2
EXACT = PRNetConfig(backbone="compact", input_size=96, head_channels=32, fc=(64, 32), dropout=0.0,
                    norm="group")
BATCHNORM = dataclasses.replace(EXACT, norm="batch", dropout=0.1)
DELTA = dataclasses.replace(EXACT, delta_weight=1.0)     # the dS head: its loss through DDP too


def _config(toy_file, toy_test_file, out, **kw) -> TrainConfig:
    return TrainConfig(**{"train": str(toy_file), "val": str(toy_test_file), "out": str(out),
                          "model": EXACT, "max_pairs": 32, "batch_size": 32, "epochs": 3,
                          "optimizer": "sgd", "lr": 0.05, "momentum": 0.9, "flips": False,
                          "workers": 0, **kw})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _refuse(name):
    def call(*args, **kwargs):
        raise AssertionError(f"a process other than rank 0 called {name}")
    return call


def _process(rank: int, runs: list, ports: list[int], results: str) -> None:
    """One torchrun process: the environment torchrun sets, then ``main`` for every run."""
    torch.set_num_threads(1)
    import prnet.train as train

    if rank:   # only rank 0 writes
        for name in ("save_checkpoint", "write_json", "write_csv", "_plot_curves"):
            setattr(train, name, _refuse(name))
    os.environ.update(MASTER_ADDR="127.0.0.1", RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(WORLD))
    for k, ((cfg, resume), port) in enumerate(zip(runs, ports)):
        os.environ["MASTER_PORT"] = str(port)     # a fresh process group per run
        result = train.main(cfg, resume=resume, progress=False)
        torch.save({"model": result["model"].state_dict(), "history": result["history"]},
                   os.path.join(results, f"run{k}-rank{rank}.pt"))


def _assert_same(a: dict, b: dict, **tol) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if tol:
            torch.testing.assert_close(a[k], b[k], **tol, msg=lambda m: f"{k}: {m}")
        else:
            assert torch.equal(a[k], b[k]), k


@pytest.mark.slow
def test_two_gloo_processes_train_like_one_process_of_the_global_batch(
        toy_file, toy_test_file, tmp_path, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")   # gloo on the CPU even where there are GPUs
    def cfg(out, **kw):
        return _config(toy_file, toy_test_file, tmp_path / out, **kw)

    runs = [(cfg("stream", epochs=2), False),          # two epochs, then resumed to three
            (cfg("stream"), True),
            (cfg("memory", in_memory=True), False),
            (cfg("bn", model=BATCHNORM, in_memory=True, epochs=1, precise_bn_batches=1,
                 flips=True), False),
            (cfg("delta", model=DELTA, in_memory=True, epochs=2), False)]
    results = tmp_path / "results"
    results.mkdir()
    mp.spawn(_process, args=(runs, [_free_port() for _ in runs], str(results)), nprocs=WORLD)
    rank = [[torch.load(results / f"run{k}-rank{r}.pt") for r in range(WORLD)]
            for k in range(len(runs))]

    for k in range(len(runs)):                        # DDP keeps the processes identical
        _assert_same(rank[k][0]["model"], rank[k][1]["model"])
        assert rank[k][0]["history"] == rank[k][1]["history"]

    torch.manual_seed(0)
    start = PRNet(EXACT).state_dict()
    for k, kw in ((1, {}), (2, dict(in_memory=True)), (4, dict(model=DELTA, in_memory=True,
                                                                epochs=2))):
        one = main(cfg(f"one-{k}", **kw), progress=False)
        single = one["model"].state_dict()
        # it trained: 3 steps move the weights by 2.6e-3, 500 times the tolerance
        assert max((single[n] - start[n]).abs().max().item() for n in start) > 1e-3
        _assert_same(rank[k][0]["model"], single, rtol=1e-4, atol=5e-6)   # 3.5e-7 seen
        for mine, theirs in zip(rank[k][0]["history"], one["history"]):
            assert mine["train_loss"] == pytest.approx(theirs["train_loss"], rel=1e-5)
            assert mine["val_loss"] == pytest.approx(theirs["val_loss"], rel=1e-4)
            if "val_delta_mae" in theirs:
                assert mine["val_delta_mae"] == pytest.approx(theirs["val_delta_mae"], rel=1e-4)
    assert "delta.weight" in rank[4][0]["model"]

    assert [r["epoch"] for r in rank[1][0]["history"]] == [1, 2, 3]
    state = read_checkpoint(tmp_path / "stream" / "last.pt")
    assert state["world_size"] == WORLD and len(state["rng_ranks"]) == WORLD
    effective = json.loads((tmp_path / "stream" / "config.json").read_text())["effective"]
    assert effective == {"processes": 2, "backend": "gloo", "batch_per_process": 16,
                         "global_batch": 32, "lr": 0.05, "batchnorm": "none"}
    bn = json.loads((tmp_path / "bn" / "config.json").read_text())["effective"]
    assert bn["batchnorm"] == "per process"
    with pytest.raises(ValueError, match="trained by 2 process"):
        main(cfg("stream", epochs=4), resume=True, progress=False)


def test_a_global_batch_that_does_not_divide_over_the_processes_is_refused(
        toy_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "3")
    argv = ["--train", str(toy_file), "--out", str(tmp_path / "x"), "--quick"]
    for rank, lines in (("0", 1), ("2", 0)):          # rank 0 says it, once
        monkeypatch.setenv("RANK", rank)
        assert train_main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == lines and ("global batch" in err) == bool(lines)
    monkeypatch.setenv("RANK", "0")
    assert train_main([*argv, "--batch-size", "31"]) == 2 and "31" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
