"""Checking a CHID file end to end: the checks behind ``chid-validate``.

Beyond what :func:`chid.schema.open_pairs` refuses (format, version, dataset shapes and dtypes),
:func:`validate` checks the root attributes against the stored generator config, the value
ranges of every per-pair field, that labels follow from the stored separation scores by the
label rule of the config, that scores follow from the stored clearances, the scene chains, that
no pair is stored twice, the stored checksums and (unless ``quick``) the ranges of the maps.
Every check runs; each failing check is one line naming how many pairs fail and the first few.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field

import numpy as np

from chid import schema
from chid.config import DIFFICULTIES, GenerateConfig
from chid.push import NUM_DIRECTIONS
from chid.separation import push_label

MAP_BLOCK = 256        # pairs per read when scanning maps
SHOW_PAIRS = 5         # pair indices named per failing check


@dataclass
class Report:
    """The outcome of :func:`validate`: the problems found (empty = valid) and what was checked."""

    path: str
    pairs: int = 0
    checks: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def check(self, bad, what: str) -> None:
        """Record a check; ``bad`` is a bool (the whole check fails) or a per-pair bool mask."""
        self.checks += 1
        bad = np.asarray(bad)
        if bad.ndim == 0:
            if bad:
                self.problems.append(what)
            return
        where = np.flatnonzero(bad)
        if where.size:
            first = ", ".join(str(i) for i in where[:SHOW_PAIRS])
            more = ", ..." if where.size > SHOW_PAIRS else ""
            self.problems.append(f"{what}: {where.size} pair{'s' * (where.size > 1)} "
                                 f"({first}{more})")


def validate(path: str | os.PathLike, quick: bool = False) -> Report:
    """Run every check on a CHID file. ``quick`` skips the scan of the depth and segmentation maps.

    Raises :class:`chid.schema.SchemaError` when the file cannot be read as a CHID file at all.
    """
    path = os.fspath(path)
    with schema.open_pairs(path) as f:
        report = Report(path, pairs=int(f.attrs["num_pairs"]))
        config = _check_attrs(f, report)
        if config is None:
            return report
        a = {fld.name: f[fld.name][...] for fld in schema.FIELDS if not fld.image}
        _check_pairs(a, config, len(json.loads(f.attrs["kinds"])), report)
        depth_digests = _check_checksums(f, report)
        _check_stored_maps(a, depth_digests, report)
        if not quick:
            out = a["separation/out_of_workspace"].astype(bool)
            footprints = int(f.attrs["schema_version"]) >= 2   # version 1: the origin rule
            _check_map_ranges(f, a["scene/num_objects"], out if footprints else None, config,
                              report)
    return report


def _check_attrs(f, report: Report) -> GenerateConfig | None:
    try:
        config = GenerateConfig.from_json(f.attrs["config"])
    except (ValueError, TypeError, KeyError) as e:
        report.check(True, f"root attribute config is not a valid generator config ({e})")
        return None
    n = report.pairs
    report.check(f.attrs["split"] != config.split,
                 f"root attribute split {f.attrs['split']!r} but the config says {config.split!r}")
    report.check(n != config.pairs, f"num_pairs {n} but the config asks for {config.pairs}")
    report.check(f.attrs["workspace"] != config.workspace.to_json(),
                 "root attribute workspace differs from the config's workspace")
    report.check(int(f.attrs["max_objects"]) != config.scene.objects_max,
                 f"max_objects {f.attrs['max_objects']} but the config allows "
                 f"{config.scene.objects_max} objects")
    for when in ("before", "after"):
        scale = f[f"{when}/depth"].attrs.get("scale_m")
        report.check(scale != schema.DEPTH_SCALE_M,
                     f"{when}/depth scale_m is {scale}, expected {schema.DEPTH_SCALE_M}")
    try:
        stats = json.loads(f.attrs.get("stats", ""))
        labels = int(f["label"][...].sum())
        report.check(stats.get("pairs") != n, f"stats count {stats.get('pairs')} pairs, file holds {n}")
        report.check(stats.get("separations") != labels,
                     f"stats count {stats.get('separations')} separations, labels sum to {labels}")
    except ValueError:
        report.check(True, "root attribute stats is missing or not JSON")
    return config


def _check_pairs(a: dict, config: GenerateConfig, num_kinds: int, report: Report) -> None:
    check = report.check
    label, oow = a["label"], a["separation/out_of_workspace"]
    s0, s1 = a["separation/before"], a["separation/after"]
    n_obj, kind = a["scene/num_objects"].astype(int), a["objects/kind"]
    m = kind.shape[1]
    present = np.arange(m)[None, :] < n_obj[:, None]          # (N, M): slot holds an object

    check(label > 1, "label not 0 or 1")
    check(oow > 1, "separation/out_of_workspace not 0 or 1")
    check(a["push/direction"] >= NUM_DIRECTIONS, f"push/direction not in 0..{NUM_DIRECTIONS - 1}")
    check(~np.isclose(a["push/length"], config.push.length),
          f"push/length differs from the config's {config.push.length} m")
    check(~(config.workspace.contains(a["push/start"]) & np.isfinite(a["push/start"]).all(1)),
          "push/start outside the workspace")
    for name, s in (("before", s0), ("after", s1)):
        check(~((s >= 0) & (s <= 1)), f"separation/{name} not in [0, 1]")
    margin = config.label.margin
    check(label != push_label(s0, s1, oow, margin),
          f"label disagrees with the label rule (S_after - S_before > {margin} and no object out "
          f"of the workspace)")
    check((n_obj < config.scene.objects_min) | (n_obj > config.scene.objects_max),
          f"scene/num_objects not in {config.scene.objects_min}..{config.scene.objects_max}")
    check((present & ((kind < 0) | (kind >= num_kinds))).any(1) | (~present & (kind != -1)).any(1),
          f"objects/kind not a kind index (0..{num_kinds - 1}) for the scene's objects and -1 after")
    check(a["push/target"] >= n_obj, "push/target not one of the scene's objects")
    mode = config.scene.difficulty
    allowed = DIFFICULTIES.index(mode) if mode in DIFFICULTIES else (0, 1)
    check(~np.isin(a["scene/difficulty"], allowed),
          f"scene/difficulty not allowed by the config's {mode!r} scenes")
    check(a["scene/push_index"] >= config.pushes_per_scene,
          f"scene/push_index not below the config's {config.pushes_per_scene} pushes per scene")
    cap = config.label.clearance_cap
    for when, s in (("before", s0), ("after", s1)):
        c, pose = a[f"objects/clearance_{when}"], a[f"objects/pose_{when}"]
        check((present & ~((c >= 0) & (c <= cap))).any(1) | (~present & ~np.isnan(c)).any(1),
              f"objects/clearance_{when} not in [0, {cap}] m for objects and NaN after")
        quat_norm = np.linalg.norm(pose[..., 3:], axis=-1)
        check((present & ~(np.abs(quat_norm - 1) < 1e-3)).any(1)
              | (~present & ~np.isnan(pose).all(-1)).any(1),
              f"objects/pose_{when} not a unit-quaternion pose for objects and NaN after")
        score = np.where(present, np.minimum(np.nan_to_num(c), cap) / cap, 0).sum(1) / np.maximum(n_obj, 1)
        check(~(np.abs(score - s) < 1e-5),
              f"separation/{when} is not the mean of objects/clearance_{when} / {cap} m")
    _check_scenes(a, report)


def _check_scenes(a: dict, report: Report) -> None:
    sid, k = a["scene/id"], a["scene/push_index"].astype(int)
    new_scene = np.r_[True, sid[1:] != sid[:-1]]
    # Pairs of a scene are stored together, in push order 0, 1, 2 ...
    expected_k = np.arange(len(sid)) - np.maximum.accumulate(np.where(new_scene, np.arange(len(sid)), 0))
    report.check(k != expected_k, "scene/push_index does not count 0, 1, 2 ... along its scene")
    first = np.flatnonzero(new_scene)
    report.check(len(np.unique(sid[first])) != len(first), "a scene's pairs are not stored together")
    same = ~new_scene
    prev = np.r_[0, np.arange(len(sid) - 1)]
    for name in ("scene/seed", "scene/num_objects", "scene/difficulty"):
        report.check(same & (a[name] != a[name][prev]), f"{name} changes within a scene")
    report.check(same & (a["objects/kind"] != a["objects/kind"][prev]).any(1),
                 "objects/kind changes within a scene")
    pose, pose_prev = a["objects/pose_before"], a["objects/pose_after"][prev]
    chained = ((pose == pose_prev) | (np.isnan(pose) & np.isnan(pose_prev))).all(axis=(1, 2))
    report.check(same & ~chained, "objects/pose_before is not the previous push's pose_after")
    seeds = a["scene/seed"][first]
    report.check(len(np.unique(seeds)) != len(seeds), "two scenes share a seed")


def _check_checksums(f, report: Report) -> dict[str, list[bytes]]:
    """Compare stored checksums; return per-pair digests of the depth maps' stored chunks."""
    stored = json.loads(f.attrs[schema.CHECKSUMS_ATTR]) if schema.CHECKSUMS_ATTR in f.attrs else None
    report.check(stored is None, "no stored checksums (the file was merged before they existed; "
                                 "chid.schema.add_checksums adds them)")
    digests = {}
    for fld in schema.FIELDS:
        per_chunk = [] if fld.name.endswith("/depth") else None
        actual = schema.dataset_checksum(f[fld.name], per_chunk)
        if per_chunk is not None:
            digests[fld.name] = per_chunk
        if stored is not None:
            report.check(stored.get(fld.name) != actual,
                         f"{fld.name}: checksum mismatch (stored "
                         f"{str(stored.get(fld.name))[:12]}..., computed {actual[:12]}...)")
    return digests


