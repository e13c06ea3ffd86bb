"""Data check: how many seeded scenes (the protocol's, and CHID's) have an object whose footprint
is off the mapped table, under the validity rule in force or with the footprint rule disabled.

    python bench/footprint_check.py --protocol-seeds 0 8 --chid-scenes 200
    python bench/footprint_check.py --old-rule ...      # the origin rule: what it let through

Prints, per source, the scenes checked and those with a footprint off the map (at margin 0 and at
PhysicsConfig.footprint_margin), and the largest overhang in mm.
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from chid.catalogue import load_catalogue  # noqa: E402
from chid.config import GenerateConfig, PhysicsConfig  # noqa: E402
from chid.generate import scene_seed  # noqa: E402
from chid.scenes import sample_scene  # noqa: E402
from chid.sim import Simulation  # noqa: E402
from chid.workspace import Workspace  # noqa: E402


def overhang(ws, xy) -> float:
    """How far (m) the footprint ``xy`` (V, 2) reaches past the map's edges (<= 0: inside)."""
    return float(max((ws.x_min - xy[:, 0]).max(), (xy[:, 0] - ws.x_max).max(),
                     (ws.y_min - xy[:, 1]).max(), (xy[:, 1] - ws.y_max).max()))


def check(sim, scenes) -> dict:
    """Count, over (spec, catalogue) ``scenes`` loaded as the simulator accepts them."""
    margin = PhysicsConfig().footprint_margin
    out = {"scenes": 0, "off_map": 0, "within_margin": 0, "worst_mm": -np.inf}
    for specs, catalogue in scenes:
        for spec in specs:                    # attempts until one is valid under sim's rule
            if sim.load_scene(spec, catalogue):
                break
        else:
            continue
        worst = max(overhang(sim.workspace, f) for f in sim.footprints())
        out["scenes"] += 1
        out["off_map"] += worst > 0
        out["within_margin"] += worst > -margin
        out["worst_mm"] = max(out["worst_mm"], worst * 1e3)
    return out


def protocol_scenes(seed: int, catalogue, attempts: int = 100):
    from policy.evaluation.protocol import EvalConfig

    env = EvalConfig(seed=seed).env_config()
    for n in range(3, 9):
        for k in range(25):
            specs = (sample_scene(np.random.default_rng(scene_seed(seed, n, k, a)), catalogue,
                                  env.split, env.scene_config(n), Workspace().center)
                     for a in range(attempts))
            yield specs, catalogue


def chid_scenes(split: str, count: int, catalogue):
    config = GenerateConfig.for_split(split)
    for k in range(count):
        specs = (sample_scene(np.random.default_rng(scene_seed(config.seed, 0, k, a)), catalogue,
                              split, config.scene, Workspace().center) for a in range(100))
        yield specs, catalogue


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocol-seeds", type=int, nargs="*", default=[0])
    p.add_argument("--chid-scenes", type=int, default=100, help="scenes of each split")
    p.add_argument("--old-rule", action="store_true",
                   help="accept scenes by the object's origin alone (the rule before the footprint)")
    args = p.parse_args(argv)
    catalogue = load_catalogue(None)
    physics = PhysicsConfig(footprint_margin=-1.0) if args.old_rule else PhysicsConfig()
    sim = Simulation(physics=physics)
    if args.old_rule:       # the origin rule: the object's origin on the map
        sim.out_of_workspace = lambda: ~sim.workspace.contains(sim.poses()[:, :2])
    rows = [(f"protocol seed {s}", check(sim, protocol_scenes(s, catalogue)))
            for s in args.protocol_seeds]
    rows += [(f"chid {split}", check(sim, chid_scenes(split, args.chid_scenes, catalogue)))
             for split in ("train", "test")]
    rule = "origin rule" if args.old_rule else f"footprint rule, margin {physics.footprint_margin} m"
    print(f"| scenes ({rule}) | checked | footprint off the map | within the margin | worst overhang (mm) |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['scenes']} | {r['off_map']} | {r['within_margin']} | {r['worst_mm']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
