"""The model card of the shipped DQN policy (data_cards/dqn-cpu.md), written from the shipped
file alone (:mod:`policy.release.shipped`): YAML front matter with ``model-index`` metrics, the
commands that made it (the file records each: policy-train, policy-fit-stop, policy-eval and
policy-export, one chain when each reads the one before's output), the nets, how they were
trained (preset, reward weights, steps, wall time), the fitted stop, the evaluation on the
paper's protocol beside the paper's Tables I-II, and the limits. No timestamps: the same file
gives the same card.
"""
from __future__ import annotations

import dataclasses
import shlex
from pathlib import PurePath

from chid.card import to_yaml
from chid.config import from_dict
from chid.files import markdown_table
from policy.config import TRAIN_PRESETS, TrainConfig
from policy.task.actions import GRASP, PUSH
from policy.task.rewards import RewardConfig

INPUTS = ("--checkpoint", "--push-net", "--run", "--eval")    # the options a step reads


# The stop a recorded evaluation ran (policy-eval --stop), in the card's words; files exported
# before the stop was recorded were evaluated with their learned stop.
EVALUATION_STOPS = {"gaps": "the gap stop", "learned": "the file's own stop (above)",
                    "q": "the push Q threshold", "oracle": "the simulator's stop"}


def _pct(v: float) -> str:
    """A percentage to one decimal, whole ones without it (56.00000000000001 -> "56")."""
    v = round(float(v), 1)
    return f"{v:.0f}" if v.is_integer() else f"{v:.1f}"


def _share(v: float | None) -> str:
    return "none (no such states)" if v is None else f"{v:.1%}"


def _fixed_rewards(config: dict) -> str:
    """The push reward's two fixed values (section III-C), saying where they are not the paper's;
    checkpoints written before they were options carry the paper's."""
    paper = RewardConfig()
    values = (config.get("no_change_reward", paper.no_change),
              config.get("push_out_reward", paper.push_out))
    text = f"{values[0]:g} for a push that changes nothing, {values[1]:g} for a push-out"
    if values == (paper.no_change, paper.push_out):
        return text + " (the paper's)"
    return text + f" (the paper's: {paper.no_change:g}, {paper.push_out:g})"


def is_chain(commands: list[str]) -> bool:
    """Whether every command after the first reads only what the ones before it wrote: each of
    its :data:`INPUTS` an earlier command's ``--out``, or inside it."""
    outs = []
    for i, command in enumerate(commands):
        words = shlex.split(command)
        values = {w: words[k + 1] for k, w in enumerate(words[:-1]) if w.startswith("--")}
        inputs = [PurePath(v) for f, v in values.items() if f in INPUTS]
        if i and not (inputs and all(any(p == o or o in p.parents for o in outs)
                                     for p in inputs)):
            return False
        if "--out" in values:
            outs.append(PurePath(values["--out"]))
    return len(commands) > 1


def train_preset_name(config: dict) -> str | None:
    """The :data:`policy.config.TRAIN_PRESETS` name whose run ``config`` (a checkpoint's, as a
    dict) is, its fitted stop threshold aside; None for none."""
    try:
        run = from_dict(TrainConfig, config)
    except (ValueError, TypeError):
        return None
    for name, preset in TRAIN_PRESETS.items():
        dqn = dataclasses.replace(preset.preset.dqn, stop_q=run.preset.dqn.stop_q)
        if run == dataclasses.replace(preset, preset=dataclasses.replace(preset.preset, dqn=dqn)):
            return name
    return None


