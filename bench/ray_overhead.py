"""Ray's overhead against the local pool: the same work on a local 2-CPU Ray cluster and on 2
local processes, the wall times and their ratio, measured in one run on this machine.

1. policy-eval episodes: ``evaluate_episodes(config, workers=2)`` against
   ``evaluate_episodes(config, backend=RayTasks())``, checking that the rows are equal (their
   ``wall_s`` aside).
2. chid-generate shards (``--pairs`` > 0): ``generate(config, out, workers=2)`` against
   ``generate(config, out, backend=RayCluster())``, checking that the files are byte-identical.

The cluster is a head started by this script (``ray start --head --block --num-cpus 2`` on the
loopback, its temp dir and token in one temporary folder, removed after); its start-up is timed
apart. Each Ray run connects a new driver and disconnects after, as each ``policy-eval
--backend ray`` or ``chid-generate --backend ray`` command does, so each pays for the cluster
starting its workers (importing Ray, chid and PyBullet, loading the catalogue). The runs go
round robin, local then Ray, ``--repeats`` times; the ratio is of the best times. One run on a
noisy machine; nothing is asserted.

Run:  python bench/ray_overhead.py [--episodes 6] [--objects 3] [--max-pushes 4]
      [--pairs 40] [--shard-size 10] [--repeats 2]
"""
from __future__ import annotations

import argparse
import contextlib
import filecmp
import importlib.util
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


@contextlib.contextmanager
def loopback_head(root: Path):
    """A 2-CPU Ray head (``ray start --head --block``) on 127.0.0.1, its files under ``root``,
    for the ``with`` block; its address. This process's environment points at its token."""
    token = root / "auth_token"                 # else Ray writes ~/.ray/auth_token
    token.write_text(secrets.token_hex(32))
    # Ray on Linux would take the machine's network address even for one node (as the tests).
    os.environ.update({"RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0",
                       "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"})
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    head = subprocess.Popen(
        [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--port",
         str(port), "--num-cpus", "2", "--temp-dir", str(root / "ray"), "--include-dashboard",
         "false", "--disable-usage-stats"],
        env={**os.environ, "TMPDIR": str(root)},   # the workers' scratch folders
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 180
        while not (root / "ray" / "ray_current_cluster").exists():   # written once it is up
            if head.poll() is not None or time.time() > deadline:
                raise SystemExit("ray start --head did not come up")
            time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)        # --block: the head stops what it started
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()


def timed(fn):
    t = time.perf_counter()
    result = fn()
    return time.perf_counter() - t, result


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6, help="policy-eval scenes (default 6)")
    p.add_argument("--objects", type=int, default=3, help="objects per scene (default 3)")
    p.add_argument("--max-pushes", type=int, default=4)
    p.add_argument("--policy", default="heuristic")
    p.add_argument("--pairs", type=int, default=40,
                   help="chid-generate pairs; 0: skip (default 40)")
    p.add_argument("--shard-size", type=int, default=10)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()

    from chid.catalogue import load_catalogue
    from chid.config import GenerateConfig
    from chid.generate import generate
    from chid.ray_backend import RayCluster
    from chid.ray_tasks import INSTALL, RayTasks
    from policy.evaluation.protocol import EvalConfig
    from policy.evaluation.runner import evaluate

    if importlib.util.find_spec("ray") is None:   # no import: Ray reads its environment then
        raise SystemExit(f"this bench needs Ray: {INSTALL}")

    root = Path(tempfile.mkdtemp(prefix="chid-ray-"))   # short: Ray's socket paths must stay short
    stack = contextlib.ExitStack()
    try:
        load_catalogue(None)                    # mesh caches built before either backend runs
        start_s, address = timed(lambda: stack.enter_context(loopback_head(root)))
        print(f"local Ray head of 2 CPUs started in {start_s:.1f} s")
        eval_config = EvalConfig(policy=args.policy, objects=(args.objects, args.objects),
                                 scenes_per_n=args.episodes, max_pushes=args.max_pushes)
        gen_config = GenerateConfig.for_split("train", pairs=args.pairs,
                                              shard_size=args.shard_size, seed=0)

        def no_wall(rows):
            return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]

        jobs = {"policy-eval": {
            "local": lambda: no_wall(evaluate(eval_config, workers=2, progress=False)),
            "ray": lambda: no_wall(evaluate(eval_config, progress=False,
                                            backend=RayTasks(address)))}}
        if args.pairs > 0:
            def make(name, **kw):
                def run():
                    out = root / f"{name}-{time.monotonic_ns()}.h5"
                    generate(gen_config, out, progress=False, **kw)
                    return out
                return run
            jobs["chid-generate"] = {"local": make("local", workers=2),
                                     "ray": make("ray", backend=RayCluster(address))}
        units = {"policy-eval": f"{args.episodes} episodes of n = {args.objects}",
                 "chid-generate": f"{args.pairs} pairs in shards of {args.shard_size}"}
        times = {(job, b): [] for job in jobs for b in ("local", "ray")}
        outputs = {}
        for _ in range(args.repeats):
            for job, backends in jobs.items():
                for backend, run in backends.items():
                    seconds, out = timed(run)
                    times[job, backend].append(seconds)
                    outputs.setdefault((job, backend), []).append(out)
        for job in jobs:
            local, ray_s = times[job, "local"], times[job, "ray"]
            if job == "policy-eval":
                same = all(o == outputs[job, "local"][0] for b in ("local", "ray")
                           for o in outputs[job, b])
            else:
                first = outputs[job, "local"][0]
                same = all(filecmp.cmp(first, o, shallow=False) for b in ("local", "ray")
                           for o in outputs[job, b])
            print(f"\n{job}, {units[job]}: results identical on both backends: {same}")
            print(f"  local pool, 2 workers: {', '.join(f'{s:.1f}' for s in local)} s")
            print(f"  Ray, 2 CPUs:           {', '.join(f'{s:.1f}' for s in ray_s)} s")
            print(f"  ray / local (best of each): {min(ray_s) / min(local):.2f}x")
    finally:
        stack.close()
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
