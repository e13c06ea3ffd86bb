"""A separable toy CHID file: after a separating push (1) the map shows two blobs, else one."""
import numpy as np
import pytest

from chid import schema
from chid.catalogue import builtin_catalogue
from chid.config import GenerateConfig
from chid.generate import write_pairs
from chid.schema import FIELDS


def _blank(n: int):
    """(config, map size, zeroed arrays of every schema field) of an n-pair toy file."""
    config = GenerateConfig.for_split("train", pairs=n)
    size, m = config.workspace.size, config.scene.objects_max
    return config, size, {f.name: np.zeros((n, *f.concrete_shape(size, m)), f.dtype) for f in FIELDS}


def write_toy_file(path, n: int = 192, seed: int = 0, graded: bool = False):
    """With ``graded``, separation scores that vary from pair to pair (drawn from their own
    generator, so that the maps and labels are the plain file's): S before in [0, 0.4) and a
    change dS = S after - S before in [0.05, 0.5) for label 1, above the label rule's margin,
    and in [-0.3, 0) for label 0."""
    config, size, arrays = _blank(n)
    rng = np.random.default_rng(seed)
    for i in range(n):
        label = i % 2
        r, c = rng.integers(40, 150, size=2)
        before = np.zeros((size, size))
        before[r:r + 30, c:c + 30] = 0.05
        after = np.zeros((size, size))
        if label:
            after[r:r + 30, c:c + 12] = 0.05
            after[r:r + 30, c + 22:c + 34] = 0.05
        else:
            after[r:r + 30, c:c + 26] = 0.05
        arrays["before/depth"][i] = schema.depth_to_units(before)
        arrays["after/depth"][i] = schema.depth_to_units(after)
        arrays["before/seg"][i] = before > 0
        arrays["after/seg"][i] = after > 0
        arrays["label"][i] = label
        arrays["separation/after"][i] = 0.1 + 0.5 * label
        arrays["scene/id"][i] = i // 2
        arrays["scene/num_objects"][i] = 3 + i % 3
        arrays["scene/difficulty"][i] = i % 2
        arrays["objects/kind"][i] = [i % 4, 4, -1, -1, -1, -1]
    if graded:
        scores = np.random.default_rng(seed + 100)
        label = arrays["label"].astype(bool)
        s_before = scores.uniform(0.0, 0.4, n).astype(np.float32)
        change = np.where(label, scores.uniform(0.05, 0.5, n), scores.uniform(-0.3, 0.0, n))
        arrays["separation/before"] = s_before
        arrays["separation/after"] = (s_before + change).astype(np.float32)
    write_pairs(path, arrays, config, builtin_catalogue().names, {"stats": "{}"})
    return path


@pytest.fixture(scope="session")
def graded_toy_file(tmp_path_factory):
    """The toy file's maps and labels with separation scores that vary (write_toy_file)."""
    return write_toy_file(tmp_path_factory.mktemp("toy") / "graded.h5", graded=True)


@pytest.fixture(scope="session")
def toy_file(tmp_path_factory):
    return write_toy_file(tmp_path_factory.mktemp("toy") / "toy.h5")


@pytest.fixture(scope="session")
def toy_test_file(tmp_path_factory):
    return write_toy_file(tmp_path_factory.mktemp("toy") / "toy-test.h5", n=64, seed=1)


def write_color_toy_file(path, n: int = 192, seed: int = 1):
    """Pairs that only the color-state-maps tell apart: before and after show the same depth
    blob of one dark colour; after a separating push (1) its right half is white, else it is
    unchanged (two touching objects of equal height, told apart by colour alone)."""
    config, size, arrays = _blank(n)
    rng = np.random.default_rng(seed)
    for i in range(n):
        label = i % 2
        r, c = rng.integers(40, 120, size=2)
        depth = np.zeros((size, size))
        depth[r:r + 60, c:c + 60] = 0.05
        a = rng.integers(30, 110, size=3)
        before = np.zeros((size, size, 3), np.uint8)
        before[r:r + 60, c:c + 60] = a
        after = before.copy()
        if label:
            after[r:r + 60, c + 30:c + 60] = 255
        arrays["before/depth"][i] = arrays["after/depth"][i] = schema.depth_to_units(depth)
        arrays["before/color"][i], arrays["after/color"][i] = before, after
        arrays["before/seg"][i] = arrays["after/seg"][i] = depth > 0
        arrays["label"][i] = label
        arrays["separation/after"][i] = 0.1 + 0.5 * label
        arrays["scene/id"][i] = i // 2
        arrays["scene/num_objects"][i] = 3
        arrays["objects/kind"][i] = [0, 4, -1, -1, -1, -1]
    write_pairs(path, arrays, config, builtin_catalogue().names, {"stats": "{}"})
    return path


@pytest.fixture(scope="session")
def color_toy_file(tmp_path_factory):
    return write_color_toy_file(tmp_path_factory.mktemp("toy") / "color-toy.h5")
