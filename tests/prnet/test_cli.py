"""prnet.cli: prnet-train, prnet-eval and prnet-export on tiny files and bad input, and the
command lines that a model card's chain rebuilds from a checkpoint's config."""
import dataclasses
import json

import pytest

from chid.config import GenerateConfig, LabelConfig, from_dict
from prnet.checkpoint import read_checkpoint, save_checkpoint
from prnet.cli import (config_from_args, eval_main, export_main, generate_argv, generate_command,
                       train_argv, train_main, train_parser)
from prnet.config import PRESETS, TrainConfig, preset_config
from prnet.model import PRNet, PRNetConfig
from prnet.shipped import shipped_checkpoint

TINY = PRNetConfig(backbone="compact", input_size=128, head_channels=32, fc=(64, 32))


@pytest.mark.slow
def test_train_smoke_and_errors(toy_file, tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["--train", str(toy_file), "--out", str(out), "--quick", "--epochs", "1", "--workers",
            "0", "--quiet"]
    assert train_main(argv) == 0, capsys.readouterr().err
    assert (out / "best.pt").exists()
    saved = json.loads((out / "config.json").read_text())
    assert saved["command"] == "prnet-train " + " ".join(argv)
    assert saved["config"]["epochs"] == 1 and saved["config"]["model"]["backbone"] == "compact"
    capsys.readouterr()
    assert train_main(["--train", str(tmp_path / "no.h5"), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "no such file" in err
    assert not (tmp_path / "x").exists()
    # an option value that makes no sense is a usage error (2), like a bad flag
    assert train_main(["--train", str(toy_file), "--out", str(tmp_path / "y"),
                       "--val-fraction", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prnet-train: error: ") and "val-fraction" in err
    assert not (tmp_path / "y").exists()
    assert train_main(argv) == 1 and "--resume" in capsys.readouterr().err   # a run is there already
    assert train_main(["--train", str(toy_file), "--out", str(tmp_path / "z"),
                       "--delta-weight", "-1"]) == 2
    err = capsys.readouterr().err
    assert "delta_weight must be at least 0" in err and err.count("\n") == 1
    assert not (tmp_path / "z").exists()


def _parsed(argv: list[str]) -> TrainConfig:
    return config_from_args(train_parser().parse_args(argv))


def test_the_options_rebuilt_from_a_config_give_it_back(capsys):
    cpu = PRESETS["cpu"]["model"]
    cases = {
        "paper": (preset_config("paper", "t.h5", "run"), ["--train", "t.h5", "--out", "run"]),
        "cpu": (preset_config("cpu", "t.h5", "run"),
                ["--train", "t.h5", "--out", "run", "--preset", "cpu"]),
        "tiny": (preset_config("cpu", "t.h5", "run", epochs=1, batch_size=8, workers=0,
                               in_memory=False),
                 ["--train", "t.h5", "--out", "run", "--preset", "cpu", "--epochs", "1",
                  "--batch-size", "8", "--workers", "0", "--no-in-memory"]),
        "many": (preset_config("quick", "t.h5", "run", val="v.h5", lr=3e-4, flips=False,
                               reverse_negatives=True, seed=5,
                               model=dataclasses.replace(cpu, color=True, crop=0)),
                 ["--train", "t.h5", "--val", "v.h5", "--out", "run", "--preset", "quick",
                  "--color", "--crop", "0", "--lr", "0.0003", "--no-flips",
                  "--reverse-negatives", "--seed", "5"]),
    }
    cases["delta"] = (preset_config("cpu", "t.h5", "run",
                                    model=dataclasses.replace(cpu, delta_weight=0.5)),
                      ["--train", "t.h5", "--out", "run", "--preset", "cpu", "--delta-weight",
                       "0.5"])
    for name, (cfg, argv) in cases.items():
        assert train_argv(cfg) == argv, name
        assert _parsed(argv) == cfg, name
    # fields that prnet-train has no option for: no command line, and nothing printed
    for cfg in (preset_config("cpu", "t.h5", "run", dense_weight=5.0),
                preset_config("paper", "t.h5", "run", model=dataclasses.replace(TINY, fc=(8, 4)))):
        assert train_argv(cfg) is None
    assert capsys.readouterr() == ("", "")


def test_the_shipped_runs_training_step_is_the_cpu_preset_alone():
    cfg = from_dict(TrainConfig, read_checkpoint(shipped_checkpoint())["train_config"])
    argv = ["--train", "chid-train.h5", "--out", "runs/cpu-deep", "--preset", "cpu"]
    assert train_argv(cfg) == argv and _parsed(argv) == cfg


def test_chid_generate_options_from_a_files_config(small_config, small_file, tmp_path):
    assert generate_argv(GenerateConfig.for_split("test")) == ["--split", "test"]
    assert generate_argv(small_config) == ["--split", "train", "--pairs", "24", "--seed", "3",
                                           "--shard-size", "8"]
    other = GenerateConfig.for_split("test", objects=(2, 4), difficulty="easy")
    assert generate_argv(other) == ["--split", "test", "--difficulty", "easy", "--objects", "2", "4"]
    margin = dataclasses.replace(small_config, label=LabelConfig(margin=0.05))
    assert generate_argv(margin) is None                       # chid-generate has no such option
    assert generate_command(str(small_file), "test") == (
        f"chid-generate --split train --pairs 24 --seed 3 --shard-size 8 --out {small_file}")
    missing = str(tmp_path / "chid-test.h5")
    assert generate_command(missing, "test") == (
        f"chid-generate --split test --out {missing}   # {missing} was not there to read: the "
        f"defaults of its split")


def test_eval_errors(tmp_path, toy_test_file, capsys):
    argv = ["--data", str(toy_test_file), "--out", str(tmp_path / "o")]
    assert eval_main(["--checkpoint", str(tmp_path / "x.pt"), *argv]) == 1
    err = capsys.readouterr().err
    assert "no such checkpoint" in err and err.count("\n") == 1
    assert eval_main(["--checkpoint", str(tmp_path / "x.pt"), *argv, "--batch-size", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prnet-eval: error: ") and "batch size" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_export_refuses_bad_files_in_one_line(tmp_path, capsys):
    save_checkpoint(tmp_path / "best.pt", PRNet(TINY))
    (tmp_path / "bad.json").write_text("{not json")
    out = tmp_path / "out.pt"
    for argv in (["--checkpoint", str(tmp_path / "best.pt"), "--metrics", str(tmp_path / "no.json")],
                 ["--checkpoint", str(tmp_path / "best.pt"), "--metrics", str(tmp_path / "bad.json")],
                 ["--checkpoint", str(tmp_path / "none.pt"), "--metrics", str(tmp_path / "bad.json")]):
        assert export_main([*argv, "--out", str(out)]) == 1
        err = capsys.readouterr().err
        assert err.startswith("prnet-export: error:") and err.count("\n") == 1
        assert not out.exists()
    (tmp_path / "metrics.json").write_text("{}")
    ok = ["--checkpoint", str(tmp_path / "best.pt"), "--metrics", str(tmp_path / "metrics.json")]
    assert export_main([*ok, "--out", str(tmp_path / "none" / "out.pt")]) == 1
    assert "the folder of --out" in capsys.readouterr().err
    assert export_main([*ok, "--out", str(out), "--card", str(tmp_path / "none" / "c.md")]) == 1
    assert "the folder of --card" in capsys.readouterr().err and not out.exists()
    assert export_main([*ok, "--out", str(tmp_path)]) == 1
    assert "is a directory" in capsys.readouterr().err
    assert export_main([*ok, "--out", str(out), "--ceiling", str(tmp_path / "c.json")]) == 2
    assert capsys.readouterr().err == ("prnet-export: error: --ceiling goes into the model card: "
                                       "give --card too\n") and not out.exists()
