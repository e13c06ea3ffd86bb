"""Command-line tools of the prnet package (``[project.scripts]`` entry points): prnet-train
(:func:`train_main`), prnet-eval (:func:`eval_main`) and prnet-export (:func:`export_main`).

Each parses and checks its options, calls one function of the library (:func:`prnet.train.main`,
:func:`prnet.evaluate.run`, :func:`prnet.shipped.export`) and prints. Exit statuses follow
chid.cli: 2 for option values that make no sense, 1 for files or a run that cannot be read,
written or continued, 130 when interrupted; every error is one line, a full disk's naming the
file (:func:`chid.files.os_error_line`). prnet-train and prnet-eval hold the lock of their
``--out`` (:func:`chid.files.run_lock`: ``OUT.lock`` beside it) while they write it, so that a
second writer of the same folder is refused.

The model cards that prnet-eval and prnet-export write open with the chain of commands that
makes their model (:func:`chain`): prnet-train's step is rebuilt from the checkpoint's config
as a preset and the options that differ from it (:func:`train_argv`), and each step reads
what the one before it wrote.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import shlex
import sys
import tempfile
from pathlib import Path

from chid.cli import (FAILURE, INTERRUPTED, USAGE_ERROR, OneLineParser, check_out, fail,
                      stopped_keeping, usage_error)
from chid.config import GenerateConfig, field_default, from_dict
from prnet.backbones import BACKBONES
from prnet.config import (LOADERS, OPTIMIZERS, PRESETS, SCHEDULES, EvalConfig, TrainConfig,
                          nearest_preset)
from prnet.model import PRNetConfig


def _command(prog: str, argv) -> str:
    """The command line as typed: ``prog`` and its arguments."""
    return shlex.join([prog, *(sys.argv[1:] if argv is None else argv)])


def _error_line(e: OSError) -> str:
    """An OSError in one line: :func:`chid.files.os_error_line` for a failed system call (a full
    disk: "cannot write FILE: no space left on device"), the message of one raised with a
    message alone (a run folder that is not empty)."""
    from chid.files import os_error_line

    return os_error_line(e) if e.errno is not None else str(e)


@contextlib.contextmanager
def _writing(out: Path, prog: str, main: bool = True):
    """Hold the lock of the folder ``out`` (:func:`chid.files.run_lock`), made with its parents
    first (as runs/ in a new checkout). In a torchrun job only rank 0 (``main``) writes, and so
    only it locks."""
    from chid.files import run_lock

    if not main:
        yield
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    with run_lock(out, prog):
        yield


# prnet-train

def _preset_help(text: str, name: str) -> str:
    """``text`` and the default of an option that the presets may set, from TrainConfig (or
    PRNetConfig for model fields) and :data:`PRESETS`: the paper's value, then each preset's."""
    model = name in {f.name for f in dataclasses.fields(PRNetConfig)}

    def value(preset: dict):
        if model:
            return getattr(preset.get("model", field_default(TrainConfig, "model")), name)
        return preset.get(name, field_default(TrainConfig, name))

    paper, others = value(PRESETS["paper"]), {}
    for k, v in PRESETS.items():
        if value(v) != paper:
            others.setdefault(value(v), []).append(k)
    return f"{text} (default {paper}" + "".join(
        f"; --preset {'/'.join(ks)}: {v}" for v, ks in others.items()) + ")"


def train_parser() -> argparse.ArgumentParser:
    """prnet-train's options; those the presets set default to None (the preset's value), the
    rest to TrainConfig's."""
    def default(name):
        return field_default(TrainConfig, name)

    p = OneLineParser(prog="prnet-train", description="Train PR-Net on CHID push pairs.")
    p.add_argument("--train", required=True, help="CHID training file")
    p.add_argument("--val", default=default("val"),
                   help="CHID validation file (default: cut from --train)")
    p.add_argument("--val-fraction", type=float, default=default("val_fraction"),
                   help="share of training scenes held out when there is no --val "
                        "(default %(default)s)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--backbone", choices=sorted(BACKBONES), default=None,
                   help=_preset_help("trunk", "backbone"))
    p.add_argument("--shared-trunk", action="store_true", help="one trunk for before and after")
    p.add_argument("--color", action=argparse.BooleanOptionalAction, default=None,
                   help=_preset_help("also the color-state-maps (compact trunk only)", "color"))
    p.add_argument("--input-size", type=int, default=None,
                   help=_preset_help("network input side", "input_size"))
    p.add_argument("--crop", type=int, default=None,
                   help=_preset_help("side in map pixels of the window around the objects that "
                                     "each pair is cut to before the resize, 0 = the whole map",
                                     "crop"))
    p.add_argument("--compact-depth", type=int, default=None,
                   help=_preset_help("convolutions per stage of the compact trunk",
                                     "compact_depth"))
    p.add_argument("--delta-weight", type=float, default=None, metavar="W",
                   help=_preset_help("weight of the dS head's loss (mean squared error of its "
                                     "predicted S after - S before) beside the cross-entropy; "
                                     "above 0 the model has the head, 0 = none",
                                     "delta_weight"))
    p.add_argument("--epochs", type=int, default=None, help=_preset_help("epochs", "epochs"))
    p.add_argument("--batch-size", type=int, default=None,
                   help=_preset_help("pairs per step", "batch_size"))
    p.add_argument("--optimizer", choices=OPTIMIZERS, default=None,
                   help=_preset_help("sgd, or adam (AdamW)", "optimizer"))
    p.add_argument("--lr", type=float, default=None, help=_preset_help("learning rate", "lr"))
    p.add_argument("--momentum", type=float, default=None,
                   help=_preset_help("SGD momentum", "momentum"))
    p.add_argument("--weight-decay", type=float, default=None,
                   help=_preset_help("weight decay", "weight_decay"))
    p.add_argument("--schedule", choices=SCHEDULES, default=None,
                   help=_preset_help("learning rate schedule", "schedule"))
    p.add_argument("--no-flips", action="store_true", help="no random horizontal/vertical flips")
    p.add_argument("--reverse-negatives", action="store_true",
                   help="add time-reversed pairs (after, before) labelled 0")
    p.add_argument("--pretrained", default=default("pretrained"),
                   help="PATH of a torchvision state dict, or 'imagenet' (needs the internet)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="paper (default: VGG-16, the paper's training), cpu (the configuration "
                        "of the shipped weights) or quick; explicit options override it")
    p.add_argument("--quick", action="store_true", help="same as --preset quick")
    p.add_argument("--max-pairs", type=int, default=default("max_pairs"),
                   help="use only the first N pairs")
    p.add_argument("--workers", type=int, default=default("workers"),
                   help="data loading threads or processes (--loader; default %(default)s)")
    p.add_argument("--loader", choices=LOADERS, default=default("loader"),
                   help="when streaming: reader threads of this process (default) or "
                        "DataLoader worker processes")
    p.add_argument("--in-memory", action=argparse.BooleanOptionalAction, default=None,
                   help=_preset_help("decode all depth pairs into memory once at the input size",
                                     "in_memory"))
    p.add_argument("--read-block", type=int, default=default("read_block"),
                   help="when streaming, shuffle blocks of this many consecutive pairs and read "
                        "each with one call (default %(default)s: single pairs)")
    p.add_argument("--sync-batchnorm", action=argparse.BooleanOptionalAction,
                   default=default("sync_batchnorm"),
                   help="under torchrun on GPUs, BatchNorm over the global batch (default "
                        "%(default)s; CPU processes always normalise their own part)")
    p.add_argument("--seed", type=int, default=default("seed"), help="default %(default)s")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def config_from_args(args) -> TrainConfig:
    """The TrainConfig of parsed prnet-train options: the preset's fields, under the options
    given."""
    base = dict(PRESETS["quick" if args.quick else args.preset])
    model = base.pop("model", PRNetConfig())
    model_over = {k: v for k, v in (("backbone", args.backbone), ("input_size", args.input_size),
                                    ("color", args.color), ("crop", args.crop),
                                    ("compact_depth", args.compact_depth),
                                    ("delta_weight", args.delta_weight)) if v is not None}
    if args.shared_trunk:
        model_over["shared_trunk"] = True
    model = dataclasses.replace(model, **model_over)
    over = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size),
                              ("optimizer", args.optimizer), ("lr", args.lr),
                              ("momentum", args.momentum), ("weight_decay", args.weight_decay),
                              ("schedule", args.schedule), ("in_memory", args.in_memory))
            if v is not None}
    return TrainConfig(train=args.train, val=args.val, val_fraction=args.val_fraction, out=args.out,
                       model=model, flips=not args.no_flips, reverse_negatives=args.reverse_negatives,
                       pretrained=args.pretrained, max_pairs=args.max_pairs, seed=args.seed,
                       workers=args.workers, read_block=args.read_block, loader=args.loader,
                       sync_batchnorm=args.sync_batchnorm, **{**base, **over})


