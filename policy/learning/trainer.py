"""The trainer of ``policy-train`` (:mod:`policy.cli.train`): Action-PNet, then Action-GNet, by
deep Q-learning (paper sections III-A, III-C, IV-A), on chid's training scenes.

Two phases, as the paper: Action-PNet learns on push episodes from the push reward (fixed values
for a push that changes nothing and for a push-out, the paper's -0.1 and -5 or the shipped
preset's -0.5, otherwise +-0.5 from PR-Net, the simulator's label, the final-only reward of
Model 1, or the local reward of [16] from Action-PNet's own Q); then Action-GNet learns
on grasp episodes from eq. (9). ``--method supervised`` trains Action-PNet as the paper's Non-RL
pushing baseline instead (:func:`policy.learning.dqn.supervised_update`: binary cross-entropy towards the
push reward's separation judgement; the same acting, replay and learned stop). Every step is one
environment step and one DQN update (:mod:`policy.learning.dqn`): the action is epsilon-greedy over
eq. (2)'s masked, PolicyNMS-suppressed Q (a random pixel of the mask and a random heading with
probability epsilon, annealed over each phase), the TD target's max runs over the next state's
action mask. Scenes: n in [3, 6] training objects, easy scenes first, then difficult ones
(:class:`policy.config.TrainConfig`). With ``separation_terminal``, reaching separation ends the
push phase: the push that reaches it is a terminal transition that earns ``completion_reward``
more, and a push made in a separated scene is terminal too.

Files in ``--out``: ``config.json`` (the command line and the config, written by the command),
``metrics.csv`` (a row per episode and per held-out evaluation), ``curves.png``, ``last.pt``
(written atomically every ``checkpoint_every`` steps, at the end of an episode, and at the end)
and ``best.pt`` (the nets of each phase's best held-out evaluation: Action-PNet by separation
success, Action-GNet by grasp success), and with ``--ema DECAY`` ``ema.pt`` (each net's
exponential moving average of its weights, written with ``last.pt``). Checkpoints load with
``torch.load(weights_only=True)`` (:mod:`policy.nets.checkpoint`). ``last.pt`` holds everything
``--resume`` needs to continue exactly: both nets, their target nets and optimizers, the replay
buffer of the current phase (saved, not refilled), the counters, the metrics rows and the numpy
and torch RNG states. A run killed between two checkpoints repeats the episodes after the last
one: episodes start from seeded scenes, so the resumed run is the uninterrupted one.

A resumed run may take larger budgets (``push_steps``, ``grasp_steps``; :func:`resume_refusal`
says when it may not): the phase it stopped in goes on to the new budget, and a later phase
trains to its own. A finished run's ``last.pt`` keeps its last phase's replay for this. A phase
that is over cannot grow (its replay was let go when the next one began), nor can a budget fall
below the steps its phase has made. What depends on a phase's budget (epsilon annealed over it,
the easy scenes of its first ``easy_share``) follows the new budget from the step the run
continues at, and the episode the old budget cut short stays short: an extended run equals one
with the larger budget from the start where neither applies.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from chid.config import from_dict, to_dict
from chid.files import atomic_path, first_difference, write_csv
from policy.task.actions import GRASP, PUSH, Action, action_angle
from policy.agents.learned import DQNPolicy
from policy.agents.scripted import SeparationHeuristic
from policy.nets.checkpoint import KINDS, read_checkpoint, save_checkpoint
from policy.evaluation.curves import CURVE_LABELS, curve_points, running_mean
from policy.learning.dqn import (epsilon, make_optimizer, make_target, seed_everything, supervised_update,
                        sync_target, to_tensors, update)
from policy.config import TrainConfig
from policy.task.env import EnvConfig, PushGraspEnv
from policy.nets.qnet import QNet
from policy.learning.replay import PrioritizedReplay

HELD_OUT = 1_000_000        # scene indices from here on are the held-out evaluation scenes
# The torch threads of a run (policy-train --threads): two on a 2-core machine, where two
# threads make a push step faster than one (docs/experiments/cpu-presets.md, "Training speed").
# The sums' order depends on the count, so a run repeats exactly on the same count alone.
DEFAULT_THREADS = min(2, os.cpu_count() or 1)
TIMED = ("env", "reward", "act", "update", "replay")    # where a step's time goes
METRIC_FIELDS = ("row", "step", "phase", "episode", "n", "difficulty", "actions", "return",
                 "separated", "grasped", "end", "epsilon", "loss", "td_error", "steps_per_s",
                 "eval_success", "eval_pushes", "eval_grasp_success", "eval_score")


@dataclass
class RunState:
    """Everything of a run that changes while it trains (what last.pt restores)."""

    step: int = 0                  # environment steps (= training steps) over both phases
    # index into KINDS: 0 Action-PNet, 1 Action-GNet; a finished run stays at its last phase
    # with steps, its replay kept, for a resume with a larger budget (2: finished by a version
    # that let the replay go)
    phase: int = 0
    phase_step: int = 0
    episode: int = 0               # episodes started, both phases: the training scene index
    updates: dict = field(default_factory=lambda: {k: 0 for k in KINDS})
    # the best held-out score so far of each phase's net (push: separation success - 1% per
    # push; grasp: grasp success)
    best: dict = field(default_factory=lambda: {k: -math.inf for k in KINDS})
    next_checkpoint: int = 0
    next_eval: int = 0
    rows: list = field(default_factory=list)


def stored_transition(config: TrainConfig, kind: str, reward: float, reason: str,
                      was_separated: bool, separated: bool) -> tuple[float, bool]:
    """The reward and terminal flag a step is stored with, from the environment's ``reward`` and
    end ``reason`` and whether the scene was separated before and after it: terminal at a
    push-out or an empty table; with ``separation_terminal``, a push that reaches separation (not
    by a push-out) earns ``completion_reward`` more and is terminal, and so is a push made in a
    separated scene."""
    terminal = reason in ("push-out", "empty")
    if kind == PUSH and config.separation_terminal and (was_separated or separated):
        if not was_separated and reason != "push-out":
            reward += config.completion_reward
        terminal = True
    return reward, terminal


def phase_steps(config: TrainConfig, kind: str) -> int:
    return config.preset.dqn.push_steps if kind == PUSH else config.preset.dqn.grasp_steps


BUDGETS = {PUSH: "push_steps", GRASP: "grasp_steps"}    # the settings a resume may change


def resume_refusal(saved: TrainConfig, run: dict, config: TrainConfig) -> str | None:
    """Why the run whose ``last.pt`` holds ``saved`` and the counters ``run`` cannot go on as
    ``config``, as words that follow "the run in OUT"; None when it can (the module docstring):
    the settings are the run's, but for the budget of a phase not yet over, at least the steps
    that phase has made."""
    def budgets_apart(c: TrainConfig) -> dict:
        d = to_dict(c)
        d["preset"]["dqn"] = {k: v for k, v in d["preset"]["dqn"].items()
                              if k not in BUDGETS.values()}
        return d

    differs = first_difference(budgets_apart(saved), budgets_apart(config))
    if differs:
        return (f"was started with other settings ({differs}); repeat its command line with "
                f"--resume (only --push-steps and --grasp-steps may change)")
    for k, kind in enumerate(KINDS):
        before, now = phase_steps(saved, kind), phase_steps(config, kind)
        flag = f"--{BUDGETS[kind].replace('_', '-')}"
        if now == before:
            continue
        if k < run["phase"]:
            return (f"cannot take {flag} {now}: its {kind} phase is over ({before} steps) and "
                    f"cannot grow, as its replay was let go when the next phase began")
        made = run["phase_step"] if k == run["phase"] else 0
        if now < made:
            return f"cannot take {flag} {now}: its {kind} phase has made {made} steps"
    return None


class Trainer:
    """The nets, the replay, the environments and the counters of one run."""

    def __init__(self, config: TrainConfig, out: Path, device: torch.device | str = "cpu",
                 push_reward_fn=None):
        from chid.catalogue import load_catalogue
        from chid.sim import Simulation
        from policy.task.rewards import make_push_reward

        self.config, self.out, self.device = config, Path(out), torch.device(device)
        preset = config.preset
        self.rng = seed_everything(config.seed)
        self.nets = {k: QNet(preset.qnet).eval() for k in KINDS}
        if config.pretrained is not None:
            from policy.nets.qnet import load_pretrained
            for net in self.nets.values():
                load_pretrained(net, config.pretrained)
        self.nets = {k: net.to(self.device) for k, net in self.nets.items()}
        self.targets = {k: make_target(self.nets[k]) for k in KINDS}
        self.optimizers = {k: make_optimizer(self.nets[k], preset.dqn) for k in KINDS}
        # the nets' weight averages (DQNConfig.ema_decay; none at 0), written as ema.pt
        self.averages = ({k: AveragedModel(self.nets[k], use_buffers=True,
                                           multi_avg_fn=get_ema_multi_avg_fn(preset.dqn.ema_decay))
                          for k in KINDS} if preset.dqn.ema_decay else {})
        self.replay = PrioritizedReplay(preset.replay)
        self.angles = {k: action_angle(k, np.arange(preset.qnet.rotations)) for k in KINDS}
        self.state = RunState()
        self.best_nets: dict = {}      # {kind: state dict} of each net's best evaluation
        self.timings = dict.fromkeys(TIMED, 0.0)
        self._mask = (None, None, None)
        base = EnvConfig(split="train")
        rewards = dataclasses.replace(
            base.rewards, push=config.reward, no_change=config.no_change_reward,
            push_out=config.push_out_reward,
            angle_weight=base.rewards.angle_weight if config.angle_reward else 0.0)
        fn = push_reward_fn or (self.local_push_reward if config.reward == "local" else
                                make_push_reward(config.reward, config.prnet, str(self.device)))
        self.sim = Simulation()
        catalogue = load_catalogue(base.catalogue)
        # room for a push and a grasp episode of the largest n (and for an evaluation's both)
        most = max(config.objects[1], config.eval_objects)
        budget = most * (config.pushes_per_object + config.grasps_per_object) \
            + config.after_separation + 1
        self.envs = {d: PushGraspEnv(self.sim, catalogue, dataclasses.replace(
            base, difficulty=d, rewards=rewards, max_actions=budget), self._timed(fn))
            for d in ("easy", "difficult")}
        # no learned stop in the held-out evaluations: the threshold is fitted after training
        self.policy = DQNPolicy(self.envs["difficult"].config, self.sim.workspace,
                                nets=self.nets, config=config, stop=False)
        # epsilon-greedy's exploring actions: random (None), or the scripted heuristic's
        self.guide = (SeparationHeuristic(self.envs["difficult"].config, self.sim.workspace)
                      if config.explore == "heuristic" else None)

    def _timed(self, fn):
        def timed(*args):
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.timings["reward"] += time.perf_counter() - t0
        return timed

    def close(self) -> None:
        self.sim.close()

    def local_push_reward(self, before, after, action, pushed, config, label, workspace) -> float:
        """The local reward of [16] (section IV-C): Action-PNet's largest Q within the push's
        length of the push point of ``action``, over all headings, after the push against before
        it (:func:`policy.task.rewards.local_q_reward`); the online net as it acts now."""
        from policy.task.rewards import local_q_reward, local_radius_px

        radius = local_radius_px(self.envs["difficult"].config.push.length, workspace)
        return local_q_reward(self.policy.q_maps(before, PUSH), self.policy.q_maps(after, PUSH),
                              action.pixel, radius, config)

    # --- acting and learning ----------------------------------------------------------------

    def mask(self, obs, kind: str) -> np.ndarray:
        """The policy's action mask of ``obs``, computed once per observation (a step stores the
        next state's mask, and the next step acts on it)."""
        if self._mask[0] is not obs or self._mask[1] != kind:
            self._mask = (obs, kind, self.policy.action_mask(obs, kind))
        return self._mask[2]

    def act(self, obs, kind: str, eps: float) -> Action | None:
        """Epsilon-greedy over eq. (2): with probability ``eps`` an exploring action (the
        guide's, ``TrainConfig.explore = "heuristic"``, where it gives one inside the action
        mask; else a random pixel of the mask and a random heading), else the policy's masked
        (PolicyNMS-suppressed) choice."""
        mask = self.mask(obs, kind)
        if not mask.any():
            return None
        if self.rng.random() < eps:
            guided = self.guide.select(obs, kind) if self.guide is not None else None
            if guided is not None and mask[guided.pixel]:
                return guided
            pixels = np.argwhere(mask)
            r, c = pixels[self.rng.integers(len(pixels))]
            return Action(kind, (int(r), int(c)), int(self.rng.integers(len(self.angles[kind]))))
        return self.policy.choose(obs, kind, self.policy.q_maps(obs, kind), mask)

    def learn(self, kind: str) -> dict | None:
        """One DQN update of ``kind``'s net on a replayed batch, the priorities refreshed and the
        target synced on schedule; None before ``learning_starts`` transitions are stored."""
        dqn = self.config.preset.dqn
        if len(self.replay) < dqn.learning_starts:
            return None
        t0 = time.perf_counter()
        sample = self.replay.sample(dqn.batch_size, self.rng, self.state.phase_step)
        t1 = time.perf_counter()
        net = self.nets[kind].train()
        batch = to_tensors(sample, self.device)
        if kind == PUSH and self.config.method == "supervised":    # the Non-RL pushing baseline
            out = supervised_update(net, self.optimizers[kind], batch, self.angles[kind])
        else:
            out = update(net, self.targets[kind], self.optimizers[kind], batch, dqn,
                         self.angles[kind])
        net.eval()
        t2 = time.perf_counter()
        self.replay.update_priorities(sample["index"], out["td_error"].cpu().numpy())
        if self.averages:
            self.averages[kind].update_parameters(net)
        self.state.updates[kind] += 1
        sync_target(net, self.targets[kind], self.state.updates[kind], dqn)
        self.timings["update"] += t2 - t1
        self.timings["replay"] += (t1 - t0) + (time.perf_counter() - t2)
        return out

    def difficulty(self, kind: str) -> str:
        steps = phase_steps(self.config, kind)
        return "easy" if self.state.phase_step < self.config.easy_share * steps else "difficult"

    def episode(self, kind: str) -> dict:
        """One training episode of ``kind`` on the next training scene; its metrics row."""
        cfg, s = self.config, self.state
        steps = phase_steps(cfg, kind)
        schedule = dataclasses.replace(cfg.preset.dqn, epsilon_steps=max(1, steps))
        difficulty = self.difficulty(kind)
        env = self.envs[difficulty]
        n = int(self.rng.integers(cfg.objects[0], cfg.objects[1] + 1))
        t_start = time.perf_counter()
        obs = env.reset(cfg.seed, n, s.episode % cfg.train_scenes if cfg.train_scenes else s.episode)
        if self.guide is not None:
            self.guide.reset(self.rng)
        s.episode += 1
        budget = n * (cfg.pushes_per_object if kind == PUSH else cfg.grasps_per_object)
        actions, ret, grasped, after, losses, tds, end = 0, 0.0, 0, 0, [], [], ""
        eps = epsilon(s.phase_step, schedule)
        while s.phase_step < steps and actions < budget and not env.done:
            was_separated = kind == PUSH and env.separated()
            if was_separated:
                if after >= cfg.after_separation:
                    break
                after += 1
            eps = epsilon(s.phase_step, schedule)
            t0 = time.perf_counter()
            action = self.act(obs, kind, eps)
            t1 = time.perf_counter()
            if action is None:
                break
            reward_before = self.timings["reward"]
            result = env.step(action)
            t2 = time.perf_counter()
            nxt = result.observation
            reward, terminal = stored_transition(cfg, kind, result.reward, result.info["reason"],
                                                 was_separated, env.separated())
            self.replay.add(obs.color, obs.depth, (action.direction, *action.pixel), reward,
                            terminal, nxt.color, nxt.depth, self.mask(nxt, kind))
            t3 = time.perf_counter()
            self.timings["act"] += t1 - t0
            self.timings["env"] += (t2 - t1) - (self.timings["reward"] - reward_before)
            self.timings["replay"] += t3 - t2
            out = self.learn(kind)
            if out is not None:
                losses.append(out["loss"])
                tds.append(float(out["td_error"].abs().mean()))
            obs, ret, actions = nxt, ret + reward, actions + 1
            grasped += len(result.info.get("lifted", ()))
            end = result.info["reason"]
            s.step += 1
            s.phase_step += 1
        wall = time.perf_counter() - t_start
        return {"row": "episode", "step": s.step, "phase": kind, "episode": s.episode - 1, "n": n,
                "difficulty": difficulty, "actions": actions, "return": round(ret, 4),
                "separated": bool(env.separated()), "grasped": grasped, "end": end,
                "epsilon": round(eps, 4),
                "loss": round(float(np.mean(losses)), 6) if losses else "",
                "td_error": round(float(np.mean(tds)), 6) if tds else "",
                "steps_per_s": round(actions / wall, 3) if wall > 0 else ""}

    def evaluate(self) -> dict:
        """The greedy policy on ``eval_scenes`` held-out difficult training scenes of
        ``eval_objects`` objects (the protocol's episode, :func:`policy.evaluation.protocol.run_episode`),
        its push phase ended by the simulator's separation check: the stop threshold is fitted
        to the trained nets afterwards (:mod:`policy.learning.stop_fit`), so the preset's level says nothing
        yet. score = separation success + grasp success - 1% per push."""
        from policy.evaluation.protocol import EvalConfig, run_episode

        cfg = self.config
        n = cfg.eval_objects
        protocol = EvalConfig(policy="dqn", objects=(n, n), scenes_per_n=cfg.eval_scenes,
                              seed=cfg.seed, stop="oracle", max_pushes=cfg.pushes_per_object * n,
                              grasps_per_object=cfg.grasps_per_object)
        env = self.envs["difficult"]
        rows = [run_episode(env, self.policy, protocol, n, HELD_OUT + k)
                for k in range(cfg.eval_scenes)]
        success = float(np.mean([r["success"] for r in rows]))
        pushes = float(np.mean([r["pushes"] for r in rows]))
        attempts = sum(r["grasp_attempts"] for r in rows)
        grasp = sum(r["grasped"] for r in rows) / attempts if attempts else 0.0
        return {"row": "eval", "step": self.state.step, "phase": KINDS[self.state.phase],
                "eval_success": round(success, 4), "eval_pushes": round(pushes, 3),
                "eval_grasp_success": round(grasp, 4),
                "eval_score": round(success + grasp - 0.01 * pushes, 4)}

    # --- checkpoints ------------------------------------------------------------------------

    def save(self, path: Path, full: bool = True) -> None:
        """``last.pt`` (``full``: everything to resume) or ``best.pt`` (config and nets)."""
        if not full:
            save_checkpoint(path, self.config, self.nets)
            return
        s = self.state
        save_checkpoint(
            path, self.config, self.nets,
            targets={k: t.state_dict() for k, t in self.targets.items()},
            optimizers={k: o.state_dict() for k, o in self.optimizers.items()},
            replay=self.replay.state_dict(),
            run={"step": s.step, "phase": s.phase, "phase_step": s.phase_step,
                 "episode": s.episode, "updates": dict(s.updates), "best": dict(s.best),
                 "next_checkpoint": s.next_checkpoint, "next_eval": s.next_eval},
            rows=s.rows, rng=self.rng.bit_generator.state, torch_rng=torch.get_rng_state(),
            **({"averages": {k: a.state_dict() for k, a in self.averages.items()}}
               if self.averages else {}))

    def save_best(self) -> None:
        """``best.pt``: each net as it was at its own phase's best held-out evaluation (a net
        not yet evaluated in its phase: as it is now)."""
        save_checkpoint(self.out / "best.pt", self.config,
                        {k: self.best_nets.get(k, self.nets[k]) for k in KINDS})

    def restore(self, state: dict) -> None:
        """Continue from a full checkpoint dict (:meth:`save`), under this trainer's config
        (the run's own, or larger budgets: :func:`resume_refusal`; ValueError otherwise)."""
        refusal = resume_refusal(from_dict(TrainConfig, state["config"]), state["run"],
                                 self.config)
        if refusal:
            raise ValueError(f"the run in {self.out} {refusal}")
        for k in KINDS:
            self.nets[k].load_state_dict(state["nets"][k])
            self.targets[k].load_state_dict(state["targets"][k])
            self.optimizers[k].load_state_dict(state["optimizers"][k])
            if self.averages:
                self.averages[k].load_state_dict(state["averages"][k])
        self.replay.load_state_dict(state["replay"])
        run = state["run"]
        self.state = RunState(step=run["step"], phase=run["phase"], phase_step=run["phase_step"],
                              episode=run["episode"], updates=dict(run["updates"]),
                              best=_best_scores(run["best"]), next_checkpoint=run["next_checkpoint"],
                              next_eval=run["next_eval"], rows=list(state["rows"]))
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        best = self.out / "best.pt"
        if best.is_file():           # the best nets so far, for the next best.pt
            saved = read_checkpoint(best)["nets"]
            self.best_nets = {k: saved[k] for k in KINDS if self.state.best[k] > -math.inf}

    def write_outputs(self) -> None:
        write_csv(self.out / "metrics.csv", self.state.rows, METRIC_FIELDS)
        plot_curves(self.state.rows, self.out / "curves.png")

    # --- the loop ---------------------------------------------------------------------------

    def run(self, progress: bool = True, stop_after: int | None = None) -> RunState:
        """Train to the end of both phases (from wherever the state is). ``stop_after``: return
        right after the first checkpoint at or past that many steps, as a killed run would
        leave it (for tests)."""
        from tqdm import tqdm

        cfg, s = self.config, self.state
        total = sum(phase_steps(cfg, k) for k in KINDS)
        bar = tqdm(total=total, initial=s.step, unit="step", disable=not progress,
                   desc="policy-train", dynamic_ncols=True)
        try:
            while s.phase < len(KINDS):
                kind = KINDS[s.phase]
                if s.phase_step >= phase_steps(cfg, kind):
                    if not any(phase_steps(cfg, k) for k in KINDS[s.phase + 1:]):
                        break           # done: the last phase keeps its replay and count
                    s.phase, s.phase_step = s.phase + 1, 0
                    self.replay = PrioritizedReplay(cfg.preset.replay)   # one buffer per net
                    continue
                before = s.step
                row = self.episode(kind)
                s.rows.append(row)
                bar.update(s.step - before)
                bar.set_postfix(phase=kind, ret=row["return"], eps=row["epsilon"],
                                success=f"{recent_success(s.rows, kind):.2f}", refresh=False)
                if s.step >= s.next_eval:
                    ev = self.evaluate()
                    s.rows.append(ev)
                    s.next_eval = s.step + cfg.eval_every
                    score = (ev["eval_success"] - 0.01 * ev["eval_pushes"] if kind == PUSH
                             else ev["eval_grasp_success"])
                    if score > s.best[kind]:
                        s.best[kind] = score
                        self.best_nets[kind] = copy.deepcopy(self.nets[kind].state_dict())
                        self.save_best()
                if s.step >= s.next_checkpoint:
                    s.next_checkpoint = s.step + cfg.checkpoint_every
                    self.checkpoint()
                    if stop_after is not None and s.step >= stop_after:
                        return s
            self.checkpoint()
        finally:
            bar.close()
        return s

    def checkpoint(self) -> None:
        self.save(self.out / "last.pt")
        if self.averages:         # the averaged nets, a checkpoint like best.pt
            save_checkpoint(self.out / "ema.pt", self.config,
                            {k: a.module for k, a in self.averages.items()})
        self.write_outputs()


