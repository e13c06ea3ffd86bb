"""``policy-fit-stop``: fit the learned stop to a trained checkpoint and write the checkpoint with
it (:func:`policy.learning.stop_fit.calibrate`).

    policy-fit-stop --checkpoint RUN/last.pt --out RUN/stop.pt [--stop q] [--separation-* ...]

Its defaults fit the shipped policy's stop (:class:`policy.stop_config.StopFitConfig`): SeparationNet's
contact head, trained on the policy's greedy push episodes without every third training kind and
with 30 randomised kinds, its threshold fitted on scenes of the held-out kinds over the push
phase's last 3 states. ``--stop q`` fits the paper's stop on Action-PNet's Q instead. Exit status
2 for option values that make no sense, 1 for a checkpoint that cannot be read, an ``--out``
that exists or cannot be written (a full disk: the file named), or another policy-fit-stop
writing the same ``--out``, 130 when interrupted (chid.cli's rule); an interrupted or failing
fit keeps its finished episodes and trained nets in ``OUT.parts`` for ``--resume``.
"""
from __future__ import annotations

import dataclasses
import shlex
import shutil
import sys
import time
from pathlib import Path

from chid.cli import OneLineParser, check_out, closing_line, fail, stopped_keeping, usage_error
from chid.config import to_dict
from chid.files import LockedError, os_error_line, resume_parts, run_lock
from policy.stop_config import STOP_STATISTICS, StopFitConfig

KEPT = ("episode-*.npz", "net-*.pt")     # what an interrupted fit keeps in OUT.parts
# the options of SeparationNet's training, which neither --stop q nor a refit reads
NET_OPTIONS = ("separation_held_kinds", "separation_folds", "separation_random_kinds")


def get_args_parser() -> OneLineParser:
    base = StopFitConfig()
    p = OneLineParser(prog="policy-fit-stop", description="Fit the learned stop to a trained "
                      "checkpoint on held-out training scenes and write the checkpoint with it.")
    p.add_argument("--checkpoint", required=True, help="policy-train checkpoint (RUN/last.pt)")
    p.add_argument("--out", required=True, type=Path, help="the checkpoint with the fitted stop")
    p.add_argument("--stop", choices=STOP_STATISTICS,
                   help="what the stop reads: separation (SeparationNet's p(separated), trained "
                        "first on the policy's greedy episodes of --separation-scenes scenes) or "
                        f"q (the paper's: the Q of the chosen push); default {base.stop}")
    p.add_argument("--scenes", type=int, help=f"greedy push episodes the threshold is fitted to "
                                              f"(default {base.scenes})")
    p.add_argument("--png", type=Path, help="plot of the fit (default: OUT with .png)")
    p.add_argument("--push-net", metavar="CHECKPOINT",
                   help="take Action-PNet from this checkpoint of the same run")
    p.add_argument("--separation", action="store_true",
                   help="--stop separation, the default (kept for earlier command lines)")
    p.add_argument("--separation-scenes", type=int,
                   help=f"SeparationNet's training episodes (default {base.separation_scenes})")
    p.add_argument("--separation-epochs", type=int,
                   help=f"SeparationNet's epochs (default {base.net.epochs})")
    p.add_argument("--separation-color-augment", action="store_true",
                   help="train SeparationNet with shuffled colour channels and colour gains")
    p.add_argument("--separation-held-kinds", type=int, metavar="K",
                   help="keep every K-th training kind from SeparationNet's training scenes and "
                        f"fit its threshold on scenes of those kinds alone (default "
                        f"{base.held_kinds}; 0: none)")
    p.add_argument("--separation-folds", action="store_true",
                   help="with --separation-held-kinds K: hold out each of the K groups of kinds "
                        "in turn, fit the threshold on all their episodes, and train the net "
                        "written on every kind")
    p.add_argument("--separation-random-kinds", type=int, metavar="R",
                   help="add R randomised primitive kinds (chid.catalogue.random_catalogue) to "
                        f"SeparationNet's training scenes (default {base.random_kinds}; 0: none)")
    p.add_argument("--separation-head", choices=("pool", "contact"),
                   help="SeparationNet's judgement: pool (one logit from the pooled features) "
                        "or contact (a logit per cell of where objects touch, learnt from the "
                        f"simulator's segmentation); default {base.net.head}")
    p.add_argument("--separation-window", type=int, metavar="W",
                   help="the stop reads the mean p(separated) over the push phase's last W "
                        f"states (default {base.window}; 1: each state alone)")
    p.add_argument("--separation-refit", action="store_true",
                   help="keep the checkpoint's SeparationNet and fit its threshold again, on "
                        "the held-out kinds its fit recorded (say, for another "
                        "--separation-window)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted fit: play only the episodes and train only the "
                        "nets missing from OUT.parts")
    return p


