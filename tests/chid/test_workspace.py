import json

import numpy as np
import pytest

from chid.config import from_dict
from chid.workspace import Camera, Workspace


def test_defaults_follow_the_released_sim():
    ws = Workspace()
    assert ws.size == 224
    assert ws.resolution == pytest.approx(0.0035)
    assert ws.x_max - ws.x_min == pytest.approx(0.784)


def test_pixel_world_round_trip():
    ws = Workspace()
    rows, cols = np.meshgrid(np.arange(ws.size), np.arange(ws.size), indexing="ij")
    xy = ws.pixel_to_world(rows, cols)
    back = ws.world_to_pixel(xy)
    assert np.array_equal(back[..., 0], rows) and np.array_equal(back[..., 1], cols)
    # Exact values: the first pixel's centre is half a pixel inside the corner.
    assert np.allclose(ws.pixel_to_world(0, 0), [0.108 + 0.00175, -0.392 + 0.00175])
    assert np.allclose(ws.pixel_to_world(223, 223), [0.892 - 0.00175, 0.392 - 0.00175])
    # Any point maps to the pixel whose square holds it.
    assert np.array_equal(ws.world_to_pixel([0.108 + 0.0035 * 10.99, -0.392 + 0.0035 * 3.01]), [3, 10])


def test_contains_and_center():
    ws = Workspace()
    assert np.allclose(ws.center, [0.5, 0.0])
    assert ws.contains([0.5, 0.0]) and not ws.contains([0.9, 0.0]) and not ws.contains([0.5, -0.4])


def test_invalid_workspaces_are_refused():
    with pytest.raises(ValueError):
        Workspace(x_min=1.0, x_max=0.0)
    with pytest.raises(ValueError):
        Workspace(y_max=1.0)  # not square
    with pytest.raises(ValueError):
        Workspace(size=0)


def test_json_round_trip():
    ws = Workspace(size=112, camera=Camera(width=320, height=240))
    assert from_dict(Workspace, json.loads(ws.to_json())) == ws


def test_camera_pose_is_a_right_handed_opencv_frame():
    cam = Camera(position=(0.5, 0.0, 1.0), target=(0.5, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    pose = cam.pose()
    r = pose[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r[:, 2], [0, 0, -1])   # looking down
    assert np.allclose(r[:, 1], [0, -1, 0])   # image down = world -y (world up shows at the top)
    assert np.allclose(r[:, 0], [1, 0, 0])
    k = cam.intrinsics()
    assert k[0, 2] == (cam.width - 1) / 2 and k[1, 2] == (cam.height - 1) / 2
