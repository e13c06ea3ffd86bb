"""Fixed benchmark scenes: a JSON file of arrangements, read and written (``policy-eval --scenes``,
``--save-scenes``).

Seeded scenes (:meth:`policy.task.env.PushGraspEnv.reset`) depend on chid's sampler and packing; a
scene file pins the arrangement itself, so that methods are compared on identical scenes (as the
authors' release ships fixed scene files and VPG its hard test cases). Each object is a kind of a
catalogue, a per-axis size factor, a colour and a pose (x, y, yaw) on the table; the episode
places the objects there and lets them settle (:meth:`policy.task.env.PushGraspEnv.reset_to`).

The table :data:`FIELDS` is the format: :func:`load_scenes` validates against it, and the table of
``docs/scene-files.md`` is :func:`fields_markdown` (``python docs/generate.py`` writes it). Files
are plain JSON, read with :func:`json.loads` and nothing else, so loading one never executes code;
they carry a format name and a version, and readers refuse other versions. Every problem is a
:class:`ScenesFileError` of one line that names the file and the field
(``scenes[2].objects[0].kind``).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chid.config import PhysicsConfig
from chid.files import write_text
from chid.geometry import quaternion_matrix
from chid.scenes import ObjectSpec, SceneSpec
from chid.workspace import Workspace

FORMAT = "chid-benchmark-scenes"
VERSION = 2                     # 2: an object's optional `rest`, its settled pose
READABLE_VERSIONS = (1, 2)
# The shipped sample: one scene of each n = 3, 4, 5 (see docs/policy.md, "Benchmark scene files").
SAMPLE = Path(__file__).with_name("scenes") / "sample.json"


class ScenesFileError(ValueError):
    """A scene file cannot be used: unreadable, not JSON, another format or version, or a field
    that breaks :data:`FIELDS` or the table (unknown kind, off the table, overlapping objects)."""


@dataclass(frozen=True)
class Range:
    """Allowed values of each number of a field: ``low <= v <= high``."""

    low: float
    high: float

    def contains(self, v: float) -> bool:
        return self.low <= v <= self.high

    def __str__(self) -> str:
        return f"[{self.low:g}, {self.high:g}]"


@dataclass(frozen=True)
class Field:
    path: str                  # JSON path: "scenes[].objects[].pose" is a key of each object
    type: str                  # one of TYPES
    required: bool
    units: str
    doc: str
    range: Range | None = None  # for numbers: every element lies in it

    @property
    def parent(self) -> str:
        return self.path.rpartition(".")[0]

    @property
    def key(self) -> str:
        return self.path.rpartition(".")[2]


TYPES = ("string", "string or null", "integer", "list of objects", "3 numbers", "7 numbers")

FIELDS: tuple[Field, ...] = (
    Field("format", "string", True, "-", f"always `{FORMAT}`"),
    Field("version", "integer", True, "-", f"{VERSION} (1: without `rest`; both are read); "
          f"readers refuse other versions"),
    Field("catalogue", "string or null", False, "path",
          "the catalogue the kinds come from: a JSON manifest of user meshes "
          "(`chid.catalogue.load_manifest`; this is how a mesh of your own enters a scene), "
          "relative to this file; absent or null: chid's built-in 30 kinds"),
    Field("scenes", "list of objects", True, "-", "the scenes, at least one, played in this order"),
    Field("scenes[].name", "string", True, "-", "the scene's name, unique in the file"),
    Field("scenes[].source", "string", False, "-",
          "where the scene came from (free text; `--save-scenes` writes the seeds)"),
    Field("scenes[].objects", "list of objects", True, "-",
          "the objects, at least one; the scene's n is their number"),
    Field("scenes[].objects[].kind", "string", True, "-", "name of a kind of the catalogue"),
    Field("scenes[].objects[].scale", "3 numbers", True, "factor",
          "(sx, sy, sz) on the kind's nominal size, as `chid.scenes.ObjectSpec.scale` (chid's "
          "scenes draw 1 +- the kind's size jitter; the range only refuses typos)",
          Range(0.25, 4.0)),
    Field("scenes[].objects[].color", "3 numbers", True, "RGB", "colour in the color-state-map",
          Range(0.0, 1.0)),
    Field("scenes[].objects[].pose", "3 numbers", True, "m, m, rad",
          "(x, y, yaw) of the object's origin, robot frame (`chid.workspace.Workspace`); it rests "
          "upright on the table; its whole footprint must lie on the mapped table, and no two "
          "objects may overlap by more than `PhysicsConfig.max_penetration` (2 mm) as PyBullet "
          "measures it, 1 mm collision margins included: hulls may touch but not "
          "interpenetrate; the episode lets the scene settle first"),
    Field("scenes[].objects[].rest", "7 numbers", False, "m, m, m, quaternion xyzw",
          "the object's settled pose, robot frame, as `--save-scenes` writes it at full "
          "precision: the pose the episode's start was respawned at "
          "(`chid.sim.Simulation.respawn_poses`). When every object of a scene has one, the "
          "episode starts from a respawn at exactly these poses, without settling, and plays "
          "as the seeded episode it was saved from, bit for bit (its (x, y) must agree with "
          "`pose`'s within 1 mm); remove it to place the objects by `pose`"),
)
FIELD_BY_PATH = {f.path: f for f in FIELDS}


@dataclass(frozen=True)
class SceneObject:
    kind: str                               # a kind name of the file's catalogue
    scale: tuple[float, float, float]       # per-axis factor on the kind's nominal size
    color: tuple[float, float, float]       # RGB in [0, 1]
    pose: tuple[float, float, float]        # x (m), y (m), yaw (rad), robot frame
    rest: tuple[float, ...] | None = None   # the settled pose: x, y, z (m), quaternion xyzw


@dataclass(frozen=True)
class BenchmarkScene:
    name: str
    objects: tuple[SceneObject, ...]
    source: str | None = None

    @property
    def n(self) -> int:
        return len(self.objects)

    def poses(self) -> np.ndarray:
        """(n, 3) float64 (x (m), y (m), yaw (rad)), robot frame: the rows of ``reset_to``."""
        return np.array([o.pose for o in self.objects], float)

    def start_poses(self) -> np.ndarray:
        """The rows ``reset_to`` starts from: every object's settled ``rest`` (n, 7) where all
        have one (the episode then starts exactly there), else :meth:`poses` (n, 3)."""
        if all(o.rest is not None for o in self.objects):
            return np.array([o.rest for o in self.objects], float)
        return self.poses()

    def spec(self, catalogue) -> SceneSpec:
        """The scene as chid's :class:`SceneSpec` for :meth:`policy.task.env.PushGraspEnv.reset_to`
        (with :meth:`poses`); ``bearing`` and ``gap`` are packing parameters and unused here."""
        objects = tuple(ObjectSpec(catalogue.index(o.kind), o.scale, o.color, o.pose[2], 0.0, 0.0)
                        for o in self.objects)
        center = tuple(float(c) for c in self.poses()[:, :2].mean(axis=0))
        return SceneSpec(difficulty="fixed", center=center, objects=objects)


@dataclass(frozen=True)
class ScenesFile:
    scenes: tuple[BenchmarkScene, ...]
    catalogue: str | None = None            # absolute path of the manifest; None: built-in kinds
    sha256: str | None = None               # of the bytes read, for the results' provenance


# --- the format, checked against FIELDS ----------------------------------------------------------

def _where(path: Path, at: str) -> str:
    return f"{path}: {at}" if at else str(path)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _as_float(v) -> float:
    try:
        return float(v)
    except OverflowError:                  # an integer too large for a float
        return math.inf


def _check_value(f: Field, v, at: str, path: Path) -> None:
    def bad(what):
        raise ScenesFileError(f"{_where(path, at)}: {what}")

    if f.type == "string" and not isinstance(v, str):
        bad(f"must be a string, got {json.dumps(v)}")
    if f.type == "string or null" and not (v is None or isinstance(v, str)):
        bad(f"must be a string or null, got {json.dumps(v)}")
    if f.type == "integer" and not (isinstance(v, int) and not isinstance(v, bool)):
        bad(f"must be an integer, got {json.dumps(v)}")
    if f.type == "list of objects" and not (isinstance(v, list) and v):
        bad("must be a non-empty list")
    if f.type.endswith(" numbers"):
        k = int(f.type.split()[0])
        if not (isinstance(v, list) and len(v) == k and all(_is_number(x) for x in v)):
            bad(f"must be a list of {k} numbers ({f.units}), got {json.dumps(v)}")
        if not all(math.isfinite(x) for x in map(_as_float, v)):
            bad(f"must be finite, got {json.dumps(v)}")
        if f.range is not None and not all(f.range.contains(x) for x in v):
            bad(f"each number must be {f.range}, got {json.dumps(v)}")


def _check_object(doc, parent: str, at: str, path: Path) -> None:
    """``doc`` is a JSON object at concrete path ``at`` whose keys are the fields under ``parent``;
    list-of-objects fields recurse into each element."""
    if not isinstance(doc, dict):
        raise ScenesFileError(f"{_where(path, at)}: must be a JSON object")
    fields = [f for f in FIELDS if f.parent == parent]
    unknown = sorted(set(doc) - {f.key for f in fields})
    if unknown:
        raise ScenesFileError(f"{_where(path, at)}: unknown field {unknown[0]!r}; known: "
                              f"{', '.join(f.key for f in fields)}")
    for f in fields:
        here = f"{at}.{f.key}" if at else f.key
        if f.key not in doc:
            if f.required:
                raise ScenesFileError(f"{_where(path, at)}: missing field {f.key!r}")
            continue
        _check_value(f, doc[f.key], here, path)
        if f.type == "list of objects":
            for i, item in enumerate(doc[f.key]):
                _check_object(item, f.path + "[]", f"{here}[{i}]", path)


def _reject_constant(name):
    raise ValueError(f"{name} is not a number JSON allows")


def _unique_keys(pairs):
    keys = [k for k, _ in pairs]
    for k in keys:
        if keys.count(k) > 1:
            raise ValueError(f"key {k!r} appears twice in one object")
    return dict(pairs)


def read_document(path: str | os.PathLike) -> tuple[dict, str]:
    """The file's JSON, checked against :data:`FIELDS` (format, version, keys, types, ranges),
    and the SHA-256 of its bytes."""
    path = Path(path)
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise ScenesFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScenesFileError(f"{path}: is a directory, not a scene file") from None
    except OSError as e:
        raise ScenesFileError(f"{path}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ScenesFileError(f"{path}: not UTF-8 text, so not a JSON scene file") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_unique_keys)
    except ValueError as e:                 # JSONDecodeError, NaN / Infinity, a repeated key
        raise ScenesFileError(f"{path}: not valid JSON: {e}") from None
    except RecursionError:                  # nested deeper than the parser goes
        raise ScenesFileError(f"{path}: not a scene file: JSON nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ScenesFileError(f"{path}: not a benchmark scene file (format {found!r}, expected "
                              f"{FORMAT!r})")
    if doc.get("version") not in READABLE_VERSIONS or isinstance(doc.get("version"), bool):
        raise ScenesFileError(f"{path}: scene file version {doc.get('version')!r}; this toolkit "
                              f"reads versions {', '.join(map(str, READABLE_VERSIONS))}")
    _check_object(doc, "", "", path)
    return doc, hashlib.sha256(data).hexdigest()


# --- reading -------------------------------------------------------------------------------------

def _footprint_on_table(kind, obj: SceneObject, workspace: Workspace, margin: float) -> bool:
    """The one validity rule of a scene (:meth:`chid.workspace.Workspace.holds`) for the upright
    object at its pose: every collision vertex on the mapped table, ``margin`` m inside."""
    pts = np.concatenate(kind.parts)[:, :2] * np.asarray(obj.scale[:2])
    x, y, yaw = obj.pose
    c, s = np.cos(yaw), np.sin(yaw)
    return workspace.holds(pts @ np.array([[c, s], [-s, c]]) + (x, y), margin)


def deepest_overlap(sim, catalogue, scene: BenchmarkScene) -> tuple[int, int, float] | None:
    """Place ``scene`` in ``sim`` (no settling) and return (i, j, depth in m) of the deepest
    interpenetration beyond ``sim.physics.max_penetration``, or None if there is none: the check
    :meth:`policy.task.env.PushGraspEnv.reset_to` makes."""
    sim.reset()
    spec = scene.spec(catalogue)
    for o, (x, y, yaw) in zip(spec.objects, scene.poses()):
        sim.spawn(catalogue.kinds[o.kind], o.scale, o.color, (x, y), yaw)
    d = sim.distances(0.0)
    if not sim.overlapping(d):
        return None
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    return int(i), int(j), float(-d[i, j])


def load_scenes(path: str | os.PathLike, workspace: Workspace = Workspace(),
                check_overlap: bool = True,
                margin: float = PhysicsConfig().footprint_margin) -> ScenesFile:
    """Read and check a scene file: :data:`FIELDS`, the catalogue and its kinds, unique names,
    every footprint on ``workspace``'s table ``margin`` m inside its edges (the simulator's rule,
    :attr:`chid.config.PhysicsConfig.footprint_margin`), and (``check_overlap``, a PyBullet client
    for the time of the check) no overlapping objects. :class:`ScenesFileError` on the first
    problem."""
    from chid.catalogue import ManifestError, load_catalogue

    path = Path(path)
    doc, sha256 = read_document(path)
    manifest = doc.get("catalogue")
    try:
        if manifest is not None:
            manifest = str((path.parent / manifest).resolve())
        catalogue = load_catalogue(manifest)
    except ManifestError as e:
        raise ScenesFileError(f"{path}: catalogue: {e}") from None
    except (OSError, ValueError, RecursionError) as e:  # a folder, a NUL byte: no manifest read
        reason = (getattr(e, "strerror", None) or str(e) or type(e).__name__).splitlines()[0]
        raise ScenesFileError(f"{path}: catalogue: {doc['catalogue']!r} is not a manifest file "
                              f"({reason[:1].lower() + reason[1:]})") from None
    scenes, names = [], set()
    for i, s in enumerate(doc["scenes"]):
        if s["name"] in names:
            raise ScenesFileError(f"{path}: scenes[{i}].name: {s['name']!r} names two scenes")
        names.add(s["name"])
        scene = scene_from_entry(s)
        for j, obj in enumerate(scene.objects):
            at = f"{path}: scenes[{i}].objects[{j}]"
            if obj.kind not in catalogue.names:
                raise ScenesFileError(f"{at}.kind: unknown kind {obj.kind!r}; known: "
                                      f"{', '.join(catalogue.names)}")
            if obj.rest is not None and math.dist(obj.rest[:2], obj.pose[:2]) > 1e-3:
                raise ScenesFileError(f"{at}.rest: its (x, y) is {math.dist(obj.rest[:2], obj.pose[:2]):.3f} "
                                      f"m from pose's; remove rest to place the object by pose")
            if not _footprint_on_table(catalogue.kinds[catalogue.index(obj.kind)], obj, workspace,
                                       margin):
                raise ScenesFileError(
                    f"{at}.pose: the object's footprint is not on the mapped table {margin} m "
                    f"inside its edges (x in [{workspace.x_min}, {workspace.x_max}] m, y in "
                    f"[{workspace.y_min}, {workspace.y_max}] m)")
        scenes.append(scene)
    if check_overlap:
        from chid.sim import COLLISION_MARGIN, Simulation

        with Simulation(workspace) as sim:
            for i, scene in enumerate(scenes):
                hit = deepest_overlap(sim, catalogue, scene)
                if hit is not None:
                    a, b, depth = hit
                    raise ScenesFileError(
                        f"{path}: scenes[{i}] ({scene.name!r}): objects {a} and {b} overlap by "
                        f"{depth * 1e3:.1f} mm as the simulator measures it (their "
                        f"{COLLISION_MARGIN * 1e3:g} mm collision margins included; at most "
                        f"{sim.physics.max_penetration * 1e3:g} mm)")
    return ScenesFile(tuple(scenes), manifest, sha256)


# --- writing -------------------------------------------------------------------------------------

def scene_from_sim(sim, spec: SceneSpec, catalogue, name: str, source: str | None = None
                   ) -> BenchmarkScene:
    """The scene now in ``sim`` (objects in ``spec``'s order, e.g. just after a reset and its
    settle) as a :class:`BenchmarkScene`: each object's kind, scale and colour from ``spec``, its
    (x, y) and heading (the yaw of its x axis) and its whole settled pose (``rest``) from the
    simulator: at an episode's start, the poses it was respawned at
    (:meth:`chid.sim.Simulation.respawn_poses`), from which ``reset_to`` rebuilds the start
    exactly."""
    objects = []
    for o, pose in zip(spec.objects, sim.respawn_poses()):
        r = quaternion_matrix(pose[3:])
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
        objects.append(SceneObject(catalogue.kinds[o.kind].name, tuple(float(v) for v in o.scale),
                                   tuple(float(v) for v in o.color),
                                   (float(pose[0]), float(pose[1]), yaw),
                                   tuple(float(v) for v in pose)))
    return BenchmarkScene(name, tuple(objects), source)


def scenes_document(scenes, catalogue: str | None = None, relative_to: Path | None = None) -> dict:
    """The JSON document of ``scenes``; ``catalogue`` (a manifest path) is written relative to the
    folder ``relative_to`` where given."""
    if catalogue is not None and relative_to is not None:
        catalogue = os.path.relpath(Path(catalogue).resolve(), Path(relative_to).resolve())
    rests = any(o.rest is not None for sc in scenes for o in sc.objects)
    doc = {"format": FORMAT, "version": VERSION if rests else 1, "scenes": []}   # 1: no rest
    if catalogue is not None:
        doc["catalogue"] = str(catalogue)
    for s in scenes:
        entry = {"name": s.name, "objects": [{"kind": o.kind, "scale": list(o.scale),
                                              "color": list(o.color), "pose": list(o.pose),
                                              **({"rest": list(o.rest)} if o.rest else {})}
                                             for o in s.objects]}
        if s.source is not None:
            entry["source"] = s.source
        doc["scenes"].append(entry)
    return doc


def scene_from_entry(entry: dict) -> BenchmarkScene:
    """One entry of a document's ``scenes`` (as :func:`scenes_document` writes it) as a
    :class:`BenchmarkScene`; the fields are not checked here (:func:`load_scenes` checks them)."""
    objects = tuple(SceneObject(o["kind"], *(tuple(float(v) for v in o[k])
                                             for k in ("scale", "color", "pose")),
                                tuple(float(v) for v in o["rest"]) if "rest" in o else None)
                    for o in entry["objects"])
    return BenchmarkScene(entry["name"], objects, entry.get("source"))


def format_document(doc: dict) -> str:
    """``doc`` as JSON text with one object per line, for reading and editing by hand."""
    head = {k: v for k, v in doc.items() if k != "scenes"}
    lines = ["{"] + [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()]
    lines.append('  "scenes": [')
    for i, s in enumerate(doc["scenes"]):
        meta = json.dumps({k: v for k, v in s.items() if k != "objects"})[:-1]
        lines.append(f'    {meta}, "objects": [')
        lines += [f"      {json.dumps(o)}{',' if j + 1 < len(s['objects']) else ''}"
                  for j, o in enumerate(s["objects"])]
        lines.append(f"    ]}}{',' if i + 1 < len(doc['scenes']) else ''}")
    return "\n".join(lines + ["  ]", "}"]) + "\n"


def write_scenes(path: str | os.PathLike, scenes, catalogue: str | None = None) -> None:
    """Write ``scenes`` as a scene file, atomically (:func:`chid.files.write_text`); floats are
    written exactly (shortest repr), so reading gives back the same numbers."""
    path = Path(path)
    text = format_document(scenes_document(scenes, catalogue, path.parent))
    _check_object(json.loads(text), "", "", path)   # what we write, we can read
    write_text(path, text)


def fields_markdown() -> str:
    """:data:`FIELDS` as a Markdown table (docs/scene-files.md)."""
    rows = ["| field | type | required | units | values | meaning |", "|---|---|---|---|---|---|"]
    for f in FIELDS:
        rows.append(f"| `{f.path}` | {f.type} | {'yes' if f.required else 'no'} | {f.units} | "
                    f"{f.range if f.range is not None else '-'} | {f.doc} |")
    return "\n".join(rows) + "\n"
