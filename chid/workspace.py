"""The workspace: table bounds, state-map resolution and the RGB-D camera, in one place.

Frames
------
Robot frame: meters, z up, the table top at z = ``z_min`` (0 by default). A state map is a
``size x size`` grid over the square ``[x_min, x_max] x [y_min, y_max]``; as in VPG, the map's
row index runs along +y and its column index along +x, and pixel ``(row, col)`` covers
``x in [x_min + col*res, x_min + (col+1)*res)``, ``y in [y_min + row*res, ...)``.

Every module imports its bounds, resolution and camera from :class:`Workspace`; no other module
writes these numbers down.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A pinhole RGB-D camera looking at the table (the paper's fixed Kinect).

    ``position`` and ``target`` are in the robot frame (meters); ``up`` is a robot-frame direction
    that appears upwards in the image. The image follows the OpenCV convention: x right, y down,
    z along the optical axis; depth is the z-distance along the optical axis in meters.
    """

    position: tuple[float, float, float] = (0.5, -0.35, 0.95)
    target: tuple[float, float, float] = (0.5, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    width: int = 640
    height: int = 480
    fov_y_deg: float = 55.0  # vertical field of view, close to a Kinect v1/v2 depth camera
    near: float = 0.2
    far: float = 2.0

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K in pixels, OpenCV convention (pixel centres at integer coordinates).

        Square pixels, principal point at the image centre.
        """
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fov_y_deg) / 2)
        return np.array([[f, 0.0, (self.width - 1) / 2], [0.0, f, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def pose(self) -> np.ndarray:
        """4x4 camera-to-robot transform (columns: camera x, y, z axes and origin, robot frame)."""
        eye = np.asarray(self.position, float)
        z = np.asarray(self.target, float) - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(self.up, float))  # x = y cross z with y (down) = -up
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
        return pose


@dataclass(frozen=True)
class Workspace:
    """Table bounds (robot frame, meters), state-map size and the RGB-D camera.

    Defaults follow the authors' released simulation: a 224 x 224 map at 0.0035 m/px, i.e. a
    0.784 m square (docs/paper-notes.md, "State maps"). Where that square sits in front of the robot is not released;
    we centre it at x = 0.5 m, y = 0.
    """

    x_min: float = 0.108
    x_max: float = 0.892
    y_min: float = -0.392
    y_max: float = 0.392
    z_min: float = 0.0  # the table top
    z_max: float = 0.4  # heights are clipped here
    size: int = 224
    camera: Camera = field(default_factory=Camera)

    def __post_init__(self):
        if self.size <= 0:
            raise ValueError(f"map size must be positive, got {self.size}")
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.z_max > self.z_min):
            raise ValueError("workspace bounds must satisfy min < max on every axis")
        if not np.isclose(self.x_max - self.x_min, self.y_max - self.y_min):
            raise ValueError("the workspace must be square so that pixels are square")

    @property
    def resolution(self) -> float:
        """Pixel edge length in meters."""
        return (self.x_max - self.x_min) / self.size

    @property
    def center(self) -> np.ndarray:
        """(x, y) of the workspace centre, robot frame, meters."""
        return np.array([(self.x_min + self.x_max) / 2, (self.y_min + self.y_max) / 2])

    def pixel_to_world(self, rows, cols) -> np.ndarray:
        """Pixel centres -> robot-frame (x, y) in meters; shape (..., 2). Fractional pixels allowed."""
        rows, cols = np.asarray(rows, float), np.asarray(cols, float)
        x = self.x_min + (cols + 0.5) * self.resolution
        y = self.y_min + (rows + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def world_to_pixel(self, xy) -> np.ndarray:
        """Robot-frame (..., 2) meters -> integer (row, col) of the pixel containing the point.

        Points outside the map get indices outside [0, size); use :meth:`contains` to test.
        """
        xy = np.asarray(xy, float)
        col = np.floor((xy[..., 0] - self.x_min) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.y_min) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=-1)

    def contains(self, xy) -> np.ndarray:
        """True where a robot-frame (..., 2) point lies on the mapped part of the table."""
        xy = np.asarray(xy, float)
        return ((xy[..., 0] >= self.x_min) & (xy[..., 0] < self.x_max)
                & (xy[..., 1] >= self.y_min) & (xy[..., 1] < self.y_max))

    def holds(self, xy, margin: float = 0.0) -> bool:
        """The one validity rule of an object's footprint: every robot-frame (k, 2) point of it
        (m; its collision vertices projected on the table) lies on the mapped table at least
        ``margin`` (m) inside its edges, so that the state maps see all of the object."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        return bool(((xy[:, 0] >= self.x_min + margin) & (xy[:, 0] < self.x_max - margin)
                     & (xy[:, 1] >= self.y_min + margin) & (xy[:, 1] < self.y_max - margin)).all())

    def to_json(self) -> str:
        """JSON of the fields; read back with ``chid.config.from_dict(Workspace, json.loads(text))``."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)
