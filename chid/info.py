"""What a CHID file holds, in numbers: the summary behind ``chid-info`` and the dataset card.

Everything is computed from the file itself: the per-pair metadata (:func:`chid.pair_metadata`,
small arrays only, never the maps) and the root attributes.
"""
from __future__ import annotations

import json
import os

from chid import schema
from chid.metadata import pair_metadata


def summarize(path: str | os.PathLike) -> dict:
    """A JSON-able summary of one CHID file.

    Keys: ``file``, ``bytes``, ``bytes_per_pair``, ``format``, ``schema_version``, ``split``,
    ``pairs``, ``scenes`` (distinct scene ids), ``labels`` ({"separation", "aggregation"}: pair
    counts), ``separation_share``, ``out_of_workspace``, ``num_objects``, ``difficulty``,
    ``push_index`` ({value: pairs}), ``kinds`` ({kind: {"pairs": pairs whose scene holds the
    kind, "objects": object instances over those pairs}}, the kinds that occur, in the file's
    kind order), ``catalogue_kinds`` (how many kinds the file's
    catalogue has, in both splits), ``score`` (mean separation score before and after, mean rise), ``config`` (the
    generator config, a dict), ``stats`` (the generator's counts), ``software`` ({package:
    version} that made the pairs) and ``checksums`` (the stored per-dataset checksums); the last
    two are ``None`` when the file has none.
    """
    path = os.fspath(path)
    with schema.open_pairs(path) as f:
        attrs = {k: f.attrs[k] for k in f.attrs}
    meta = pair_metadata(path)
    n = len(meta)
    size = os.path.getsize(path)
    separations = int(meta["label"].sum())
    objects = meta["kinds"].explode().value_counts()
    pairs_with = meta["kinds"].map(set).explode().value_counts()
    # The kinds that occur, in the file's kind order (the catalogue's); absent kinds are left out.
    kinds = {name: {"pairs": int(pairs_with[name]), "objects": int(objects[name])}
             for name in json.loads(attrs["kinds"]) if name in objects.index}
    rise = meta["separation_after"] - meta["separation_before"]
    return {
        "file": path,
        "bytes": size,
        "bytes_per_pair": size / max(n, 1),
        "format": str(attrs["format"]),
        "schema_version": int(attrs["schema_version"]),
        "split": str(attrs["split"]),
        "pairs": n,
        "scenes": int(meta["scene_id"].nunique()),
        "labels": {"separation": separations, "aggregation": n - separations},
        "separation_share": separations / max(n, 1),
        "out_of_workspace": int(meta["separation_out_of_workspace"].sum()),
        "num_objects": _counts(meta["scene_num_objects"]),
        "difficulty": {str(k): int(v) for k, v in
                       meta["difficulty"].value_counts(sort=False).items()},
        "push_index": _counts(meta["scene_push_index"]),
        "kinds": kinds,
        "catalogue_kinds": len(json.loads(attrs["kinds"])),
        "score": {"before_mean": float(meta["separation_before"].mean()),
                  "after_mean": float(meta["separation_after"].mean()),
                  "rise_mean": float(rise.mean())},
        "config": json.loads(attrs["config"]),
        "stats": json.loads(attrs.get("stats", "{}")),
        "software": (json.loads(attrs[schema.SOFTWARE_ATTR])
                     if schema.SOFTWARE_ATTR in attrs else None),
        "checksums": (json.loads(attrs[schema.CHECKSUMS_ATTR])
                      if schema.CHECKSUMS_ATTR in attrs else None),
    }


def _counts(column) -> dict[str, int]:
    return {str(k): int(v) for k, v in column.value_counts().sort_index().items()}


def _share(count: int, total: int) -> str:
    return f"{count} ({count / max(total, 1):.1%})"


def format_summary(s: dict) -> str:
    """The one-screen text of ``chid-info`` for a :func:`summarize` result."""
    n, cfg, st = s["pairs"], s["config"], s["stats"]
    scene = cfg["scene"]
    lines = [
        f"{s['file']}: CHID schema {s['schema_version']}, {s['split']} split, "
        f"{s['bytes'] / 1e6:.1f} MB ({s['bytes_per_pair'] / 1e3:.1f} KB per pair)",
        f"pairs       {n} from {s['scenes']} scenes",
        f"labels      separation (1) {_share(s['labels']['separation'], n)}, aggregation (0) "
        f"{_share(s['labels']['aggregation'], n)}; {s['out_of_workspace']} pushed an object "
        f"out of the workspace",
        "objects     " + ", ".join(f"{k}: {_share(v, n)}" for k, v in s["num_objects"].items()),
        "difficulty  " + ", ".join(f"{k}: {_share(v, n)}" for k, v in s["difficulty"].items()),
        "push index  " + ", ".join(f"{k}: {v}" for k, v in s["push_index"].items()),
        f"score S     before {s['score']['before_mean']:.3f}, after {s['score']['after_mean']:.3f}"
        f" (mean rise {s['score']['rise_mean']:+.3f}; label 1 needs > {cfg['label']['margin']})",
        "kinds       pairs holding each kind:",
    ]
    items = [f"{k} {v['pairs']}" for k, v in s["kinds"].items()]
    lines += ["            " + ", ".join(items[i:i + 5]) for i in range(0, len(items), 5)]
    lines += [
        f"generator   seed {cfg['seed']}, {cfg['pairs']} pairs in shards of {cfg['shard_size']}, "
        f"{cfg['pushes_per_scene']} pushes per scene, {scene['objects_min']}-{scene['objects_max']} "
        f"objects, {scene['difficulty']} (easy share {scene['easy_share']}), push "
        f"{cfg['push']['length']} m, clearance cap {cfg['label']['clearance_cap']} m, catalogue "
        f"{cfg['catalogue'] or 'built-in'}",
        f"rejected    {st.get('rejected_scenes', '?')} scenes, {st.get('rejected_pushes', '?')} "
        f"pushes, {st.get('blocked_starts', '?')} blocked pusher starts (all resampled)",
        "software    " + (", ".join(f"{k} {v}" for k, v in s["software"].items())
                          if s["software"] else "not recorded (made before chid recorded it)"),
        "checksums   " + (f"stored for {len(s['checksums'])} datasets" if s["checksums"]
                          else "none stored (chid.schema.add_checksums adds them)"),
    ]
    return "\n".join(lines)
