"""A local Ray cluster for the tests of both Ray backends (chid-generate's shards, policy-eval's
episodes): the session fixture ``ray_cluster`` of tests/conftest.py.

The cluster is a 2-CPU head of ``ray start --head --block`` on the loopback address, its temp
dir, token and its workers' TMPDIR in one folder; the processes and the folder are gone after the
session (checked). One head serves the session: Ray reads its environment when first imported,
so every driver of the session must see the head's."""
import contextlib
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
from typing import Iterator, NamedTuple

import pytest

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason='Ray is not installed: pip install -e ".[ray]"')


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


def _gone(head: subprocess.Popen, root: Path, seconds: float) -> bool:
    """Wait up to ``seconds`` for the head's processes to exit; True once none is left."""
    deadline = time.time() + seconds
    while _processes_of(head.pid, str(root)):
        if time.time() >= deadline:
            return False
        time.sleep(0.2)
    return True


def _stop(head: subprocess.Popen, root: Path) -> list[int]:
    """Stop the head and everything it started: what outlives it by 10 s (a worker may still be
    finishing) is sent SIGTERM, then, 5 s later, SIGKILL; each step only while some process is
    left. The pids still alive after that: processes left behind."""
    head.send_signal(signal.SIGTERM)  # --block: the head stops every process it started
    try:
        head.wait(30)
    except subprocess.TimeoutExpired:
        head.kill()
        head.wait()
    if _gone(head, root, 10):
        return []
    for sig in (signal.SIGTERM, signal.SIGKILL):  # ours: in the head's session or its folder
        for pid in _processes_of(head.pid, str(root)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        if _gone(head, root, 5):
            return []
    return _processes_of(head.pid, str(root))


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


@contextlib.contextmanager
def local_cluster() -> Iterator[Cluster]:
    """A 2-CPU Ray head on 127.0.0.1; no process or file of it is left after (checked)."""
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
