"""The per-pair metadata of a CHID file as a pandas table, without torch: what chid-info,
chid-show and the benchmarks read, and what :class:`chid.PushPairs` filters on."""
from __future__ import annotations

import json
import os

import numpy as np
import pandas as pd

from chid import schema
from chid.config import DIFFICULTIES

_META_FIELDS = ("label", "scene/id", "scene/seed", "scene/push_index", "scene/num_objects",
                "scene/difficulty", "push/direction", "push/length", "separation/before",
                "separation/after", "separation/out_of_workspace")


def pair_metadata(path: str | os.PathLike) -> pd.DataFrame:
    """One row per pair: label, scene, push and separation fields, and the scene's object kinds.

    Reads only the small per-pair arrays, never the maps. Columns use ``_`` for ``/``;
    ``difficulty`` is "easy"/"difficult"; ``kinds`` is a tuple of object-kind names.
    """
    with schema.open_pairs(path) as f:
        cols = {name.replace("/", "_"): f[name][...] for name in _META_FIELDS}
        start = f["push/start"][...]
        names = json.loads(f.attrs["kinds"])
        kinds = f["objects/kind"][...]
    df = pd.DataFrame(cols)
    df.insert(0, "pair", np.arange(len(df)))
    df["push_start_x"], df["push_start_y"] = start[:, 0], start[:, 1]
    df["difficulty"] = pd.Categorical.from_codes(df.pop("scene_difficulty"), DIFFICULTIES)
    df["kinds"] = [tuple(names[k] for k in row if k >= 0) for row in kinds]
    return df


def separation_change(frame: pd.DataFrame) -> np.ndarray:
    """(N,) float32 dS = S_after - S_before of :func:`pair_metadata` rows, computed in float32:
    what ``chid.PushPairs(delta=True)`` serves and the dS head learns."""
    return (frame["separation_after"].to_numpy(np.float32)
            - frame["separation_before"].to_numpy(np.float32))
