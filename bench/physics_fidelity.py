"""Does the coarser default physics step change the labels?

For K seeded train scenes, the same scene spec is loaded in two Simulations: the reference with
PyBullet's defaults, PhysicsConfig(time_step=1/240, solver_iterations=50, cone_friction=True),
and the default PhysicsConfig(). The settled before states differ slightly across step sizes,
so both get the same push spec: the first candidate of ``chid.push.push_candidates`` on the
reference's segmentation map that is not "blocked" in the reference. Each simulation scores
separation before and after (``chid.separation``) and labels the push.

Prints label agreement, the correlation of delta-S, the median distance between the two
simulations' object positions before and after the push, and steps/s and wall time per push of
each configuration. Scenes that fail to load (or whose push is blocked or never settles) in
either simulation are skipped and counted. One run on a noisy machine; nothing is asserted.

Run:  python bench/physics_fidelity.py [--scenes 60] [--seed 0]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from chid.catalogue import load_catalogue
from chid.config import LabelConfig, PhysicsConfig, PushConfig, SceneConfig
from chid.maps import object_geometry, render_state_maps
from chid.push import direction_angle, push_candidates
from chid.scenes import sample_scene
from chid.separation import nearest_clearance, push_label, separation_score
from chid.sim import Simulation
from chid.workspace import Workspace

CONFIGS = {"ref 1/240 s, 50 it, cone": PhysicsConfig(time_step=1 / 240, solver_iterations=50,
                                                      cone_friction=True),
           "default": PhysicsConfig()}


def score(sim: Simulation, label: LabelConfig) -> float:
    cap = label.clearance_cap
    return separation_score(nearest_clearance(sim.distances(cap), cap), cap)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=60, help="scenes K to try")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    ws, scene_cfg, push_cfg, label_cfg = Workspace(), SceneConfig(), PushConfig(), LabelConfig()
    catalogue = load_catalogue(None)
    sims = {name: Simulation(ws, ph) for name, ph in CONFIGS.items()}
    ref, fast = list(CONFIGS)
    rows, skipped = [], {"load": 0, "no push": 0, "blocked": 0, "moving": 0}
    steps = {name: 0 for name in sims}
    wall = {name: 0.0 for name in sims}
    try:
        for i in range(args.scenes):
            rng = np.random.default_rng([args.seed, i])
            spec = sample_scene(rng, catalogue, "train", scene_cfg, ws.center)
            if not all(sim.load_scene(spec, catalogue) for sim in sims.values()):
                skipped["load"] += 1
                continue
            before = {n: (score(s, label_cfg), s.poses()[:, :3]) for n, s in sims.items()}
            geoms = [object_geometry(catalogue.kinds[o.kind].parts, catalogue.kinds[o.kind].planes,
                                     o.scale) for o in spec.objects]
            seg = render_state_maps(geoms, [o.color for o in spec.objects], sims[ref].poses(), ws).seg
            result = {}
            for push in push_candidates(rng, seg, ws, push_cfg):
                motion = (push.start, float(direction_angle(push.direction)), push.length)
                s0, t = sims[ref].steps, time.perf_counter()
                result[ref] = sims[ref].push(*motion)
                if result[ref] != "blocked":
                    result[ref + " t"] = (time.perf_counter() - t, sims[ref].steps - s0)
                    s0, t = sims[fast].steps, time.perf_counter()
                    result[fast] = sims[fast].push(*motion)
                    result[fast + " t"] = (time.perf_counter() - t, sims[fast].steps - s0)
                    break
            if fast not in result:
                skipped["no push"] += 1
                continue
            outcomes = {result[ref], result[fast]}
            if outcomes != {"done"}:
                skipped["blocked" if "blocked" in outcomes else "moving"] += 1
                continue
            row = {}
            for name, sim in sims.items():
                seconds, n = result[name + " t"]
                wall[name] += seconds
                steps[name] += n
                s_before, pos_before = before[name]
                s_after = score(sim, label_cfg)
                out = bool(sim.out_of_workspace().any())
                row[name] = (int(push_label(s_before, s_after, out, label_cfg.margin)),
                             s_after - s_before, pos_before, sim.poses()[:, :3])
            rows.append(row)
    finally:
        for sim in sims.values():
            sim.close()

    n = len(rows)
    print(f"{n} of {args.scenes} scenes compared; skipped: "
          + ", ".join(f"{k} {v}" for k, v in skipped.items()))
    if n == 0:
        return
    lab = {name: np.array([r[name][0] for r in rows]) for name in sims}
    ds = {name: np.array([r[name][1] for r in rows]) for name in sims}
    agree = (lab[ref] == lab[fast]).mean()
    print(f"label agreement: {agree:.1%}  (label 1: ref {lab[ref].mean():.0%}, "
          f"default {lab[fast].mean():.0%}; ref 1 / default 0: {int(((lab[ref] == 1) & (lab[fast] == 0)).sum())}, "
          f"ref 0 / default 1: {int(((lab[ref] == 0) & (lab[fast] == 1)).sum())})")
    corr = np.corrcoef(ds[ref], ds[fast])[0, 1] if n > 1 else float("nan")
    print(f"delta-S correlation: {corr:.3f}  (median |delta-S difference| "
          f"{np.median(np.abs(ds[ref] - ds[fast])):.4f})")
    for k, when in ((2, "before the push (settled)"), (3, "after the push")):
        d = np.concatenate([np.linalg.norm(r[ref][k] - r[fast][k], axis=1) for r in rows])
        print(f"object positions {when}: median |difference| {np.median(d) * 1000:.2f} mm, "
              f"90th percentile {np.percentile(d, 90) * 1000:.2f} mm")
    for name in sims:
        print(f"{name:<24}: {steps[name] / wall[name]:7,.0f} steps/s, {wall[name] / n * 1000:6.1f} ms "
              f"per push ({steps[name] / n:.0f} steps)")
    print(f"default / ref wall time per push: {wall[fast] / wall[ref]:.2f}  "
          f"(speed-up {wall[ref] / wall[fast]:.1f}x)")


if __name__ == "__main__":
    main()
