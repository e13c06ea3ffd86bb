"""``policy-eval``: score a policy with the paper's protocol (Tables I-II,
:mod:`policy.evaluation.protocol`), its episodes played by :mod:`policy.evaluation.runner`, its
files written by :mod:`policy.evaluation.report`.

    policy-eval --policy NAME [--objects MIN MAX] [--scenes-per-n K | --scenes FILE] --out DIR

Exit status 2 for option values that make no sense, 1 for inputs that cannot be read, an
output that exists or cannot be written (a full disk: the file named), or another policy-eval
writing the same ``--out``, 130 when interrupted (chid.cli's rule); an interrupted or failing
run keeps its finished episodes in ``DIR.parts`` for ``--resume``.
"""
from __future__ import annotations

import shlex
import shutil
import sys
import time
from pathlib import Path

from chid.cli import OneLineParser, check_out, closing_line, fail, stopped_keeping, usage_error
from chid.config import field_default, to_dict
from chid.files import LockedError, PartsError, os_error_line, resume_parts, run_lock
from policy.cli import folder_error_line
from policy.evaluation.protocol import STOPS, EvalConfig, config_for_scenes
from policy.evaluation.report import results_table, results_title, write_results
from policy.agents.registry import NAMES, agent_class
from policy.evaluation.runner import episode_plan, evaluate_episodes, kept_episodes
from policy.task.rewards import PUSH_REWARD_NAMES
from policy.task.scenes_file import ScenesFileError, load_scenes, write_scenes


def get_args_parser() -> OneLineParser:
    def default(name):
        return field_default(EvalConfig, name)

    p = OneLineParser(prog="policy-eval", description="Score a policy with the paper's protocol "
                      "(Tables I-II): separation success, pushes, grasp success per n.")
    p.add_argument("--policy", required=True, choices=NAMES)
    lo, hi = default("objects")
    p.add_argument("--objects", nargs=2, type=int, metavar=("MIN", "MAX"),
                   help=f"n from MIN to MAX (default {lo} {hi}; not with --scenes)")
    p.add_argument("--scenes-per-n", type=int,
                   help=f"seeded scenes per n (default {default('scenes_per_n')}; not with --scenes)")
    p.add_argument("--scenes", type=Path, metavar="FILE",
                   help="play the fixed scenes of a benchmark scene file (policy/task/scenes_file.py) "
                        "instead of seeded ones; each scene's n is its number of objects")
    p.add_argument("--save-scenes", type=Path, metavar="FILE",
                   help="also write the run's scenes, as they stood after their initial settle, "
                        "as a new scene file (replayed by --scenes FILE)")
    p.add_argument("--seed", type=int, default=default("seed"), help="root seed (default %(default)s)")
    p.add_argument("--max-pushes", type=int, default=default("max_pushes"),
                   help="pushes per scene at most (default %(default)s)")
    p.add_argument("--grasps-per-object", type=int, default=default("grasps_per_object"),
                   help="grasp attempts per object at most (default %(default)s)")
    p.add_argument("--reward", choices=PUSH_REWARD_NAMES, default=default("reward"),
                   help="push reward summed per episode (reported; the metrics do not use it; "
                        "default %(default)s)")
    p.add_argument("--prnet", metavar="CHECKPOINT",
                   help="PR-Net checkpoint for --reward prnet (default: the shipped weights)")
    p.add_argument("--checkpoint", help="policy-train checkpoint for --policy dqn (default: the "
                   "shipped weights)")
    p.add_argument("--stop", choices=STOPS, help="who ends the push phase: the simulator's "
                   "separation check (oracle), the policy (learned: for dqn its checkpoint's "
                   "stop), for dqn the gaps it reads in the state maps (gaps, "
                   "policy.task.gaps) or its push Q threshold even where the checkpoint has a "
                   "SeparationNet (q); default: gaps for learned policies (dqn), oracle for "
                   "the scripted ones")
    p.add_argument("--workers", type=int, help="processes of the local backend (default 1)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="this machine's processes (--workers) or an episode per task on a Ray "
                        "cluster (pip install -e \".[ray]\"); the results are the same "
                        "(default %(default)s)")
    p.add_argument("--address", metavar="auto|HOST:PORT",
                   help="--backend ray's cluster: auto (the one this machine belongs to) or a "
                        "head's HOST:PORT (default: RAY_ADDRESS, else a cluster on this machine, "
                        "else a new local one)")
    p.add_argument("--out", required=True, type=Path, help="new directory for the results")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run of the same command: play only the episodes "
                        "missing from OUT.parts")
    p.add_argument("--no-progress", action="store_true")
    return p