def train_argv(cfg: TrainConfig) -> list[str] | None:
    """prnet-train's options that give ``cfg``: its files, the nearest preset
    (:func:`prnet.config.nearest_preset`) and an option per field that differs from it; None
    when no options give it (a field that prnet-train has no option for). Checked by parsing
    them back."""
    name, differences = nearest_preset(cfg)
    argv = ["--train", cfg.train, *(["--val", cfg.val] if cfg.val else []), "--out", cfg.out]
    if name != "paper":
        argv += ["--preset", name]
    for field, value in differences.items():
        flag = "--" + field.replace("_", "-")
        if isinstance(value, bool):     # --in-memory / --no-in-memory, --no-flips, ...
            argv.append(flag if value else "--no-" + flag[2:])
        elif value is not None:
            argv += [flag, str(value)]
        else:
            return None
    try:
        with contextlib.redirect_stderr(io.StringIO()):     # an option it has not: no message
            again = config_from_args(train_parser().parse_args(argv))
    except (SystemExit, ValueError):
        return None
    return argv if again == cfg else None


def train_main(argv=None) -> int:
    """prnet-train. Under torchrun every process runs this; the errors that every process meets
    alike (options, input files) are printed by rank 0 alone, the others by the process they
    happened in."""
    from chid.schema import open_pairs
    from prnet.distributed import per_process_batch, processes_from_env
    from prnet.train import main

    prog = "prnet-train"
    args = train_parser().parse_args(argv)
    procs = processes_from_env()

    def refuse(message: str, status: int) -> int:     # the same on every process: rank 0 says it
        return fail(prog, message, status) if procs.main else status

    try:
        cfg = config_from_args(args)
        per_process_batch(cfg, procs)
    except ValueError as e:
        return refuse(str(e), USAGE_ERROR)
    command = _command(prog, argv)
    try:
        for path in filter(None, (cfg.train, cfg.val)):
            open_pairs(path).close()
    except (OSError, ValueError) as e:                 # SchemaError
        return refuse(str(e), FAILURE)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        return refuse(f"--out {out} is a file; give a folder", FAILURE)
    made = procs.main and (not out.exists() or not any(out.iterdir()))    # by this run: ours
    where = f"rank {procs.rank} of {procs.world_size}: " if procs.world_size > 1 else ""
    try:
        with _writing(out, prog, procs.main):
            main(cfg, resume=args.resume, progress=not args.quiet, command=command)
    except KeyboardInterrupt:
        return _stopped(prog, out, made)
    except OSError as e:
        if e.errno is None:                            # a refusal: a folder that is not empty
            return fail(prog, where + str(e))
        return _stopped(prog, out, made, where + _error_line(e))   # a full disk: epochs kept
    except (RuntimeError, ValueError) as e:   # LockedError; SchemaError, CheckpointError
        return fail(prog, where + str(e))
    return 0


