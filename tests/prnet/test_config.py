"""prnet.config: the paper's defaults, the presets, and the cpu preset as the configuration of the
shipped weights."""
import dataclasses

import pytest

from chid.config import from_dict
from prnet.checkpoint import read_checkpoint
from prnet.config import (PRESETS, EvalConfig, TrainConfig, differences, nearest_preset,
                          preset_config)
from prnet.model import PRNetConfig
from prnet.shipped import shipped_checkpoint

# The files of the shipped run, the only fields of its config that are its own; the chain of
# commands in its model card names them (tests/prnet/test_cli.py).
SHIPPED_RUN = dict(train="chid-train.h5", out="runs/cpu-deep")


def test_the_defaults_are_the_papers():
    d = TrainConfig(train="x", out="y")
    assert d.model == PRNetConfig() and d.model.fusion == "late" and d.model.crop == 0
    assert (d.epochs, d.batch_size, d.optimizer, d.lr, d.momentum, d.weight_decay, d.flips,
            d.schedule) == (60, 32, "sgd", 1e-4, 0.95, 2e-5, True, "constant")
    assert preset_config("paper", "x", "y") == d


def test_quick_configuration_deviates_only_where_it_says():
    cfg = preset_config("quick", "x", "y")
    assert cfg.model.backbone == "compact" and cfg.model.input_size == 128
    assert cfg.model.fusion == "early"
    assert PRESETS["cpu"]["model"] == cfg.model and PRESETS["cpu"]["epochs"] > cfg.epochs
    assert cfg.model.dense_head and cfg.dense_weight > 0 and cfg.model.input_channels == 1
    assert cfg.model.crop == 160 and PRNetConfig().crop == 0      # the paper sees the whole map
    assert cfg.model.compact_depth == 2 and PRNetConfig().compact_depth == 1
    # the two CPU presets differ in their length alone
    assert differences(cfg, preset_config("cpu", "x", "y")) == {"epochs": 7}


def test_the_cpu_preset_is_the_configuration_of_the_shipped_weights():
    state = read_checkpoint(shipped_checkpoint())
    saved = from_dict(TrainConfig, state["train_config"])
    preset = preset_config("cpu", **SHIPPED_RUN)
    # field by field (a model field by its PRNetConfig name), then as a whole
    assert differences(saved, preset) == {}
    for f in dataclasses.fields(TrainConfig):
        assert getattr(saved, f.name) == getattr(preset, f.name), f.name
    assert saved == preset and saved.epochs == 20
    assert from_dict(PRNetConfig, state["model_config"]) == preset.model
    # its seed and validation split are the defaults: only its files are its own
    assert (saved.seed, saved.val, saved.val_fraction) == (0, None, 0.1)
    assert nearest_preset(saved) == ("cpu", {})


def test_the_nearest_preset_and_the_fields_that_differ_from_it():
    # a tie goes to the first preset: cpu and quick differ in their epochs alone
    assert nearest_preset(preset_config("quick", "a.h5", "run", epochs=3)) == ("cpu", {"epochs": 3})
    assert nearest_preset(preset_config("quick", "a.h5", "run", lr=3e-3)) == ("quick", {"lr": 3e-3})
    assert nearest_preset(preset_config("quick", "a.h5", "run", epochs=20)) == ("cpu", {})
    cfg = preset_config("paper", "a.h5", "run", val="b.h5", lr=1e-3)   # files never count
    assert nearest_preset(cfg) == ("paper", {"lr": 1e-3})
    model = dataclasses.replace(PRESETS["cpu"]["model"], crop=0, color=True)
    assert nearest_preset(preset_config("cpu", "a", "b", model=model, seed=4)) == \
        ("cpu", {"crop": 0, "color": True, "seed": 4})
    # a model field is named alone, so the two configs must have no field name in common
    assert not ({f.name for f in dataclasses.fields(TrainConfig)}
                & {f.name for f in dataclasses.fields(PRNetConfig)})


def test_invalid_configs_are_refused():
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        preset_config("gpu", "a", "b")
    with pytest.raises(ValueError, match="dense head"):
        preset_config("paper", "a", "b", dense_weight=1.0)
    with pytest.raises(ValueError, match="val-fraction"):
        TrainConfig(train="a", out="b", val_fraction=1.0)
    TrainConfig(train="a", out="b", val="c", val_fraction=1.0)    # unused with a val file
    with pytest.raises(ValueError, match="batch size >= 1"):
        EvalConfig("a.pt", "b.h5", "out", batch_size=0)
