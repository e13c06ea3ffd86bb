"""Color-, depth- and segmentation-state maps: top-down orthographic views in the robot frame.

Two ways to make them, giving the same maps (tests/chid/test_maps.py compares them):

* :func:`render_state_maps`, the simulation fast path. Every collision part is convex, so it
  covers the convex hull of its vertices seen from above, and its top surface over a pixel is
  the lowest of its upward-facing face planes there. This is exact for the geometry PyBullet
  simulates and costs a few milliseconds per map in numpy.
* :func:`heightmap_from_rgbd`, for any RGB-D frame (a real RealSense/Kinect or a simulated
  pinhole camera): back-project, transform to the robot frame, keep the highest point per cell.

Conventions: heights are meters above the table (``Workspace.z_min``), float32; colors uint8 RGB;
segmentation uint8 with 0 for the table and ``i + 1`` for the scene's ``i``-th object; pixel
``(row, col)`` as in :class:`chid.workspace.Workspace`.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from chid.geometry import TABLE_COLOR, quaternion_matrix
from chid.workspace import Workspace

LIGHT = np.array([-0.3, -0.4, 1.0]) / np.linalg.norm([-0.3, -0.4, 1.0])  # towards the light
AMBIENT, DIFFUSE = 0.45, 0.55


@dataclass(frozen=True)
class StateMaps:
    color: np.ndarray  # (S, S, 3) uint8
    depth: np.ndarray  # (S, S) float32, meters above the table
    seg: np.ndarray    # (S, S) uint8, 0 = table, i + 1 = object i


@dataclass(frozen=True)
class ObjectGeometry:
    """Convex parts of one object instance in its own frame, already scaled (meters)."""

    vertices: tuple[np.ndarray, ...]  # (V, 3) per part
    planes: tuple[np.ndarray, ...]    # (F, 4) per part: outward normal n and offset o, n.p + o <= 0 inside


def object_geometry(parts, planes, scale) -> ObjectGeometry:
    """Scale a kind's convex parts (vertices (V, 3), meters) and their planes (F, 4) per axis."""
    scale = np.asarray(scale, float)
    verts, scaled = [], []
    for v, p in zip(parts, planes):
        n = p[:, :3] / scale                      # n.p + o <= 0 for p = x / scale
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        verts.append(np.asarray(v, float) * scale)
        scaled.append(np.column_stack([n / norm, p[:, 3:] / norm]))
    return ObjectGeometry(tuple(verts), tuple(scaled))


def _raster_part(planes: np.ndarray, verts: np.ndarray, ws: Workspace):
    """Top surface of one convex part (world frame) over the pixel centres it covers.

    A convex part covers exactly the convex hull of its vertices' (x, y) projection, and over it
    the top surface is the lowest of the upward-facing face planes. Returns (rows, cols, heights
    (m, world z), Lambert shade of the top face (k,)), or None when no pixel centre is covered.
    """
    res = ws.resolution
    uv = (verts[:, :2] - (ws.x_min, ws.y_min)) / res - 0.5   # (col, row), pixel centres at integers
    c0, r0 = np.maximum(np.ceil(uv.min(0)).astype(int), 0)
    c1, r1 = np.minimum(np.floor(uv.max(0)).astype(int), ws.size - 1)
    if r0 > r1 or c0 > c1:
        return None
    hull = cv2.convexHull(uv.astype(np.float32), clockwise=False)[:, 0].astype(np.float64)
    rows, cols = np.mgrid[r0:r1 + 1, c0:c1 + 1]
    rows, cols = rows.ravel(), cols.ravel()
    if len(hull) >= 3:
        a, b = hull, np.roll(hull, -1, axis=0)
        cross = ((b[:, 0] - a[:, 0])[:, None] * (rows - a[:, 1, None])
                 - (b[:, 1] - a[:, 1])[:, None] * (cols - a[:, 0, None]))
        inside = (cross >= -1e-9).all(0) | (cross <= 1e-9).all(0)
        rows, cols = rows[inside], cols[inside]
    if rows.size == 0:
        return None
    x, y = ws.x_min + (cols + 0.5) * res, ws.y_min + (rows + 0.5) * res
    up = planes[planes[:, 2] > 1e-6]
    z = -(up[:, 0, None] * x + up[:, 1, None] * y + up[:, 3, None]) / up[:, 2, None]
    face = z.argmin(0)
    shade = AMBIENT + DIFFUSE * np.clip(up[:, :3] @ LIGHT, 0.0, 1.0)
    return rows, cols, z[face, np.arange(z.shape[1])], shade[face]