def _stopped(prog: str, out: Path, made: bool, message: str | None = None) -> int:
    """prnet-train stopped, interrupted (``message`` None) or failing with ``message``: the
    epochs finished are kept in ``out``'s last.pt for --resume (:func:`chid.cli.stopped_keeping`);
    a folder that this run ``made`` and in which no epoch finished is removed."""
    if made or (out / "last.pt").exists():
        return stopped_keeping(prog, out, "last.pt", message, what="epochs")
    if message is not None:
        return fail(prog, message)
    print(f"{prog}: interrupted; no epoch finished, rerun with --resume to start again",
          file=sys.stderr)
    return INTERRUPTED


# The chain of commands in a model card

def generate_argv(config: GenerateConfig) -> list[str] | None:
    """chid-generate's options (without ``--out``) that make a file of ``config``; None when no
    options give it. Checked as chid-generate builds its config."""
    base, scene = GenerateConfig.for_split(config.split), config.scene
    objects = (scene.objects_min, scene.objects_max)
    argv = ["--split", config.split]
    for flag, mine, theirs in (
            ("--pairs", config.pairs, base.pairs), ("--seed", config.seed, base.seed),
            ("--difficulty", scene.difficulty, base.scene.difficulty),
            ("--easy-share", scene.easy_share, base.scene.easy_share),
            ("--objects", objects, (base.scene.objects_min, base.scene.objects_max)),
            ("--pushes-per-scene", config.pushes_per_scene, base.pushes_per_scene),
            ("--shard-size", config.shard_size, base.shard_size),
            ("--catalogue", config.catalogue, base.catalogue),
            ("--random-kinds", config.random_kinds, base.random_kinds)):
        if mine != theirs:
            argv += [flag, *map(str, mine if isinstance(mine, tuple) else (mine,))]
    again = GenerateConfig.for_split(
        config.split, pairs=config.pairs, objects=objects, difficulty=scene.difficulty,
        easy_share=scene.easy_share, seed=config.seed, pushes_per_scene=config.pushes_per_scene,
        shard_size=config.shard_size, catalogue=config.catalogue,
        random_kinds=config.random_kinds)
    return argv if again == config else None