def config_from_args(args) -> StopFitConfig:
    """The fit's config: :class:`StopFitConfig`'s defaults with every option given; ValueError
    naming the option for one that makes no sense."""
    for flag, value, least in (("--scenes", args.scenes, 1),
                               ("--separation-scenes", args.separation_scenes, 2),
                               ("--separation-epochs", args.separation_epochs, 1),
                               ("--separation-window", args.separation_window, 1),
                               ("--separation-held-kinds", args.separation_held_kinds, 0),
                               ("--separation-random-kinds", args.separation_random_kinds, 0)):
        if value is not None and value < least:
            raise ValueError(f"{flag} must be at least {least}, got {value}")
    given = [f"--{name.replace('_', '-')}" for name in NET_OPTIONS if getattr(args, name)]
    stop = args.stop or "separation"
    if stop == "q":
        flags = given + [f for f, v in (("--separation", args.separation),
                                        ("--separation-refit", args.separation_refit),
                                        ("--separation-window", args.separation_window)) if v]
        if flags:
            raise ValueError(f"{', '.join(flags)} {'is' if len(flags) == 1 else 'are'} for "
                             f"SeparationNet's stop, not --stop q")
    if args.separation_refit and given:
        raise ValueError("--separation-refit keeps the checkpoint's net and its held-out "
                         "kinds: no --separation-held-kinds, -folds or -random-kinds")
    base = StopFitConfig()
    held = base.held_kinds if args.separation_held_kinds is None else args.separation_held_kinds
    if args.separation_folds and held < 2:
        raise ValueError(f"--separation-folds needs --separation-held-kinds K >= 2, got {held}")
    net = dataclasses.replace(base.net, **{k: v for k, v in (
        ("epochs", args.separation_epochs), ("head", args.separation_head),
        ("color_augment", args.separation_color_augment or None)) if v is not None})
    fields = {k: v for k, v in (
        ("stop", stop), ("scenes", args.scenes), ("refit", args.separation_refit),
        ("window", args.separation_window), ("separation_scenes", args.separation_scenes),
        ("held_kinds", args.separation_held_kinds), ("folds", args.separation_folds),
        ("random_kinds", args.separation_random_kinds)) if v is not None}
    return dataclasses.replace(base, net=net, **fields)


def fit_stop_main(argv=None) -> int:
    """policy-fit-stop; the exit status (the module docstring)."""
    prog = "policy-fit-stop"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as e:
        return usage_error(prog, str(e))
    out = args.out
    png = args.png or out.with_suffix(".png")
    if out.exists():
        return fail(prog, f"--out {out} exists; choose a new file name")
    for flag, path in (("--out", out), ("--png", png)):
        problem = check_out(flag, path, "file")
        if problem:
            return fail(prog, problem)
    for flag, path in (("--checkpoint", args.checkpoint), ("--push-net", args.push_net)):
        if path is not None and not Path(path).is_file():
            return fail(prog, f"{flag} {path}: no such checkpoint")
    try:
        with run_lock(out, prog):
            return fit_run(prog, argv, args, config, png)
    except LockedError as e:
        return fail(prog, str(e))
    except OSError as e:                      # the lock file beside --out cannot be made
        return fail(prog, os_error_line(e))


def fit_run(prog: str, argv: list[str], args, config: StopFitConfig, png: Path) -> int:
    """policy-fit-stop once its arguments are checked and --out is locked: play and train what
    OUT.parts does not keep, write the checkpoint, and say how it ended (the module
    docstring)."""
    from chid.card import file_sha256
    from policy.learning.stop_fit import calibrate

    out = args.out
    # the job OUT.parts belongs to: its config, its inputs and their bytes
    plan = {"config": to_dict(config), "checkpoint": args.checkpoint, "push_net": args.push_net}
    try:
        plan["checkpoint_sha256"] = file_sha256(args.checkpoint)
        if args.push_net is not None:
            plan["push_net_sha256"] = file_sha256(args.push_net)
        parts = resume_parts(out, plan, args.resume)
    except OSError as e:
        return fail(prog, os_error_line(e))
    except ValueError as e:                   # PartsError is a ValueError
        return fail(prog, str(e))
    if args.resume:
        print(f"{prog}: resuming {out}: {sum(1 for g in KEPT for _ in parts.glob(g))} finished "
              f"episodes and nets kept in {parts}", file=sys.stderr)
    command = shlex.join([prog, *(a for a in argv if a != "--resume")])
    t0 = time.perf_counter()
    try:
        try:
            fit = calibrate(args.checkpoint, out, config, png, command=command,
                            push_net=args.push_net, parts=parts)
        except BaseException:
            out.unlink(missing_ok=True)       # written before its plot: no half of the output
            raise
    except KeyboardInterrupt:
        return stopped_keeping(prog, parts, KEPT, what="episodes and nets")
    except OSError as e:                      # a full disk
        return stopped_keeping(prog, parts, KEPT, os_error_line(e), what="episodes and nets")
    except ValueError as e:                   # CheckpointError is a ValueError
        return stopped_keeping(prog, parts, KEPT, str(e), what="episodes and nets")
    shutil.rmtree(parts)
    rule = (f"q < {fit['threshold']:.4f}" if fit["statistic"] == "q"
            else f"p(separated) >= {1 - fit['threshold']:.4f}"
                 + (f" (mean of the last {fit['window']} states)" if fit["window"] > 1 else ""))
    print(f"stop at {rule}: {fit['success']:.1%} of {fit['episodes']} greedy episodes separated "
          f"within 2n pushes ({fit['pushes_mean']:.2f} pushes; oracle stop "
          f"{fit['oracle_success']:.1%})")
    played = fit["episodes"] + config.nets_trained * config.separation_scenes
    print(closing_line(played, "episodes", time.perf_counter() - t0, out,
                       f"{config.mode} fit"), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(fit_stop_main())
