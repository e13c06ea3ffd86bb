import json

import numpy as np
import pytest
import trimesh

from chid.catalogue import builtin_catalogue, load_manifest
from chid.config import SceneConfig
from chid.maps import object_geometry, render_state_maps
from chid.scenes import sample_scene
from chid.separation import nearest_clearance, separation_score
from chid.sim import COLLISION_MARGIN, Simulation
from chid.workspace import Workspace

CATALOGUE_NAMES = [k.name for k in builtin_catalogue().kinds]


@pytest.fixture(scope="module")
def sim():
    s = Simulation()
    yield s
    s.close()


@pytest.fixture(scope="module")
def blocks(tmp_path_factory):
    """A catalogue of one 4 x 4 x 4 cm block kind."""
    folder = tmp_path_factory.mktemp("blocks")
    trimesh.creation.box((0.04, 0.04, 0.04)).export(folder / "block.stl")
    (folder / "m.json").write_text(json.dumps({"objects": [
        {"name": "block", "file": "block.stl", "mass": 0.1, "friction": 0.5, "split": "train"}]}))
    return load_manifest(folder / "m.json")


@pytest.mark.parametrize("name", CATALOGUE_NAMES)
def test_every_kind_rests_and_renders(sim, name):
    cat = builtin_catalogue()
    kind = cat.kinds[cat.index(name)]
    sim.reset()
    sim.spawn(kind, (1, 1, 1), kind.colors[0], sim.workspace.center, 0.3)
    assert sim.settle(), f"{name} never came to rest"
    assert sim.is_valid()
    pose = sim.poses()[0]
    assert np.linalg.norm(pose[:2] - sim.workspace.center) < 0.03  # it stays where it was put
    maps = render_state_maps([object_geometry(kind.parts, kind.planes, (1, 1, 1))],
                             [kind.colors[0]], sim.poses(), sim.workspace)
    area = (maps.seg == 1).sum() * sim.workspace.resolution ** 2
    dx, dy, dz = kind.extents
    assert 0.3 * dx * dy < area <= 1.05 * dx * dy + 0.002 * (dx + dy)
    assert 0.5 * min(dx, dy, dz) < maps.depth.max() <= max(dx, dy, dz) + 1e-3


def test_distances_between_blocks_are_exact(sim, blocks):
    kind = blocks.kinds[0]
    sim.reset()
    x0 = 0.4
    for dx in (0.0, 0.05, 0.1 + 0.004):   # gaps: 1 cm to the 2nd, 1.4 cm 2nd to 3rd
        sim.spawn(kind, (1, 1, 1), (1, 0, 0), (x0 + dx, 0.0), 0.0)
    d = sim.distances(cap=0.02)
    skin = 2 * COLLISION_MARGIN                  # both blocks' margins lie in the gap
    assert d[0, 1] == pytest.approx(0.01 - skin, abs=1e-5)
    assert d[1, 2] == pytest.approx(0.014 - skin, abs=1e-5)
    assert d[0, 2] == pytest.approx(0.02)        # 6.4 cm apart: capped
    c = nearest_clearance(d, 0.02)
    assert c == pytest.approx(np.array([0.01, 0.01, 0.014]) - skin, abs=1e-5)
    assert separation_score(c, 0.02) == pytest.approx((0.4 + 0.4 + 0.6) / 3, abs=1e-3)


def test_push_moves_the_block_by_the_push_minus_the_gap(sim, blocks):
    kind = blocks.kinds[0]
    sim.reset()
    sim.spawn(kind, (1, 1, 1), (1, 0, 0), (0.4, 0.0), 0.0)
    assert sim.settle()
    hx = sim.physics.pusher_half_extents[0]
    start = 0.4 - 0.02 - hx - 0.01                # pusher face 1 cm from the block
    assert sim.push((start, 0.0), 0.0, 0.15) == "done"
    x = sim.poses()[0, 0]
    # Pushed 14 cm (15 cm minus the 1 cm gap), plus a little sliding after the pusher stops.
    assert 0.4 + 0.135 < x < 0.4 + 0.17
    assert abs(sim.poses()[0, 1]) < 0.01
    # A start inside the block is refused without moving anything.
    before = sim.poses()
    assert sim.push((x, 0.0), 0.0, 0.15) == "blocked"
    assert np.allclose(sim.poses(), before)


def test_packed_scene_is_valid_and_reproducible():
    cat = builtin_catalogue()
    ws = Workspace()
    cfg = SceneConfig(objects_min=6, objects_max=6, difficulty="difficult")
    poses = []
    for _ in range(2):
        with Simulation(ws) as sim:
            spec = sample_scene(np.random.default_rng(42), cat, "train", cfg, ws.center)
            assert sim.load_scene(spec, cat)
            poses.append(sim.poses())
            clearance = nearest_clearance(sim.distances(0.02), 0.02)
    assert np.array_equal(poses[0], poses[1])
    assert len(spec.objects) == 6 and spec.difficulty == "difficult"
    # Tightly packed: most objects touch or nearly touch a neighbour.
    assert (clearance < 0.005).mean() >= 0.5


def test_a_respawn_at_its_respawn_poses_plays_on_bit_for_bit():
    """Simulation.respawn_poses gives the poses a respawn was given; PyBullet reads back others
    (a rotation matrix turned back into a quaternion, here a bit off), and a push from a respawn
    at those ends elsewhere. A respawn at the given poses, in another client after other work,
    pushes the objects to the same poses, bit for bit; after a step the read-back is the state."""
    cat, ws = builtin_catalogue(), Workspace()
    cfg = SceneConfig(objects_min=6, objects_max=6, difficulty="difficult")
    spec = sample_scene(np.random.default_rng(42), cat, "train", cfg, ws.center)
    with Simulation(ws) as a, Simulation(ws) as b:
        assert a.load_scene(spec, cat) and b.load_scene(spec, cat)
        start = (np.concatenate(a.footprints())[:, 0].min() - 0.03, ws.center[1])   # behind all
        a.respawn(spec, cat, a.poses())
        given, read_back = a.respawn_poses(), a.poses()
        assert not np.array_equal(read_back, given)
        assert a.push(start, 0.0, 0.15) == "done"
        np.testing.assert_array_equal(a.respawn_poses(), a.poses())
        b.respawn(spec, cat, read_back)
        assert b.push(start, 0.0, 0.15) == "done"
        assert not np.array_equal(b.poses(), a.poses())
        b.respawn(spec, cat, given)
        np.testing.assert_array_equal(b.respawn_poses(), given)
        assert b.push(start, 0.0, 0.15) == "done"
        np.testing.assert_array_equal(b.poses(), a.poses())


def test_rgbd_needs_visuals(sim):
    with pytest.raises(RuntimeError, match="visuals=True"):
        sim.render_rgbd()