def _check_stored_maps(a: dict, depth: dict[str, list[bytes]], report: Report) -> None:
    n = report.pairs
    before, after = depth["before/depth"], depth["after/depth"]
    if len(before) != n or len(after) != n:
        report.check(True, f"depth maps have {len(before)} / {len(after)} stored chunks, "
                           f"expected {n} each (unwritten pairs)")
        return
    same = np.r_[False, a["scene/id"][1:] == a["scene/id"][:-1]]
    report.check(same & np.array([i > 0 and before[i] != after[i - 1] for i in range(n)]),
                 "before/depth is not the previous push's after/depth")
    keys = {}
    dup = np.zeros(n, bool)
    start, direction = a["push/start"], a["push/direction"]
    for i in range(n):
        key = hashlib.sha256(before[i] + after[i] + start[i].tobytes() + direction[i].tobytes()).digest()
        if key in keys:
            dup[i] = True
        keys.setdefault(key, i)
    report.check(dup, "duplicated pair (same before and after depth, push start and direction "
                      "as an earlier pair)")


def _check_map_ranges(f, n_obj: np.ndarray, out: np.ndarray | None, config: GenerateConfig,
                      report: Report) -> None:
    """Heights, segment indices and, where ``out`` (per pair: the push pushed an object off) is
    given, the footprint rule: with PhysicsConfig.footprint_margin of a pixel or more, no object of
    a state the simulator accepted shows in the map's outermost ring of pixels."""
    n = report.pairs
    top = int(round((config.workspace.z_max - config.workspace.z_min) / schema.DEPTH_SCALE_M))
    ring = config.physics.footprint_margin >= config.workspace.resolution
    for when in ("before", "after"):
        depth_max = np.zeros(n, np.int64)
        seg_max = np.zeros(n, np.int64)
        edge = np.zeros(n, bool)
        for i in range(0, n, MAP_BLOCK):
            depth_max[i:i + MAP_BLOCK] = f[f"{when}/depth"][i:i + MAP_BLOCK].max(axis=(1, 2))
            seg = f[f"{when}/seg"][i:i + MAP_BLOCK]
            seg_max[i:i + MAP_BLOCK] = seg.max(axis=(1, 2))
            edge[i:i + MAP_BLOCK] = ((seg[:, 0] > 0).any(1) | (seg[:, -1] > 0).any(1)
                                     | (seg[:, :, 0] > 0).any(1) | (seg[:, :, -1] > 0).any(1))
        if out is not None and ring:
            report.check(edge & ~(out if when == "after" else np.zeros(n, bool)),
                         f"{when}/seg shows an object on the map's edge (its footprint is not on "
                         f"the mapped table, chid.workspace.Workspace.holds)")
        report.check(depth_max > top, f"{when}/depth has heights above the workspace's "
                                      f"{config.workspace.z_max} m")
        report.check(seg_max > n_obj, f"{when}/seg has object indices above the scene's objects")
        report.check(seg_max == 0, f"{when}/seg shows no object")
