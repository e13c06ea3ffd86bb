"""The configs that define a CHID file: scenes, physics, pushes, labels and the whole job.

Every config is a frozen dataclass whose defaults are the paper's values (or the authors'
release where the paper is silent: ``docs/paper-notes.md``); each deviation is commented at its
line. This module imports neither pybullet, torch nor h5py, so tools that only read a file's
config (``chid-validate``, ``chid-card``, ``prnet-eval``) load none of them.

:func:`to_dict` and :func:`from_dict` are the one dataclass <-> dict conversion of the toolkit:
JSON lists come back as tuples where the field is a tuple, nested dicts as their dataclasses,
and an unknown key is a ``ValueError`` naming it.
"""
from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field

from chid.workspace import Workspace

PAPER_PAIRS = {"train": 31628, "test": 7907}           # the paper's CHID sizes (section IV-A)
PAPER_OBJECTS = {"train": (3, 6), "test": (3, 8)}      # n objects per scene (section IV-A)
DIFFICULTIES = ("easy", "difficult")                   # scene/difficulty codes 0 and 1
SCENE_MODES = (*DIFFICULTIES, "mixed")


# --- dataclass <-> dict -------------------------------------------------------------------------

def to_dict(config) -> dict:
    """A (nested) config dataclass as plain dicts, lists and numbers (JSON-ready)."""
    return dataclasses.asdict(config)


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def _coerce(hint, value, where: str):
    """``value`` checked against the type ``hint`` of the field ``where`` (a JSON value: lists
    become tuples, dicts nested dataclasses); ValueError naming the field for a value of
    another type. Numbers are not converted, so a config's JSON reads back unchanged."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(option, value, where)
            except ValueError:
                continue
        raise ValueError(f"{where}: {_shown(value)} is not a "
                         f"{' or '.join(_type_name(a) for a in args)}")
    if hint is typing.Any:
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: needs a mapping of {hint.__name__} fields")
        return from_dict(hint, value, where)
    if origin is tuple or hint is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: {_shown(value)} is not a list")
        if args and args[-1] is not Ellipsis and len(args) != len(value):
            raise ValueError(f"{where}: needs a list of {len(args)}, got {len(value)}")
        kinds = [args[0]] * len(value) if args and args[-1] is Ellipsis else list(args)
        if not kinds:
            return _tuples(value)
        return tuple(_coerce(k, v, f"{where}[{i}]") for i, (k, v) in enumerate(zip(kinds, value)))
    if hint in _CHECKS and not _CHECKS[hint](value):
        raise ValueError(f"{where}: {_shown(value)} is not a {_type_name(hint)}")
    return value


_CHECKS = {bool: lambda v: isinstance(v, bool),
           int: lambda v: isinstance(v, int) and not isinstance(v, bool),
           float: lambda v: (isinstance(v, (int, float)) and not isinstance(v, bool)
                             and not math.isnan(v)),
           str: lambda v: isinstance(v, str)}


def _shown(value) -> str:
    return json.dumps(value, default=str)[:60]


def _type_name(hint) -> str:
    return {type(None): "null", float: "number", int: "integer", bool: "true or false",
            str: "string"}.get(hint, getattr(hint, "__name__", str(hint)))


def from_dict(cls, data: dict, where: str | None = None):
    """Build dataclass ``cls`` from :func:`to_dict`'s output (or JSON of it); nested dataclass
    fields from their dicts, lists to tuples. An unknown key, or a value of the wrong type, is a
    ``ValueError`` naming the field; the dataclass's own ``__post_init__`` checks the values."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(f"{where} needs a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(map(str, set(data) - names))
    if unknown:
        raise ValueError(f"unknown {where} fields {unknown}; known: {sorted(names)}")
    values = {k: _coerce(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**values)
    except TypeError as e:           # a __post_init__ that met a value it cannot compare
        raise ValueError(f"{where}: {str(e).splitlines()[0]}") from None


def field_default(cls, name: str):
    """The default of field ``name`` of dataclass ``cls`` (for CLI defaults and help texts)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
            raise ValueError(f"{cls.__name__}.{name} has no default")
    raise ValueError(f"{cls.__name__} has no field {name!r}")


# --- scenes -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneConfig:
    """How scenes are drawn. Distances in meters.

    The paper's curriculum has easy scenes "with clear gaps between objects" and difficult ones
    "packed tightly" (section IV-A); the gaps below are our reading of that.
    """

    objects_min: int = 3
    objects_max: int = 6                    # paper: n in [3, 6] train, [3, 8] test
    difficulty: str = "mixed"               # "easy", "difficult" or "mixed"
    easy_share: float = 0.5                 # share of easy scenes in "mixed"
    easy_gap: tuple[float, float] = (0.005, 0.03)      # clear gaps, 1.5-9 px, up to 1.5 finger widths
    difficult_gap: tuple[float, float] = (0.0, 0.002)  # touching or nearly
    center_jitter: float = 0.08             # cluster centre within +-this of the workspace centre

    def __post_init__(self):
        if not 1 <= self.objects_min <= self.objects_max:
            raise ValueError(f"need 1 <= objects min <= max, got {self.objects_min}, {self.objects_max}")
        if self.difficulty not in SCENE_MODES:
            raise ValueError(f"unknown difficulty {self.difficulty!r}; choose from {SCENE_MODES}")
        if not 0.0 <= self.easy_share <= 1.0:
            raise ValueError(f"easy_share must lie in [0, 1], got {self.easy_share}")
        for lo, hi in (self.easy_gap, self.difficult_gap):
            if not 0.0 <= lo <= hi:
                raise ValueError("gap ranges need 0 <= low <= high")


# --- physics ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PhysicsConfig:
    """Simulation constants. Units: seconds, meters, newtons."""

    # PyBullet's defaults are 1/240 s, 50 solver iterations and cone friction; this setting runs
    # 3.4x faster, and the same pushes got the same label in 94% of 99 scenes
    # (bench/physics_fidelity.py --scenes 100).
    time_step: float = 1 / 120
    solver_iterations: int = 10
    gravity: float = 9.81
    cone_friction: bool = False         # PyBullet's default is the cone; Bullet's classic pyramid
                                        # approximation is ~20% faster and pushes alike
    static_linear: float = 0.005        # m/s: below this every object counts as at rest
    static_angular: float = 0.1         # rad/s
    settle_max_s: float = 2.0           # a scene still moving after this is invalid
    settle_check_every: int = 4         # steps between rest checks
    max_penetration: float = 0.002      # m: deeper overlap of two objects is invalid
    # The one validity rule of a scene (chid.workspace.Workspace.holds): every object's footprint
    # lies on the mapped table at least this far inside its edges, one 224 px map pixel, so the
    # state maps see all of every object with table around it. A scene that breaks it after
    # settling is resampled; a push that makes one break it is a push-out.
    footprint_margin: float = 0.0035
    # The pusher is a closed two-finger gripper tip (Robotiq-85 sized): 2 cm along the push,
    # 2.5 cm across, 6 cm tall, its bottom 5 mm above the table.
    pusher_half_extents: tuple[float, float, float] = (0.01, 0.0125, 0.03)
    pusher_clearance: float = 0.005
    pusher_speed: float = 0.3           # m/s; slower pushes cost proportionally more steps
    pusher_max_force: float = 200.0

    def __post_init__(self):
        if self.time_step <= 0 or self.solver_iterations < 1 or self.pusher_speed <= 0:
            raise ValueError("time_step, solver_iterations and pusher_speed must be positive")


# --- pushes -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PushConfig:
    length: float = 0.15          # m, the released simulation's push length (docs/paper-notes.md)
    band_inner_px: int = 7        # push band = dilate(outer) - dilate(inner) of the object mask,
    band_outer_px: int = 15       # the released push mask: about 3-7 px outside each object
    # Share of pushes aimed at the target object (the 3 directions nearest the bearing to its
    # closest pixel); the rest take any of the 16 directions and mostly touch nothing. All
    # aimed gives 41% separation labels on the default configuration (bench/label_balance.py).
    aim_share: float = 1.0
    start_tries: int = 20         # band pixels tried before a scene's push is given up

    def __post_init__(self):
        if self.length <= 0 or not 0 < self.band_inner_px < self.band_outer_px:
            raise ValueError("need length > 0 and 0 < band_inner_px < band_outer_px")
        if not 0 <= self.aim_share <= 1 or self.start_tries < 1:
            raise ValueError("need 0 <= aim_share <= 1 and start_tries >= 1")


# --- labels -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LabelConfig:
    # A parallel-jaw finger needs about 2 cm beside an object to close around it
    # (the released grasp boxes put the fingers 10-16 px = 3.5-5.6 cm from the grasp centre).
    clearance_cap: float = 0.02
    # S must rise by more than this: one object of a 5-object scene gaining 2 mm of room.
    margin: float = 0.02

    def __post_init__(self):
        if self.clearance_cap <= 0 or not 0 <= self.margin < 1:
            raise ValueError("need clearance_cap > 0 and 0 <= margin < 1")


# --- the whole job ------------------------------------------------------------------------------

@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a generated file. Stored as JSON in the file's ``config``."""

    split: str = "train"
    pairs: int = PAPER_PAIRS["train"]
    seed: int = 0
    pushes_per_scene: int = 5       # pushes chained in one scene; each after is the next before
    shard_size: int = 100           # pairs per shard (part of the output's definition)
    catalogue: str | None = None    # manifest path, None = the built-in 30 kinds
    # Not in the paper: this many randomised primitive kinds (chid.meshes.random_kind) of the
    # file's split join the catalogue, drawn from the file's seed (chid.generate.file_catalogue).
    random_kinds: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    push: PushConfig = field(default_factory=PushConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    workspace: Workspace = field(default_factory=Workspace)

    def __post_init__(self):
        if self.split not in PAPER_PAIRS:
            raise ValueError(f"unknown split {self.split!r}; choose from {tuple(PAPER_PAIRS)}")
        if self.pairs < 1:
            raise ValueError(f"pairs must be at least 1, got {self.pairs}")
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")
        if self.pushes_per_scene < 1 or self.shard_size < 1:
            raise ValueError("pushes_per_scene and shard_size must be at least 1")
        if self.random_kinds < 0:
            raise ValueError(f"random_kinds must be non-negative, got {self.random_kinds}")
        if self.scene.objects_max > 255:
            raise ValueError("at most 255 objects per scene")

    @classmethod
    def for_split(cls, split: str, pairs: int | None = None, objects: tuple[int, int] | None = None,
                  difficulty: str = "mixed", easy_share: float = 0.5, **kw) -> "GenerateConfig":
        """The paper's defaults for ``split`` with the given overrides."""
        if split not in PAPER_PAIRS:
            raise ValueError(f"unknown split {split!r}; choose from {tuple(PAPER_PAIRS)}")
        lo, hi = objects or PAPER_OBJECTS[split]
        scene = SceneConfig(objects_min=lo, objects_max=hi, difficulty=difficulty,
                            easy_share=easy_share)
        return cls(split=split, pairs=PAPER_PAIRS[split] if pairs is None else pairs, scene=scene, **kw)

    @property
    def num_shards(self) -> int:
        return math.ceil(self.pairs / self.shard_size)

    def shard_pairs(self, index: int) -> int:
        return min(self.shard_size, self.pairs - index * self.shard_size)

    def to_json(self) -> str:
        return json.dumps(to_dict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "GenerateConfig":
        return from_dict(cls, json.loads(text))
