"""Compiled (Numba) pair enumeration for :mod:`spnets_gym.physics.neighbors`.

Integer work only: it lists pairs and filters them by distance, so no gradient passes through it.
Particles are binned into a dense cell grid (counting sort, batch index in the key), then every
particle scans its own cell and the half shell of neighbour cells in parallel, writing its
neighbours into its own row of a fixed-width table, which is compacted into flat pair arrays.
:func:`dense_pairs` returns ``None`` when the grid would be too large (particles spread far apart)
or a row overflows (extreme compression); the caller then uses the PyTorch path. Imported lazily.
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


@numba.njit(cache=True)
def _dense_cells(points, batch_size, radius, max_cells):
    """Dense cell grid: per-particle cell key, grid strides and cell starts (counting sort), or None."""
    total, dim = points.shape
    per_batch = total // batch_size
    lowest = np.empty(dim, dtype=np.int64)
    highest = np.empty(dim, dtype=np.int64)
    cells = np.empty((total, dim), dtype=np.int64)
    for c in range(dim):
        lowest[c] = np.iinfo(np.int64).max
        highest[c] = np.iinfo(np.int64).min
    for i in range(total):
        for c in range(dim):
            cell = np.int64(np.floor(points[i, c] / radius))
            cells[i, c] = cell
            lowest[c] = min(lowest[c], cell)
            highest[c] = max(highest[c], cell)
    strides = np.empty(dim, dtype=np.int64)
    size = 1
    for c in range(dim - 1, -1, -1):
        strides[c] = size
        size *= highest[c] - lowest[c] + 3  # one empty layer on each side: ±1 offsets never wrap
        if size * batch_size > max_cells:
            return None
    keys = np.empty(total, dtype=np.int64)
    for i in range(total):
        key = (i // per_batch) * size
        for c in range(dim):
            key += (cells[i, c] - lowest[c] + 1) * strides[c]
        keys[i] = key
    starts = np.zeros(size * batch_size + 1, dtype=np.int64)
    for i in range(total):
        starts[keys[i] + 1] += 1
    for k in range(size * batch_size):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    order = np.empty(total, dtype=np.int64)
    for i in range(total):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return keys, strides, starts, order


@numba.njit(cache=True, parallel=True)
def _dense_table(sorted_points, sorted_keys, starts, deltas, radius2, table):
    """One pass: the half-shell neighbours of each sorted particle into its row of ``table``.

    Returns the per-particle counts; a count above the table width marks an overflow (rows then
    hold only the first ``width`` neighbours).
    """
    total = sorted_points.shape[0]
    width = table.shape[1]
    counts = np.zeros(total, dtype=np.int64)
    for a in numba.prange(total):
        key = sorted_keys[a]
        found = 0
        for b in range(a + 1, starts[key + 1]):
            if _close(sorted_points, a, b, radius2):
                if found < width:
                    table[a, found] = b
                found += 1
        for s in range(deltas.shape[0]):
            other = key + deltas[s]
            for b in range(starts[other], starts[other + 1]):
                if _close(sorted_points, a, b, radius2):
                    if found < width:
                        table[a, found] = b
                    found += 1
        counts[a] = found
    return counts


@numba.njit(cache=True, parallel=True)
def _compact_table(table, counts, offsets, order, first, second):
    for a in numba.prange(table.shape[0]):
        out = offsets[a]
        for k in range(counts[a]):
            first[out + k] = order[a]
            second[out + k] = order[table[a, k]]


# Serial twins for small systems (a parallel region costs more than the work there).
_dense_table_serial = numba.njit(cache=True)(_dense_table.py_func)
_compact_table_serial = numba.njit(cache=True)(_compact_table.py_func)
_PARALLEL_MIN_PARTICLES = 2048

#: Row width of the one-pass neighbour table (half-shell neighbours per particle: ~13 at rest).
_TABLE_WIDTH = 48


def dense_pairs(points: np.ndarray, batch_size: int, radius: float, half_shell: np.ndarray,
                max_cells: int) -> tuple[np.ndarray, np.ndarray] | None:
    """All pairs closer than ``radius`` through a dense cell grid, or ``None`` when the grid would exceed ``max_cells``.

    Args:
        points: ``(B·N, D)`` flat positions (batch-major).
        batch_size: B.
        radius: cutoff [m].
        half_shell: ``(K, D)`` int64 half-shell cell offsets.
        max_cells: largest grid (B × cells per batch) to allocate.

    Returns:
        ``(first, second)`` flat particle indices of every unordered pair.
    """
    built = _dense_cells(points, batch_size, float(radius), max_cells)
    if built is None:
        return None
    keys, strides, starts, order = built
    deltas = (half_shell * strides[None, :]).sum(axis=1)
    sorted_points = np.ascontiguousarray(points[order])
    sorted_keys = keys[order]
    radius2 = float(radius) * float(radius)
    table = np.empty((sorted_points.shape[0], _TABLE_WIDTH), dtype=np.int64)
    parallel = sorted_points.shape[0] >= _PARALLEL_MIN_PARTICLES
    counts = (_dense_table if parallel else _dense_table_serial)(sorted_points, sorted_keys, starts, deltas, radius2,
                                                                 table)
    offsets = np.zeros(counts.shape[0], dtype=np.int64)
    if counts.shape[0] > 1:
        offsets[1:] = np.cumsum(counts[:-1])
    if counts.max(initial=0) > _TABLE_WIDTH:
        return None
    total = int(counts.sum())
    first = np.empty(total, dtype=np.int64)
    second = np.empty(total, dtype=np.int64)
    (_compact_table if parallel else _compact_table_serial)(table, counts, offsets, order, first, second)
    return first, second
