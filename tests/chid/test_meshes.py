"""Geometry, physics and catalogue checks for the 30 procedural kinds of chid.meshes."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from chid.meshes import BUILTIN_KINDS, KindMesh

NAMES = sorted(BUILTIN_KINDS)

# Open-top vessels whose cavity must stay empty in the collision geometry.
VESSELS = {"mug", "bowl", "tea_cup", "tumbler"}
# Convex items (cans, boxes, round fruit ...) that must be a single convex part.
SINGLE_PART = {"soda_can", "tuna_can", "salt_shaker", "cereal_box", "tea_box", "toothpaste_box",
               "sponge", "soap_bar", "tissue_box", "juice_box", "remote_control", "butter_pack",
               "apple", "orange", "lemon", "computer_mouse"}
# Elongated items that must lie on their side in the canonical pose.
ELONGATED = {"banana", "screwdriver", "toothpaste_box", "carrot", "flashlight", "remote_control"}
CYLINDERS = {"soda_can", "salt_shaker", "jam_jar", "tuna_can", "yogurt_cup"}
BOXES = {"cereal_box", "tea_box", "toothpaste_box", "sponge", "soap_bar", "tissue_box",
         "juice_box", "remote_control", "butter_pack"}
ROUND_FRUIT = {"apple", "lemon", "orange", "pear"}


@functools.lru_cache(maxsize=None)
def built(name: str) -> KindMesh:
    return BUILTIN_KINDS[name].build()


def winding_number(mesh, points) -> np.ndarray:
    """Generalised winding number of closed ``mesh`` at ``points`` (1 inside, 0 outside)."""
    tri = np.asarray(mesh.triangles)[None] - np.asarray(points, float)[:, None, None, :]
    a, b, c = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
           + np.einsum("pfi,pfi->pf", a, c) * lb + np.einsum("pfi,pfi->pf", b, c) * la)
    return np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)


def inside_visual(mesh, points) -> np.ndarray:
    return winding_number(mesh, points) > 0.5


def inside_any_part(parts, point, tol=1e-9) -> bool:
    """Whether ``point`` lies in at least one convex part (half-space test on its faces)."""
    for part in parts:
        d = np.einsum("fi,fi->f", part.face_normals, point - part.triangles[:, 0])
        if np.all(d <= tol):
            return True
    return False


# --- catalogue -----------------------------------------------------------------------------------

def test_thirty_kinds_fifteen_per_split():
    assert len(BUILTIN_KINDS) == 30
    splits = [k.split for k in BUILTIN_KINDS.values()]
    assert splits.count("train") == 15 and splits.count("test") == 15
    assert all(name == kind.name for name, kind in BUILTIN_KINDS.items())
    train = {k.name for k in BUILTIN_KINDS.values() if k.split == "train"}
    test = {k.name for k in BUILTIN_KINDS.values() if k.split == "test"}
    assert not train & test and len(train | test) == 30


def test_every_split_has_the_same_spread_of_shapes():
    for split in ("train", "test"):
        names = {k.name for k in BUILTIN_KINDS.values() if k.split == split}
        for group in (VESSELS, CYLINDERS, BOXES, ROUND_FRUIT, ELONGATED):
            assert names & group, (split, group)


def test_named_groups_exist():
    assert VESSELS | SINGLE_PART | ELONGATED | CYLINDERS | BOXES | ROUND_FRUIT <= set(NAMES)


# --- per-kind geometry ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_canonical_frame_and_dimensions(name):
    mesh = built(name)
    lo, hi = mesh.visual.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.abs((lo[:2] + hi[:2]) / 2.0) < 1e-6)
    ext = hi - lo
    assert np.all((0.03 <= ext[:2]) & (ext[:2] <= 0.20)), ext
    assert 0.015 <= ext[2] <= 0.20, ext
    if ext[2] > 0.13:
        assert ext[:2].min() >= 0.06, ext
    if name in ELONGATED:
        assert ext[:2].max() >= 2.5 * ext[2], ext


@pytest.mark.parametrize("name", NAMES)
def test_visual_mesh(name):
    visual = built(name).visual
    assert 0 < len(visual.faces) <= 2000
    assert visual.is_watertight and visual.is_winding_consistent
    assert visual.volume > 0


@pytest.mark.parametrize("name", NAMES)
def test_collision_parts(name):
    mesh = built(name)
    assert 1 <= len(mesh.parts) <= 32
    lo, hi = mesh.visual.bounds
    for part in mesh.parts:
        assert part.is_convex and part.volume > 0
        assert np.all(part.bounds[0] >= lo - 0.002) and np.all(part.bounds[1] <= hi + 0.002)
    if name in SINGLE_PART:
        assert len(mesh.parts) == 1


@pytest.mark.parametrize("name", sorted(set(NAMES) - VESSELS))
def test_solid_parts_match_visual_volume(name):
    mesh = built(name)
    part_volume = sum(p.volume for p in mesh.parts)
    assert part_volume == pytest.approx(mesh.visual.volume, rel=0.15)


@pytest.mark.parametrize("name", sorted(VESSELS))
def test_vessel_cavity_is_empty(name):
    mesh = built(name)
    visual, parts = mesh.visual, mesh.parts
    top = visual.bounds[1, 2]
    # Inner floor: the first height along the axis that is outside the visual solid.
    zs = np.linspace(1e-4, top, 400)
    axis = np.column_stack([np.zeros_like(zs), np.zeros_like(zs), zs])
    floor = zs[np.argmin(inside_visual(visual, axis))]
    assert 0.002 < floor < 0.5 * top
    cavity = np.array([0.0, 0.0, (floor + top) / 2.0])
    assert not inside_visual(visual, cavity[None])[0]
    assert not inside_any_part(parts, cavity)
    assert inside_any_part(parts, np.array([0.0, 0.0, floor / 2.0]))
    # Wall: the first run of inside samples on rays from the axis at the cavity's mid height.
    radii = np.linspace(0.0, 0.1, 801)
    for angle in (0.3, 1.9, 3.6, 5.1):
        ray = np.column_stack([radii * np.cos(angle), radii * np.sin(angle),
                               np.full_like(radii, cavity[2])])
        inside = inside_visual(visual, ray)
        first = np.argmax(inside)
        assert inside[first], angle
        last = first + np.argmin(inside[first:]) - 1
        mid = ray[(first + last) // 2]
        assert inside_any_part(parts, mid), (angle, mid)
        # The cavity just inside the wall stays free of collision geometry, give or take
        # the chord of one wedge (3 mm).
        assert not inside_any_part(parts, ray[max(first - 24, 0)]), angle


@pytest.mark.parametrize("name", sorted(VESSELS))
def test_vessel_parts_are_wedges_not_a_filled_hull(name):
    mesh = built(name)
    assert len(mesh.parts) >= 12
    part_volume = sum(p.volume for p in mesh.parts)
    assert part_volume == pytest.approx(mesh.visual.volume, rel=0.25)
    assert part_volume < 0.5 * mesh.visual.convex_hull.volume


# --- physics and appearance ----------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_physical_properties(name):
    kind = BUILTIN_KINDS[name]
    assert kind.split in ("train", "test")
    assert 0.01 <= kind.mass_kg <= 1.0
    assert 0.3 <= kind.friction <= 1.0
    assert 2 <= len(kind.colors) <= 5
    assert all(len(c) == 3 and all(0.0 <= x <= 1.0 for x in c) for c in kind.colors)
    assert 0.0 <= kind.size_jitter <= 0.2


@pytest.mark.parametrize("name", NAMES)
def test_density_is_plausible(name):
    """Mass over solid volume lies between a sponge (~30 kg/m^3) and glass/ceramic (2500)."""
    kind, mesh = BUILTIN_KINDS[name], built(name)
    density = kind.mass_kg / mesh.visual.volume
    assert 30.0 <= density <= 2600.0, density


@pytest.mark.parametrize("name", NAMES)
def test_builders_are_deterministic(name):
    a, b = BUILTIN_KINDS[name].build(), BUILTIN_KINDS[name].build()
    assert np.array_equal(a.visual.vertices, b.visual.vertices)
    assert np.array_equal(a.visual.faces, b.visual.faces)
    assert len(a.parts) == len(b.parts)
    for pa, pb in zip(a.parts, b.parts):
        assert np.array_equal(pa.vertices, pb.vertices)
