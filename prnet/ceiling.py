"""The label's observability ceiling: what an ideal reader of the maps gets right at a resolution.

CHID's label compares the separation score S before and after a push (S is the mean capped
clearance between the objects' collision geometry, chid.separation), and its margin, dS > 0.02,
is a change of the mean capped clearance of 0.4 mm (0.02 of the 2 cm cap): at n = 5 objects,
2 mm over all of them, under one 3.5 mm map pixel. A network sees the maps at its input
resolution, not the geometry, so part of the label cannot be read from its input.

:func:`measure` bounds that part with a reader that needs no learning. For N pairs of a CHID
file drawn at random, each segmentation map (instances known: the reader never merges touching
objects) is resampled to a side of ``size`` pixels (nearest pixel centre), each object's clearance
is read as its distance in pixels to the nearest pixel of another object, and the label is
predicted as S_after - S_before > margin with no object vanished, the file's own cap and margin
(the rule of bench/label_ceiling.py, there at the stored 224 px). Beside it, the naive depth
reading: objects as the connected components of the depth map, resampled alike, above 3 mm, so
touching objects merge. (Nearest samples for both: an area average, as the network's input is
made, blurs every gap of a pixel or two above the 3 mm threshold and merges nearly all objects,
which says nothing about what a learned reader could do.) The sides of interest follow from the presets (:func:`preset_sides`):
a preset that cuts a window of ``crop`` map pixels and resizes it to ``input_size`` sees the
whole map at ``224 * input_size / crop`` pixels.

The reader at a side is a ceiling for that input in one sense only: it is told the instances
and measures clearances exactly as the pixels give them; the physics noise floor
(chid.label_noise, bench/label_noise.py) bounds every reader from above independently of the
resolution. :func:`summarize` gives accuracy per side, per number of objects and per band of
|dS| (prnet.evaluate.SIZE_BINS); :func:`summary_of`, :func:`write_summary` and :func:`read_summary` keep it as JSON for
the model card (``prnet-export --ceiling``), :func:`plot` draws the curve.
"""
from __future__ import annotations

import json
import os

import numpy as np
from scipy import ndimage

from chid import schema
from chid.config import from_dict
from chid.files import read_json_keys
from chid.separation import separation_score
from chid.workspace import Workspace

OBJECT_HEIGHT_M = 0.003   # depth rule: a pixel higher than this above the table is an object
RULES = ("segmentation", "depth components")
SIZE_BANDS = (0.0, 0.01, 0.02, 0.06, 0.2, 1.0)   # |dS|, as prnet.evaluate.SIZE_BINS
# what the summary holds (write_summary) and the model card reads
SUMMARY_KEYS = ("command", "file", "pairs", "margin", "cap_m", "map_size", "resolution_m",
                "sides", "noise_ceiling")


def pixel_score(instances: np.ndarray, cap_px: float) -> tuple[float, int]:
    """(S, number of objects) of an instance map (0 = table, k > 0 = object k), clearances in px
    (adjacent pixels: 0), capped at ``cap_px``.

    Each object's distance transform runs on its bounding box grown by the cap and 2 pixels:
    another object beyond that box is farther than the cap, and the clearance is capped."""
    ids = [k for k in np.unique(instances) if k]
    pad = int(np.ceil(cap_px)) + 2
    boxes = ndimage.find_objects(instances)
    clearances = []
    for k in ids:
        rows, cols = boxes[k - 1]
        window = (slice(max(rows.start - pad, 0), rows.stop + pad),
                  slice(max(cols.start - pad, 0), cols.stop + pad))
        near = instances[window]
        others = (near > 0) & (near != k)
        if not others.any():
            clearances.append(cap_px)
            continue
        distance = ndimage.distance_transform_edt(~others)
        clearances.append(min(distance[near == k].min() - 1.0, cap_px))
    return separation_score(clearances, cap_px), len(ids)


def nearest_resample(seg: np.ndarray, side: int) -> np.ndarray:
    """(H, W) map -> (side, side), each output pixel the input pixel under its centre."""
    h, w = seg.shape
    rows = np.minimum(((np.arange(side) + 0.5) * h / side).astype(int), h - 1)
    cols = np.minimum(((np.arange(side) + 0.5) * w / side).astype(int), w - 1)
    return seg[np.ix_(rows, cols)]


def preset_sides(map_size: int = 224) -> dict[str, int]:
    """{preset name: the side at which its input sees the whole map}, from prnet.config.PRESETS
    (the window of ``crop`` map pixels resized to ``input_size``; the whole map when crop is 0)."""
    from prnet.config import PRESETS
    from prnet.model import PRNetConfig

    out = {}
    for name, fields in PRESETS.items():
        model = fields.get("model", PRNetConfig())
        out[name] = round(map_size * model.input_size / (model.crop or map_size))
    return out


def model_side(config, map_size: int = 224) -> int:
    """The side at which a model of ``config`` (a PRNetConfig) sees the whole map."""
    return round(map_size * config.input_size / (config.crop or map_size))


