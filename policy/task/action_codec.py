"""Flat action indices for discrete-action RL libraries, and back to :class:`Action`.

The action space of the task (paper section III-A) is a kind (push or grasp), one of 16
headings and a pixel (row, col) of the ``size x size`` state maps. A flat index lays these out
as (kind, heading, row, col), row-major, so that a vector of one value per action reshapes to
the Q-map layout ``(kinds, 16, grid, grid)`` of Action-PNet and Action-GNet, and the eq. (1)
masks, which depend on the pixel alone, broadcast over the headings.

``grid`` may be coarser than the maps: the map's rows and columns are then cut into ``grid``
blocks each (edges at ``floor(i * size / grid)``), and a cell stands for the pixels of its block.
A cell is inside a mask when any of its pixels is, and it runs the valid pixel nearest the
cell's centre (:meth:`ActionCodec.decode` with the mask), so a masked cell always executes a
pixel the mask allows. At ``grid == size`` a cell is a pixel and the codec is exact both ways.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from chid.push import NUM_DIRECTIONS
from policy.task.actions import ACTION_TYPES, Action


@dataclass(frozen=True)
class ActionCodec:
    kinds: tuple[str, ...]        # the kinds the space holds, in index order (ACTION_TYPES' names)
    size: int                     # side of the state maps in pixels (Workspace.size)
    grid: int                     # side of the action grid: size (exact) or coarser

    def __post_init__(self):
        if not self.kinds or len(set(self.kinds)) != len(self.kinds) \
                or any(k not in ACTION_TYPES for k in self.kinds):
            raise ValueError(f"kinds must be distinct names of {ACTION_TYPES}, got {self.kinds}")
        if not 1 <= self.grid <= self.size:
            raise ValueError(f"the action grid must lie in [1, {self.size}] (the map's side), "
                             f"got {self.grid}")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(kinds, headings, grid rows, grid cols): the Q-map layout a flat index reshapes to."""
        return len(self.kinds), NUM_DIRECTIONS, self.grid, self.grid

    @property
    def n(self) -> int:
        """The number of flat actions."""
        return int(np.prod(self.shape))

    @property
    def edges(self) -> np.ndarray:
        """(grid + 1,) int: the map rows (and cols) where the cells start; the last: ``size``."""
        return np.arange(self.grid + 1) * self.size // self.grid

    def cell(self, pixel) -> tuple[int, int]:
        """The (row, col) cell holding map ``pixel`` (row, col)."""
        if not all(0 <= int(v) < self.size for v in pixel):
            raise ValueError(f"pixel {tuple(pixel)} lies off the {self.size} x {self.size} map")
        edges = self.edges
        return tuple(int(np.searchsorted(edges, int(v), side="right")) - 1 for v in pixel)

    def encode(self, action: Action) -> int:
        """The flat index of ``action`` (its pixel's cell on a coarser grid)."""
        if action.kind not in self.kinds:
            raise ValueError(f"a {action.kind} is not in this action space (kinds {self.kinds})")
        r, c = self.cell(action.pixel)
        index = np.ravel_multi_index((self.kinds.index(action.kind), action.direction, r, c),
                                     self.shape)
        return int(index)

    def unravel(self, index: int) -> tuple[str, int, int, int]:
        """(kind, heading, cell row, cell col) of flat ``index``."""
        index = int(index)
        if not 0 <= index < self.n:
            raise ValueError(f"action index {index} lies outside [0, {self.n})")
        k, d, r, c = (int(v) for v in np.unravel_index(index, self.shape))
        return self.kinds[k], d, r, c

    def decode(self, index: int, mask: np.ndarray | None = None) -> Action:
        """The :class:`Action` of flat ``index``. On a coarser grid its pixel is the valid pixel
        nearest the cell's centre, ``mask`` being the (size, size) bool eq. (1) mask of the
        index's kind; the pixel nearest the centre when ``mask`` is None or allows none of the
        cell (ties: the first in row-major order)."""
        kind, d, r, c = self.unravel(index)
        if self.grid == self.size:
            return Action(kind, (r, c), d)
        e = self.edges
        r0, r1, c0, c1 = e[r], e[r + 1], e[c], e[c + 1]
        block = (np.ones((r1 - r0, c1 - c0), bool) if mask is None
                 else np.asarray(mask, bool)[r0:r1, c0:c1])
        if not block.any():
            block = np.ones_like(block)
        rows, cols = np.nonzero(block)
        centre = ((r1 - r0 - 1) / 2, (c1 - c0 - 1) / 2)
        k = int(np.argmin((rows - centre[0]) ** 2 + (cols - centre[1]) ** 2))
        return Action(kind, (int(r0 + rows[k]), int(c0 + cols[k])), d)

    def cell_mask(self, mask: np.ndarray) -> np.ndarray:
        """(grid, grid) bool: the cells holding at least one pixel of a (size, size) ``mask``."""
        mask = np.asarray(mask, bool)
        if mask.shape != (self.size, self.size):
            raise ValueError(f"a mask must be ({self.size}, {self.size}), got {mask.shape}")
        if self.grid == self.size:
            return mask
        starts = self.edges[:-1]
        return np.logical_or.reduceat(np.logical_or.reduceat(mask, starts, axis=0), starts, axis=1)

    def flat_mask(self, masks: Mapping[str, np.ndarray]) -> np.ndarray:
        """(n,) int8, 1 where an action may be taken: each kind's (size, size) bool mask of
        ``masks`` (:meth:`cell_mask` on a coarser grid) for every heading; 0 for the kinds that
        ``masks`` leaves out."""
        out = np.zeros(self.shape, np.int8)
        for k, kind in enumerate(self.kinds):
            if kind in masks:
                out[k] = self.cell_mask(masks[kind])
        return out.reshape(-1)