def generate_command(path: str, split: str) -> str:
    """The chid-generate command line that makes the CHID file ``path``, from the generator
    config stored in it; where the file cannot be read here, the defaults of ``split``, said in
    a shell comment."""
    from chid.schema import SchemaError, open_pairs

    try:
        with open_pairs(path) as f:
            config = GenerateConfig.from_json(f.attrs["config"])
    except (OSError, KeyError, ValueError, SchemaError):
        return (shlex.join(["chid-generate", "--split", split, "--out", path])
                + f"   # {path} was not there to read: the defaults of its split")
    argv = generate_argv(config)
    if argv is None:
        return (shlex.join(["chid-generate", "--split", config.split, "--out", path])
                + f"   # with the generator config stored in the file: chid-info {path}")
    return shlex.join(["chid-generate", *argv, "--out", path])


def chain(train_config: dict | None, data: str, eval_command: str,
          export_command: str | None = None) -> list[str]:
    """The command lines that make a model, each reading what the one before it wrote:
    chid-generate of its training (and validation) file and of the evaluated ``data``,
    prnet-train with the options that give ``train_config`` (a checkpoint's, as a dict), the
    ``eval_command`` that evaluated it on ``data`` and, when given, the ``export_command``."""
    try:
        cfg = from_dict(TrainConfig, train_config)
    except (TypeError, ValueError):       # no config, or one of another version
        cfg = None
    files = [(cfg.train, "train"), (cfg.val, "test")] if cfg else []
    steps, seen = [], set()
    for path, split in [*files, (data, "test")]:
        if path and path not in seen:
            seen.add(path)
            steps.append(generate_command(path, split))
    argv = train_argv(cfg) if cfg else None
    steps.append(shlex.join(["prnet-train", *argv]) if argv else
                 "# prnet-train: no options give this training config (see Training below)")
    steps.append(eval_command)
    return steps + ([export_command] if export_command else [])


# prnet-eval

