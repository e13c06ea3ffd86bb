"""The paper's evaluation protocol (section IV, Tables I-II; docs/paper-notes.md "Evaluation
protocol") for any policy, and ``policy-eval``.

For each n in [3, 8], ``scenes_per_n`` seeded scenes of n tightly stacked test objects. An
episode has two phases in one environment:

1. push: the policy is asked for pushes until the scene is separated (chid's separation score
   S = 1, :meth:`policy.env.PushGraspEnv.separated`: with ``stop="oracle"`` the evaluator checks
   this, so every policy is stopped by the same rule; with ``stop="learned"`` only the policy
   decides), the policy declines (``None``), ``max_pushes`` pushes were made, or the episode ends
   (a push-out, more than 15 actions without change).
2. grasp: then grasps until the table is empty, ``grasps_per_object * n`` attempts, or the end.

Metrics per n: success of separation (separated within 2n pushes), mean and standard deviation of
the pushes made, grasp success (objects lifted / grasp attempts). Episode (n, scene) uses the
seeds ``chid.generate.scene_seed(seed, n, scene, attempt)`` for its scene and
``SeedSequence(seed, spawn_key=(n, scene, POLICY_STREAM))`` for the policy, so results depend on
the seed alone, never on the number of workers.
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import os
import shlex
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from chid.config import PAPER_OBJECTS, to_dict
from chid.files import markdown_table, write_csv, write_json, write_text
from policy.actions import GRASP, PUSH
from policy.env import EnvConfig, PushGraspEnv

POLICY_STREAM = 1_000_000   # spawn-key component that keeps policy seeds apart from scene seeds
STOPS = ("oracle", "learned")


@dataclass(frozen=True)
class EvalConfig:
    policy: str = "heuristic"
    objects: tuple[int, int] = PAPER_OBJECTS["test"]
    scenes_per_n: int = 25                 # the paper: 25 tests per n
    seed: int = 0
    success_pushes_per_object: int = 2     # separated within 2n pushes
    max_pushes: int = 25                   # the action budget (docs/paper-notes.md "Episode ends")
    # The paper gives no grasp budget; two attempts per object lets each object fail once.
    grasps_per_object: int = 2
    reward: str = "ground_truth"           # push reward summed per episode (reported only)
    prnet: str | None = None               # PR-Net checkpoint, for reward "prnet"
    checkpoint: str | None = None          # policy-train checkpoint, for policy "dqn"
    # Who ends the push phase: "oracle", the simulator's separation check (the same rule for
    # every policy), or "learned", the policy itself (declining a push: the DQN's push Q falls
    # below its stop threshold). policy-eval's default is "learned" for learned policies.
    stop: str = "oracle"
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self):
        lo, hi = self.objects
        if not 1 <= lo <= hi:
            raise ValueError(f"need 1 <= objects min <= max, got {lo} {hi}")
        if self.scenes_per_n < 1 or self.max_pushes < 0 or self.grasps_per_object < 0:
            raise ValueError("need scenes_per_n >= 1, max_pushes >= 0, grasps_per_object >= 0")
        if self.reward == "prnet" and self.prnet is None:
            raise ValueError("the prnet push reward needs a PR-Net checkpoint (--prnet PATH)")
        if self.stop not in STOPS:
            raise ValueError(f"unknown stop {self.stop!r}; choose from {STOPS}")

    def episodes(self) -> list[tuple[int, int]]:
        return [(n, k) for n in range(self.objects[0], self.objects[1] + 1)
                for k in range(self.scenes_per_n)]

    def env_config(self) -> EnvConfig:
        """The environment with room for both phases (the push budget plus the grasp budget)."""
        budget = self.max_pushes + self.grasps_per_object * self.objects[1]
        rewards = dataclasses.replace(self.env.rewards, push=self.reward)
        return dataclasses.replace(self.env, max_actions=max(1, budget), rewards=rewards)


EPISODE_FIELDS = ("policy", "n", "scene", "seed", "score_start", "score_end", "separated",
                  "success", "pushes", "blocked_pushes", "grasp_attempts", "grasped",
                  "push_reward", "grasp_reward", "end", "physics_steps", "wall_s")


def run_episode(env: PushGraspEnv, policy, config: EvalConfig, n: int, scene: int) -> dict:
    """One evaluation episode of ``policy`` on scene (n, scene); a row of :data:`EPISODE_FIELDS`."""
    t0, steps0 = time.perf_counter(), env.sim.steps
    obs = env.reset(config.seed, n, scene)
    policy.reset(np.random.default_rng(np.random.SeedSequence(config.seed,
                                                              spawn_key=(n, scene, POLICY_STREAM))))
    row = {"policy": policy.name, "n": n, "scene": scene, "seed": env.seed, "score_start": obs.score,
           "pushes": 0, "blocked_pushes": 0, "grasp_attempts": 0, "grasped": 0,
           "push_reward": 0.0, "grasp_reward": 0.0, "end": ""}
    oracle = config.stop == "oracle"
    while (not oracle or not env.separated()) and row["pushes"] < config.max_pushes and not env.done:
        action = policy.select(env.observation, PUSH)
        if action is None:
            break
        step = env.step(action)
        row["pushes"] += 1
        row["blocked_pushes"] += step.info["outcome"] == "blocked"
        row["push_reward"] += step.reward
        row["end"] = step.info["reason"]
    row["separated"] = env.separated()
    row["success"] = row["separated"] and row["pushes"] <= config.success_pushes_per_object * n
    row["score_end"] = env.observation.score
    while (not env.done and env.observation.num_objects > 0
           and row["grasp_attempts"] < config.grasps_per_object * n):
        action = policy.select(env.observation, GRASP)
        if action is None:
            break
        step = env.step(action)
        row["grasp_attempts"] += 1
        row["grasped"] += len(step.info["lifted"])
        row["grasp_reward"] += step.reward
        row["end"] = step.info["reason"]
    row["physics_steps"] = env.sim.steps - steps0
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    return row


def summarize(rows: list[dict]) -> list[dict]:
    """Per n: separation success (%), pushes mean and standard deviation, grasp success (%)."""
    out = []
    for n in sorted({r["n"] for r in rows}):
        rs = [r for r in rows if r["n"] == n]
        pushes = np.array([r["pushes"] for r in rs], float)
        attempts = sum(r["grasp_attempts"] for r in rs)
        out.append({"policy": rs[0]["policy"], "n": n, "scenes": len(rs),
                    "separation_success_pct": 100.0 * np.mean([r["success"] for r in rs]),
                    "pushes_mean": float(pushes.mean()), "pushes_std": float(pushes.std()),
                    "grasp_attempts": attempts, "grasped": sum(r["grasped"] for r in rs),
                    "grasp_success_pct": (100.0 * sum(r["grasped"] for r in rs) / attempts
                                          if attempts else float("nan")),
                    "push_outs": sum(r["end"] == "push-out" for r in rs)})
    return out


def results_title(config: EvalConfig) -> str:
    return f"Policy `{config.policy}`, push phase ended by the {config.stop} stop"


def results_table(summary: list[dict]) -> str:
    """The summary laid out like the paper's Tables I-II in Markdown: one column per n."""
    rows = [("success of separation, <= 2n pushes (%)", lambda s: f"{s['separation_success_pct']:.0f}"),
            ("pushes, mean +- std", lambda s: f"{s['pushes_mean']:.2f} +- {s['pushes_std']:.2f}"),
            ("grasp success (%)", lambda s: "-" if np.isnan(s["grasp_success_pct"])
             else f"{s['grasp_success_pct']:.2f}"),
            ("grasped / attempts", lambda s: f"{s['grasped']} / {s['grasp_attempts']}"),
            ("episodes ended by a push-out", lambda s: str(s["push_outs"]))]
    lines = markdown_table(["metric"] + [f"n = {s['n']}" for s in summary],
                           [[name] + [f(s) for s in summary] for name, f in rows])
    return "\n".join(lines) + "\n"


