"""Pictures of CHID pairs in the style of the paper's Fig. 7: the grid behind ``chid-show``.

Each pair is a cell: the depth-state-map before and after the push (one colour scale for the
whole figure), optionally the color-state-maps under them, the push drawn as an arrow from its
start along its direction for its length, and the label and the rise of the separation score
written under it. Maps are shown as stored: rows run along +y (downwards in the picture),
columns along +x.
"""
from __future__ import annotations

import json
import os

import numpy as np

from chid import schema
from chid.config import from_dict
from chid.files import atomic_path
from chid.metadata import pair_metadata
from chid.push import direction_angle
from chid.workspace import Workspace

PAIRS_PER_ROW = 4
PANEL_IN = 1.9          # inches per map panel
TEXT_IN = 0.42          # inches of text under each pair
HEADER_IN = 0.75        # inches of title and colour bar above the grid
ZOOM_PAD_PX = 14        # pixels kept around the objects and the arrow when zooming in
ZOOM_MIN_PX = 90        # smallest zoomed square, in pixels
DPI = 80
LABEL_NAMES = {0: "aggregation (0)", 1: "separation (1)"}
LABEL_COLORS = {0: "#b2182b", 1: "#1b7837"}


def choose_pairs(labels: np.ndarray, n: int, label: int | None = None, seed: int = 0) -> np.ndarray:
    """Sorted indices of ``n`` pairs drawn without replacement, of ``label`` only when given."""
    pool = np.flatnonzero(labels == label) if label is not None else np.arange(len(labels))
    if pool.size == 0:
        raise ValueError(f"the file has no pairs with label {label}")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(pool, size=min(n, pool.size), replace=False))


