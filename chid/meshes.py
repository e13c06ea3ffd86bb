"""Procedural geometry of CHID's 30 built-in household object kinds.

Every kind is composed from a handful of small, pure, deterministic primitives:

* :func:`lathe` - a closed surface of revolution from an (r, z) profile;
* :func:`revolved_solid` - a solid of revolution whose collision parts are convex slabs;
* :func:`open_vessel` - a hollow open-top vessel whose wall is made of convex wedge segments;
* :func:`rounded_box`, :func:`ellipsoid` - single convex solids;
* :func:`tube` - a swept circular tube along a planar path (bananas, tools, cup handles).

:func:`random_kind` draws a randomised primitive kind (not in the paper) from a generator.
:func:`convex_decomposition` splits a user's non-convex mesh into convex parts (V-HACD).

All lengths are meters, masses kilograms. Each builder returns a :class:`KindMesh` in the
canonical frame: z up, resting on the plane z = 0, footprint bounding box centred on x = y = 0.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from chid.bullet import import_pybullet

_EPS = 1e-12


@dataclass(frozen=True)
class KindMesh:
    """A household object kind's geometry at its nominal real-world size.

    Frame: meters, z up, the object in its canonical resting pose on the plane z = 0
    (min z == 0 exactly), x/y centred on the centre of its footprint's bounding box.
    """

    visual: trimesh.Trimesh              # one mesh for rendering, <= 2000 faces
    parts: tuple[trimesh.Trimesh, ...]   # convex collision parts (each part.is_convex), 1..32 parts


@dataclass(frozen=True)
class BuiltinKind:
    """One built-in object kind: how to build its mesh and its physical properties."""

    name: str                 # snake_case, unique
    split: str                # "train" or "test"
    build: Callable[[], KindMesh]
    mass_kg: float            # realistic mass of the real item
    friction: float           # lateral friction coefficient against a table (0.3 .. 1.0)
    colors: tuple[tuple[float, float, float], ...]   # palette of RGB in [0, 1]
    size_jitter: float = 0.1  # relative per-axis scale variation U(1-j, 1+j)


# --- low-level helpers ---------------------------------------------------------------------------

def _hull(points) -> trimesh.Trimesh:
    """Convex hull mesh of a point set (meters)."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def _hull_volume(points) -> float:
    """Volume (m^3) of the convex hull of a point set; 0 for flat or degenerate sets."""
    try:
        return float(ConvexHull(np.asarray(points, dtype=float)).volume)
    except (QhullError, ValueError):
        return 0.0


