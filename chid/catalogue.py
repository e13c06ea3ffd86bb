"""Object kinds: the built-in 30 household items, or a manifest of the user's own meshes.

A :class:`Catalogue` is what the generator draws objects from. The built-in one comes from the
procedural meshes of :mod:`chid.meshes`; :func:`load_manifest` turns a folder of OBJ/STL/PLY/GLB
meshes (YCB, Freiburg ...) into a catalogue of the same kind. Collision geometry is a set of
convex parts in both cases; for user meshes that are not convex the parts come from PyBullet's
V-HACD, cached on disk by content hash.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from chid.files import atomic_path, write_text
from chid.geometry import hull_planes
from chid.meshes import BUILTIN_KINDS, convex_decomposition, random_kind

SPLITS = ("train", "test")
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")


class ManifestError(ValueError):
    """A manifest or one of its meshes cannot be used."""


@dataclass(frozen=True, eq=False)
class ObjectKind:
    """One kind of household item at its nominal size.

    Geometry is in the object frame: meters, z up, resting on z = 0, footprint centred at x = y = 0.
    """

    name: str
    split: str
    parts: tuple[np.ndarray, ...]  # vertices (V, 3) of each convex collision part
    planes: tuple[np.ndarray, ...] # face planes (F, 4) of each part, see chid.geometry.hull_planes
    visual_vertices: np.ndarray    # (V, 3) float
    visual_faces: np.ndarray       # (F, 3) int
    collision_file: str            # multi-object OBJ of the parts (PyBullet makes a compound)
    mass_kg: float
    friction: float
    colors: tuple[tuple[float, float, float], ...]
    size_jitter: float
    source: str                    # "builtin", "random" (chid.meshes.random_kind) or the mesh file

    @property
    def extents(self) -> np.ndarray:
        """Nominal (dx, dy, dz) of the collision geometry in meters."""
        pts = np.concatenate(self.parts)
        return pts.max(0) - pts.min(0)

    def describe(self) -> dict:
        return {"name": self.name, "split": self.split, "source": self.source,
                "mass_kg": self.mass_kg, "friction": self.friction,
                "size_jitter": self.size_jitter, "parts": len(self.parts),
                "extents_m": [round(float(e), 4) for e in self.extents]}


@dataclass(frozen=True)
class Catalogue:
    kinds: tuple[ObjectKind, ...]

    def __post_init__(self):
        names = [k.name for k in self.kinds]
        if len(set(names)) != len(names):
            raise ManifestError(f"object names must be unique, got duplicates in {names}")

    @property
    def names(self) -> list[str]:
        return [k.name for k in self.kinds]

    def in_split(self, split: str) -> list[ObjectKind]:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
        return [k for k in self.kinds if k.split == split]

    def without(self, names) -> "Catalogue":
        """The catalogue less the kinds named in ``names`` (scenes then draw from the rest)."""
        names = set(names)
        return Catalogue(tuple(k for k in self.kinds if k.name not in names))

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown object kind {name!r}; known: {', '.join(self.names)}") from None

    def describe(self) -> list[dict]:
        return [k.describe() for k in self.kinds]


def cache_dir() -> Path:
    """Where derived meshes live: $CHID_CACHE_DIR, else ~/.cache/chid."""
    return Path(os.environ.get("CHID_CACHE_DIR", Path.home() / ".cache" / "chid"))


def _parts_obj_text(parts) -> str:
    """A multi-object OBJ with one convex hull per ``o`` block."""
    lines, offset = [], 1
    for i, pts in enumerate(parts):
        hull = trimesh.convex.convex_hull(pts)
        lines.append(f"o part{i}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in hull.faces]
        offset += len(hull.vertices)
    return "\n".join(lines) + "\n"


def _cached_collision_file(parts, tag: str) -> str:
    digest = hashlib.sha1(b"".join(np.ascontiguousarray(p, np.float64).tobytes()
                                   for p in parts)).hexdigest()[:16]
    path = cache_dir() / "collision" / f"{tag}-{digest}.obj"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, _parts_obj_text(parts))
    return str(path)


# Collision cost grows with hull size. With 128 vertices the simplified hull of every built-in
# part lies within 2.8 mm of its full hull (95% of parts within 1.3 mm; 64 vertices: 4.8 mm).
MAX_PART_VERTICES = 128


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def simplify_convex(points, max_vertices: int = MAX_PART_VERTICES) -> np.ndarray:
    """At most ``max_vertices`` points whose hull approximates the hull of ``points`` from inside.

    Keeps the supporting vertex of the hull in each of a set of evenly spread directions, plus
    the axis-aligned extremes so that bounding boxes are kept exactly. Units are unchanged.
    """
    hull = np.asarray(points, float)[ConvexHull(points).vertices]
    if len(hull) <= max_vertices:
        return hull
    centre = hull.mean(0)
    axes = np.vstack([np.eye(3), -np.eye(3)])
    for n in range(max_vertices, 6, -4):
        dirs = np.vstack([axes, _fibonacci_sphere(n - 6)])
        keep = np.unique(np.argmax((hull - centre) @ dirs.T, axis=0))
        if len(keep) <= max_vertices:
            return hull[keep]
    return hull[np.unique(np.argmax((hull - centre) @ axes.T, axis=0))]


def _kind(name, split, parts, visual: trimesh.Trimesh, mass_kg, friction, colors, size_jitter,
          source) -> ObjectKind:
    parts = tuple(simplify_convex(p) for p in parts)
    return ObjectKind(name=name, split=split, parts=parts,
                      planes=tuple(hull_planes(p) for p in parts),
                      visual_vertices=np.asarray(visual.vertices, np.float64),
                      visual_faces=np.asarray(visual.faces, np.int64),
                      collision_file=_cached_collision_file(parts, name),
                      mass_kg=float(mass_kg), friction=float(friction),
                      colors=tuple(tuple(float(c) for c in rgb) for rgb in colors),
                      size_jitter=float(size_jitter), source=source)


def _built(specs, source: str) -> Catalogue:
    kinds = []
    for spec in specs:
        mesh = spec.build()
        kinds.append(_kind(spec.name, spec.split, [p.vertices for p in mesh.parts], mesh.visual,
                           spec.mass_kg, spec.friction, spec.colors, spec.size_jitter, source))
    return Catalogue(tuple(kinds))


@functools.lru_cache(maxsize=None)
def builtin_catalogue() -> Catalogue:
    """The 30 procedural household kinds of :mod:`chid.meshes` (15 train, 15 test)."""
    return _built(BUILTIN_KINDS.values(), "builtin")


@functools.lru_cache(maxsize=None)
def random_catalogue(count: int, seed: int, split: str = "train") -> Catalogue:
    """``count`` randomised primitive kinds of ``split`` (:func:`chid.meshes.random_kind`),
    named ``random_<seed>_<i>``, the same for the same seed (:func:`with_random_kinds` adds them
    to another catalogue)."""
    if count < 0:
        raise ValueError(f"count must be non-negative, got {count}")
    rng = np.random.default_rng([seed, 0x7A4D])
    return _built([random_kind(rng, f"random_{seed}_{i}", split) for i in range(count)], "random")


def with_random_kinds(catalogue: Catalogue, count: int, seed: int,
                      split: str = "train") -> Catalogue:
    """``catalogue`` followed by the kinds of :func:`random_catalogue` (``count``, ``seed``,
    ``split``); ``catalogue`` itself when ``count`` is 0."""
    if not count:
        return catalogue
    return Catalogue(catalogue.kinds + random_catalogue(count, seed, split).kinds)


def load_catalogue(manifest: str | os.PathLike | None = None) -> Catalogue:
    """The built-in catalogue, or the one described by a manifest file."""
    return builtin_catalogue() if manifest is None else load_manifest(manifest)


# --- user meshes -------------------------------------------------------------------------------

_DEFAULT_COLORS = ((0.8, 0.3, 0.2), (0.2, 0.5, 0.8), (0.3, 0.7, 0.3), (0.9, 0.8, 0.2))


def _rest_on_table(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    mesh = mesh.copy()
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


def convex_parts(mesh: trimesh.Trimesh, tag: str) -> list[np.ndarray]:
    """Convex collision parts of a mesh: the mesh itself if convex, else a cached V-HACD."""
    if mesh.is_convex:
        return [np.asarray(mesh.vertices)]
    key = hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes()
                       + np.ascontiguousarray(mesh.faces).tobytes()).hexdigest()[:16]
    out = cache_dir() / "vhacd" / f"{tag}-{key}.obj"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp, atomic_path(out) as dst:
            src = Path(tmp) / "in.obj"
            mesh.export(src)
            convex_decomposition(src, dst, Path(tmp) / "log.txt")
            if not dst.exists():
                raise ManifestError(f"V-HACD failed on mesh {tag!r}")
    pieces = trimesh.load(out, force="mesh", process=False).split(only_watertight=False)
    return [np.asarray(p.vertices) for p in pieces if len(p.vertices) >= 4]


def _need(entry: dict, key: str, where: str):
    if key not in entry:
        raise ManifestError(f"{where}: missing field {key!r}")
    return entry[key]


def load_manifest(path: str | os.PathLike) -> Catalogue:
    """Read a JSON manifest of user meshes into a :class:`Catalogue`.

    Format (paths relative to the manifest)::

        {"objects": [{"name": "mustard", "file": "meshes/mustard.obj", "scale": 1.0,
                      "mass": 0.6, "friction": 0.5, "split": "train",
                      "colors": [[0.9, 0.8, 0.1]], "size_jitter": 0.05}]}

    ``scale`` (a number or [sx, sy, sz]) turns file units into meters; meshes must be z-up in
    the pose they rest in. ``colors`` and ``size_jitter`` are optional.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ManifestError(f"manifest {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ManifestError(f"manifest {path} is not valid JSON: {e}") from None
    except RecursionError:
        raise ManifestError(f"manifest {path} is not valid JSON: nested too deeply") from None
    except (OSError, ValueError) as e:        # a folder, a NUL byte in the name, no permission
        reason = (getattr(e, "strerror", None) or str(e)).splitlines()[0]
        raise ManifestError(f"manifest {path} cannot be read ({reason})") from None
    entries = doc.get("objects") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not entries:
        raise ManifestError(f"manifest {path}: expected {{\"objects\": [ ... ]}} with at least one entry")
    kinds = []
    for i, entry in enumerate(entries):
        where = f"manifest {path}, object {i}"
        if not isinstance(entry, dict):
            raise ManifestError(f"{where}: each object must be a JSON object")
        name = str(_need(entry, "name", where))
        split = _need(entry, "split", where)
        if split not in SPLITS:
            raise ManifestError(f"{where}: split must be one of {SPLITS}, got {split!r}")
        mesh_path = path.parent / str(_need(entry, "file", where))
        if mesh_path.suffix.lower() not in MESH_SUFFIXES:
            raise ManifestError(f"{where}: {mesh_path.name} is not one of {MESH_SUFFIXES}")
        if not mesh_path.exists():
            raise ManifestError(f"{where}: mesh file {mesh_path} does not exist")
        try:
            mass, friction = float(_need(entry, "mass", where)), float(_need(entry, "friction", where))
            scale = np.broadcast_to(np.asarray(entry.get("scale", 1.0), float), (3,))
            jitter = float(entry.get("size_jitter", 0.0))
            colors = entry.get("colors", _DEFAULT_COLORS)
            colors = np.asarray(colors, float).reshape(-1, 3)
        except (TypeError, ValueError) as e:
            raise ManifestError(f"{where}: {e}") from None
        if mass <= 0 or not 0 < friction <= 2 or np.any(scale <= 0) or not 0 <= jitter < 0.5:
            raise ManifestError(f"{where}: need mass > 0, 0 < friction <= 2, scale > 0, "
                                f"0 <= size_jitter < 0.5")
        if np.any(colors < 0) or np.any(colors > 1):
            raise ManifestError(f"{where}: colors must be RGB triples in [0, 1]")
        try:
            mesh = trimesh.load(mesh_path, force="mesh")
        except Exception as e:  # trimesh raises many types for unreadable files
            raise ManifestError(f"{where}: cannot read mesh {mesh_path}: {e}") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ManifestError(f"{where}: {mesh_path} holds no triangles")
        mesh.apply_scale(scale) if np.allclose(scale, scale[0]) else mesh.apply_transform(
            np.diag([*scale, 1.0]))
        mesh = _rest_on_table(mesh)
        parts = convex_parts(mesh, name)
        kinds.append(_kind(name, split, parts, mesh, mass, friction, colors, jitter,
                           str(mesh_path)))
    return Catalogue(tuple(kinds))