def measure(path: str | os.PathLike, sides: list[int], pairs: int = 2000, seed: int = 0) -> dict:
    """Both rules at every side in ``sides`` on ``pairs`` pairs of the CHID file ``path`` drawn
    with ``seed``: per-pair predictions, labels, n, dS and the file's cap, margin and workspace."""
    with schema.open_pairs(path) as f:
        config = json.loads(f.attrs["config"])
        workspace = from_dict(Workspace, json.loads(f.attrs["workspace"]))
        n = len(f["label"])
        rows = np.sort(np.random.default_rng(seed).choice(n, min(pairs, n), replace=False))
        cap_m, margin = config["label"]["clearance_cap"], config["label"]["margin"]
        label = f["label"][...][rows].astype(int)
        objects = f["scene/num_objects"][...][rows].astype(int)
        change = (f["separation/after"][...] - f["separation/before"][...])[rows].astype(float)
        scale = {w: f[f"{w}/depth"].attrs["scale_m"] for w in ("before", "after")}
        predicted = {(side, rule): np.zeros(len(rows), int) for side in sides for rule in RULES}
        for i, j in enumerate(rows):   # one pair at a time: fancy indexing of chunked maps is slow
            seg = {w: f[f"{w}/seg"][j] for w in ("before", "after")}
            depth = {w: f[f"{w}/depth"][j] * scale[w] for w in ("before", "after")}
            for side in sides:
                cap_px = cap_m / (workspace.resolution * workspace.size / side)
                maps = {w: {"segmentation": nearest_resample(seg[w], side),
                            "depth components": ndimage.label(
                                nearest_resample(depth[w], side) > OBJECT_HEIGHT_M)[0]}
                        for w in ("before", "after")}
                for rule in RULES:
                    (s_b, n_b), (s_a, n_a) = (pixel_score(maps[w][rule], cap_px)
                                              for w in ("before", "after"))
                    vanished = rule == "segmentation" and n_a < n_b
                    predicted[side, rule][i] = int(s_a - s_b > margin and not vanished)
    return {"sides": list(sides), "predicted": predicted, "label": label, "objects": objects,
            "change": change, "cap_m": cap_m, "margin": margin, "map_size": workspace.size,
            "resolution_m": workspace.resolution}


def _band_names() -> list[str]:
    e = SIZE_BANDS
    return [f"[{lo:.2f}, {hi:.2f}{']' if hi == e[-1] else ')'}" for lo, hi in zip(e[:-1], e[1:])]


def summarize(m: dict) -> list[dict]:
    """Per side: its pixel size (mm), and per rule the accuracy overall, by n and by |dS| band."""
    label, objects = m["label"], m["objects"]
    band = np.searchsorted(SIZE_BANDS[1:-1], np.abs(m["change"]), side="right")
    out = []
    for side in m["sides"]:
        row = {"side": side, "pixel_mm": m["resolution_m"] * m["map_size"] / side * 1e3,
               "rules": {}}
        for rule in RULES:
            right = m["predicted"][side, rule] == label
            row["rules"][rule] = {
                "accuracy": float(right.mean()),
                "by_n": {str(k): float(right[objects == k].mean()) for k in np.unique(objects)},
                "by_size": {name: float(right[band == b].mean())
                            for b, name in enumerate(_band_names()) if (band == b).any()}}
        out.append(row)
    return out


def summary_of(m: dict, command: str, file: str, noise_ceiling: float | None = None,
               png: str | None = None) -> dict:
    """The summary of the measurement ``m`` of the CHID file named ``file``: :func:`summarize`'s
    numbers, ``command`` (the line that measured it), the physics noise floor's accuracy ceiling
    (``noise_ceiling``, from a bench/label_noise.py summary) and ``png``, the curve's path if one
    was drawn."""
    counts = {str(k): int((m["objects"] == k).sum()) for k in np.unique(m["objects"])}
    return {"command": command, "file": file, "pairs": int(len(m["label"])),
            "pairs_by_n": counts, "margin": m["margin"], "cap_m": m["cap_m"],
            "map_size": m["map_size"], "resolution_m": m["resolution_m"],
            "sides": summarize(m), "noise_ceiling": noise_ceiling, "png": png}


def write_summary(path: str | os.PathLike, summary: dict) -> None:
    """Write a :func:`summary_of` to ``path`` (JSON, atomically)."""
    from chid.files import write_json

    write_json(path, summary)


def read_summary(path: str | os.PathLike) -> dict:
    """The summary that :func:`write_summary` wrote to ``path``; OSError when it cannot be read,
    ValueError when it is not JSON or lacks one of :data:`SUMMARY_KEYS`."""
    return read_json_keys(path, SUMMARY_KEYS,
                          f"{path}: not a ceiling summary of bench/label_ceiling.py --json")