def model_card(state: dict, parameters: dict, command: str, paper: dict | None = None,
               curves: str | None = None) -> str:
    """Markdown of the shipped checkpoint dict ``state``; ``parameters``: {kind: parameter count};
    ``command``: the command that wrote the card; ``paper``: {n: (separation %, pushes mean,
    grasp %)} of the paper's Tables I-II for the rows beside ours; ``curves``: a relative link to
    the run's curves.png."""
    config = state["config"]
    qnet, dqn = config["preset"]["qnet"], config["preset"]["dqn"]
    evaluation = state.get("evaluation") or []
    training = state.get("training") or {}
    fit = state.get("stop_fit")
    name = (f"Action-PNet / Action-GNet ({config['preset_name']} preset, {qnet['trunk']} trunk, "
            f"{qnet['input_size']} px)")
    metrics = []
    for row in evaluation:
        metrics += [{"type": "separation_success", "value": row["separation_success_pct"],
                     "name": f"separation success within 2n pushes, n = {row['n']} (%)"},
                    {"type": "grasp_success", "value": row["grasp_success_pct"],
                     "name": f"grasp success, n = {row['n']} (%)"}]
    front = {"library_name": "pytorch", "license": "mit", "pipeline_tag": "robotics",
             "tags": ["robotics", "pushing", "grasping", "dqn", "chid"], "datasets": ["chid"],
             "model-index": [{"name": name, "results": [{
                 "task": {"type": "robotics", "name": "push apart, then grasp, tightly packed objects"},
                 "dataset": {"type": "chid", "name": "CHID test kinds, seeded difficult scenes"},
                 "metrics": metrics}]}]}
    refits, f = [], fit or {}             # the fits a --separation-refit replaced, oldest first
    while f.get("refit_of"):
        f = f["refit_of"]
        refits.insert(0, f)
    made = [c for c in (training.get("command"), *[r.get("command") for r in refits],
                        (fit or {}).get("command"),
                        state.get("evaluation_command"), command) if c]
    lines = ["---", to_yaml(front).rstrip(), "---", "", f"# {name}", "",
             "Made by one chain, each step reading the previous step's output:" if is_chain(made)
             else "Made by, in order:", "", "```bash", *made, "```", "",
             "Action-PNet and Action-GNet of the paper (section III-A): pixel-wise Q over 16 "
             "headings, computed by rotating the color- and depth-state-maps to each heading, "
             "running a fully convolutional net and rotating the Q map back. The policy acts by "
             "eq. (2), masked Q with PolicyNMS" + (" (on)" if config["nms"] else " (off)") + ", and "
             + ("stops pushing once the gaps it reads in the state maps give every object its "
                "room (below). " if state.get("gap_stop") else
                "stops pushing once SeparationNet judges the scene separated (below). "
                if state.get("separation_net") else
                "stops pushing when the Q of the push it chooses falls below its threshold. ")
             + "It reads the color- and depth-state-maps only, never the simulator's "
             "segmentation.", "",
             "## Nets", "",
             *markdown_table(["", "value"], [
                 ["trunk", f"{qnet['trunk']} {tuple(qnet['compact_channels'])}, strides "
                           f"{tuple(qnet['compact_strides'])}, head {qnet['head_channels']}"
                  if qnet["trunk"] == "compact" else qnet["trunk"]],
                 ["input", f"{qnet['input_size']} px color + depth (depth / "
                           f"{qnet['depth_range_m']} m), padded to the diagonal"],
                 ["parameters", ", ".join(f"{k} {v:,}" for k, v in parameters.items())],
                 ["headings", f"{qnet['rotations']} per net"]]), ""]
    push, grasp = training.get(PUSH, {}), training.get(GRASP, {})
    weights = training.get("prnet_weights") or {}
    preset = train_preset_name(config)
    lines += ["## Training", "",
              (f"`policy-train --preset {preset}`" if preset else
               f"`policy-train` with the {config['preset_name']} preset's nets, replay and update"
               + (" and the options of its command above" if training.get("command") else ""))
              + f" on chid's training kinds: n in "
              f"[{config['objects'][0]}, {config['objects'][1]}], easy scenes for the first "
              f"{config['easy_share']:.0%} of each phase, then difficult ones (section IV-A).", "",
              *markdown_table(["", "value"], [
                  ["push reward", config["reward"] + (f" (PR-Net weights sha256 "
                                                      f"`{weights['sha256'][:12]}...`)"
                                                      if weights.get("sha256") else "")
                   + f"; {_fixed_rewards(config)}"],
                  ["grasp reward", "eq. (9), G - lambda dTheta" if config["angle_reward"]
                   else "eq. (9) without the angle term"],
                  *[[f"{label} phase", f"{t['steps']:,} steps, {t['episodes']:,} episodes, "
                                       f"{t['episode_seconds'] / 60:.0f} min of episodes"]
                    for label, t in (("push", push), ("grasp", grasp)) if t],
                  ["optimizer", f"{dqn['optimizer']} lr {dqn['lr']:g}, weight decay "
                                f"{dqn['weight_decay']:g}, {dqn['batch_size']} transitions per step"],
                  ["DQN", f"gamma {dqn['gamma']}, TD target "
                          f"{'Double DQN' if dqn.get('double') else 'max of the target net'}, "
                          f"target sync every {dqn['target_update']} "
                          f"updates, epsilon {dqn['epsilon_start']} -> {dqn['epsilon_end']}, "
                          f"prioritized replay of {config['preset']['replay']['capacity']:,}"],
                  ["seed", str(config["seed"])]]), ""]
    if curves:
        lines += [f"![Pushes per episode and grasp success against training steps]({curves})", "",
                  "*The run's `curves.png` (policy-train writes it).*", ""]
    lines += ["## Stop", ""]
    separation, gaps = state.get("separation_net"), state.get("gap_stop")
    if gaps:
        lines += ["Pushing stops once every object's top-view gap to its neighbours and to the "
                  f"table's edge reaches {gaps['clearance'] * 100:.2f} cm, read from the color- "
                  "and depth-state-maps by `policy.task.gaps.read_gaps` (not in the paper: "
                  "[docs/differences.md](../docs/differences.md)): object pixels are the heights "
                  f"above {gaps['height_min'] * 1000:g} mm, split into regions where neighbours' "
                  f"colour directions differ by more than {gaps['chroma_deg']:g} degree or their "
                  f"heights step by {gaps['step_m'] * 100:g} cm, and each region's gap comes from "
                  "a distance transform. It reads geometry that every object has, so it needs no "
                  "fit to these nets or to the kinds they trained on; its values were chosen on "
                  "scenes of a fresh seed ([docs/policy.md](../docs/policy.md#the-gap-stop)).", ""]
    elif fit and separation:
        net = separation["config"]
        best = min(separation["history"], key=lambda r: r["val_loss"])
        inputs = "color- and depth-state-maps" if net.get("color", True) else "depth-state-maps"
        head = ("a logit per output cell of whether an object there is short of its 2 cm of "
                "room, learnt beside the scene's label from the simulator's segmentation, the "
                "scene's logit minus their max" if net.get("head") == "contact"
                else "global max and mean, one logit")
        held, folds = fit.get("held_kinds") or [], fit.get("folds") or []
        kinds = (f"training scenes without the kinds {', '.join(held)}" if held
                 else "training scenes")
        if fit.get("random_kinds"):
            kinds += (f", whose objects were also drawn from {fit['random_kinds']} randomised "
                      f"primitive kinds (`chid.catalogue.random_catalogue`, seed {fit['seed']})")
        fitted = (f"greedy push episodes on scenes of those {len(held)} kinds alone, kinds the "
                  f"net never saw" if held else
                  f"greedy push episodes in {len(folds)} folds over the training kinds, each "
                  f"fold's scenes of its kinds alone ({'; '.join(', '.join(g) for g in folds)}) "
                  f"judged by a net trained like this one but without them" if folds
                  else "other greedy push episodes")
        lines += ["Pushing stops once SeparationNet (not in the paper: "
                  "[docs/differences.md](../docs/differences.md)) judges the scene separated with "
                  + (f"p >= {separation['stop_p']:.4f}" if separation.get("window", 1) == 1 else
                     f"a mean p over the push phase's last {separation['window']} states of at "
                     f"least {separation['stop_p']:.4f}")
                  + f". It reads the {net['input_size']} px "
                  f"{inputs} (conv stages {tuple(net['channels'])}, strides "
                  f"{tuple(net['strides'])}, {head}) and was trained "
                  f"by `policy-fit-stop` on the {separation['states']:,} states "
                  f"({separation['separated_states']:,} separated) of this policy's greedy push "
                  f"episodes on {separation['scenes']} held-out {kinds}, labelled by the "
                  f"simulator; epoch {best['epoch']} of {len(separation['history'])} kept, "
                  f"validation accuracy {best['val_accuracy']:.1%}. The threshold was fitted to "
                  f"{fit['episodes']} {fitted}: replayed with that stop, "
                  f"{fit['success']:.0%} of them end separated within 2n pushes, after "
                  f"{fit['pushes_mean']:.2f} pushes on average; the simulator's stop would have "
                  f"{fit['oracle_success']:.0%}. Of their {fit['states']} states, the net calls "
                  f"{_share(fit['separated_recall'])} of the separated ones "
                  f"({fit['separated_states']}) separated and "
                  f"{_share(fit['unseparated_recall'])} of the others not "
                  "([docs/policy.md](../docs/policy.md#separationnet-a-stop-that-reads-the-scene) "
                  "compares it with the paper's stop on Action-PNet's Q, which this checkpoint "
                  f"keeps at {dqn['stop_q']:.4f}: `policy-eval --policy dqn --stop q` evaluates "
                  "that one).", ""]
        if refits:
            old = refits[-1]
            lines[-2] += (f" The net is the one the stop fit before it trained; "
                          f"`--separation-refit` fitted its threshold again (that fit's: p >= "
                          f"{1 - old['threshold']:.4f} over {old['window']} state"
                          f"{'s' if old['window'] > 1 else ''}).")
    elif fit:
        lines += [f"Pushing stops when the Q of the push the policy chooses (eq. 2, PolicyNMS "
                  f"included) is below {fit['threshold']:.4f}, "
                  f"fitted by `policy-fit-stop --stop q` to {fit['episodes']} greedy push episodes "
                  f"of the whole 2n-push budget on held-out training scenes: replayed with that "
                  f"stop, {fit['success']:.0%} of them end separated within 2n pushes, after "
                  f"{fit['pushes_mean']:.2f} pushes on average; the simulator's stop would have "
                  f"{fit['oracle_success']:.0%}. Of their {fit['states']} states, the separated "
                  f"ones ({fit['separated_states']}) fall below the threshold in "
                  f"{_share(fit['separated_recall'])} and the others stay above it in "
                  f"{_share(fit['unseparated_recall'])} "
                  "([docs/policy.md](../docs/policy.md#the-learned-stop) says why the fit weighs "
                  "episodes).", ""]
        if fit.get("push_net"):
            src = fit["push_net"]
            lines += [f"Action-PNet comes from the run's checkpoint `{src['checkpoint']}` (step "
                      f"{src['step']}), Action-GNet from the checkpoint the fit was given "
                      "([docs/policy.md](../docs/policy.md#the-shipped-policy) says why).", ""]
    else:
        lines += [f"The preset's threshold, {dqn['stop_q']}, not fitted to these nets.", ""]
    lines += ["## Evaluation", ""]
    if evaluation:
        ns = [row["n"] for row in evaluation]
        header = ["metric"] + [f"n = {n}" for n in ns]
        body = [["separation success, <= 2n pushes (%)"]
                + [_pct(r["separation_success_pct"]) for r in evaluation],
                ["pushes, mean +- std (ddof 0)"]
                + [f"{r['pushes_mean']:.2f} +- {r['pushes_std']:.2f}" for r in evaluation],
                ["grasp success, mean of the tests' ratios (%)"]
                + [f"{r['grasp_success_pct']:.1f}" for r in evaluation],
                ["episodes ended by a push-out"] + [str(r["push_outs"]) for r in evaluation]]
        if paper and all(n in paper for n in ns):
            body += [["paper: separation success (%)"] + [_pct(paper[n][0]) for n in ns],
                     ["paper: pushes, mean"] + [f"{paper[n][1]:.2f}" for n in ns],
                     ["paper: grasp success (%)"] + [_pct(paper[n][2]) for n in ns]]
        scenes = sorted({r["scenes"] for r in evaluation})
        lines += ["`policy-eval --policy dqn`: the paper's protocol "
                  f"(section IV-B) on seeded difficult scenes of test kinds, "
                  f"{'/'.join(map(str, scenes))} per n, "
                  + EVALUATION_STOPS.get(state.get("evaluation_stop"), "the learned stop")
                  + " "
                  "([docs/policy.md](../docs/policy.md#the-statistics) counts each statistic).", "",
                  *markdown_table(header, body), ""]
    else:
        lines += ["Not evaluated.", ""]
    lines += ["## Limits", "",
              "- Trained and evaluated in simulation only (PyBullet, chid's procedural household "
              "meshes); a real robot needs its own state maps at this resolution.",
              f"- {qnet['input_size']} px maps over the 0.784 m workspace: "
              f"{0.784 / qnet['input_size'] * 100:.1f} cm per pixel, so small gaps between "
              "objects are below what the nets see.",
              "- The push reward is PR-Net's judgement, with PR-Net's errors "
              "([its card](prnet-cpu.md)).",
              "- [docs/policy.md](../docs/policy.md#the-shipped-policy) compares this policy with "
              "the oracle stop and the scripted baselines, and says what would improve it.", ""]
    return "\n".join(lines)
