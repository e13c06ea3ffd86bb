"""``policy-train``: Action-PNet, then Action-GNet, by deep Q-learning on chid's training scenes
(paper section IV-A; :mod:`policy.learning.trainer`).

    policy-train [--preset NAME] [options that change the preset's fields] --out DIR [--resume]

``--preset`` names a whole configuration (:data:`policy.config.TRAIN_PRESETS`): by default
``dqn-cpu``, the run of the shipped weights; each option given changes one field of it. Exit
status 2 for option values that make no sense, 1 for inputs that cannot be read, an ``--out``
that is not a new or empty folder, another policy-train writing it, a full disk (the file named),
or a ``--resume`` with other settings (the setting named, with both values), 130 when
interrupted (chid.cli's rule); the run keeps its ``last.pt`` for ``--resume``.

``--resume`` continues the run from ``last.pt`` with the run's own settings, but for larger
budgets: ``--push-steps`` and ``--grasp-steps`` may change while their phase is not over (a
finished run's last phase included), to at least the steps the phase has made
(:func:`policy.learning.trainer.resume_refusal`); ``--threads`` and ``--no-progress`` may
change too. The run's ``config.json`` then holds the new config, and each such resume under
``extended``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from pathlib import Path

import torch

from chid.cli import OneLineParser, check_out, closing_line, fail, stopped_keeping, usage_error
from chid.config import from_dict, to_dict
from chid.files import LockedError, os_error_line, run_lock, write_json
from policy.config import (DEFAULT_TRAIN_PRESET, EXPLORATION, METHODS, NORMS, REWARD_SOURCES,
                           TRAIN_PRESETS, TrainConfig, train_preset)
from policy.learning.trainer import DEFAULT_THREADS, resume_refusal, train
from policy.nets.checkpoint import CheckpointError, read_checkpoint

TD_TARGETS = ("max", "double")          # --target: DQNConfig.double False / True
KEPT = "steps up to its last.pt"         # what a stopped run keeps (chid.cli.stopped_keeping)


def get_args_parser() -> OneLineParser:
    base = TRAIN_PRESETS[DEFAULT_TRAIN_PRESET]
    p = OneLineParser(prog="policy-train", description="Train Action-PNet, then Action-GNet, "
                      "by deep Q-learning on chid's training scenes (paper section IV-A).")
    p.add_argument("--out", required=True, type=Path, help="directory of the run")
    p.add_argument("--preset", choices=tuple(TRAIN_PRESETS), default=DEFAULT_TRAIN_PRESET,
                   help="the run's configuration: dqn-cpu, the shipped weights' (the default), "
                        "or the nets, replay and update of paper, cpu, cpu-wide or cpu-112 with "
                        "the paper's reward values and seed 0; the options below change it")
    p.add_argument("--push-steps", type=int, help="Action-PNet steps (default: the preset's)")
    p.add_argument("--grasp-steps", type=int, help="Action-GNet steps (default: the preset's)")
    p.add_argument("--target", choices=TD_TARGETS, help="the next state's value in the TD target: "
                   "max (the target net's max, DQN as in the paper) or double (the target net "
                   "at the online net's argmax, Double DQN); default: the preset's (max)")
    p.add_argument("--gamma", type=float, help="the discount of the TD target, in [0, 1) (default: "
                   "the preset's, the paper's 0.5; 0 regresses each action's own reward); both "
                   "nets learn with it")
    p.add_argument("--norm", choices=NORMS,
                   help="the nets' normalisation: batch (BatchNorm, the paper's) or group "
                        "(GroupNorm, each image normalised alone); default: the preset's")
    p.add_argument("--ema", type=float, metavar="DECAY",
                   help="also keep an exponential moving average of each net's weights with "
                        "this decay per update, written as ema.pt (default: the preset's, none)")
    p.add_argument("--method", choices=METHODS,
                   help="how Action-PNet learns: dqn, or supervised (the paper's Non-RL pushing "
                        "baseline: binary cross-entropy towards the push reward's separation "
                        f"judgement); default: the preset's ({base.method})")
    p.add_argument("--reward", choices=REWARD_SOURCES,
                   help="push reward: prnet, ground_truth (the simulator's label), final (only "
                        "the separating push, Model 1), local ([16]: the rise of the largest Q "
                        f"near the push point); default: the preset's ({base.reward})")
    p.add_argument("--explore", choices=EXPLORATION,
                   help="epsilon-greedy's exploring actions: random (the paper) or heuristic (the "
                        "scripted heuristic's push or grasp, which reads the simulator's "
                        f"segmentation; training only); default: the preset's ({base.explore})")
    lo, hi = base.objects
    p.add_argument("--objects", nargs=2, type=int, metavar=("MIN", "MAX"),
                   help=f"training scenes of MIN to MAX objects (default: the preset's, {lo} {hi}; "
                        f"the ablations of Figs. 9-10: 6 6)")
    p.add_argument("--after-separation", type=int, metavar="K",
                   help=f"pushes a push episode makes in a separated scene before it ends (the "
                        f"samples that teach the learned stop; default: the preset's, "
                        f"{base.after_separation})")
    p.add_argument("--separation-terminal", action=argparse.BooleanOptionalAction,
                   default=None,
                   help=f"reaching separation ends the push phase: a terminal transition that "
                        f"earns --completion-reward more (default: the preset's, "
                        f"{base.separation_terminal})")
    p.add_argument("--completion-reward", type=float, metavar="R",
                   help=f"the extra reward of the push that reaches separation, at least 0, "
                        f"with --separation-terminal (default: the preset's, "
                        f"{base.completion_reward:g})")
    p.add_argument("--eval-objects", type=int, metavar="N",
                   help=f"objects in the held-out evaluation scenes that choose best.pt "
                        f"(default: the preset's, {base.eval_objects})")
    for name, what in (("no_change_reward", "a push that changes nothing"),
                       ("push_out_reward", "a push that pushes an object out of the workspace")):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, metavar="R",
                       help=f"the push reward of {what}, at most 0 (default: the preset's, "
                            f"{getattr(base, name):g}; the paper's "
                            f"{getattr(TrainConfig(), name):g})")
    p.add_argument("--prnet", metavar="CHECKPOINT", help="PR-Net checkpoint for --reward prnet "
                   "(default: the package's shipped weights)")
    p.add_argument("--pretrained", metavar="PTH", help="local torchvision DenseNet-121 ImageNet "
                   "weights for the paper preset's trunks (e.g. densenet121-a639ec97.pth)")
    p.add_argument("--no-nms", action="store_true", help="greedy actions without PolicyNMS")
    p.add_argument("--no-angle-reward", action="store_true", help="eq. (9) without -lambda dTheta")
    p.add_argument("--seed", type=int, help=f"root seed (default: the preset's, {base.seed})")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from last.pt, with its own settings but for "
                        "--push-steps and --grasp-steps: a phase not yet over (a finished "
                        "run's last phase too) may get a larger budget, never below the steps "
                        "it has made; epsilon's annealing and the easy scenes then follow the "
                        "new budget")
    p.add_argument("--threads", type=int, default=DEFAULT_THREADS,
                   help=f"torch threads (default {DEFAULT_THREADS}, at most the machine's cores)")
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from_args(args) -> TrainConfig:
    """The run's config: ``--preset``'s, with the field of every option given replaced;
    ValueError for invalid values."""
    config = train_preset(args.preset)
    dqn = config.preset.dqn
    for name, value in (("push_steps", args.push_steps), ("grasp_steps", args.grasp_steps)):
        if value is not None:
            if value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be non-negative, got {value}")
            dqn = dataclasses.replace(dqn, **{name: value})
    if args.target is not None:
        dqn = dataclasses.replace(dqn, double=args.target == "double")
    if args.gamma is not None:
        if not 0 <= args.gamma < 1:
            raise ValueError(f"--gamma must lie in [0, 1), got {args.gamma}")
        dqn = dataclasses.replace(dqn, gamma=args.gamma)
    if args.ema is not None:
        if not 0 < args.ema < 1:
            raise ValueError(f"--ema must lie in (0, 1), got {args.ema}")
        dqn = dataclasses.replace(dqn, ema_decay=args.ema)
    if args.eval_objects is not None and args.eval_objects < 1:
        raise ValueError(f"--eval-objects must be at least 1, got {args.eval_objects}")
    if args.after_separation is not None and args.after_separation < 0:
        raise ValueError(f"--after-separation must be non-negative, got {args.after_separation}")
    given = {name: value for name, value in (
        ("method", args.method), ("reward", args.reward), ("explore", args.explore),
        ("prnet", args.prnet), ("pretrained", args.pretrained),
        ("no_change_reward", args.no_change_reward), ("push_out_reward", args.push_out_reward),
        ("objects", args.objects and tuple(args.objects)),
        ("after_separation", args.after_separation), ("eval_objects", args.eval_objects),
        ("separation_terminal", args.separation_terminal),
        ("completion_reward", args.completion_reward),
        ("seed", args.seed)) if value is not None}
    if args.no_nms:
        given["nms"] = False
    if args.no_angle_reward:
        given["angle_reward"] = False
    qnet = config.preset.qnet
    if args.norm is not None:
        qnet = dataclasses.replace(qnet, norm=args.norm)
    preset = dataclasses.replace(config.preset, qnet=qnet, dqn=dqn)
    return dataclasses.replace(config, preset=preset, **given)


def prnet_weights(prog: str, config: TrainConfig) -> tuple[dict | None, int | None]:
    """(the path and SHA-256 of the PR-Net weights that pay the push reward, None for another
    reward; None, or the exit status of a checkpoint that cannot be read)."""
    from chid.card import file_sha256
    from prnet.checkpoint import CheckpointError as PRNetCheckpointError
    from prnet.checkpoint import read_checkpoint as read_prnet
    from prnet.shipped import shipped_checkpoint

    if config.reward != "prnet":
        return None, None
    try:
        path = config.prnet if config.prnet is not None else shipped_checkpoint()
        read_prnet(path)
    except PRNetCheckpointError as e:
        return None, fail(prog, f"--prnet {e}")
    return {"path": str(path), "sha256": file_sha256(path)}, None


def train_main(argv=None) -> int:
    """policy-train; the exit status (the module docstring)."""
    prog = "policy-train"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if args.threads < 1:
        return usage_error(prog, f"--threads must be at least 1, got {args.threads}")
    try:
        config = config_from_args(args)
    except ValueError as e:
        return usage_error(prog, str(e))
    if config.reward != "prnet" and config.prnet is not None:
        return usage_error(prog, f"--prnet is for --reward prnet, not {config.reward}")
    if config.pretrained is not None:
        from policy.nets.qnet import QNet, load_pretrained
        try:        # checked on a throwaway net before anything is written
            load_pretrained(QNet(config.preset.qnet), config.pretrained)
        except FileNotFoundError as e:
            return fail(prog, f"--pretrained {e}")
        except ValueError as e:
            return usage_error(prog, f"--pretrained: {e}")
    reward_weights, status = prnet_weights(prog, config)
    if status is not None:
        return status
    out = args.out
    if args.resume:
        if not (out / "last.pt").is_file():
            return fail(prog, f"--resume: {out / 'last.pt'} does not exist; start the run "
                              f"without --resume")
    else:
        try:                              # the run folder's parents, as runs/ in a new checkout
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            return fail(prog, f"cannot write to --out {out}: {e.strerror or e}")
        problem = check_out("--out", out, "folder")
        if problem:
            return fail(prog, problem + (" or continue it with --resume" if out.is_dir() else ""))
    try:
        with run_lock(out, prog):
            return train_run(prog, argv, args, config, reward_weights)
    except LockedError as e:
        return fail(prog, str(e))
    except OSError as e:                  # the lock file beside --out cannot be made
        return fail(prog, f"cannot write to --out {out}: {e.strerror or e}")


def train_run(prog: str, argv: list[str], args, config: TrainConfig, reward_weights) -> int:
    """policy-train once --out is checked and locked: start or continue the run, train, and say
    how it ended (the module docstring's exit status)."""
    out, last = args.out, args.out / "last.pt"
    start = 0                             # the step this call starts from
    try:
        if args.resume:
            try:
                state = read_checkpoint(last)
                saved = from_dict(TrainConfig, state["config"])
            except (CheckpointError, ValueError, TypeError) as e:
                return fail(prog, f"--resume: {e}")
            refusal = resume_refusal(saved, state["run"], config)
            if refusal:
                return fail(prog, f"--resume: the run in {out} {refusal}")
            start = state["run"]["step"]
            if saved != config:           # a larger budget: config.json says so
                extend_record(out, config, shlex.join([prog, *argv]), start)
        else:
            out.mkdir(exist_ok=True)
            write_json(out / "config.json", {"command": shlex.join([prog, *argv]),
                                             "config": to_dict(config),
                                             "prnet_weights": reward_weights})
    except OSError as e:                  # a full disk: a new run's folder is removed
        return stopped_keeping(prog, out, "last.pt", os_error_line(e), what=KEPT)
    if not os.access(out, os.W_OK):
        return fail(prog, f"cannot write to --out {out}: permission denied")
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    try:
        state = train(config, out, resume=args.resume, progress=not args.no_progress).state
    except KeyboardInterrupt:
        return stopped_keeping(prog, out, "last.pt", what=KEPT)
    except OSError as e:                  # a full disk: the last finished last.pt stays
        return stopped_keeping(prog, out, "last.pt", os_error_line(e), what=KEPT)
    best = ", ".join(f"{k} {v:.3f}" for k, v in state.best.items())
    print(closing_line(state.step - start, "steps", time.perf_counter() - t0, out,
                       f"best held-out scores {best}"), file=sys.stderr)
    return 0


def extend_record(out: Path, config: TrainConfig, command: str, step: int) -> None:
    """The run's config.json with the larger budgets of ``config``, and this resume's command
    line and first step appended to its ``extended`` list."""
    path = out / "config.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):        # a run started by policy.learning.trainer.train
        record = {"command": None}
    if not isinstance(record, dict):
        record = {"command": None}
    record["config"] = to_dict(config)
    record["extended"] = [*record.get("extended", []), {"command": command, "step": step}]
    write_json(path, record)


if __name__ == "__main__":
    sys.exit(train_main())
