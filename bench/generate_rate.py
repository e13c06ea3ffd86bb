"""Generation throughput and its limits, all measured in one run on this machine.

1. End-to-end pairs/s of ``chid.generate.generate`` with 1 and with 2 workers on the same config
   (wall time including process start, shards and merge; the merge alone is timed too), and the
   1 -> 2 scaling efficiency rate2 / (2 * rate1).
2. The raw PyBullet limit: physics steps/s of a settled default scene with the pusher parked and
   while pushing (``Simulation.push``, its settling included), and state-map renders/s
   (``render_state_maps``). With the steps and renders per pair that the generator reported
   (ShardStats) this gives an ideal pairs/s = 1 / (steps_per_pair / steps_per_s +
   renders_per_pair / renders_per_s), and how close the 1-worker generator gets to it.
3. The projected time of the full CHID (31,628 train + 7,907 test pairs) with 2 workers.

Numbers come from one run on a noisy machine; nothing is asserted.

Run:  python bench/generate_rate.py [--pairs 600] [--shard-size 100]
      [--scenes 5] [--steps 1000] [--out DIR]
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

import chid.generate as gen
from chid.config import PAPER_PAIRS, GenerateConfig
from chid.catalogue import load_catalogue
from chid.maps import object_geometry, render_state_maps
from chid.push import direction_angle, push_candidates
from chid.scenes import sample_scene
from chid.sim import Simulation

FULL_CHID = PAPER_PAIRS["train"] + PAPER_PAIRS["test"]


def timed_generate(config, out: Path, workers: int):
    """(seconds, merge seconds, ShardStats) of one end-to-end generate() call."""
    merge_s = []
    real_merge = gen.merge_shards

    def merge(*a, **kw):  # generate() merges in this process; time that step alone
        t = time.perf_counter()
        real_merge(*a, **kw)
        merge_s.append(time.perf_counter() - t)

    gen.merge_shards = merge
    try:
        t0 = time.perf_counter()
        stats = gen.generate(config, out, workers=workers, progress=False)
        seconds = time.perf_counter() - t0
    finally:
        gen.merge_shards = real_merge
    return seconds, sum(merge_s), stats


def raw_limits(config, scenes: int, steps: int):
    """Steps/s parked, steps/s while pushing, renders/s, over ``scenes`` settled default scenes."""
    catalogue = load_catalogue(config.catalogue)
    ws = config.workspace
    idle_t = idle_n = push_t = push_n = render_t = 0.0
    renders = 0
    with Simulation(ws, config.physics) as sim:
        done, seed = 0, 0
        while done < scenes:
            seed += 1
            rng = np.random.default_rng(seed)
            spec = sample_scene(rng, catalogue, config.split, config.scene, ws.center)
            if not sim.load_scene(spec, catalogue):
                continue
            done += 1
            # parked pusher, resting scene
            t = time.perf_counter()
            sim.step(steps)
            idle_t += time.perf_counter() - t
            idle_n += steps
            # state maps of this scene
            geoms = [object_geometry(catalogue.kinds[o.kind].parts, catalogue.kinds[o.kind].planes,
                                     o.scale) for o in spec.objects]
            colors = [o.color for o in spec.objects]
            poses = sim.poses()
            t = time.perf_counter()
            for _ in range(20):
                maps = render_state_maps(geoms, colors, poses, ws)
            render_t += time.perf_counter() - t
            renders += 20
            # pushes from this state, each from the freshly reloaded scene
            for push in push_candidates(rng, maps.seg, ws, config.push):
                s0, t = sim.steps, time.perf_counter()
                outcome = sim.push(push.start, float(direction_angle(push.direction)), push.length)
                if outcome != "blocked":
                    push_t += time.perf_counter() - t
                    push_n += sim.steps - s0
                    if push_n >= steps:
                        break
                    sim.load_scene(spec, catalogue)
    return idle_n / idle_t, push_n / push_t, renders / render_t


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=600, help="train pairs per generate() run")
    p.add_argument("--shard-size", type=int, default=None,
                   help="pairs per shard (default: the config's, 100); 2 workers need >= 2 shards")
    p.add_argument("--scenes", type=int, default=5, help="scenes for the raw PyBullet limit")
    p.add_argument("--steps", type=int, default=1000, help="physics steps timed per scene")
    p.add_argument("--out", type=Path, default=None, help="folder for the files (default: temp)")
    args = p.parse_args()

    config = GenerateConfig.for_split("train", pairs=args.pairs)
    if args.shard_size:
        config = dataclasses.replace(config, shard_size=args.shard_size)
    print(f"config: {config.pairs} train pairs, {config.num_shards} shards of {config.shard_size}, "
          f"time_step {config.physics.time_step:.5f} s, {config.physics.solver_iterations} iterations")

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.out or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        runs = {}
        for workers in (1, 2):
            out = folder / f"rate-w{workers}.h5"
            out.unlink(missing_ok=True)
            runs[workers] = timed_generate(config, out, workers)
            s, m, st = runs[workers]
            print(f"workers={workers}: {st.pairs / s:6.1f} pairs/s ({st.pairs / s / workers:.1f} per "
                  f"core), {s:.1f} s end to end, merge {m:.2f} s")
    rate1 = runs[1][2].pairs / runs[1][0]
    rate2 = runs[2][2].pairs / runs[2][0]
    print(f"scaling 1 -> 2 workers: efficiency rate2 / (2 * rate1) = {rate2 / (2 * rate1):.2f}")

    stats = runs[1][2]
    steps_pp, renders_pp = stats.physics_steps / stats.pairs, stats.renders / stats.pairs
    idle_sps, push_sps, rps = raw_limits(config, args.scenes, args.steps)
    print(f"raw PyBullet ({args.scenes} settled scenes): {idle_sps:,.0f} steps/s pusher parked, "
          f"{push_sps:,.0f} steps/s in sim.push; {rps:,.0f} state-map renders/s")
    print(f"generator per pair: {steps_pp:.0f} physics steps, {renders_pp:.2f} renders")
    for name, sps in (("push-rate steps", push_sps), ("parked-rate steps", idle_sps)):
        ideal = 1.0 / (steps_pp / sps + renders_pp / rps)
        print(f"ideal with {name}: {ideal:6.1f} pairs/s per core; generator (1 worker) reaches "
              f"{rate1 / ideal:.0%} of it")

    full_s = FULL_CHID / rate2
    verdict = "within" if full_s <= 15 * 60 else "NOT within"
    print(f"full CHID ({FULL_CHID:,} pairs) with 2 workers: {full_s / 60:.1f} min projected, "
          f"{verdict} 15 min (needs {FULL_CHID / 900:.1f} pairs/s)")


if __name__ == "__main__":
    main()