def plot_pushes(summary: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ns = [s["n"] for s in summary]
    ax.errorbar(ns, [s["pushes_mean"] for s in summary], yerr=[s["pushes_std"] for s in summary],
                marker="o", capsize=4, label=summary[0]["policy"])
    ax.plot(ns, [2 * n for n in ns], "k--", lw=1, label="2n (success budget)")
    ax.set_xlabel("objects n")
    ax.set_ylabel("pushes per scene")
    ax.set_xticks(ns)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- running episodes, in this process or a pool ------------------------------------------------

_worker: tuple | None = None


def _make_runner(config: EvalConfig):
    from chid.catalogue import load_catalogue
    from chid.sim import Simulation
    from policy.baselines import make_policy
    from policy.rewards import make_push_reward

    env_cfg = config.env_config()
    sim = Simulation()
    env = PushGraspEnv(sim, load_catalogue(env_cfg.catalogue), env_cfg,
                       make_push_reward(config.reward, config.prnet))
    return env, make_policy(config.policy, env=env_cfg, workspace=sim.workspace,
                            **policy_arguments(config))


def policy_arguments(config: EvalConfig) -> dict:
    """The registry's extra arguments for ``config.policy``: a learned policy's checkpoint."""
    return {} if config.checkpoint is None else {"checkpoint": config.checkpoint}


def _pool_episode(config: EvalConfig, n: int, scene: int) -> dict:
    global _worker  # one simulation and policy per worker process, reused across episodes
    if _worker is None:
        if config.reward == "prnet" or config.checkpoint is not None:
            import torch
            torch.set_num_threads(1)
        _worker = _make_runner(config)
    return run_episode(*_worker, config, n, scene)


def evaluate(config: EvalConfig, workers: int = 1, progress: bool = True) -> list[dict]:
    """Every episode's row, in (n, scene) order."""
    from tqdm import tqdm

    from chid.catalogue import load_catalogue
    from policy.baselines import make_policy

    make_policy(config.policy, **policy_arguments(config))   # fail on a bad policy before any work
    load_catalogue(config.env.catalogue)             # mesh caches built once, before workers fork
    todo = config.episodes()
    bar = tqdm(total=len(todo), unit="scene", disable=not progress, desc=f"policy-eval {config.policy}")
    rows = []
    try:
        if workers == 1:
            env, policy = _make_runner(config)
            try:
                for n, k in todo:
                    rows.append(run_episode(env, policy, config, n, k))
                    bar.update()
            finally:
                env.sim.close()
        else:
            # fork on Linux (workers inherit the catalogue; the parent holds no PyBullet client)
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context()) as pool:
                futures = [pool.submit(_pool_episode, config, n, k) for n, k in todo]
                for fut in futures:
                    rows.append(fut.result())
                    bar.update()
    finally:
        bar.close()
    return rows