def plot(summary: dict, path: str | os.PathLike, model: tuple[float, float] | None = None) -> None:
    """The ideal readers' accuracy against the input's pixel size, per n and overall, with the
    noise floor's ceiling, as a PNG at ``path``; ``model``: (pixel mm, accuracy) drawn as a point."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from chid.files import atomic_path

    rows = sorted(summary["sides"], key=lambda r: r["pixel_mm"])
    mm = [r["pixel_mm"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 5))
    seg = [r["rules"]["segmentation"] for r in rows]
    ax.plot(mm, [100 * s["accuracy"] for s in seg], "o-", color="k", lw=2,
            label="segmentation reader, all n")
    for k in sorted(seg[0]["by_n"], key=int):
        ax.plot(mm, [100 * s["by_n"].get(k, np.nan) for s in seg], "-", lw=0.8, alpha=0.7,
                label=f"n = {k}")
    ax.plot(mm, [100 * r["rules"]["depth components"]["accuracy"] for r in rows], "s--",
            color="tab:gray", label="depth components, all n")
    if summary.get("noise_ceiling") is not None:
        ax.axhline(100 * summary["noise_ceiling"], color="tab:red", ls=":",
                   label="physics noise floor's ceiling")
    if model is not None:
        ax.plot([model[0]], [100 * model[1]], "*", ms=12, color="tab:blue",
                label="the model (test split)")
    ax.set(xlabel="input pixel size (mm)", ylabel="labels right (%)",
           title=f"ideal readers of the maps, {summary['pairs']} pairs of {summary['file']}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.14))
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def ceiling_table(summary: dict) -> tuple[list[str], list[list]]:
    """(header, rows) of the ceiling per side: pixel size, each rule overall, the segmentation
    reader by n."""
    ns = sorted(summary["sides"][0]["rules"]["segmentation"]["by_n"], key=int)
    header = ["input side (whole map)", "pixel", "segmentation reader", "depth components",
              *(f"n = {k}" for k in ns)]
    rows = []
    for r in summary["sides"]:
        seg = r["rules"]["segmentation"]
        rows.append([f"{r['side']} px", f"{r['pixel_mm']:.2f} mm", f"{seg['accuracy']:.1%}",
                     f"{r['rules']['depth components']['accuracy']:.1%}",
                     *(f"{seg['by_n'][k]:.1%}" if k in seg["by_n"] else "-" for k in ns)])
    return header, rows


def nearest_side(summary: dict, side: int) -> dict:
    """The summary's row whose side is closest to ``side``."""
    return min(summary["sides"], key=lambda r: abs(r["side"] - side))


def card_section(summary: dict, model_config: dict, accuracy: float,
                 card_dir: str | os.PathLike) -> list[str]:
    """The model card's ceiling section: the table by side and n, the curve (linked relative to
    ``card_dir``, the card's folder) and how far the model's test ``accuracy`` lies below the
    segmentation reader at the side its input sees the map at (``model_config``: the
    checkpoint's PRNetConfig as a dict)."""
    from chid.files import markdown_table
    from prnet.model import PRNetConfig

    side = model_side(from_dict(PRNetConfig, model_config), summary["map_size"])
    row = nearest_side(summary, side)
    reader = row["rules"]["segmentation"]["accuracy"]
    noise = summary.get("noise_ceiling")
    header, rows = ceiling_table(summary)
    L = ["## The label's ceiling", "",
         "CHID's margin, dS > 0.02, is a change of the mean capped clearance of "
         f"{summary['margin'] * summary['cap_m'] * 1e3:.1f} mm: at n = 5 objects, "
         f"{5 * summary['margin'] * summary['cap_m'] * 1e3:.0f} mm over all of them, under one "
         f"{summary['resolution_m'] * 1e3:.1f} mm map pixel. How much of the label the maps show "
         f"at an input's resolution, read without learning on {summary['pairs']} pairs of "
         f"`{summary['file']}` (`prnet.ceiling`): the segmentation reader knows the instances and "
         "reads each clearance in pixels of the resampled segmentation map; the depth components "
         "are the connected depth blobs above 3 mm, where touching objects merge.", ""]
    L += markdown_table(header, rows)
    L += ["", f"This model sees the map at {side} px (its {model_config.get('crop') or 'whole'} "
          f"{'px window' if model_config.get('crop') else 'map'} at {model_config.get('input_size')} "
          f"px, {row['pixel_mm']:.2f} mm pixels): there the segmentation reader gets "
          f"{reader:.1%} right, and the model's {accuracy:.1%} on the test split is "
          f"{100 * (reader - accuracy):.1f} points below it."
          + (f" The physics noise floor (`bench/label_noise.py`: labels that flip when the push "
             f"is repeated 0.5 mm or 0.5 degrees off) caps every reader at {noise:.1%}."
             if noise is not None else "")]
    if summary.get("png"):
        link = os.path.relpath(os.path.abspath(summary["png"]), os.path.abspath(card_dir))
        L += ["", f"![Ideal readers' accuracy against the input's pixel size]({link})"]
    L += ["", f"Measured by `{summary['command']}`.", ""]
    return L