def eval_main(argv=None) -> int:
    """policy-eval; the exit status (the module docstring)."""
    prog = "policy-eval"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        return usage_error(prog, f"--workers must be at least 1, got {args.workers}")
    if args.backend == "ray" and args.workers is not None:
        return usage_error(prog, "--workers is for --backend local; on Ray every CPU of the "
                                 "cluster runs an episode")
    if args.backend != "ray" and args.address is not None:
        return usage_error(prog, "--address needs --backend ray")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    learned = agent_class(args.policy).learned_stop
    if learned and args.checkpoint is None:
        from policy.nets.checkpoint import CheckpointError, shipped_checkpoint
        try:
            args.checkpoint = str(shipped_checkpoint())
        except CheckpointError as e:
            return fail(prog, f"--policy {args.policy} without --checkpoint: {e}")
    elif not learned and args.checkpoint is not None:
        return usage_error(prog, f"--checkpoint is for learned policies; --policy {args.policy} "
                                 f"takes none")
    if not learned and args.stop in ("q", "gaps"):
        return usage_error(prog, f"--stop {args.stop} is a DQN's stop; --policy {args.policy} "
                                 f"has its own (use oracle or learned)")
    seeded_flags = [f for f, v in (("--objects", args.objects), ("--scenes-per-n", args.scenes_per_n))
                    if v is not None]
    if args.scenes is not None and seeded_flags:
        return usage_error(prog, f"{' and '.join(seeded_flags)} choose seeded scenes; --scenes "
                                 f"{args.scenes} has its own (drop one)")
    try:
        config = EvalConfig(policy=args.policy,
                            objects=tuple(args.objects or field_default(EvalConfig, "objects")),
                            scenes_per_n=(field_default(EvalConfig, "scenes_per_n")
                                          if args.scenes_per_n is None else args.scenes_per_n),
                            seed=args.seed,
                            max_pushes=args.max_pushes, grasps_per_object=args.grasps_per_object,
                            reward=args.reward, prnet=args.prnet, checkpoint=args.checkpoint,
                            stop=args.stop or ("gaps" if learned else "oracle"))
    except ValueError as e:
        return usage_error(prog, str(e))
    for flag, path in (("--prnet", args.prnet), ("--checkpoint", args.checkpoint)):
        if path is not None and not Path(path).is_file():
            return fail(prog, f"{flag} {path}: no such file")
    provenance = {}
    if args.checkpoint is not None:
        from chid.card import file_sha256
        from policy.nets.checkpoint import CheckpointError, load_nets
        try:
            load_nets(args.checkpoint)          # the nets rebuild from it, or one line
        except CheckpointError as e:
            return fail(prog, f"--checkpoint {e}")
        provenance["checkpoint_sha256"] = file_sha256(args.checkpoint)
    problem = check_out("--out", args.out, "folder")
    if problem:
        return fail(prog, problem)
    save = args.save_scenes
    if save is not None:
        problem = (f"--save-scenes {save} exists; choose a new file name"
                   if save.exists() or save.is_symlink() else check_out("--save-scenes", save))
        if problem:
            return fail(prog, problem)
    scenes = None
    if args.scenes is not None:
        try:
            scenes = load_scenes(args.scenes)
        except ScenesFileError as e:
            return fail(prog, f"--scenes {e}")
        config = config_for_scenes(config, str(args.scenes), scenes)
        provenance["scenes_sha256"] = scenes.sha256
    from chid.ray_tasks import ClusterError, RayTasks, import_ray
    backend, ran_on = None, f"{args.workers or 1} workers"
    if args.backend == "ray":
        try:
            import_ray()
        except ClusterError as e:
            return fail(prog, str(e))
        backend, ran_on = RayTasks(address=args.address), "on the Ray cluster"
    try:
        with run_lock(args.out, prog):
            return evaluate_run(prog, argv, args, config, scenes, provenance, backend, ran_on)
    except LockedError as e:
        return fail(prog, str(e))
    except OSError as e:                         # the lock file beside --out cannot be made
        return fail(prog, os_error_line(e))


def evaluate_run(prog: str, argv: list[str], args, config: EvalConfig, scenes, provenance: dict,
                 backend, ran_on: str) -> int:
    """policy-eval once its arguments are checked and --out is locked: play the episodes not
    kept in OUT.parts, write the results, and say how it ended (the module docstring)."""
    from chid.ray_tasks import ClusterError

    save = args.save_scenes
    try:
        parts = resume_parts(args.out, {"config": to_dict(config), **provenance}, args.resume)
    except PartsError as e:
        return fail(prog, str(e))
    except OSError as e:
        return fail(prog, os_error_line(e))
    try:
        kept = kept_episodes(parts, episode_plan(config, scenes))
    except ValueError as e:
        return fail(prog, str(e))
    if kept:
        print(f"{prog}: resuming {args.out}: {len(kept)} finished episodes kept in {parts}",
              file=sys.stderr)
    t0 = time.perf_counter()
    try:
        results = evaluate_episodes(config, args.workers or 1, progress=not args.no_progress,
                                    scenes=scenes, backend=backend, parts=parts, kept=kept)
    except KeyboardInterrupt:
        return stopped_keeping(prog, parts, "episode-*.json")
    except ScenesFileError as e:                 # a scene the simulator finds invalid once settled
        shutil.rmtree(parts, ignore_errors=True)   # it fails again: nothing to resume
        return fail(prog, f"--scenes {e}")
    except ClusterError as e:                    # no cluster at --address, a task Ray gave up on
        return stopped_keeping(prog, parts, "episode-*.json", str(e))
    except OSError as e:                         # a full disk
        return stopped_keeping(prog, parts, "episode-*.json", os_error_line(e))
    rows = [row for row, _ in results]
    if save is not None:
        try:
            write_scenes(save, [scene for _, scene in results], config.env.catalogue)
        except OSError as e:
            return stopped_keeping(prog, parts, "episode-*.json",
                                   f"--save-scenes: {os_error_line(e)}")
    try:
        summary = write_results(rows, args.out, config, shlex.join([prog, *argv]), provenance)
    except OSError as e:
        if save is not None:
            save.unlink(missing_ok=True)         # no half of the run's output stays behind
        return stopped_keeping(prog, parts, "episode-*.json", folder_error_line(e, args.out))
    shutil.rmtree(parts)
    wall = time.perf_counter() - t0
    print(results_title(config) + "\n\n" + results_table(summary), end="")
    print(closing_line(len(rows), "episodes", wall, args.out, ran_on)
          + (f", scenes -> {save}" if save is not None else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(eval_main())