def _best_scores(saved) -> dict:
    """RunState.best from a checkpoint's run entry (a float before the per-phase scores: the
    push phase's)."""
    if isinstance(saved, dict):
        return {k: float(saved.get(k, -math.inf)) for k in KINDS}
    return {PUSH: float(saved), GRASP: -math.inf}


def recent_success(rows: list[dict], kind: str, last: int = 10) -> float:
    """Push phase: the share of the last episodes that ended separated; grasp phase: objects
    lifted per grasp attempt over them."""
    rs = [r for r in rows if r["row"] == "episode" and r["phase"] == kind][-last:]
    if not rs:
        return 0.0
    if kind == PUSH:
        return float(np.mean([r["separated"] for r in rs]))
    return sum(r["grasped"] for r in rs) / max(1, sum(r["actions"] for r in rs))


def plot_curves(rows: list[dict], path: Path) -> None:
    """Pushes per push episode and grasp success per grasp episode against the phase's step
    (the paper's Figs. 9-10), with a :data:`policy.evaluation.curves.CURVE_WINDOW`-episode running
    mean."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, kind in zip(axes, (PUSH, GRASP)):
        x, y = curve_points(rows, kind)
        if len(x):
            ax.plot(x, y, ".", alpha=0.3)
            ax.plot(*running_mean(x, y), "-")
        ax.set_xlabel(f"{kind} training step")
        ax.set_ylabel(CURVE_LABELS[kind])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def train(config: TrainConfig, out: Path, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, push_reward_fn=None) -> Trainer:
    """Run (or with ``resume``, continue from ``out/last.pt``) a training run into ``out``."""
    Path(out).mkdir(parents=True, exist_ok=True)
    trainer = Trainer(config, out, push_reward_fn=push_reward_fn)
    try:
        if resume:
            trainer.restore(read_checkpoint(Path(out) / "last.pt"))
        trainer.run(progress, stop_after)
    finally:
        trainer.close()
    return trainer

