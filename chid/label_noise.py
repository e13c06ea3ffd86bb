"""The label noise floor: how often a push's label flips under sub-millimetre changes of the push.

For N pairs of a CHID file (drawn at random), :func:`measure` rebuilds each pair's scene from
its stored seed as ``chid-generate`` built it (``chid.generate.simulate_shard``:
``sample_scene`` from ``default_rng(scene/seed)``, then the chain of pushes drawn by
``push_candidates`` from the same generator, each on the segmentation map observed before it) up
to push ``scene/push_index``. The replayed before state must equal the stored one (object poses,
bit for bit), and an unperturbed repeat of the stored push must give the stored label; pairs
that fail either are counted and left out. Then the push is repeated K times from a fresh
reload, each time either with its start moved :data:`SHIFT_M` in a random direction or with its
heading turned by +-:data:`TURN_RAD` (even odds), and relabelled by chid's rule (the file's
margin). A repeat whose start is blocked or whose scene does not come to rest is not counted.

:func:`summarize` gives the flip rate (repeats whose label differs from the stored one), the
flip rate and the share of pairs by the distance |dS - margin| of the stored change of the
separation score from the margin, the pairs that never flip, and the implied accuracy ceiling
of any classifier: 1 - the mean over pairs of the minority label's share of its K repeats.

The summary is a JSON file (:func:`write_summary`, :func:`read_summary`, its keys
:data:`SUMMARY_KEYS`), which ``chid-card --label-noise`` puts into the dataset card's labelling
section; ``bench/label_noise.py`` is the command that measures and writes it. The simulation is
imported only to measure, so that reading a summary loads no PyBullet.
"""
from __future__ import annotations

import os

import numpy as np

from chid import schema
from chid.config import GenerateConfig
from chid.files import atomic_path, read_json_keys, write_json
from chid.push import direction_angle, push_candidates
from chid.scenes import sample_scene
from chid.separation import nearest_clearance, push_label, separation_score

SHIFT_M = 0.0005                     # start moved this far, in a random direction
TURN_RAD = np.radians(0.5)           # or the heading turned by +- this
MARGIN_BINS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 1.0)   # |dS - margin|

# what the summary holds (write_summary) and chid-card's label-noise section reads
SUMMARY_KEYS = ("command", "file", "shift_m", "turn_deg", "pairs", "repeats", "flips",
                "never_flip", "ceiling", "bins")


# --- the measurement --------------------------------------------------------------------------

def before_push(sim, config: GenerateConfig, catalogue, seed: int, k: int):
    """Rebuild scene ``seed`` in ``sim`` (a :class:`chid.sim.Simulation`) and replay its chain to
    the state before push ``k``, as ``chid.generate.simulate_shard`` made it; the SceneState
    then, or None if the replay fails."""
    from chid.observation import SceneObserver

    rng = np.random.default_rng(seed)
    spec = sample_scene(rng, catalogue, config.split, config.scene, config.workspace.center)
    if not sim.load_scene(spec, catalogue):
        return None
    scene = SceneObserver(sim, spec, catalogue, config.workspace, config.label,
                          config.scene.objects_max)
    before = scene.observe()
    for _ in range(k):
        outcome = None
        for push in push_candidates(rng, before.maps.seg, config.workspace, config.push):
            outcome = sim.push(push.start, float(direction_angle(push.direction)), push.length)
            if outcome != "blocked":
                break
        if outcome != "done":
            return None
        before = scene.observe()
    return before


def label_of_push(sim, config: GenerateConfig, s_before: float, start, angle: float,
                  length: float) -> int | None:
    """Push (start: robot-frame xy in m, angle: rad, length: m), then the label by chid's rule
    against the separation score ``s_before``; None if the start is blocked or the scene keeps
    moving."""
    if sim.push(start, angle, length) != "done":
        return None
    cap = config.label.clearance_cap
    s_after = separation_score(nearest_clearance(sim.distances(cap), cap), cap)
    return int(push_label(s_before, s_after, sim.out_of_workspace().any(), config.label.margin))


