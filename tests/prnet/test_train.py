"""prnet.train: the data, the epoch, PreciseBN, resume and the cropped and dense variants."""
import csv
import dataclasses

import numpy as np
import pytest
import torch

from prnet.checkpoint import read_checkpoint
from prnet.config import TrainConfig
from prnet.data import augment, clearance_cap, scene_split
from prnet.model import PRNetConfig
from prnet.train import load_data, main, seed_everything

TINY = PRNetConfig(backbone="compact", input_size=96, head_channels=32, fc=(64, 32), dropout=0.1)
# Cosine decay lets BatchNorm's running statistics catch up with the last weights.
TOY_TRAINING = dict(model=TINY, epochs=10, batch_size=16, optimizer="adam", lr=3e-3,
                    weight_decay=1e-4, schedule="cosine", workers=0, val_fraction=0.25)


def _cfg(toy_file, out, **kw):
    return TrainConfig(**{"train": str(toy_file), "out": str(out), **TOY_TRAINING, **kw})


@pytest.mark.slow
def test_training_learns_a_separable_toy_set(toy_file, tmp_path):
    result = main(_cfg(toy_file, tmp_path / "run"), progress=False)
    rows = result["history"]
    assert rows[-1]["train_loss"] < 0.6 * rows[0]["train_loss"]
    assert result["best_val_acc"] >= 0.9
    run = tmp_path / "run"
    for name in ("best.pt", "last.pt", "metrics.csv", "curves.png", "config.json"):
        assert (run / name).exists(), name
    with open(run / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 10 and {"train_loss", "val_acc", "train_pairs_per_s", "data_wait_share"} <= set(table[0])
    assert read_checkpoint(run / "best.pt")["val_acc"] == result["best_val_acc"]


@pytest.mark.slow
def test_resume_continues_exactly(toy_file, tmp_path):
    kw = dict(schedule="constant")   # a cosine schedule's length depends on --epochs
    full = main(_cfg(toy_file, tmp_path / "full", epochs=3, **kw), progress=False)
    main(_cfg(toy_file, tmp_path / "cut", epochs=2, **kw), progress=False)
    resumed = main(_cfg(toy_file, tmp_path / "cut", epochs=3, **kw), resume=True, progress=False)
    assert [r["epoch"] for r in resumed["history"]] == [1, 2, 3]
    a = read_checkpoint(tmp_path / "full" / "last.pt")["model"]
    b = read_checkpoint(tmp_path / "cut" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["history"][-1]["val_loss"] == pytest.approx(full["history"][-1]["val_loss"])
    with pytest.raises(FileExistsError, match="--resume"):
        main(_cfg(toy_file, tmp_path / "cut", epochs=3, **kw), progress=False)
    with pytest.raises(ValueError, match=r"other settings \(lr: 0.003 \(started\) != 0.5 \(now\)\)"):
        main(_cfg(toy_file, tmp_path / "cut", epochs=4, lr=0.5, **kw), resume=True, progress=False)


def test_validation_split_is_by_scene(toy_file):
    import chid
    frame = chid.PushPairs(toy_file).frame
    train, val = scene_split(frame, 0.25, seed=0)
    assert len(train) + len(val) == len(frame) and len(val) > 0
    assert not set(frame["scene_id"].iloc[train]) & set(frame["scene_id"].iloc[val])


def test_reversed_negatives_double_the_training_set(toy_file, tmp_path):
    cfg = _cfg(toy_file, tmp_path, reverse_negatives=True)
    train, _, _ = load_data(cfg, seed_everything(0))
    plain, _, _ = load_data(_cfg(toy_file, tmp_path), seed_everything(0))
    assert len(train.dataset) == 2 * len(plain.dataset)
    ds = train.dataset
    b, a, y, rev, target = ds[len(ds) // 2]
    assert rev.item() and not ds[0][3].item() and target.numel() == 0
    positive = next(i for i in range(len(ds) // 2, len(ds)) if ds[i][2].item() == 1)
    b, a, y, rev, target = (t.unsqueeze(0) for t in ds[positive])
    b2, a2, y2, _ = augment(b, a, y, rev, target, flips=False, generator=torch.Generator())
    assert torch.equal(b2, a) and torch.equal(a2, b) and y2.item() == 0   # undoing a push


def test_flips_move_both_maps_together():
    before = torch.arange(2 * 16.0).view(2, 1, 4, 4)
    after = before + 100
    seen = set()
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        b, a, y, t = augment(before, after, torch.tensor([1, 0]), torch.tensor([False, False]),
                             before.expand(-1, 4, -1, -1) + 1000, True, g)
        assert torch.equal(a, b + 100) and y.tolist() == [1, 0]
        assert torch.equal(t, b.expand(-1, 4, -1, -1) + 1000)   # the dense target flips along
        for i in range(2):
            assert sorted(b[i].flatten().tolist()) == sorted(before[i].flatten().tolist())
            seen.add(tuple(b[i, 0, 0].tolist()))
    assert len(seen) == 8           # each pair's four flips occur


def test_in_memory_batches_match_the_file(toy_file, tmp_path):
    streamed, val_s, _ = load_data(_cfg(toy_file, tmp_path), seed_everything(0))
    cached, val_m, what = load_data(_cfg(toy_file, tmp_path, in_memory=True), seed_everything(0))
    assert "in memory" in what and len(cached) == len(streamed) and len(val_m) == len(val_s)
    for (b1, a1, y1, r1, _), (b2, a2, y2, r2, _) in zip(val_s, val_m):
        size = TINY.input_size
        ref = torch.nn.functional.interpolate(b1, size=(size, size), mode="area")
        assert b2.shape == ref.shape and torch.allclose(b2, ref, atol=1e-4)
        assert torch.equal(y1, y2) and not r2.any()
    labels = torch.cat([y for _, _, y, *_ in cached])
    assert len(labels) == len(cached) * cached.batch_size    # full batches, shuffled
    assert not torch.equal(labels, torch.cat([y for _, _, y, *_ in cached]))  # a new order per epoch


@pytest.mark.slow
def test_in_memory_training_learns_and_resumes_exactly(toy_file, tmp_path):
    kw = dict(schedule="constant", in_memory=True, reverse_negatives=True)
    full = main(_cfg(toy_file, tmp_path / "full", epochs=3, **kw), progress=False)
    main(_cfg(toy_file, tmp_path / "cut", epochs=2, **kw), progress=False)
    resumed = main(_cfg(toy_file, tmp_path / "cut", epochs=3, **kw), resume=True, progress=False)
    a = read_checkpoint(tmp_path / "full" / "last.pt")["model"]
    b = read_checkpoint(tmp_path / "cut" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["history"][-1]["val_loss"] == pytest.approx(full["history"][-1]["val_loss"])
    assert full["history"][-1]["train_loss"] < full["history"][0]["train_loss"]


def test_precise_batchnorm_re_estimates_the_statistics_of_the_current_weights():
    from prnet.model import PRNet, prepare
    from prnet.train import precise_batchnorm
    torch.manual_seed(0)
    model = PRNet(dataclasses.replace(TINY, fusion="early"))
    bn = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    bn.running_mean.fill_(100.0)             # stale statistics
    before, after = torch.rand(8, 1, 96, 96) * 0.1, torch.rand(8, 1, 96, 96) * 0.1
    batch = (before, after, torch.zeros(8, dtype=torch.int64), torch.zeros(8, dtype=torch.bool),
             torch.zeros(8, 0))
    precise_batchnorm(model, [batch] * 3, "cpu", batches=2, flips=False, generator=torch.Generator())
    x = torch.cat([prepare(before, TINY), prepare(after, TINY)], dim=1)
    expected = model.trunk_before[0](x).mean(dim=(0, 2, 3))
    torch.testing.assert_close(bn.running_mean, expected, rtol=1e-4, atol=1e-5)
    assert bn.momentum == 0.1 and bn.num_batches_tracked.item() == 2


@pytest.mark.slow
def test_dense_targets_are_the_pooled_clearance_maps_and_training_uses_them(toy_file, tmp_path):
    import chid
    from chid.separation import clearance_map
    model = dataclasses.replace(TINY, fusion="early", dense_head=True)
    cfg = _cfg(toy_file, tmp_path / "dense", model=model, dense_weight=10.0, epochs=3)
    for in_memory in (False, True):
        train, val, _ = load_data(dataclasses.replace(cfg, in_memory=in_memory), seed_everything(0))
        b, a, y, rev, target = next(iter(train))
        assert target.shape == (len(y), 4, 56, 56)
        assert next(iter(val))[4].numel() == 0           # validation needs no targets
    item = chid.PushPairs(toy_file, seg=True, clearance=True)[int(train.dataset.pairs.indices[0])]
    maps = np.concatenate([clearance_map(item[f"{w}_seg"].numpy(), item[f"{w}_clearance"].numpy(),
                                         clearance_cap(toy_file)) for w in ("before", "after")])
    expected = maps.reshape(4, 56, 4, 56, 4).mean(axis=(2, 4))
    np.testing.assert_allclose(train.dataset[0][4].numpy(), expected, atol=1e-6)
    result = main(cfg, progress=False)
    rows = result["history"]
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    with pytest.raises(ValueError, match="dense head"):
        _cfg(toy_file, tmp_path, dense_weight=1.0)


def test_threaded_batches_are_the_dataloader_batches_with_reversed_copies(color_toy_file):
    import chid
    from torch.utils.data import DataLoader

    from prnet.data import NO_TARGET, PairDataset, ThreadedBatches

    pairs = chid.PushPairs(color_toy_file, color=True)
    order = torch.randperm(2 * len(pairs), generator=torch.Generator().manual_seed(0)).tolist()
    threaded = ThreadedBatches(pairs, 32, 2, sampler=order, reverse_negatives=True, color=True)
    loader = DataLoader(PairDataset(pairs, reverse_negatives=True, color=True), batch_size=32,
                        sampler=order)
    assert len(threaded) == len(loader) == 12
    for mine, theirs in zip(threaded, loader):
        for a, b in zip(mine[:4], theirs[:4]):
            assert a.dtype == b.dtype and torch.equal(a, b)
        assert mine[0].shape == (32, 4, 224, 224) and mine[4] is NO_TARGET
    assert torch.cat([b[3] for b in threaded]).sum() == len(pairs)   # each reversed copy once
    sequential = ThreadedBatches(pairs, 50, 1, color=True)                  # in order
    assert torch.equal(torch.cat([b[2] for b in sequential]), pairs._labels)


def test_the_threaded_and_the_process_loader_serve_the_same_validation(toy_file, tmp_path):
    _, threads, _ = load_data(_cfg(toy_file, tmp_path), seed_everything(0))
    _, processes, _ = load_data(_cfg(toy_file, tmp_path, loader="processes"), seed_everything(0))
    assert type(threads).__name__ == "ThreadedBatches" and len(threads) == len(processes)
    for mine, theirs in zip(threads, processes):
        assert all(torch.equal(a, b) for a, b in zip(mine[:4], theirs[:4]))
    with pytest.raises(ValueError, match="--loader must be one of"):
        _cfg(toy_file, tmp_path, loader="fibers")


@pytest.mark.slow
def test_a_cropped_model_sees_the_same_windows_in_memory_streamed_and_as_a_reward(toy_file, tmp_path):
    from prnet.data import TARGET_POOL
    from prnet.model import area_resize, crop_windows, frame, object_windows
    from prnet.reward import PushReward
    from prnet.train import batch_loss, forward
    model = dataclasses.replace(TINY, fusion="early", dense_head=True, crop=128)
    cfg = _cfg(toy_file, tmp_path / "crop", model=model, dense_weight=10.0, epochs=2)
    _, val_s, _ = load_data(cfg, seed_everything(0))
    cached, val_m, _ = load_data(dataclasses.replace(cfg, in_memory=True), seed_everything(0))
    (b1, a1, *_), (b2, a2, *_) = next(iter(val_s)), next(iter(val_m))
    assert b1.shape[-1] == 224 and b2.shape[-1] == 96
    framed = frame(b1, a1, model)
    assert torch.allclose(b2, area_resize(framed[0], 96), atol=1e-4)
    assert torch.allclose(a2, area_resize(framed[1], 96), atol=1e-4)
    # the dense target is cut to the pair's window too, on whole target pixels
    before, after, _, _, target = cached.dataset[0]
    corners = object_windows(before[None], after[None], model)
    expected = crop_windows(target[None], corners // TARGET_POOL, 128 // TARGET_POOL)[0]
    assert cached.target.shape[1:] == (4, 32, 32) and expected.sum() == pytest.approx(target.sum().item())
    torch.testing.assert_close(cached.target[0].float(), expected, atol=1e-3, rtol=0)
    main(cfg, progress=False)                     # streamed: batch_loss cuts the targets alike
    net = PushReward(tmp_path / "crop" / "best.pt", device="cpu")
    assert net.model.config.crop == 128
    with torch.no_grad():
        p_train = torch.softmax(forward(net.model, b1, a1, "cpu"), 1)[:, 1].numpy()
        p_memory = torch.softmax(forward(net.model, b2, a2, "cpu"), 1)[:, 1].numpy()
    p_reward = net.probability(b1[:, 0].numpy(), a1[:, 0].numpy())
    np.testing.assert_allclose(p_reward, p_train, atol=1e-3)
    np.testing.assert_allclose(p_memory, p_train, atol=1e-3)
    # a streamed training batch (whole maps and targets) has the loss of its in-memory copy
    items = [cached.dataset[i] for i in range(4)]
    full = [torch.stack([it[k] for it in items]) for k in (0, 1, 4)]
    label = torch.tensor([int(it[2]) for it in items])
    idx = torch.arange(4)
    memory = (cached.before[idx].float(), cached.after[idx].float(), cached.target[idx].float())
    with torch.no_grad():
        losses = [batch_loss(net.model.eval(), b, a, label, t, "cpu", 10.0)[1].item()
                  for b, a, t in (full, memory)]
    assert losses[0] == pytest.approx(losses[1], rel=1e-3)


def _file_delta(path) -> np.ndarray:
    """S after - S before of every pair, read with h5py (float32, as stored)."""
    from chid.schema import open_pairs      # an h5py.File, with the maps' filter registered

    with open_pairs(path) as f:
        return f["separation/after"][...] - f["separation/before"][...]


@pytest.mark.parametrize("in_memory", [False, True])
def test_with_the_delta_head_the_batches_carry_the_files_ds(graded_toy_file, tmp_path, in_memory):
    from prnet.data import reverse_delta

    change = _file_delta(graded_toy_file)
    assert change.std() > 0.1
    head = dataclasses.replace(TINY, fusion="early", input_channels=1, delta_weight=1.0)
    cfg = _cfg(graded_toy_file, tmp_path, model=head, in_memory=in_memory,
               reverse_negatives=True)
    train, val, _ = load_data(cfg, seed_everything(0))
    rows = train.dataset.pairs.indices            # the training pairs' positions in the file
    n = len(rows)
    for i in (0, n - 1, n, 2 * n - 1):            # a pair and its time-reversed copy alike
        sample = train.dataset[i]
        assert len(sample) == 6 and sample[5].dtype == torch.float32
        assert sample[5].item() == change[rows[i % n]]
    batch = next(iter(train))
    assert len(batch) == 6 and batch[5].shape == (cfg.batch_size,)
    reversed_ = batch[3]
    assert reversed_.any() and not reversed_.all()
    assert torch.equal(reverse_delta(batch[5], reversed_)[reversed_], -batch[5][reversed_])
    val_rows = val.dataset.pairs.indices
    seen = torch.cat([b[5] for b in val]).numpy()              # in order
    np.testing.assert_array_equal(seen, change[val_rows])
    plain, _, _ = load_data(_cfg(graded_toy_file, tmp_path, in_memory=in_memory),
                            seed_everything(0))
    assert len(next(iter(plain))) == 5                          # without the head, as before


def test_a_training_step_with_delta_weight_trains_the_head_on_ds(graded_toy_file, one_thread):
    from prnet.model import PRNet
    from prnet.train import batch_loss, forward_heads

    torch.manual_seed(0)
    head = dataclasses.replace(TINY, fusion="early", input_channels=1, delta_weight=2.0,
                               dropout=0.0)
    train, _, _ = load_data(_cfg(graded_toy_file, "unused", model=head), seed_everything(0))
    before, after, label, _, _, delta = next(iter(train))
    model = PRNet(head).train()
    logits, loss = batch_loss(model, before, after, label, torch.zeros(0), "cpu", 0.0, delta)
    _, _, predicted = forward_heads(model, before, after, "cpu")
    ce = torch.nn.functional.cross_entropy(logits, label)
    mse = torch.nn.functional.mse_loss(predicted, delta)
    torch.testing.assert_close(loss, ce + 2.0 * mse)
    loss.backward()
    assert model.delta.weight.grad.abs().sum() > 0
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def ds_loss():
        with torch.no_grad():
            return torch.nn.functional.mse_loss(forward_heads(model, before, after, "cpu")[2],
                                                delta).item()

    first = ds_loss()
    for _ in range(30):
        opt.zero_grad()
        batch_loss(model, before, after, label, torch.zeros(0), "cpu", 0.0, delta)[1].backward()
        opt.step()
    assert ds_loss() < 0.3 * first
    # without dS targets the loss is the cross-entropy alone, as for a model without the head
    logits, plain = batch_loss(model, before, after, label, torch.zeros(0), "cpu")
    torch.testing.assert_close(plain, torch.nn.functional.cross_entropy(logits, label))


@pytest.mark.slow
def test_training_with_the_delta_head_reports_its_error_and_the_reward_gives_delta(
        graded_toy_file, tmp_path):
    from prnet.reward import PushReward

    head = dataclasses.replace(TINY, fusion="early", input_channels=1, delta_weight=1.0)
    cfg = _cfg(graded_toy_file, tmp_path / "run", model=head)
    result = main(cfg, progress=False)
    rows = result["history"]
    assert all(0 <= r["val_delta_mae"] < 1 for r in rows)
    # better than the best constant (the median), which a head that ignored the maps would be
    _, val, _ = load_data(cfg, seed_everything(0))
    change = _file_delta(graded_toy_file)[val.dataset.pairs.indices]
    constant = np.abs(change - np.median(change)).mean()
    assert rows[-1]["val_delta_mae"] < 0.75 * constant
    state = read_checkpoint(tmp_path / "run" / "best.pt")
    assert state["model_config"]["delta_weight"] == 1.0 and "delta.weight" in state["model"]
    reward = PushReward(tmp_path / "run" / "best.pt", "cpu")
    import chid
    pairs = chid.PushPairs(graded_toy_file)
    before = torch.stack([pairs[i]["before"] for i in range(8)])
    after = torch.stack([pairs[i]["after"] for i in range(8)])
    r = reward(before, after)
    assert r.delta.shape == (8,) and np.isfinite(r.delta).all()


def test_an_epoch_trains_the_time_reversed_copies_on_minus_ds(graded_toy_file, monkeypatch):
    import prnet.train as train
    from prnet.model import PRNet

    head = dataclasses.replace(TINY, fusion="early", input_channels=1, delta_weight=1.0)
    cfg = _cfg(graded_toy_file, "unused", model=head, reverse_negatives=True)
    loader, _, _ = load_data(cfg, seed_everything(0))
    batches = [next(iter(loader))]
    seen = []
    real = train.batch_loss

    def spy(model, before, after, label, target, device, dense_weight=0.0, delta=None):
        seen.append(delta)
        return real(model, before, after, label, target, device, dense_weight, delta)

    monkeypatch.setattr(train, "batch_loss", spy)
    model = PRNet(head)
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    train.train_one_epoch(model, batches, opt, sched, torch.amp.GradScaler("cpu", enabled=False),
                          torch.device("cpu"), 1, False, True, torch.Generator())
    stored, reversed_ = batches[0][5], batches[0][3]
    assert reversed_.any() and (stored[reversed_] != 0).all()
    assert torch.equal(seen[0], torch.where(reversed_, -stored, stored))
