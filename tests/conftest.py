"""Shared fixtures: a private mesh cache and small generated CHID files."""
import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _mesh_cache(tmp_path_factory):
    # Keep derived meshes of the test run out of the user's ~/.cache.
    os.environ["CHID_CACHE_DIR"] = str(tmp_path_factory.mktemp("chid-cache"))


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
