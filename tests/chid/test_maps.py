import numpy as np
import pytest
import trimesh

from chid.catalogue import builtin_catalogue
from chid.geometry import hull_planes
from chid.maps import heightmap_from_rgbd, object_geometry, render_state_maps
from chid.sim import Simulation
from chid.workspace import Camera, Workspace


def _box(extents):
    m = trimesh.creation.box(extents)
    m.apply_translation([0, 0, extents[2] / 2])
    return [m.vertices]


def test_box_heightmap_is_exact():
    ws = Workspace()
    parts = _box((0.035, 0.07, 0.05))          # 10 x 20 pixels, 5 cm tall
    geom = object_geometry(parts, [hull_planes(p) for p in parts], (1.0, 1.0, 1.0))
    # Centre the box on a pixel corner so that it covers whole pixels.
    corner = ws.pixel_to_world(100, 50) - ws.resolution / 2
    pose = np.array([[*corner, 0.0, 0, 0, 0, 1]])
    maps = render_state_maps([geom], [(1.0, 0.0, 0.0)], pose, ws)
    covered = maps.depth > 0
    rows, cols = np.nonzero(covered)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (90, 109, 45, 54)
    assert covered.sum() == 200
    assert np.allclose(maps.depth[covered], 0.05, atol=1e-6)
    assert np.array_equal(maps.seg > 0, covered) and set(np.unique(maps.seg)) == {0, 1}
    # The top face is lit from above: red, shaded, and the table keeps its color.
    assert (maps.color[covered][:, 0] > 200).all() and (maps.color[covered][:, 1:] == 0).all()
    assert len(np.unique(maps.color[~covered].reshape(-1, 3), axis=0)) == 1


def test_scaling_and_rotation_of_planes():
    ws = Workspace()
    parts = _box((0.02, 0.02, 0.02))
    planes = [hull_planes(p) for p in parts]
    geom = object_geometry(parts, planes, (2.0, 1.0, 1.5))   # 4 x 2 x 3 cm
    yaw = np.pi / 2
    pose = np.array([[0.5, 0.0, 0.0, 0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]])
    maps = render_state_maps([geom], [(0.5, 0.5, 0.5)], pose, ws)
    covered = maps.depth > 0
    assert np.allclose(maps.depth[covered], 0.03, atol=1e-6)
    rows, cols = np.nonzero(covered)
    # Turned by 90 degrees, the 4 cm side lies along y (rows).
    assert (rows.max() - rows.min() + 1) * ws.resolution == pytest.approx(0.04, abs=ws.resolution)
    assert (cols.max() - cols.min() + 1) * ws.resolution == pytest.approx(0.02, abs=ws.resolution)


def test_heightmap_from_rgbd_of_a_synthetic_plane():
    # A camera 1 m above the table looking straight down at a flat 10 cm high slab.
    ws = Workspace()
    cam = Camera(position=(0.5, 0.0, 1.0), target=(0.5, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                 width=400, height=400, fov_y_deg=50.0)
    depth = np.full((cam.height, cam.width), 0.9)
    color = np.full((cam.height, cam.width, 3), 200, np.uint8)
    c_map, d_map = heightmap_from_rgbd(color, depth, cam.intrinsics(), cam.pose(), ws)
    seen = d_map > 0
    assert seen.sum() > 1000
    assert np.allclose(d_map[seen], 0.1, atol=1e-6) and (c_map[seen] == 200).all()
    # The pixel under the optical axis is the workspace centre.
    r, c = ws.world_to_pixel([0.5, 0.0])
    assert seen[r, c]


@pytest.fixture(scope="module")
def pile():
    """A settled 5-object test scene in a simulation with visual shapes."""
    from chid.config import SceneConfig
    from chid.scenes import sample_scene

    cat = builtin_catalogue()
    ws = Workspace()
    sim = Simulation(ws, visuals=True)
    rng = np.random.default_rng(5)
    spec = sample_scene(rng, cat, "test", SceneConfig(objects_min=5, objects_max=5,
                                                      difficulty="difficult"), ws.center)
    assert sim.load_scene(spec, cat)
    kinds = [cat.kinds[o.kind] for o in spec.objects]
    geoms = [object_geometry(k.parts, k.planes, o.scale) for k, o in zip(kinds, spec.objects)]
    yield sim, geoms, [o.color for o in spec.objects]
    sim.close()


def test_fast_path_agrees_with_a_simulated_rgbd_camera(pile):
    """The two ways of making state maps give the same depth-state-map of the same scene."""
    sim, geoms, colors = pile
    ws = sim.workspace
    fast = render_state_maps(geoms, colors, sim.poses(), ws)
    cam = Camera(position=(0.5, 0.0, 1.2), target=(0.5, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                 width=640, height=640, fov_y_deg=40.0)
    color, depth = sim.render_rgbd(cam)
    c_map, d_map = heightmap_from_rgbd(color, depth, cam.intrinsics(), cam.pose(), ws)
    objects = fast.seg > 0
    # Inside the camera's view, on the objects: heights agree to within 5 mm on >= 90% of pixels
    # (the rest sit at outlines, where the perspective view sees sides the top view does not).
    close = np.abs(d_map - fast.depth) < 0.005
    assert close[objects].mean() > 0.9
    assert close.mean() > 0.98
    # Same object, same color family: mean color over object pixels within 40 levels.
    assert np.abs(c_map[objects].astype(int) - fast.color[objects].astype(int)).mean() < 40
