"""chid-generate --backend ray: the local backend's file, Ray's retries without duplicates, resume,
and one clear line where Ray is missing.

The cluster is a 2-CPU head of ``ray start --head --block`` on the loopback address, its temp
dir, token and its workers' TMPDIR in one folder; the processes and the folder are gone after the
module (checked)."""
import contextlib
import dataclasses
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
import types
from pathlib import Path
from typing import NamedTuple

import pytest

from chid import cli
from chid.cli import FAILURE, USAGE_ERROR, generate_main
from chid.generate import GenerateError, generate, parts_dir, run_shard, shard_path
from chid.schema import open_pairs
from tests.chid.test_generate import SMALL_FILE_DIGEST, content_digest

# Imported by the cluster fixture, once the environment keeps Ray on the loopback.
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason='Ray is not installed: pip install -e ".[ray]"')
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

class Cluster(NamedTuple):
    address: str
    root: Path
    ray: types.ModuleType


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_of(session: int, text: str) -> list[int]:
    """Processes in ``session`` (the head's; Ray's agents rename themselves) or whose command line
    or environment mentions ``text``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            if fields[0] == "Z":
                continue  # exited, waiting for its parent to reap it
            if int(fields[3]) == session or any(
                    text.encode() in (proc / name).read_bytes() for name in ("cmdline", "environ")):
                pids.append(int(proc.name))
        except (OSError, IndexError, ValueError):
            pass
    return pids


def _stop(head: subprocess.Popen, root: Path) -> list[int]:
    """Stop the head and everything it started. The pids that outlived it by 30 s (killed)."""
    head.send_signal(signal.SIGTERM)  # --block: the head stops every process it started
    try:
        head.wait(30)
    except subprocess.TimeoutExpired:
        head.kill()
        head.wait()
    deadline = time.time() + 30
    while _processes_of(head.pid, str(root)) and time.time() < deadline:
        time.sleep(0.2)
    left = _processes_of(head.pid, str(root))
    for sig in (signal.SIGTERM, signal.SIGKILL):  # ours: in the head's session or its folder
        for pid in _processes_of(head.pid, str(root)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        time.sleep(5)
    return left


def _start_head(root: Path, env: dict) -> tuple[subprocess.Popen, str] | None:
    """``ray start --head --block`` with 2 CPUs; it and its address once up, None if it died."""
    port = _free_port()
    head = subprocess.Popen(
        [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", "--port", str(port),
         "--num-cpus", "2", "--temp-dir", str(root / "ray"), "--include-dashboard", "false",
         "--disable-usage-stats"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and head.poll() is None:
        if (root / "ray" / "ray_current_cluster").exists():  # written once the node is up
            return head, f"127.0.0.1:{port}"
        time.sleep(0.2)
    _stop(head, root)  # a head that died on startup may leave its agents: killed
    return None


@pytest.fixture(scope="module")
def cluster():
    """A 2-CPU Ray head on 127.0.0.1 for this module; no process or file of it is left after."""
    if not HAVE_RAY:
        pytest.skip('Ray is not installed: pip install -e ".[ray]"')
    # Ray reads this when imported: drivers here must see it as the head does.
    assert "ray" not in sys.modules, "ray was imported before the cluster fixture ran"
    root = Path(tempfile.mkdtemp(prefix="chid-ray-"))  # short: Ray's socket paths must stay short
    home_token = Path.home() / ".ray" / "auth_token"
    had_home_token = home_token.exists()
    token = root / "auth_token"  # else Ray writes ~/.ray/auth_token
    token.write_text(secrets.token_hex(32))
    (root / "tmp").mkdir()
    # Ray on Windows and macOS is one machine on 127.0.0.1; on Linux it would take the machine's
    # network address even for one node. The tests' traffic stays on the loopback.
    env = {"RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the tests' drivers connect with the same token, on the loopback
    head = None
    try:
        import ray

        # Ray's startup deadlines are fixed (about 20 s for its agents): one more try where a
        # busy machine made it miss them.
        head_env = {**os.environ, "TMPDIR": str(root / "tmp")}  # the workers' scratch folders
        for _ in range(2):
            started = _start_head(root, head_env)
            if started:
                head, address = started
                break
        assert head is not None, "ray start --head did not come up in two tries (a busy machine?)"
        yield Cluster(address, root, ray)
    finally:
        left = _stop(head, root) if head is not None else []
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(root, ignore_errors=True)
        assert not left, f"Ray processes left behind: {left}"
        assert had_home_token or not home_token.exists(), "Ray wrote ~/.ray/auth_token"


def _pairs(path) -> list[tuple[int, int]]:
    with open_pairs(path) as f:
        return list(zip(f["scene/id"][...].tolist(), f["scene/push_index"][...].tolist()))


@needs_ray
@pytest.mark.slow
def test_cli_on_a_running_cluster_writes_the_local_backends_file(cluster, small_file, tmp_path,
                                                                 run_cli):
    out = tmp_path / "ray.h5"
    r = run_cli(generate_main, *SMALL_ARGS, "--out", out, "--quiet", "--backend", "ray",
                "--address", cluster.address)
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
def test_dead_workers_are_retried_and_resume_skips_finished_shards(cluster, small_file,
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
    cluster.ray.init(address=cluster.address, runtime_env={"worker_process_setup_hook": hook},
                     log_to_driver=False)
    try:
        generate(small_config, out, resume=True, progress=False,
                 backend=RayCluster(transfer="shared-fs", max_retries=2))
    finally:
        cluster.ray.shutdown()
    assert (marks / "died-1-with-its-part-written").exists()
    attempts = sorted(p.name.split("-")[1] for p in marks.glob("shard-*"))
    assert attempts == ["0", "0", "1", "1"]  # each died once and ran again; 2 never ran
    pairs = _pairs(out)
    assert len(pairs) == 24 and len(set(pairs)) == 24  # every pair once
    assert out.read_bytes() == small_file.read_bytes()
    assert not parts.exists()


@needs_ray
@pytest.mark.slow
def test_a_shard_that_keeps_killing_its_worker_fails_in_one_line(cluster, small_config, tmp_path):
    from chid.ray_backend import RayCluster

    out = tmp_path / "failed.h5"
    marks = tmp_path / "marks"
    marks.mkdir()
    config = dataclasses.replace(small_config, pairs=8)  # one shard
    hook = _faulty_workers(str(marks), die_before=(0,), die_after=())
    cluster.ray.init(address=cluster.address, runtime_env={"worker_process_setup_hook": hook},
                     log_to_driver=False)
    try:
        with pytest.raises(GenerateError) as e:
            generate(config, out, progress=False, backend=RayCluster(max_retries=0))
    finally:
        cluster.ray.shutdown()
    message = str(e.value)
    assert message.startswith("shard 0 failed on the Ray cluster (") and "\n" not in message
    assert message.endswith("rerun with --resume")
    assert [p.name.split("-")[1] for p in marks.iterdir()] == ["0"]  # no retry with 0 retries
    assert not out.exists() and sorted(os.listdir(parts_dir(out))) == ["plan.json"]