def measure(path: str | os.PathLike, pairs: int, repeats: int, seed: int) -> dict:
    """Per measured pair of the CHID file ``path``: its stored label, |dS - margin| and the
    labels of its ``repeats`` perturbed repeats (``pairs`` pairs drawn with ``seed``); and the
    counts of pairs and repeats left out."""
    from chid.generate import file_catalogue
    from chid.sim import Simulation

    rng = np.random.default_rng(seed)
    with schema.open_pairs(path) as f:
        config = GenerateConfig.from_json(f.attrs["config"])
        a = {name: f[name][...] for name in ("label", "scene/seed", "scene/push_index", "push/start",
                                              "push/direction", "push/length", "objects/pose_before",
                                              "separation/before", "separation/after")}
    n = len(a["label"])
    rows = np.sort(rng.choice(n, min(pairs, n), replace=False))
    catalogue = file_catalogue(config)
    sim = Simulation(config.workspace, config.physics)
    out = {"distance": [], "label": [], "repeats": [], "not_reproduced": 0, "label_differs": 0,
           "void_repeats": 0}
    try:
        for i in rows:
            seed_i, k = int(a["scene/seed"][i]), int(a["scene/push_index"][i])
            start, length = a["push/start"][i].astype(float), float(a["push/length"][i])
            angle = float(direction_angle(int(a["push/direction"][i])))
            state = before_push(sim, config, catalogue, seed_i, k)
            if state is None or not np.array_equal(state.pose, a["objects/pose_before"][i],
                                                   equal_nan=True):
                out["not_reproduced"] += 1
                continue
            if label_of_push(sim, config, state.score, start, angle, length) != a["label"][i]:
                out["label_differs"] += 1
                continue
            labels = []
            for _ in range(repeats):
                if rng.random() < 0.5:
                    t = rng.uniform(0, 2 * np.pi)
                    s, th = start + SHIFT_M * np.array([np.cos(t), np.sin(t)]), angle
                else:
                    s, th = start, angle + TURN_RAD * rng.choice((-1.0, 1.0))
                state = before_push(sim, config, catalogue, seed_i, k)
                label = label_of_push(sim, config, state.score, s, th, length)
                if label is None:
                    out["void_repeats"] += 1
                else:
                    labels.append(label)
            if labels:
                ds = float(a["separation/after"][i]) - float(a["separation/before"][i])
                out["distance"].append(abs(ds - config.label.margin))
                out["label"].append(int(a["label"][i]))
                out["repeats"].append(np.array(labels))
    finally:
        sim.close()
    out["drawn"], out["file_pairs"] = len(rows), n
    return out


# --- the summary --------------------------------------------------------------------------------

def bin_names(edges) -> list[str]:
    """"[lo, hi)" for each pair of neighbouring ``edges``, the last bin closed: "[lo, hi]"."""
    return [f"[{lo:.2f}, {hi:.2f}{']' if hi == edges[-1] else ')'}"
            for lo, hi in zip(edges[:-1], edges[1:])]


def summarize(m: dict) -> dict:
    """Flip rates overall and by |dS - margin| bin (:data:`MARGIN_BINS`), the pairs that never
    flip, and the implied ceiling, of what :func:`measure` returned (at least one pair)."""
    label, distance = np.array(m["label"]), np.array(m["distance"])
    flips = np.array([int((r != y).sum()) for r, y in zip(m["repeats"], label)])
    counts = np.array([len(r) for r in m["repeats"]])
    ones = np.array([int(r.sum()) for r in m["repeats"]])
    minority = np.minimum(ones, counts - ones) / counts
    codes = np.searchsorted(MARGIN_BINS[1:-1], distance, side="right")
    bins = [{"bin": name, "pairs": int((codes == b).sum()), "repeats": int(counts[codes == b].sum()),
             "flips": int(flips[codes == b].sum())} for b, name in enumerate(bin_names(MARGIN_BINS))]
    return {"pairs": len(label), "repeats": int(counts.sum()), "flips": int(flips.sum()),
            "never_flip": int((flips == 0).sum()), "ceiling": float(1 - minority.mean()), "bins": bins}


def write_summary(path: str | os.PathLike, m: dict, command: str, file: str,
                  png: str | None = None) -> dict:
    """Write the summary of the measurement ``m`` of the CHID file named ``file`` to ``path``
    (JSON, atomically): :func:`summarize`'s numbers, the perturbations, ``command`` (the command
    line that measured it) and ``png``, the path of its figure if one was drawn. Returns it."""
    summary = {"command": command, "file": file, "shift_m": SHIFT_M,
               "turn_deg": float(np.degrees(TURN_RAD)), "drawn": m["drawn"], "png": png,
               **summarize(m)}
    write_json(path, summary)
    return summary


def read_summary(path: str | os.PathLike) -> dict:
    """The summary that :func:`write_summary` wrote to ``path``; OSError when it cannot be read,
    ValueError when it is not JSON or lacks one of :data:`SUMMARY_KEYS`."""
    return read_json_keys(path, SUMMARY_KEYS,
                          "not a label-noise summary of bench/label_noise.py --json")


def plot(s: dict, path: str | os.PathLike) -> None:
    """The flip rate per |dS - margin| bin of the summary ``s``, as a PNG at ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [b for b in s["bins"] if b["repeats"]]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    x = np.arange(len(rows))
    ax.bar(x, [100 * b["flips"] / b["repeats"] for b in rows], color="tab:red")
    for xi, b in zip(x, rows):
        ax.text(xi, 100 * b["flips"] / b["repeats"], f"{b['pairs']} pairs", ha="center",
                va="bottom", fontsize=7)
    ax.set_xticks(x, [b["bin"] for b in rows], rotation=20, fontsize=8)
    ax.set(xlabel="|dS - margin| of the stored pair", ylabel="labels flipped (% of repeats)",
           title=f"0.5 mm / 0.5 deg perturbations: {100 * s['flips'] / max(s['repeats'], 1):.1f}% flip")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