def render_state_maps(geometries, colors, poses, ws: Workspace) -> StateMaps:
    """State maps of objects at ``poses`` ((n, 7): xyz m, quaternion xyzw; robot frame).

    ``geometries[i]`` is the :class:`ObjectGeometry` of object i, ``colors[i]`` its RGB in [0, 1].
    Colors are Lambert-shaded by the top face's normal; the table is :data:`TABLE_COLOR`.
    """
    size = ws.size
    height = np.full((size, size), -np.inf)
    shade = np.ones((size, size), np.float32)
    seg = np.zeros((size, size), np.uint8)
    for i, (geom, pose) in enumerate(zip(geometries, np.asarray(poses, float))):
        rot, t = quaternion_matrix(pose[3:]), pose[:3]
        for verts, planes in zip(geom.vertices, geom.planes):
            n = planes[:, :3] @ rot.T
            world_planes = np.column_stack([n, planes[:, 3] - n @ t])
            hit = _raster_part(world_planes, verts @ rot.T + t, ws)
            if hit is None:
                continue
            rows, cols, top, top_shade = hit
            higher = top > height[rows, cols]
            rows, cols = rows[higher], cols[higher]
            height[rows, cols] = top[higher]
            shade[rows, cols] = top_shade[higher]
            seg[rows, cols] = i + 1
    palette = np.vstack([TABLE_COLOR, np.asarray(colors, float).reshape(-1, 3)]).astype(np.float32)
    rgb = palette[seg] * shade[..., None]
    depth = np.clip(np.where(np.isfinite(height), height - ws.z_min, 0.0), 0.0, ws.z_max - ws.z_min)
    return StateMaps(color=np.round(rgb * 255).astype(np.uint8), depth=depth.astype(np.float32),
                     seg=seg)


def heightmap_from_rgbd(color: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
                        camera_pose: np.ndarray, workspace: Workspace) -> tuple[np.ndarray, np.ndarray]:
    """Project an RGB-D frame into the color- and depth-state maps of ``workspace``.

    Args:
        color: (H, W, 3) uint8 RGB image.
        depth: (H, W) float depth in meters, z along the optical axis; 0 or non-finite = no reading.
        intrinsics: 3x3 pinhole matrix, OpenCV convention (pixel centres at integer coordinates).
        camera_pose: 4x4 camera-to-robot transform; camera frame x right, y down, z forward.
        workspace: the map's bounds and size.

    Returns:
        color map (S, S, 3) uint8 and depth map (S, S) float32 of heights above the table in
        meters. Each cell takes its highest point; cells no point falls in stay 0 (black, table
        height), as in VPG.
    """
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    if color.shape[:2] != (h, w):
        raise ValueError(f"color {color.shape[:2]} and depth {(h, w)} images differ in size")
    v, u = np.mgrid[0:h, 0:w]
    ok = np.isfinite(depth) & (depth > 0)
    z = depth[ok]
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    cam = np.stack([(u[ok] - cx) * z / fx, (v[ok] - cy) * z / fy, z], axis=1)
    pts = cam @ np.asarray(camera_pose)[:3, :3].T + np.asarray(camera_pose)[:3, 3]
    rgb = color[ok]
    keep = workspace.contains(pts[:, :2]) & (pts[:, 2] >= workspace.z_min - 0.01) \
        & (pts[:, 2] <= workspace.z_max)
    pts, rgb = pts[keep], rgb[keep]
    rc = workspace.world_to_pixel(pts[:, :2])
    cell = rc[:, 0] * workspace.size + rc[:, 1]
    order = np.lexsort((-pts[:, 2], cell))          # by cell, highest point first
    cells, first = np.unique(cell[order], return_index=True)
    best = order[first]
    depth_map = np.zeros(workspace.size ** 2, np.float32)
    color_map = np.zeros((workspace.size ** 2, 3), np.uint8)
    depth_map[cells] = np.clip(pts[best, 2] - workspace.z_min, 0.0, workspace.z_max - workspace.z_min)
    color_map[cells] = rgb[best]
    s = workspace.size
    return color_map.reshape(s, s, 3), depth_map.reshape(s, s)