def figure_size(n: int, color: bool = False) -> tuple[float, float]:
    """(width, height) in inches of the grid for ``n`` pairs."""
    cols = min(n, PAIRS_PER_ROW)
    rows = -(-n // PAIRS_PER_ROW)
    panel_rows = 2 if color else 1
    return cols * 2 * PANEL_IN, rows * (panel_rows * PANEL_IN + TEXT_IN) + HEADER_IN


def zoom_window(heights: list[np.ndarray], points: list[tuple[float, float]], size: int):
    """(col_lo, col_hi, row_lo, row_hi): a square around all objects and points, inside the map.

    ``heights``: (S, S) maps in meters; ``points``: (col, row) pixels that must stay visible.
    """
    occupied = np.logical_or.reduce([h > 0 for h in heights])
    rows, cols = np.nonzero(occupied)
    cs = np.r_[cols, [p[0] for p in points]]
    rs = np.r_[rows, [p[1] for p in points]]
    side = max(cs.max() - cs.min(), rs.max() - rs.min()) + 2 * ZOOM_PAD_PX
    side = int(min(max(side, ZOOM_MIN_PX), size))
    c0 = int(np.clip((cs.min() + cs.max() - side) / 2, 0, size - side))
    r0 = int(np.clip((rs.min() + rs.max() - side) / 2, 0, size - side))
    return c0 - 0.5, c0 + side - 0.5, r0 - 0.5, r0 + side - 0.5


def push_arrow_px(start_xy, direction: int, length_m: float, workspace: Workspace):
    """(col, row) of the arrow's start and (dcol, drow) of its length, in map pixels.

    ``start_xy``: robot-frame (x, y) in meters; ``direction``: index k, heading k * 22.5 deg from
    +x towards +y; columns run along +x and rows along +y, so the heading keeps its sign.
    """
    row, col = workspace.world_to_pixel(np.asarray(start_xy, float))
    angle = float(direction_angle(direction))
    steps = length_m / workspace.resolution
    return (float(col), float(row)), (steps * np.cos(angle), steps * np.sin(angle))


def show_pairs(path: str | os.PathLike, out: str | os.PathLike, n: int = 16,
               label: int | None = None, seed: int = 0, color: bool = False) -> np.ndarray:
    """Draw ``n`` pairs of a CHID file into the PNG ``out`` (written atomically); return their indices.

    Reads the label metadata of all pairs and the maps of the chosen pairs only.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = pair_metadata(path)
    chosen = choose_pairs(meta["label"].to_numpy(), n, label, seed)
    with schema.open_pairs(path) as f:
        workspace = from_dict(Workspace, json.loads(f.attrs["workspace"]))
        scale = float(f["before/depth"].attrs["scale_m"])
        # One pair at a time: h5py's fancy indexing of chunked maps is ~20x slower here.
        maps = {name: np.stack([f[name][i] for i in chosen]) for name in
                ("before/depth", "after/depth") + (("before/color", "after/color") if color else ())}
        start, length = f["push/start"][chosen], f["push/length"][chosen]
    heights = {k: v * scale for k, v in maps.items() if k.endswith("depth")}
    top = max(0.05, float(max(h.max() for h in heights.values())))
    # The bare table (height 0, masked) in light grey, objects in colour.
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#e8e8e8")

    n = len(chosen)
    width, height = figure_size(n, color)
    fig = plt.figure(figsize=(width, height), dpi=DPI)
    panel_rows = 2 if color else 1
    cell_h = panel_rows * PANEL_IN + TEXT_IN
    image = None
    for j, i in enumerate(chosen):
        row, col = divmod(j, PAIRS_PER_ROW)
        m = meta.iloc[i]
        (c0, r0), (dc, dr) = push_arrow_px(start[j], int(m["push_direction"]), float(length[j]),
                                           workspace)
        window = zoom_window([heights["before/depth"][j], heights["after/depth"][j]],
                             [(c0, r0), (c0 + dc, r0 + dr)], workspace.size)
        for side, when in enumerate(("before", "after")):
            for r, kind in enumerate(("depth", "color")[:panel_rows]):
                left = (col * 2 + side) * PANEL_IN / width
                bottom = 1 - (HEADER_IN + row * cell_h + (r + 1) * PANEL_IN) / height
                ax = fig.add_axes((left + 0.02 * PANEL_IN / width, bottom,
                                   0.96 * PANEL_IN / width, 0.96 * PANEL_IN / height))
                ax.set_xticks([])
                ax.set_yticks([])
                if kind == "depth":
                    h = heights[f"{when}/depth"][j]
                    image = ax.imshow(np.ma.masked_equal(h, 0), cmap=cmap, vmin=0, vmax=top,
                                      interpolation="nearest")
                else:
                    ax.imshow(maps[f"{when}/color"][j], interpolation="nearest")
                if when == "before":
                    ax.annotate("", xy=(c0 + dc, r0 + dr), xytext=(c0, r0),
                                arrowprops=dict(arrowstyle="-|>", color="#ff2020", lw=2,
                                                mutation_scale=14))
                    ax.plot([c0], [r0], "o", color="#ff2020", ms=4)
                ax.set_xlim(window[0], window[1])
                ax.set_ylim(window[3], window[2])
                if r == 0:
                    ax.set_title(when, fontsize=8, pad=2)
        y = 1 - (HEADER_IN + row * cell_h + panel_rows * PANEL_IN + 0.05) / height
        x = (col * 2 + 1) * PANEL_IN / width
        lab = int(m["label"])
        s0, s1 = float(m["separation_before"]), float(m["separation_after"])
        out_note = ", object left the table" if m["separation_out_of_workspace"] else ""
        fig.text(x, y, f"#{i}  {LABEL_NAMES[lab]}", ha="center", va="top", fontsize=9,
                 color=LABEL_COLORS[lab], weight="bold")
        fig.text(x, y - 0.18 / height, f"S {s0:.2f} → {s1:.2f} (ΔS {s1 - s0:+.3f}), {int(m['scene_num_objects'])} objects, "
                 f"{m['difficulty']}{out_note}", ha="center", va="top", fontsize=7.5)
    name = os.path.basename(os.fspath(path))
    fig.text(0.01, 1 - 0.12 / height, f"{name}: {n} pairs"
             + (f" with label {label}" if label is not None else "") + f" (seed {seed})\n"
             "depth-state-maps zoomed on the objects; red arrow = the push (start, direction, "
             "length); S = separation score before → after", fontsize=9, va="top", linespacing=1.5)
    cax = fig.add_axes((0.72, 1 - 0.3 / height, 0.26, 0.1 / height))
    bar = fig.colorbar(image, cax=cax, orientation="horizontal")
    bar.ax.tick_params(labelsize=7)
    bar.set_label("height (m)", fontsize=7, labelpad=1)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=DPI, format="png")
    finally:
        plt.close(fig)
    return chosen
