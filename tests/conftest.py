"""Shared fixtures: a private mesh cache, small generated CHID files, a local Ray cluster."""
import os
import shutil
import tempfile

import pytest


def pytest_configure(config):
    # Derived meshes of the test run stay out of the user's ~/.cache, from before collection on
    # (some test modules build the catalogue at import), and are removed at the end.
    config._chid_cache = tempfile.mkdtemp(prefix="chid-test-cache-")
    os.environ["CHID_CACHE_DIR"] = config._chid_cache
    if "PYTEST_XDIST_WORKER" in os.environ:
        # One of several test processes (pyproject's addopts): one torch thread each, so that
        # the processes share the cores instead of each spreading over all of them.
        os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_unconfigure(config):
    shutil.rmtree(getattr(config, "_chid_cache", ""), ignore_errors=True)


@pytest.fixture
def one_thread():
    """One torch thread for the test, then the caller's count again. Tiny convolutions run
    fastest on one thread, and a short training run's float rounding, and so its trajectory,
    depends on the thread count: one count makes the test one computation under -n 0 and
    under xdist's workers alike."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def small_config():
    from chid.config import GenerateConfig

    return GenerateConfig.for_split("train", pairs=24, shard_size=8, seed=3)


@pytest.fixture(scope="session")
def small_file(tmp_path_factory, small_config):
    """24 train pairs in 3 shards, generated once per session with one worker."""
    from chid.generate import generate

    path = tmp_path_factory.mktemp("chid") / "small.h5"
    generate(small_config, path, workers=1, progress=False)
    return path


@pytest.fixture(scope="session")
def ray_cluster():
    """A 2-CPU Ray head on 127.0.0.1 for the session (tests/ray_cluster.py), skipped without Ray."""
    from tests.ray_cluster import HAVE_RAY, local_cluster

    if not HAVE_RAY:
        pytest.skip('Ray is not installed: pip install -e ".[ray]"')
    with local_cluster() as cluster:
        yield cluster