def write_results(rows: list[dict], out: Path, config: EvalConfig, command: str) -> list[dict]:
    """results.csv, table.md, pushes.png, episodes.csv and config.json (``config`` and the
    ``command`` line) into a new directory ``out``, atomically (written beside it, then renamed)."""
    summary = summarize(rows)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        write_json(tmp / "config.json", {"command": command, "config": to_dict(config)})
        write_csv(tmp / "episodes.csv", rows, EPISODE_FIELDS)
        write_csv(tmp / "results.csv", summary)
        write_text(tmp / "table.md", results_title(config) + "\n\n" + results_table(summary))
        plot_pushes(summary, tmp / "pushes.png")
        if out.exists():
            out.rmdir()                              # empty: checked by the caller
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


# --- policy-eval ---------------------------------------------------------------------------------

def get_args_parser():
    from chid.cli import OneLineParser
    from chid.config import field_default
    from policy.baselines import ALL_POLICIES
    from policy.rewards import PUSH_REWARD_NAMES

    def default(name):
        return field_default(EvalConfig, name)

    p = OneLineParser(prog="policy-eval", description="Score a policy with the paper's protocol "
                      "(Tables I-II): separation success, pushes, grasp success per n.")
    p.add_argument("--policy", required=True, choices=sorted(ALL_POLICIES))
    p.add_argument("--objects", nargs=2, type=int, metavar=("MIN", "MAX"),
                   default=list(default("objects")), help="n from MIN to MAX (default %(default)s)")
    p.add_argument("--scenes-per-n", type=int, default=default("scenes_per_n"),
                   help="seeded scenes per n (default %(default)s)")
    p.add_argument("--seed", type=int, default=default("seed"), help="root seed (default %(default)s)")
    p.add_argument("--max-pushes", type=int, default=default("max_pushes"),
                   help="pushes per scene at most (default %(default)s)")
    p.add_argument("--grasps-per-object", type=int, default=default("grasps_per_object"),
                   help="grasp attempts per object at most (default %(default)s)")
    p.add_argument("--reward", choices=PUSH_REWARD_NAMES, default=default("reward"),
                   help="push reward summed per episode (reported; the metrics do not use it; "
                        "default %(default)s)")
    p.add_argument("--prnet", metavar="CHECKPOINT", help="PR-Net checkpoint for --reward prnet")
    p.add_argument("--checkpoint", help="policy-train checkpoint for --policy dqn")
    p.add_argument("--stop", choices=STOPS, help="who ends the push phase: the simulator's "
                   "separation check (oracle) or the policy (learned); default: learned for "
                   "learned policies (dqn), oracle for the scripted ones")
    p.add_argument("--workers", type=int, default=1, help="processes (default %(default)s)")
    p.add_argument("--out", required=True, type=Path, help="new directory for the results")
    p.add_argument("--no-progress", action="store_true")
    return p


