"""Prioritized experience replay [42] (Schaul et al. 2016, proportional variant) of compact
transitions, for the DQN of paper section IV-A.

A transition (s_t, a_t, r_t, done, s_{t+1}) is declared once, in :data:`FIELDS` (name, dtype,
shape, units); storage, validation and the checkpoint state (:meth:`PrioritizedReplay.state_dict`)
all derive from that table. States are stored at the nets' training resolution
(``ReplayConfig.size``): color as uint8, depth as uint16 in 0.1 mm like CHID files
(:func:`chid.schema.depth_to_units`), about 49 KiB per state at 112 px.

Sampling is proportional: transition i is drawn with P(i) = p_i^alpha / sum_k p_k^alpha,
p_i = |delta_i| + eps, and weighted by w_i = (N P(i))^-beta / max_j w_j, with beta annealed
linearly from beta_start to beta_end. New transitions enter at the largest priority seen so far,
so each is replayed at least once soon. The sum tree is our own ~40 lines of numpy: the
maintained implementations come inside RL frameworks (torchrl, tianshou, dopamine) far heavier
than this module's need, and a vectorised tree keeps a batch's draws and updates in numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from chid.config import from_dict, to_dict
from chid.schema import DEPTH_SCALE_M, depth_to_units
from policy.config import ReplayConfig

FORMAT = "policy-replay"
VERSION = 2                    # 2: the next state's action mask is stored


@dataclass(frozen=True)
class TransitionField:
    name: str
    dtype: str
    shape: tuple[str, ...]     # trailing dims: "S" = the stored map side, or a number
    units: str
    doc: str
    scale: float | None = None  # stored value x scale = physical value (depth: m)

    def concrete_shape(self, size: int) -> tuple[int, ...]:
        return tuple(size if d == "S" else int(d) for d in self.shape)


def _state_fields(prefix: str, when: str) -> list[TransitionField]:
    return [
        TransitionField(f"{prefix}color", "uint8", ("S", "S", "3"), "RGB",
                        f"color-state-map {when}, top-down, rows along +y"),
        TransitionField(f"{prefix}depth", "uint16", ("S", "S"), f"{DEPTH_SCALE_M} m",
                        f"depth-state-map {when}: height above the table", scale=DEPTH_SCALE_M),
    ]


FIELDS: tuple[TransitionField, ...] = tuple(
    _state_fields("", "s_t, before the action")
    + [
        TransitionField("action", "int16", ("3",), "index, px, px",
                        "a_t: rotation index k (heading k of the net's action kind), row, col "
                        "of the stored map"),
        TransitionField("reward", "float32", (), "-", "r_t (section III-C)"),
        TransitionField("done", "bool", (), "-", "s_{t+1} ends the episode: no bootstrapping"),
    ]
    + _state_fields("next_", "s_{t+1}, after the action")
    + [TransitionField("next_mask", "bool", ("S", "S"), "-",
                       "M(s_{t+1}, kind) of eq. (1): where the next action of the net's kind may "
                       "start; the TD target's max runs over it")])
FIELD_NAMES = tuple(f.name for f in FIELDS)


def beta(step: int, config: ReplayConfig) -> float:
    """The importance-sampling exponent at ``step``: linear from beta_start to beta_end."""
    frac = min(max(step, 0) / config.beta_steps, 1.0)
    return config.beta_start + frac * (config.beta_end - config.beta_start)


class SumTree:
    """Priorities in the leaves of a complete binary tree whose nodes hold their children's sum:
    O(log N) updates and draws proportional to the priorities, vectorised over a batch."""

    def __init__(self, capacity: int):
        self.leaves = 1 << max(0, (capacity - 1).bit_length())     # a power of two >= capacity
        self.nodes = np.zeros(2 * self.leaves)                      # node 1 is the root

    @property
    def total(self) -> float:
        return float(self.nodes[1])

    def get(self, indices) -> np.ndarray:
        return self.nodes[self.leaves + np.asarray(indices)]

    def set(self, indices, values) -> None:
        node = self.leaves + np.asarray(indices, dtype=np.int64)
        if node.size == 0:
            return
        self.nodes[node] = values                   # a repeated index keeps its last value
        while node[0] > 1:
            node = np.unique(node // 2)
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1]

    def find(self, mass: np.ndarray) -> np.ndarray:
        """The leaf index whose prefix-sum interval contains each value in [0, total)."""
        mass = np.array(mass, dtype=np.float64)
        node = np.ones(len(mass), dtype=np.int64)
        while node[0] < self.leaves:
            left = self.nodes[2 * node]
            right = mass >= left
            mass -= left * right
            node = 2 * node + right
        return node - self.leaves


class PrioritizedReplay:
    """A ring buffer of :data:`FIELDS` with proportional priorities."""

    def __init__(self, config: ReplayConfig):
        self.config = config
        self.data = {f.name: np.zeros((config.capacity, *f.concrete_shape(config.size)), f.dtype)
                     for f in FIELDS}
        self.tree = SumTree(config.capacity)
        self.max_priority = 1.0        # of |delta| + eps, before the exponent alpha
        self.position = 0              # the slot the next transition goes to
        self.count = 0

    def __len__(self) -> int:
        return self.count

    # --- storing ---------------------------------------------------------------------------

    def _resize(self, image: np.ndarray) -> np.ndarray:
        s = self.config.size
        if image.shape[0] == s:
            return image
        interpolation = cv2.INTER_AREA if image.shape[0] > s else cv2.INTER_LINEAR
        return cv2.resize(image, (s, s), interpolation=interpolation)

    def _resize_mask(self, mask: np.ndarray) -> np.ndarray:
        """A bool mask at the stored side: a stored pixel is in when any map pixel under it is
        (a thin push band survives the shrinking)."""
        s = self.config.size
        mask = np.asarray(mask, bool)
        if mask.shape[0] == s:
            return mask
        return cv2.resize(mask.astype(np.float32), (s, s), interpolation=cv2.INTER_AREA) > 0

    def encode(self, color, depth, action, reward, done, next_color, next_depth,
               next_mask=None) -> dict:
        """One transition from the environment's maps -> the stored field values.

        color, next_color: (S, S, 3) uint8; depth, next_depth: (S, S) float m above the table;
        action: (rotation index, row, col) with the pixel in the (S, S) map, any S (the maps are
        resized to ``config.size`` and the pixel moves with them); next_mask: (S, S) bool action
        mask of the next state (None: every pixel).
        """
        k, row, col = (int(a) for a in action)
        ratio = self.config.size / np.shape(depth)[0]
        stored = (k, int((row + 0.5) * ratio), int((col + 0.5) * ratio))
        return {"color": self._resize(np.asarray(color)),
                "depth": depth_to_units(self._resize(np.asarray(depth, np.float32))),
                "action": np.array(stored, np.int16), "reward": np.float32(reward),
                "done": np.bool_(done), "next_color": self._resize(np.asarray(next_color)),
                "next_depth": depth_to_units(self._resize(np.asarray(next_depth, np.float32))),
                "next_mask": (np.ones((self.config.size,) * 2, bool) if next_mask is None
                              else self._resize_mask(next_mask))}

    def validate(self, values: dict) -> None:
        """Raise ``ValueError`` listing every missing, unknown or ill-typed field of one
        transition's stored values."""
        problems = [f"unknown field {n!r}" for n in sorted(set(values) - set(FIELD_NAMES))]
        for f in FIELDS:
            if f.name not in values:
                problems.append(f"missing field {f.name!r}")
                continue
            value = np.asarray(values[f.name])
            shape = f.concrete_shape(self.config.size)
            if value.shape != shape or value.dtype != np.dtype(f.dtype):
                problems.append(f"{f.name}: need {f.dtype} {shape}, got {value.dtype} {value.shape}")
        if not problems:
            k, row, col = (int(a) for a in values["action"])
            size = self.config.size
            if k < 0 or not (0 <= row < size and 0 <= col < size):
                problems.append(f"action: need a rotation index >= 0 and a pixel inside the "
                                f"{size} px map, got {(k, row, col)}")
        if problems:
            raise ValueError("bad transition: " + "; ".join(problems))

    def add(self, color, depth, action, reward, done, next_color, next_depth, next_mask=None) -> int:
        """Store one transition (arguments as :meth:`encode`) at the largest priority seen;
        the oldest is overwritten once the buffer is full. Returns its slot."""
        values = self.encode(color, depth, action, reward, done, next_color, next_depth, next_mask)
        self.validate(values)
        i = self.position
        for name, value in values.items():
            self.data[name][i] = value
        self.tree.set([i], [self.max_priority ** self.config.alpha])
        self.position = (i + 1) % self.config.capacity
        self.count = min(self.count + 1, self.config.capacity)
        return i

    # --- sampling --------------------------------------------------------------------------

    def sample(self, batch_size: int, rng: np.random.Generator, step: int) -> dict:
        """``batch_size`` transitions drawn with P(i) proportional to p_i^alpha, one from each
        of ``batch_size`` equal slices of the total priority (stratified, as in [42]).

        Returns the fields decoded (depth in m, float32), plus ``index`` (int64 slots, for
        :meth:`update_priorities`) and ``weight`` (float32 importance weights at ``step``'s beta,
        normalised by the largest weight of any stored transition).
        """
        if self.count == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        total = self.tree.total
        bounds = np.arange(batch_size + 1) * (total / batch_size)
        mass = rng.uniform(bounds[:-1], bounds[1:])
        index = np.minimum(self.tree.find(np.minimum(mass, np.nextafter(total, 0))), self.count - 1)
        prob = self.tree.get(index) / total
        min_prob = self.tree.get(np.arange(self.count)).min() / total
        b = beta(step, self.config)
        weight = (prob / min_prob) ** -b            # (N P)^-b / (N P_min)^-b
        batch = {f.name: (self.data[f.name][index] * np.float32(f.scale) if f.scale
                          else self.data[f.name][index]) for f in FIELDS}
        return {**batch, "index": index.astype(np.int64), "weight": weight.astype(np.float32)}

    def update_priorities(self, indices, td_errors) -> None:
        """p_i = |delta_i| + eps for the sampled ``indices`` after an update."""
        p = np.abs(np.asarray(td_errors, dtype=np.float64)) + self.config.eps
        self.tree.set(np.asarray(indices, dtype=np.int64), p ** self.config.alpha)
        self.max_priority = max(self.max_priority, float(p.max()))

    def probabilities(self) -> np.ndarray:
        """(len,) P(i) of each stored transition."""
        return self.tree.get(np.arange(self.count)) / self.tree.total

    # --- checkpoints -----------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Plain tensors and numbers (``torch.load(weights_only=True)`` reads them back): the
        stored transitions, their priorities and the ring position."""
        n = self.count
        return {"format": FORMAT, "version": VERSION, "config": to_dict(self.config),
                "fields": {name: torch.from_numpy(self.data[name][:n].copy()) for name in FIELD_NAMES},
                "priorities": torch.from_numpy(self.tree.get(np.arange(n))),
                "max_priority": self.max_priority, "position": self.position, "count": n}

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != FORMAT or state.get("version") != VERSION:
            raise ValueError(f"not a {FORMAT} state of version {VERSION}")
        saved = from_dict(ReplayConfig, state["config"])
        if (saved.capacity, saved.size) != (self.config.capacity, self.config.size):
            raise ValueError(f"the state holds a replay of capacity {saved.capacity} at "
                             f"{saved.size} px; this one has {self.config.capacity} at "
                             f"{self.config.size} px")
        n = int(state["count"])
        for f in FIELDS:
            value = state["fields"][f.name].numpy()
            if value.shape != (n, *f.concrete_shape(self.config.size)) or value.dtype != np.dtype(f.dtype):
                raise ValueError(f"replay state field {f.name}: need {f.dtype} "
                                 f"{(n, *f.concrete_shape(self.config.size))}, got {value.dtype} {value.shape}")
            self.data[f.name][:n] = value
        self.tree = SumTree(self.config.capacity)
        self.tree.set(np.arange(n), state["priorities"].numpy())
        self.max_priority = float(state["max_priority"])
        self.position, self.count = int(state["position"]), n