def _concat(meshes: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Disjoint union of closed meshes (vertices are not merged, so each stays watertight)."""
    vertices, faces, offset = [], [], 0
    for m in meshes:
        vertices.append(np.asarray(m.vertices, dtype=float))
        faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
        offset += len(m.vertices)
    return trimesh.Trimesh(np.vstack(vertices), np.vstack(faces), process=False)


def _ring_stack(centers, radii, u, v, segments: int):
    """Closed surface through a sequence of circles ("rings").

    Ring k is ``centers[k] + radii[k] * (cos t * u[k] + sin t * v[k])`` for
    ``t = 2 pi m / segments``; a ring of radius 0 collapses to one vertex. The first and last
    rings must have radius 0 so the surface is closed. Returns the mesh (outward normals,
    watertight) and the list of ring vertex arrays, one per input ring, in meters.
    """
    theta = 2.0 * np.pi * np.arange(segments) / segments
    cos_t, sin_t = np.cos(theta)[:, None], np.sin(theta)[:, None]
    rings, index, n = [], [], 0
    for c, r, uu, vv in zip(np.asarray(centers, float), np.asarray(radii, float),
                            np.asarray(u, float), np.asarray(v, float)):
        pts = c[None] if r <= _EPS else c + r * (cos_t * uu + sin_t * vv)
        rings.append(pts)
        index.append(np.arange(n, n + len(pts)))
        n += len(pts)
    m0 = np.arange(segments)
    m1 = (m0 + 1) % segments
    faces = []
    for a, b in zip(index[:-1], index[1:]):
        if len(a) == 1 and len(b) == 1:
            continue
        if len(a) == 1:
            faces.append(np.column_stack([np.full(segments, a[0]), b[m1], b[m0]]))
        elif len(b) == 1:
            faces.append(np.column_stack([a[m0], a[m1], np.full(segments, b[0])]))
        else:
            faces.append(np.column_stack([a[m0], a[m1], b[m1]]))
            faces.append(np.column_stack([a[m0], b[m1], b[m0]]))
    mesh = trimesh.Trimesh(np.vstack(rings), np.vstack(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh, rings


def _convex_slabs(rings, tol: float = 0.02, max_parts: int = 8) -> tuple[trimesh.Trimesh, ...]:
    """Convex collision parts for a ring stack whose consecutive rings bound convex slabs.

    Consecutive slabs are merged greedily while the hull of the merged group is at most
    ``1 + tol`` times the summed slab volumes; the tolerance doubles until at most
    ``max_parts`` parts remain. Flat (zero-volume) groups are dropped.
    """
    slab_vol = [_hull_volume(np.vstack(rings[i:i + 2])) for i in range(len(rings) - 1)]
    while True:
        groups, start, acc = [], 0, slab_vol[0]
        for i in range(1, len(slab_vol)):
            merged = _hull_volume(np.vstack(rings[start:i + 2]))
            if acc <= 0.0 or merged <= (1.0 + tol) * (acc + slab_vol[i]):
                acc += slab_vol[i]
            else:
                groups.append((start, i))
                start, acc = i, slab_vol[i]
        groups.append((start, len(rings) - 1))
        points = [np.vstack(rings[s:e + 1]) for s, e in groups]
        points = [p for p in points if _hull_volume(p) > 0.0]
        if len(points) <= max_parts:
            return tuple(_hull(p) for p in points)
        tol *= 2.0


def _lathe_rings(profile_rz, segments: int, scale_xy=(1.0, 1.0)):
    """Profile closed onto the axis, and the ring stack of :func:`lathe`."""
    p = np.asarray(profile_rz, dtype=float)
    if p[0, 0] > _EPS:
        p = np.vstack([[0.0, p[0, 1]], p])
    if p[-1, 0] > _EPS:
        p = np.vstack([p, [0.0, p[-1, 1]]])
    n = len(p)
    centers = np.column_stack([np.zeros(n), np.zeros(n), p[:, 1]])
    u = np.tile([scale_xy[0], 0.0, 0.0], (n, 1))
    v = np.tile([0.0, scale_xy[1], 0.0], (n, 1))
    mesh, rings = _ring_stack(centers, p[:, 0], u, v, segments)
    return p, mesh, rings


# --- public primitives ---------------------------------------------------------------------------

def lathe(profile_rz, segments: int = 32, scale_xy=(1.0, 1.0)) -> trimesh.Trimesh:
    """Closed surface of revolution about the z axis.

    ``profile_rz`` is a polyline of (radius, height) points in meters; its ends are closed onto
    the axis if they are off it. ``scale_xy`` stretches the circles into ellipses.
    """
    return _lathe_rings(profile_rz, segments, scale_xy)[1]


def convex_solid(visual: trimesh.Trimesh) -> KindMesh:
    """A (near-)convex object: its single collision part is the hull of the visual mesh."""
    return KindMesh(visual, (_hull(visual.vertices),))


def revolved_solid(profile_rz, segments: int = 32, scale_xy=(1.0, 1.0),
                   max_parts: int = 8) -> KindMesh:
    """Solid of revolution (bottles, jars, pears) with convex slab collision parts.

    ``profile_rz``: (radius, height) points in meters with non-decreasing height; parts are
    the hulls of consecutive groups of frustum slabs (one part when the shape is convex).
    """
    _, mesh, rings = _lathe_rings(profile_rz, segments, scale_xy)
    return KindMesh(mesh, _convex_slabs(rings, max_parts=max_parts))


def open_vessel(outer_rz, wall: float, bottom: float, wedges: int = 14, sub: int = 2,
                bands: int = 1) -> KindMesh:
    """Hollow open-top vessel (mug, bowl, cup, glass) whose cavity stays empty.

    ``outer_rz``: outer (radius, height) profile in meters from the foot (z = 0) to the rim,
    height strictly increasing. ``wall``: horizontal wall thickness, ``bottom``: thickness of
    the floor (meters). Collision: one convex bottom disc plus ``wedges`` x ``bands`` convex
    wall segments (each wedge spans ``sub`` visual segments around the axis).
    """
    outer = np.asarray(outer_rz, dtype=float)
    r_bottom = float(np.interp(bottom, outer[:, 1], outer[:, 0]))
    below = outer[outer[:, 1] < bottom]
    outer = np.vstack([below, [[r_bottom, bottom]], outer[outer[:, 1] > bottom]])
    wall_levels = outer[len(below):]
    inner = wall_levels[::-1] - [wall, 0.0]
    profile = np.vstack([[[0.0, 0.0]], outer, inner, [[0.0, bottom]]])
    segments = wedges * sub
    _, mesh, rings = _lathe_rings(profile, segments)

    outer_rings = rings[1:1 + len(outer)]
    wall_outer = outer_rings[len(below):]
    wall_inner = rings[1 + len(outer):1 + len(outer) + len(inner)][::-1]
    parts = [_hull(np.vstack([rings[0]] + outer_rings[:len(below) + 1]))]
    cuts = np.unique(np.round(np.linspace(0, len(wall_levels) - 1, bands + 1)).astype(int))
    for j in range(wedges):
        idx = (j * sub + np.arange(sub + 1)) % segments
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            pts = [ring[idx] for ring in wall_outer[lo:hi + 1] + wall_inner[lo:hi + 1]]
            parts.append(_hull(np.vstack(pts)))
    return KindMesh(mesh, tuple(parts))


def rounded_box(extents, radius: float = 0.0, steps: int = 3) -> KindMesh:
    """Box of the given (x, y, z) extents in meters, edges rounded with ``radius`` meters."""
    half = np.asarray(extents, dtype=float) / 2.0
    if radius <= 0.0:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return convex_solid(_hull(corners * half))
    a, e = np.meshgrid(np.linspace(0, np.pi / 2, steps + 1), np.linspace(0, np.pi / 2, steps + 1))
    octant = np.column_stack([(np.cos(e) * np.cos(a)).ravel(), (np.cos(e) * np.sin(a)).ravel(),
                              np.sin(e).ravel()])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    pts = np.vstack([s * (half - radius + radius * octant) for s in signs])
    return convex_solid(_hull(np.unique(np.round(pts, 12), axis=0)))


def ellipsoid(radii, z_cut: float | None = None, pointy: float = 1.0, rings: int = 14,
              segments: int = 32) -> KindMesh:
    """Ellipsoid centred at the origin with semi-axes ``radii`` = (a, b, c) in meters.

    ``z_cut`` in (-1, 1) flattens it below z = z_cut * c (a standing fruit, a mouse dome);
    ``pointy`` > 1 sharpens the tips on the z axis (a lemon). Single convex part.
    """
    a, b, c = radii
    t0 = 0.0 if z_cut is None else float(np.arccos(-z_cut))
    t = np.linspace(t0, np.pi, rings)
    r = a * np.sin(t) ** pointy
    r[-1] = 0.0
    profile = np.column_stack([r, -c * np.cos(t)])
    return convex_solid(lathe(profile, segments, scale_xy=(1.0, b / a)))


def tube(path, radii, sides: int = 16, up=(0.0, 0.0, 1.0), round_ends=(True, True),
         cap_steps: int = 3, max_parts: int = 8) -> KindMesh:
    """Circular tube swept along a planar polyline, with rounded or flat ends.

    ``path``: (n, 3) station centres in meters lying in a plane perpendicular to ``up``;
    ``radii``: (n,) tube radius per station in meters. Parts: convex slabs between rings.
    """
    path = np.asarray(path, dtype=float)
    radii = np.asarray(radii, dtype=float)
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)

    def cap(end: int, sign: float, phis):
        """Stations closing the tube at ``end``: a hemisphere, or a flat disc if ``phis`` is empty."""
        p, r, t = path[end], radii[end], tangent[end]
        if len(phis) == 0:
            return [p], [0.0], [t]
        return ([p + sign * t * r * np.sin(f) for f in phis],
                [0.0 if np.isclose(f, np.pi / 2) else r * np.cos(f) for f in phis], [t] * len(phis))

    hemi = np.linspace(0.0, np.pi / 2, cap_steps + 1)[1:]
    start = cap(0, -1.0, hemi[::-1] if round_ends[0] else [])
    end = cap(-1, 1.0, hemi if round_ends[1] else [])
    centers = np.vstack([start[0], path, end[0]])
    rad = np.concatenate([start[1], radii, end[1]])
    tang = np.vstack([start[2], tangent, end[2]])
    v = np.cross(tang, up)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    mesh, rings = _ring_stack(centers, rad, np.tile(up, (len(rad), 1)), v, sides)
    return KindMesh(mesh, _convex_slabs(rings, max_parts=max_parts))


def cup_handle(outer_rz, wall: float, z_top: float, z_bottom: float, reach: float,
               radius: float) -> KindMesh:
    """C-shaped handle on the +x side of a vessel with outer profile ``outer_rz`` (meters).

    The handle's ends sink into the wall by 60 % of ``wall`` (never into the cavity); it bulges
    ``reach`` meters out from the wall. Three convex parts.
    """
    outer = np.asarray(outer_rz, dtype=float)
    x_top, x_bottom = (float(np.interp(z, outer[:, 1], outer[:, 0])) + radius - 0.6 * wall
                       for z in (z_top, z_bottom))
    phi = np.linspace(np.pi / 2, -np.pi / 2, 11)
    s = (1.0 - np.sin(phi)) / 2.0
    path = np.column_stack([x_top + (x_bottom - x_top) * s + reach * np.cos(phi),
                            np.zeros_like(phi), z_top + (z_bottom - z_top) * s])
    return tube(path, np.full(len(phi), radius), sides=10, up=(0.0, 1.0, 0.0), max_parts=3)


def combine(*pieces: KindMesh) -> KindMesh:
    """One object from several pieces: visuals concatenated, parts collected."""
    return KindMesh(_concat([p.visual for p in pieces]),
                    tuple(part for p in pieces for part in p.parts))


def transformed(piece: KindMesh, matrix) -> KindMesh:
    """A copy of ``piece`` moved by a 4x4 homogeneous transform (meters)."""
    def move(m: trimesh.Trimesh) -> trimesh.Trimesh:
        m = m.copy()
        m.apply_transform(matrix)
        return m
    return KindMesh(move(piece.visual), tuple(move(p) for p in piece.parts))


def translated(piece: KindMesh, offset) -> KindMesh:
    """A copy of ``piece`` shifted by ``offset`` (meters)."""
    return transformed(piece, trimesh.transformations.translation_matrix(offset))


def lying(piece: KindMesh) -> KindMesh:
    """A copy of ``piece`` rotated so its z axis lies along x (an elongated item on its side)."""
    return transformed(piece, trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))


def placed(piece: KindMesh) -> KindMesh:
    """``piece`` in the canonical frame: min z = 0, footprint bounding box centred on x = y = 0."""
    lo, hi = piece.visual.bounds
    return translated(piece, [-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]])


def _stem(z0: float, length: float, radius: float = 0.002, lean: float = 0.002) -> KindMesh:
    """Visual-only fruit stalk (no collision part) rising from height ``z0`` (meters)."""
    path = [[0.0, 0.0, z0], [lean / 2, 0.0, z0 + length / 2], [lean, 0.0, z0 + length]]
    visual = tube(path, [radius] * 3, sides=8, up=(0.0, 1.0, 0.0), cap_steps=1).visual
    return KindMesh(visual, ())


# --- builders: train kinds -----------------------------------------------------------------------

def soda_can() -> KindMesh:
    """330 ml soda can: 6.6 cm diameter, 12.2 cm tall, tapered top and bottom."""
    return placed(revolved_solid([(0.026, 0.0), (0.033, 0.007), (0.033, 0.108), (0.0275, 0.119),
                                  (0.027, 0.122)]))


def water_bottle() -> KindMesh:
    """0.5 l PET water bottle: 6.4 cm diameter, 17.5 cm tall with shoulder, neck and cap."""
    return placed(revolved_solid([(0.029, 0.0), (0.032, 0.004), (0.032, 0.105), (0.029, 0.125),
                                  (0.021, 0.14), (0.0125, 0.152), (0.0125, 0.156),
                                  (0.015, 0.1565), (0.015, 0.175)]))


_MUG = [(0.038, 0.0), (0.041, 0.004), (0.041, 0.095)]


def mug() -> KindMesh:
    """Ceramic coffee mug: 8.2 cm diameter, 9.5 cm tall, 4 mm wall, C handle."""
    return placed(combine(open_vessel(_MUG, wall=0.004, bottom=0.007),
                          cup_handle(_MUG, 0.004, 0.078, 0.022, reach=0.022, radius=0.005)))


def bowl() -> KindMesh:
    """Ceramic cereal bowl: 15 cm rim diameter, 6.5 cm tall, on a 7 cm foot."""
    return placed(open_vessel([(0.035, 0.0), (0.05, 0.012), (0.066, 0.032), (0.075, 0.065)],
                              wall=0.005, bottom=0.007, wedges=15, bands=2))


def cereal_box() -> KindMesh:
    """Small cereal box standing upright: 14 x 6.5 x 19 cm."""
    return placed(rounded_box((0.14, 0.065, 0.19), 0.002))


def tea_box() -> KindMesh:
    """Box of 20 tea bags: 13.5 x 7.5 x 7 cm."""
    return placed(rounded_box((0.135, 0.075, 0.07), 0.002))


def toothpaste_box() -> KindMesh:
    """Toothpaste carton lying flat: 18 x 4.5 x 4 cm."""
    return placed(rounded_box((0.18, 0.045, 0.04), 0.002))


def sponge() -> KindMesh:
    """Kitchen sponge: 11 x 7 x 3 cm, softly rounded edges."""
    return placed(rounded_box((0.11, 0.07, 0.03), 0.005))


def soap_bar() -> KindMesh:
    """Bar of soap: 9 x 6 x 3 cm, strongly rounded."""
    return placed(rounded_box((0.09, 0.06, 0.03), 0.012, steps=4))


def apple() -> KindMesh:
    """Apple: 7.6 cm diameter, 7 cm tall, dimpled top and a stalk (visual only)."""
    body = convex_solid(lathe([(0.0, 0.003), (0.014, 0.0), (0.027, 0.006), (0.036, 0.018),
                               (0.038, 0.032), (0.036, 0.047), (0.029, 0.062), (0.018, 0.07),
                               (0.008, 0.069), (0.0, 0.064)]))
    return placed(combine(body, _stem(0.062, 0.014)))


def lemon() -> KindMesh:
    """Lemon lying on its side: 8.5 cm long, 5.8 cm diameter, pointed ends."""
    return placed(lying(ellipsoid((0.029, 0.029, 0.0425), pointy=1.25, rings=16)))


def banana() -> KindMesh:
    """Banana lying on its side: about 17 cm long, 3.6 cm thick, curved (radius 12 cm)."""
    s = np.linspace(0.0, 1.0, 15)
    theta = (s - 0.5) * np.radians(80.0)
    path = np.column_stack([0.12 * np.sin(theta), 0.12 * (1 - np.cos(theta)), np.zeros_like(s)])
    radii = 0.005 + 0.013 * np.sin(np.pi * s ** 0.85) ** 0.6
    return placed(tube(path, radii, sides=12, max_parts=8))


def screwdriver() -> KindMesh:
    """Flat-head screwdriver lying on its side: 17.5 cm long, 3.2 cm handle."""
    x = [0.0, 0.006, 0.082, 0.09, 0.097, 0.102, 0.158]
    r = [0.013, 0.016, 0.016, 0.012, 0.005, 0.0032, 0.0032]
    path = np.column_stack([x, np.zeros(len(x)), np.zeros(len(x))])
    return placed(tube(path, r, sides=16))


def salt_shaker() -> KindMesh:
    """Glass salt shaker with a domed metal top: 4.4 cm diameter, 9 cm tall."""
    return placed(revolved_solid([(0.02, 0.0), (0.022, 0.003), (0.022, 0.066), (0.0205, 0.078),
                                  (0.015, 0.086), (0.007, 0.0895), (0.0, 0.09)]))


def jam_jar() -> KindMesh:
    """Glass jam jar with a screw lid: 7 cm diameter, 9.5 cm tall."""
    return placed(revolved_solid([(0.032, 0.0), (0.035, 0.004), (0.035, 0.068), (0.0315, 0.076),
                                  (0.0315, 0.079), (0.034, 0.0795), (0.034, 0.094),
                                  (0.033, 0.095)]))


# --- builders: test kinds ------------------------------------------------------------------------

def tuna_can() -> KindMesh:
    """Flat tuna can: 8.5 cm diameter, 4 cm tall."""
    return placed(revolved_solid([(0.04, 0.0), (0.0425, 0.003), (0.0425, 0.037), (0.041, 0.04)]))


def mustard_bottle() -> KindMesh:
    """Squeezable mustard bottle, oval section 9.6 x 6.4 cm, 18.5 cm tall with a nozzle cap."""
    return placed(revolved_solid([(0.045, 0.0), (0.048, 0.006), (0.048, 0.12), (0.043, 0.138),
                                  (0.03, 0.15), (0.018, 0.153), (0.018, 0.172), (0.008, 0.18),
                                  (0.004, 0.185)], scale_xy=(1.0, 2.0 / 3.0)))


_TEA_CUP = [(0.026, 0.0), (0.03, 0.006), (0.04, 0.028), (0.046, 0.06)]


def tea_cup() -> KindMesh:
    """Porcelain tea cup: 9.2 cm rim, 5 cm foot, 6 cm tall, 4 mm wall, small handle."""
    return placed(combine(open_vessel(_TEA_CUP, wall=0.004, bottom=0.005, wedges=12, bands=2),
                          cup_handle(_TEA_CUP, 0.004, 0.05, 0.018, reach=0.018, radius=0.004)))


def tumbler() -> KindMesh:
    """Drinking glass: 6 cm base, 7.5 cm rim, 10 cm tall, 3 mm wall, 1 cm thick base."""
    return placed(open_vessel([(0.03, 0.0), (0.0375, 0.1)], wall=0.003, bottom=0.01, wedges=16))


def tissue_box() -> KindMesh:
    """Cube tissue box: 11.5 x 11.5 x 12.5 cm."""
    return placed(rounded_box((0.115, 0.115, 0.125), 0.003))


def juice_box() -> KindMesh:
    """200 ml drink carton standing upright: 6.3 x 4 x 10.5 cm."""
    return placed(rounded_box((0.063, 0.04, 0.105), 0.0015))


def remote_control() -> KindMesh:
    """TV remote control lying flat: 17 x 4.8 x 2.2 cm."""
    return placed(rounded_box((0.17, 0.048, 0.022), 0.006))


def butter_pack() -> KindMesh:
    """250 g block of butter: 12.5 x 6.5 x 3.5 cm."""
    return placed(rounded_box((0.125, 0.065, 0.035), 0.003))


def orange() -> KindMesh:
    """Orange: 7.6 cm diameter, 7.2 cm tall, slightly flattened where it rests."""
    return placed(ellipsoid((0.038, 0.038, 0.0365), z_cut=-0.97))


def pear() -> KindMesh:
    """Standing pear: 6.8 cm diameter, 10.2 cm tall, narrow neck and a stalk (visual only)."""
    body = revolved_solid([(0.0, 0.0), (0.018, 0.002), (0.029, 0.011), (0.034, 0.026),
                           (0.033, 0.041), (0.028, 0.055), (0.0225, 0.068), (0.019, 0.08),
                           (0.0155, 0.09), (0.009, 0.098), (0.0, 0.1)])
    return placed(combine(body, _stem(0.097, 0.014)))


def carrot() -> KindMesh:
    """Carrot lying on its side: 17 cm long, 3.2 cm thick at the top, tapering to the tip."""
    s = np.linspace(0.0, 1.0, 9)
    path = np.column_stack([0.16 * s, np.zeros_like(s), np.zeros_like(s)])
    return placed(tube(path, 0.0025 + 0.0135 * (1.0 - s) ** 0.8, sides=16))


def flashlight() -> KindMesh:
    """Flashlight lying on its side: 16 cm long, 2.7 cm body, 3.8 cm head, flat lens."""
    x = [0.0, 0.1, 0.118, 0.147]
    r = [0.0135, 0.0135, 0.019, 0.019]
    path = np.column_stack([x, np.zeros(4), np.zeros(4)])
    return placed(tube(path, r, sides=16, round_ends=(True, False)))


def yogurt_cup() -> KindMesh:
    """Sealed 125 g yogurt cup: 5.6 cm base, 7.4 cm lip, 7.3 cm tall."""
    return placed(revolved_solid([(0.026, 0.0), (0.028, 0.003), (0.035, 0.069), (0.037, 0.07),
                                  (0.037, 0.073)]))


def rubber_duck() -> KindMesh:
    """Bath rubber duck: 11 x 7.4 cm footprint, 9.5 cm tall; body, head and beak."""
    body = translated(ellipsoid((0.048, 0.037, 0.032), z_cut=-0.75, segments=24), [0, 0, 0.024])
    head = translated(ellipsoid((0.024, 0.024, 0.024), rings=12, segments=24),
                      [0.022, 0.0, 0.071])
    beak = translated(ellipsoid((0.013, 0.011, 0.005), rings=8, segments=16), [0.05, 0.0, 0.066])
    return placed(combine(body, head, beak))


def computer_mouse() -> KindMesh:
    """Computer mouse: 11.5 x 6.2 cm, 3.8 cm tall dome."""
    return placed(ellipsoid((0.0575, 0.031, 0.038), z_cut=0.0, rings=12))


# --- randomised kinds ----------------------------------------------------------------------------

RANDOM_FAMILIES = ("box", "cylinder", "lying_cylinder", "ellipsoid", "frustum")


def random_kind(rng: np.random.Generator, name: str, split: str = "train") -> BuiltinKind:
    """One randomised kind (not in the paper): a primitive household-sized solid drawn from
    ``rng``, for training what must carry to kinds never seen (domain randomisation of shape
    and colour).

    The family is one of :data:`RANDOM_FAMILIES`, its dimensions drawn within the range of the
    built-in kinds (footprint 3-21 cm, height 2-15 cm; meters below); the mass is its hull's
    volume at a density of 150-900 kg/m^3, clipped to the built-in kinds' 0.015-0.6 kg; friction
    0.4-0.8; a palette of three colours uniform in RGB, so colour says nothing about the kind.
    """
    family = RANDOM_FAMILIES[int(rng.integers(len(RANDOM_FAMILIES)))]
    u = rng.uniform
    if family == "box":
        extents = (u(0.04, 0.19), u(0.03, 0.12), u(0.02, 0.15))
        params = (extents, u(0.0, 0.25) * min(extents))
        build = _random_box
    elif family == "cylinder":
        params = (u(0.02, 0.05), u(0.03, 0.15), u(0.6, 1.0))
        build = _random_cylinder
    elif family == "lying_cylinder":
        params = (u(0.06, 0.15), u(0.012, 0.03))
        build = _random_lying_cylinder
    elif family == "ellipsoid":
        a = u(0.025, 0.06)
        params = ((a, a * u(0.6, 1.0), u(0.02, 0.05)), u(-0.95, -0.5))
        build = _random_ellipsoid
    else:
        r0 = u(0.02, 0.05)
        params = (r0, r0 * u(0.6, 1.5), u(0.03, 0.12))
        build = _random_frustum
    mesh = build(*params)
    volume = float(mesh.visual.convex_hull.volume)
    mass = float(np.clip(volume * u(150.0, 900.0), 0.015, 0.6))
    colors = tuple(tuple(float(c) for c in rgb) for rgb in u(0.05, 0.95, size=(3, 3)))
    return BuiltinKind(name, split, functools.partial(build, *params), mass, float(u(0.4, 0.8)),
                       colors, 0.05)


def _random_box(extents, radius: float) -> KindMesh:
    return placed(rounded_box(extents, radius))


def _random_cylinder(radius: float, height: float, taper: float) -> KindMesh:
    """An upright can whose bottom and top edges are chamfered by (1 - ``taper``) x 5 mm."""
    chamfer = 0.005 * (1.0 - taper)
    return placed(revolved_solid([(radius - chamfer, 0.0), (radius, chamfer),
                                  (radius, height - chamfer), (radius - chamfer, height)]))


def _random_lying_cylinder(length: float, radius: float) -> KindMesh:
    path = np.column_stack([np.linspace(0.0, length, 3), np.zeros(3), np.zeros(3)])
    return placed(tube(path, [radius] * 3, sides=16))


def _random_ellipsoid(radii, z_cut: float) -> KindMesh:
    return placed(ellipsoid(radii, z_cut=z_cut))


def _random_frustum(r_bottom: float, r_top: float, height: float) -> KindMesh:
    return placed(revolved_solid([(r_bottom, 0.0), (r_top, height)]))


# --- collision decomposition of user meshes -----------------------------------------------------

def convex_decomposition(src: str | os.PathLike, dst: str | os.PathLike,
                         log: str | os.PathLike) -> None:
    """PyBullet's V-HACD: split the mesh in OBJ ``src`` into convex parts, written as one OBJ
    to ``dst`` (its log to ``log``). Loads PyBullet on first use only."""
    import_pybullet().vhacd(os.fspath(src), os.fspath(dst), os.fspath(log))


# --- the catalogue -------------------------------------------------------------------------------

def _kinds() -> dict[str, BuiltinKind]:
    specs = [
        # train
        BuiltinKind("soda_can", "train", soda_can, 0.35, 0.4,
                    ((0.8, 0.1, 0.1), (0.75, 0.75, 0.78), (0.1, 0.25, 0.7), (0.1, 0.55, 0.2))),
        BuiltinKind("water_bottle", "train", water_bottle, 0.45, 0.45,
                    ((0.7, 0.85, 0.95), (0.6, 0.78, 0.9), (0.65, 0.85, 0.7)), 0.05),
        BuiltinKind("mug", "train", mug, 0.32, 0.5,
                    ((0.95, 0.95, 0.93), (0.1, 0.1, 0.1), (0.75, 0.15, 0.15), (0.15, 0.2, 0.45),
                     (0.95, 0.8, 0.2))),
        BuiltinKind("bowl", "train", bowl, 0.35, 0.5,
                    ((0.95, 0.95, 0.92), (0.93, 0.87, 0.75), (0.2, 0.35, 0.65), (0.75, 0.4, 0.25))),
        BuiltinKind("cereal_box", "train", cereal_box, 0.3, 0.5,
                    ((0.95, 0.8, 0.15), (0.8, 0.15, 0.12), (0.2, 0.35, 0.75), (0.95, 0.5, 0.1)),
                    0.05),
        BuiltinKind("tea_box", "train", tea_box, 0.08, 0.5,
                    ((0.15, 0.45, 0.2), (0.85, 0.75, 0.3), (0.6, 0.1, 0.15), (0.95, 0.95, 0.9))),
        BuiltinKind("toothpaste_box", "train", toothpaste_box, 0.14, 0.5,
                    ((0.95, 0.95, 0.95), (0.8, 0.1, 0.1), (0.15, 0.4, 0.8))),
        BuiltinKind("sponge", "train", sponge, 0.015, 0.9,
                    ((0.95, 0.85, 0.2), (0.3, 0.7, 0.3), (0.95, 0.5, 0.6), (0.3, 0.6, 0.9))),
        BuiltinKind("soap_bar", "train", soap_bar, 0.11, 0.5,
                    ((0.95, 0.93, 0.88), (0.9, 0.7, 0.75), (0.7, 0.85, 0.7), (0.85, 0.75, 0.5))),
        BuiltinKind("apple", "train", apple, 0.15, 0.5,
                    ((0.75, 0.1, 0.1), (0.5, 0.75, 0.2), (0.9, 0.75, 0.2), (0.6, 0.15, 0.1))),
        BuiltinKind("lemon", "train", lemon, 0.1, 0.6,
                    ((0.98, 0.88, 0.2), (0.95, 0.8, 0.1), (0.8, 0.85, 0.25))),
        BuiltinKind("banana", "train", banana, 0.12, 0.6,
                    ((0.98, 0.85, 0.25), (0.85, 0.85, 0.3), (0.9, 0.75, 0.2))),
        BuiltinKind("screwdriver", "train", screwdriver, 0.08, 0.5,
                    ((0.85, 0.15, 0.1), (0.95, 0.75, 0.1), (0.1, 0.3, 0.75), (0.1, 0.1, 0.1))),
        BuiltinKind("salt_shaker", "train", salt_shaker, 0.12, 0.45,
                    ((0.9, 0.9, 0.92), (0.75, 0.78, 0.8), (0.2, 0.2, 0.22))),
        BuiltinKind("jam_jar", "train", jam_jar, 0.5, 0.45,
                    ((0.6, 0.1, 0.15), (0.85, 0.45, 0.1), (0.4, 0.1, 0.35), (0.9, 0.3, 0.3))),
        # test
        BuiltinKind("tuna_can", "test", tuna_can, 0.185, 0.4,
                    ((0.75, 0.75, 0.78), (0.2, 0.35, 0.7), (0.9, 0.8, 0.3))),
        BuiltinKind("mustard_bottle", "test", mustard_bottle, 0.45, 0.5,
                    ((0.95, 0.8, 0.1), (0.9, 0.7, 0.05), (0.8, 0.15, 0.1)), 0.05),
        BuiltinKind("tea_cup", "test", tea_cup, 0.16, 0.5,
                    ((0.97, 0.97, 0.95), (0.7, 0.85, 0.9), (0.9, 0.75, 0.8), (0.35, 0.5, 0.4))),
        BuiltinKind("tumbler", "test", tumbler, 0.2, 0.45,
                    ((0.85, 0.9, 0.95), (0.7, 0.75, 0.75), (0.6, 0.75, 0.9))),
        BuiltinKind("tissue_box", "test", tissue_box, 0.22, 0.5,
                    ((0.95, 0.95, 0.95), (0.6, 0.8, 0.9), (0.9, 0.75, 0.85), (0.7, 0.85, 0.6))),
        BuiltinKind("juice_box", "test", juice_box, 0.22, 0.5,
                    ((0.95, 0.6, 0.1), (0.3, 0.7, 0.25), (0.85, 0.2, 0.3), (0.95, 0.9, 0.3))),
        BuiltinKind("remote_control", "test", remote_control, 0.12, 0.6,
                    ((0.1, 0.1, 0.1), (0.3, 0.3, 0.32), (0.85, 0.85, 0.85))),
        BuiltinKind("butter_pack", "test", butter_pack, 0.25, 0.4,
                    ((0.95, 0.85, 0.4), (0.85, 0.7, 0.2), (0.9, 0.9, 0.88))),
        BuiltinKind("orange", "test", orange, 0.18, 0.6,
                    ((1.0, 0.55, 0.05), (0.95, 0.45, 0.05), (0.98, 0.65, 0.15))),
        BuiltinKind("pear", "test", pear, 0.18, 0.55,
                    ((0.7, 0.8, 0.25), (0.85, 0.8, 0.3), (0.7, 0.45, 0.2))),
        BuiltinKind("carrot", "test", carrot, 0.07, 0.6,
                    ((0.95, 0.45, 0.05), (0.9, 0.5, 0.1), (0.85, 0.35, 0.05))),
        BuiltinKind("flashlight", "test", flashlight, 0.15, 0.45,
                    ((0.1, 0.1, 0.1), (0.75, 0.1, 0.1), (0.7, 0.72, 0.75), (0.15, 0.25, 0.6))),
        BuiltinKind("yogurt_cup", "test", yogurt_cup, 0.135, 0.45,
                    ((0.95, 0.95, 0.95), (0.9, 0.6, 0.7), (0.6, 0.75, 0.95), (0.95, 0.85, 0.4))),
        BuiltinKind("rubber_duck", "test", rubber_duck, 0.05, 0.8,
                    ((1.0, 0.85, 0.1), (0.95, 0.6, 0.1), (0.3, 0.6, 0.95))),
        BuiltinKind("computer_mouse", "test", computer_mouse, 0.09, 0.4,
                    ((0.1, 0.1, 0.1), (0.85, 0.85, 0.87), (0.4, 0.4, 0.45))),
    ]
    kinds = {k.name: k for k in specs}
    assert len(kinds) == len(specs), "duplicate kind names"
    return kinds


BUILTIN_KINDS: dict[str, BuiltinKind] = _kinds()