def cli(argv=None) -> int:
    from chid.cli import fail, usage_error

    prog = "policy-eval"
    argv = sys.argv[1:] if argv is None else list(argv)
    args = get_args_parser().parse_args(argv)
    if args.workers < 1:
        return usage_error(prog, f"--workers must be at least 1, got {args.workers}")
    if args.seed < 0:
        return usage_error(prog, f"--seed must be non-negative, got {args.seed}")
    from policy.baselines import ALL_POLICIES

    learned = ALL_POLICIES[args.policy].learned_stop
    if learned and args.checkpoint is None:
        return usage_error(prog, f"--policy {args.policy} needs --checkpoint PATH (a policy-train "
                                 f"checkpoint; no trained weights ship with the package yet)")
    if not learned and args.checkpoint is not None:
        return usage_error(prog, f"--checkpoint is for learned policies; --policy {args.policy} "
                                 f"takes none")
    try:
        config = EvalConfig(policy=args.policy, objects=tuple(args.objects),
                            scenes_per_n=args.scenes_per_n, seed=args.seed,
                            max_pushes=args.max_pushes, grasps_per_object=args.grasps_per_object,
                            reward=args.reward, prnet=args.prnet, checkpoint=args.checkpoint,
                            stop=args.stop or ("learned" if learned else "oracle"))
    except ValueError as e:
        return usage_error(prog, str(e))
    for flag, path in (("--prnet", args.prnet), ("--checkpoint", args.checkpoint)):
        if path is not None and not Path(path).is_file():
            return fail(prog, f"{flag} {path}: no such file")
    if args.checkpoint is not None:
        from policy.checkpoint import CheckpointError, load_nets
        try:
            load_nets(args.checkpoint)          # the nets rebuild from it, or one line
        except CheckpointError as e:
            return fail(prog, f"--checkpoint {e}")
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        return fail(prog, f"--out {args.out} exists and is not an empty directory; choose a new one")
    t0 = time.perf_counter()
    rows = evaluate(config, args.workers, progress=not args.no_progress)
    try:
        summary = write_results(rows, args.out, config, shlex.join([prog, *argv]))
    except OSError as e:
        return fail(prog, f"cannot write the results to {args.out}: {e}")
    wall = time.perf_counter() - t0
    print(results_title(config) + "\n\n" + results_table(summary), end="")
    print(f"{len(rows)} episodes in {wall:.1f} s ({len(rows) / wall:.2f} episodes/s, "
          f"{args.workers} workers) -> {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
