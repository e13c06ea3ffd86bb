"""chid-generate --backend ray: the local backend's file, Ray's retries without duplicates, resume,
and one clear line where Ray is missing. The cluster: tests/ray_cluster.py."""
import dataclasses
import os
import subprocess
import sys

import pytest

from chid import cli
from chid.cli import FAILURE, USAGE_ERROR, generate_main
from chid.generate import GenerateError, generate, parts_dir, run_shard
from chid.schema import open_pairs
from tests.chid.test_generate import SMALL_FILE_DIGEST, content_digest
from tests.ray_cluster import needs_ray

# The suite runs on several workers (pyproject's addopts): these tests share one worker, so one
# Ray cluster serves them all.
pytestmark = pytest.mark.xdist_group("ray")

SMALL_ARGS = ["--split", "train", "--pairs", "24", "--shard-size", "8", "--seed", "3"]  # small_config


# --- without a cluster ----------------------------------------------------------------------------

def test_without_ray_the_backend_says_how_to_install_it(tmp_path, run_cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "x.h5"
    r = run_cli(generate_main, *SMALL_ARGS, "--out", out, "--backend", "ray")
    assert r.returncode == FAILURE
    assert r.stderr.count("\n") == 1 and 'pip install -e ".[ray]"' in r.stderr, r.stderr
    assert r.stderr.startswith("chid-generate: error: the Ray backend needs Ray")
    assert list(tmp_path.iterdir()) == []  # neither the file nor its parts folder


@pytest.mark.parametrize("args, message", [
    (["--address", "auto"], "--address needs --backend ray"),
    (["--ray-transfer", "shared-fs"], "--ray-transfer needs --backend ray"),
    (["--backend", "ray", "--workers", "2"], "--workers is for --backend local"),
])
def test_ray_options_without_the_ray_backend_are_refused(tmp_path, run_cli, args, message):
    r = run_cli(generate_main, *SMALL_ARGS, "--out", tmp_path / "x.h5", *args)
    assert r.returncode == USAGE_ERROR and message in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_backend_module_does_not_import_ray():
    code = ("import sys, chid.cli, chid.generate, chid.ray_backend\n"
            "print('ray' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False"]


def test_the_cli_knows_the_backends_transfers():
    from chid.ray_backend import TRANSFERS
    assert cli.RAY_TRANSFERS == TRANSFERS


def test_a_shared_parts_folder_missing_on_a_node_is_named(tmp_path, small_config):
    from chid.ray_backend import shard_into_folder
    with pytest.raises(GenerateError, match="is not visible on node .*--ray-transfer object-store"):
        shard_into_folder(small_config.to_json(), 0, str(tmp_path / "elsewhere.parts"))


# --- on a local cluster ---------------------------------------------------------------------------

def _pairs(path) -> list[tuple[int, int]]:
    with open_pairs(path) as f:
        return list(zip(f["scene/id"][...].tolist(), f["scene/push_index"][...].tolist()))


@needs_ray
@pytest.mark.slow
def test_cli_on_a_running_cluster_writes_the_local_backends_file(ray_cluster, small_file, tmp_path,
                                                                 run_cli):
    out = tmp_path / "ray.h5"
    r = run_cli(generate_main, *SMALL_ARGS, "--out", out, "--quiet", "--backend", "ray",
                "--address", ray_cluster.address)
    assert r.returncode == 0, r.stderr
    assert "24 pairs from 7 scenes" in r.stdout and "on the Ray cluster" in r.stdout
    assert out.read_bytes() == small_file.read_bytes()
    assert content_digest(out) == SMALL_FILE_DIGEST
    assert not parts_dir(out).exists() and sorted(tmp_path.iterdir()) == [out]


def _faulty_workers(marks: str, die_before: tuple[int, ...], die_after: tuple[int, ...]):
    """A Ray ``worker_process_setup_hook``: each worker wraps ``chid.generate.run_shard`` so that
    every call leaves a mark in ``marks``; the first attempt of a shard in ``die_before`` kills
    its worker before simulating, of one in ``die_after`` once its part file is complete."""
    def hook():
        import os
        import time
        from pathlib import Path

        import chid.generate as gen

        real = gen.run_shard

        def run_shard(config, index, directory, sim=None):
            first = not any(Path(marks).glob(f"shard-{index}-*"))
            (Path(marks) / f"shard-{index}-{os.getpid()}-{time.monotonic_ns()}").touch()
            if first and index in die_before:
                os._exit(1)
            stats = real(config, index, directory, sim)
            if first and index in die_after:
                if gen.shard_path(directory, index).exists():
                    (Path(marks) / f"died-{index}-with-its-part-written").touch()
                os._exit(1)
            return stats

        gen.run_shard = run_shard
    return hook


@needs_ray
@pytest.mark.slow
def test_dead_workers_are_retried_and_resume_skips_finished_shards(ray_cluster, small_file,
                                                                  small_config, tmp_path):
    # shared-fs: shard 1's part is complete under its final name when its worker dies, the
    # hardest case for duplicates; the CLI test above covers the object store.
    from chid.ray_backend import RayCluster

    out = tmp_path / "retried.h5"
    parts = parts_dir(out)
    parts.mkdir()
    (parts / "plan.json").write_text(small_config.to_json())
    run_shard(small_config, 2, parts)  # an interrupted run finished shard 2
    marks = tmp_path / "marks"
    marks.mkdir()
    hook = _faulty_workers(str(marks), die_before=(0,), die_after=(1,))
    ray_cluster.ray.init(address=ray_cluster.address,
                         runtime_env={"worker_process_setup_hook": hook}, log_to_driver=False)
    try:
        generate(small_config, out, resume=True, progress=False,
                 backend=RayCluster(transfer="shared-fs", max_retries=2))
    finally:
        ray_cluster.ray.shutdown()
    assert (marks / "died-1-with-its-part-written").exists()
    attempts = sorted(p.name.split("-")[1] for p in marks.glob("shard-*"))
    assert attempts == ["0", "0", "1", "1"]  # each died once and ran again; 2 never ran
    pairs = _pairs(out)
    assert len(pairs) == 24 and len(set(pairs)) == 24  # every pair once
    assert out.read_bytes() == small_file.read_bytes()
    assert not parts.exists()


@needs_ray
@pytest.mark.slow
def test_a_shard_that_keeps_killing_its_worker_fails_in_one_line(ray_cluster, small_config,
                                                                 tmp_path):
    from chid.ray_backend import RayCluster

    out = tmp_path / "failed.h5"
    marks = tmp_path / "marks"
    marks.mkdir()
    config = dataclasses.replace(small_config, pairs=8)  # one shard
    hook = _faulty_workers(str(marks), die_before=(0,), die_after=())
    ray_cluster.ray.init(address=ray_cluster.address,
                         runtime_env={"worker_process_setup_hook": hook}, log_to_driver=False)
    try:
        with pytest.raises(GenerateError) as e:
            generate(config, out, progress=False, backend=RayCluster(max_retries=0))
    finally:
        ray_cluster.ray.shutdown()
    message = str(e.value)
    assert message.startswith("shard 0 failed on the Ray cluster (") and "\n" not in message
    assert message.endswith("rerun with --resume")
    assert [p.name.split("-")[1] for p in marks.iterdir()] == ["0"]  # no retry with 0 retries
    assert not out.exists() and sorted(os.listdir(parts_dir(out))) == ["plan.json"]
