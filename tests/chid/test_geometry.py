import numpy as np

from chid.geometry import hull_planes, quat_yaw, quaternion_matrix


def test_quaternion_matrix():
    q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert np.allclose(quaternion_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])


def test_quat_yaw_turns_about_z():
    assert np.allclose(quaternion_matrix(quat_yaw(np.pi / 2)), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert quat_yaw(0.0) == [0.0, 0.0, 0.0, 1.0]


def test_hull_planes_of_a_cube_are_its_six_faces():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    planes = hull_planes(cube)
    assert planes.shape == (6, 4)
    assert np.allclose(np.abs(planes[:, :3]).sum(1), 1)             # axis-aligned unit normals
    assert np.all(cube @ planes[:, :3].T + planes[:, 3] <= 1e-9)    # n.p + o <= 0 inside
