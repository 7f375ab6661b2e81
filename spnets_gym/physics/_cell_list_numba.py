"""Compiled (Numba) pair enumeration for :mod:`spnets_gym.physics.neighbors`.

Integer work only: it lists candidate pairs and filters them by distance, so no gradient passes through
it. Work is split per occupied cell (threads over cells), which keeps the particles of a cell and of
its half shell hot in cache. Imported lazily; when Numba is missing (or for non-CPU tensors) the
pure-PyTorch path is used.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _close(points: np.ndarray, a: int, b: int, radius2: float) -> bool:
    total = 0.0
    for axis in range(points.shape[1]):
        diff = points[a, axis] - points[b, axis]
        total += diff * diff
    return total < radius2


@numba.njit(cache=True, parallel=True)
def _shell_table(cell_keys: np.ndarray, shell_deltas: np.ndarray) -> np.ndarray:
    """``table[c, s]`` = index of the cell at shell offset ``s`` of cell ``c``, or -1 when empty."""
    cells = cell_keys.shape[0]
    table = np.full((cells, shell_deltas.shape[0]), -1, dtype=np.int64)
    for c in numba.prange(cells):
        for s in range(shell_deltas.shape[0]):
            key = cell_keys[c] + shell_deltas[s]
            index = np.searchsorted(cell_keys, key)
            if index < cells and cell_keys[index] == key:
                table[c, s] = index
    return table


@numba.njit(cache=True, parallel=True)
def _count_pairs(points, cell_starts, cell_sizes, table, radius2):
    cells = cell_starts.shape[0]
    counts = np.zeros(cells, dtype=np.int64)
    for c in numba.prange(cells):
        begin, end = cell_starts[c], cell_starts[c] + cell_sizes[c]
        found = 0
        for a in range(begin, end):
            for b in range(a + 1, end):
                if _close(points, a, b, radius2):
                    found += 1
        for s in range(table.shape[1]):
            other = table[c, s]
            if other >= 0:
                other_begin, other_end = cell_starts[other], cell_starts[other] + cell_sizes[other]
                for a in range(begin, end):
                    for b in range(other_begin, other_end):
                        if _close(points, a, b, radius2):
                            found += 1
        counts[c] = found
    return counts


@numba.njit(cache=True, parallel=True)
def _fill_pairs(points, cell_starts, cell_sizes, table, radius2, offsets, first, second):
    cells = cell_starts.shape[0]
    for c in numba.prange(cells):
        begin, end = cell_starts[c], cell_starts[c] + cell_sizes[c]
        out = offsets[c]
        for a in range(begin, end):
            for b in range(a + 1, end):
                if _close(points, a, b, radius2):
                    first[out] = a
                    second[out] = b
                    out += 1
        for s in range(table.shape[1]):
            other = table[c, s]
            if other >= 0:
                other_begin, other_end = cell_starts[other], cell_starts[other] + cell_sizes[other]
                for a in range(begin, end):
                    for b in range(other_begin, other_end):
                        if _close(points, a, b, radius2):
                            first[out] = a
                            second[out] = b
                            out += 1


def enumerate_pairs(
    points: np.ndarray,
    cell_keys: np.ndarray,
    cell_starts: np.ndarray,
    cell_sizes: np.ndarray,
    shell_deltas: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(a, b)`` of sorted slots closer than ``radius``: within a cell (``b > a``) and across the half shell.

    Args:
        points: ``(S, D)`` particle positions sorted by cell key.
        cell_keys: ``(C,)`` sorted keys of the occupied cells.
        cell_starts: ``(C,)`` first sorted slot of each cell.
        cell_sizes: ``(C,)`` particles per cell.
        shell_deltas: ``(K,)`` key differences of the half-shell neighbour cells.
        radius: cutoff [m].
    """
    radius2 = float(radius) * float(radius)
    table = _shell_table(cell_keys, shell_deltas)
    counts = _count_pairs(points, cell_starts, cell_sizes, table, radius2)
    offsets = np.zeros(counts.shape[0], dtype=np.int64)
    if counts.shape[0] > 1:
        offsets[1:] = np.cumsum(counts[:-1])
    total = int(counts.sum())
    first = np.empty(total, dtype=np.int64)
    second = np.empty(total, dtype=np.int64)
    _fill_pairs(points, cell_starts, cell_sizes, table, radius2, offsets, first, second)
    return first, second