def eval_parser() -> argparse.ArgumentParser:
    def default(name):
        return field_default(EvalConfig, name)

    p = OneLineParser(prog="prnet-eval", description="Evaluate a PR-Net checkpoint on a CHID file.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="CHID file, e.g. the test split")
    p.add_argument("--out", required=True,
                   help="folder for metrics.json, metrics.md, PNGs, MODEL_CARD.md and config.json")
    p.add_argument("--batch-size", type=int, default=default("batch_size"),
                   help="default %(default)s")
    p.add_argument("--workers", type=int, default=default("workers"),
                   help="data loading threads (default %(default)s)")
    p.add_argument("--data-card", default=default("data_card"),
                   help="the training data's card (e.g. data_cards/chid-default.md), linked from "
                        "MODEL_CARD.md")
    p.add_argument("--flips", action="store_true",
                   help="score as PushReward(flips=True): P averaged over the pair's flips")
    p.add_argument("--average", nargs="+", default=[], metavar="CHECKPOINT",
                   help="also these checkpoints, their P averaged with --checkpoint's, as "
                        "PushReward([...]) scores")
    return p


def eval_main(argv=None) -> int:
    """prnet-eval."""
    from chid.schema import open_pairs
    from prnet.checkpoint import read_checkpoint
    from prnet.evaluate import metric_text, run

    prog = "prnet-eval"
    args = eval_parser().parse_args(argv)
    try:
        cfg = EvalConfig(args.checkpoint, args.data, args.out, args.batch_size, args.workers,
                         args.data_card, args.flips, tuple(args.average))
    except ValueError as e:
        return usage_error(prog, str(e))
    command = _command(prog, argv)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        return fail(prog, f"--out {out} is a file; give a folder")
    try:
        state = read_checkpoint(cfg.checkpoint)
        for other in cfg.average:
            read_checkpoint(other)
        open_pairs(cfg.data).close()
        with _writing(out, prog):
            result = run(cfg, command=command,
                         chain=chain(state.get("train_config"), cfg.data, command))
    except OSError as e:                 # a full disk: --out is as it was (evaluate.staged)
        return fail(prog, _error_line(e))
    except (RuntimeError, ValueError) as e:   # LockedError; CheckpointError, SchemaError
        return fail(prog, str(e))
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; {out} is as it was", file=sys.stderr)
        return INTERRUPTED
    delta = result.get("delta")
    print(f"accuracy {result['accuracy']:.4f}, f1 {result['f1']:.4f}, roc_auc {result['roc_auc']:.4f}, "
          f"ece {result['ece']:.4f}, reversal agreement {metric_text(result['reversal_agreement'])}"
          + (f", dS mae {metric_text(delta['mae'])}, pearson {metric_text(delta['pearson'])}"
             if delta else "")
          + f" on {result['n']} pairs; wrote {cfg.out}/metrics.json and MODEL_CARD.md")
    return 0


# prnet-export

def export_parser() -> argparse.ArgumentParser:
    from prnet.shipped import SHIPPED_NAME, package_path

    p = OneLineParser(prog="prnet-export", description="Write the package's shipped PR-Net "
                      "weights from a prnet-train checkpoint and its test metrics.")
    p.add_argument("--checkpoint", required=True, help="prnet-train checkpoint (best.pt)")
    p.add_argument("--metrics", required=True, help="prnet-eval metrics.json of that checkpoint")
    p.add_argument("--out", default=str(package_path()),
                   help="default: the package's prnet/weights/" + SHIPPED_NAME)
    p.add_argument("--card", default=None,
                   help="also write its model card here (e.g. data_cards/prnet-cpu.md), with "
                        "the chain of commands that made it")
    p.add_argument("--ceiling", default=None,
                   help="with --card: the label's ceiling (bench/label_ceiling.py --json) for "
                        "the card's section on it")
    return p


def _eval_run(metrics_path: Path, metrics: dict) -> tuple[str, str | None]:
    """(the prnet-eval command that wrote ``metrics_path``, its --data-card), from the
    config.json beside it; rebuilt from ``metrics`` where that file is missing."""
    try:
        saved = json.loads(metrics_path.with_name("config.json").read_text())
        return saved["command"], saved["config"].get("data_card")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return shlex.join(["prnet-eval", "--checkpoint", str(metrics.get("checkpoint")),
                           "--data", str(metrics.get("data")), "--out",
                           str(metrics_path.parent)]), None


def _not_eval_metrics(metrics, card: bool) -> str | None:
    """What a metrics.json lacks for prnet-export (a JSON object; with a ``card``, every entry the
    model card reads, :data:`prnet.card.CARD_FIELDS`); None when it lacks nothing."""
    from prnet.card import CARD_FIELDS

    if not isinstance(metrics, dict):
        return f"it holds a JSON {type(metrics).__name__}, not an object"
    missing = [k for k in CARD_FIELDS if k not in metrics] if card else []
    return f"it has no {missing[0]!r}, which the model card reads" if missing else None


def export_main(argv=None) -> int:
    """prnet-export: the shipped file (and, with --card, its model card)."""
    from prnet.checkpoint import read_checkpoint
    from prnet.shipped import export, make_check_file, write_card

    prog = "prnet-export"
    args = export_parser().parse_args(argv)
    if args.ceiling and not args.card:
        return usage_error(prog, "--ceiling goes into the model card: give --card too")
    for flag, path in (("--out", args.out), ("--card", args.card)):
        problem = path and check_out(flag, path)
        if problem:
            return fail(prog, problem)
    try:
        metrics = json.loads(Path(args.metrics).read_text())
        missing = _not_eval_metrics(metrics, card=bool(args.card))
        if missing:
            return fail(prog, f"{args.metrics} is not a prnet-eval metrics.json: {missing}")
        ceiling = None
        if args.ceiling:
            from prnet.ceiling import read_summary
            ceiling = read_summary(args.ceiling)
        state = read_checkpoint(args.checkpoint)
        with tempfile.TemporaryDirectory() as tmp:
            check = export(args.checkpoint, args.out, metrics, make_check_file(tmp))
        if args.card:
            eval_command, data_card = _eval_run(Path(args.metrics), metrics)
            command = _command(prog, argv)
            steps = chain(state.get("train_config"), str(metrics.get("data")), eval_command,
                          command)
            write_card(args.out, args.card, metrics, data_card, command, steps, ceiling)
    except OSError as e:                      # a full disk: the file it names is as it was
        return fail(prog, _error_line(e))
    except ValueError as e:                   # CheckpointError and JSON errors
        return fail(prog, str(e))
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return INTERRUPTED
    size = Path(args.out).stat().st_size
    print(f"wrote {args.out} ({size / 1e6:.1f} MB): test accuracy "
          f"{metrics.get('accuracy', float('nan')):.4f}; self-check accuracy "
          f"{check['accuracy']:.4f} on {len(check['probability'])} pairs"
          + (f"; its card {args.card}" if args.card else ""))
    return 0
