"""Compiled (Numba) pair enumeration for :mod:`spnets_gym.physics.neighbors`.

Integer work only: it lists pairs and filters them by distance, so no gradient passes through it.
Particles are binned into a dense cell grid (counting sort), each batch element's over its own bounding box
(the elements' grids one after the other in the key space), then every particle scans its own cell and the half
shell of neighbour cells in parallel (row by row: a row of cells along the last axis is one contiguous range of
the sorted particles), writing its neighbours into its own row of a fixed-width table, which is compacted into
flat pair arrays. Grids larger than the caller allows (an element's particles spread far apart) stay virtual:
the particles are sorted by key and a row's particles found by bisection. A row that overflows the table (a liquid
compressed on impact) gets the table searched again, as wide as the most crowded row. :func:`dense_pairs` returns
``None`` when a coordinate or the keys exceed the int64 cell arithmetic, or that table would be too large
(extreme crowding); the caller then uses the PyTorch path. Imported lazily.
"""

from __future__ import annotations

import numba
import numpy as np

from spnets_gym.physics._compiled import compiled_twin


#: The largest cell coordinate (in cells from the origin) the grid bins; a particle beyond it (1,700 km at
#: h = 0.1 m) hands the search over to the PyTorch path, which clamps such cells. It keeps a cell coordinate, and
#: so each factor of a grid's size (below 2²⁵), far inside int64.
_MAX_CELL = 2.0**24
#: Keys at or beyond this (every element's grid together, dense or virtual) would risk int64 overflow: the
#: PyTorch path then. Checked before every factor of the grids' sizes.
_KEY_LIMIT = 1 << 62


@numba.njit(cache=True)
def _stable_argsort(keys):
    """The order that sorts ``keys (P,)`` (int64), ties in index order: a bottom-up merge sort. NumPy's
    ``argsort(kind="mergesort")`` under Numba compiles its generic comparisons (complex numbers' included) into
    every cold start, ~3 s, for the virtual grids only."""
    count = keys.shape[0]
    order = np.arange(count)
    merged = np.empty(count, dtype=np.int64)
    width = 1
    while width < count:
        for lo in range(0, count, 2 * width):
            middle = min(lo + width, count)
            hi = min(lo + 2 * width, count)
            i = lo
            j = middle
            for k in range(lo, hi):
                if j >= hi or (i < middle and keys[order[i]] <= keys[order[j]]):
                    merged[k] = order[i]
                    i += 1
                else:
                    merged[k] = order[j]
                    j += 1
        order, merged = merged, order
        width *= 2
    return order


@numba.njit(cache=True)
def _bisect(sorted_keys, key, right):
    """``np.searchsorted(sorted_keys, key, side="right" if right else "left")`` (Numba's compiles ~2 s)."""
    lo = 0
    hi = sorted_keys.shape[0]
    while lo < hi:
        middle = (lo + hi) // 2
        if sorted_keys[middle] < key or (right and sorted_keys[middle] == key):
            lo = middle + 1
        else:
            hi = middle
    return lo


@numba.njit(cache=True)
def _dense_cells(points, batch_size, radius, max_cells):
    """Cell grids, one per batch element over its particles' bounding box: per-particle cell key, each element's
    grid strides ``(B, D)`` and first key ``(B + 1,)`` (the last: the total), cell starts and the particles in key
    order (counting sort). Where the grids would hold more than ``max_cells`` cells (an element's particles spread
    far apart) they stay virtual: ``starts`` is empty and the order comes from a stable sort of the keys (the same
    order). None where a coordinate is beyond :data:`_MAX_CELL` cells or the keys beyond :data:`_KEY_LIMIT`.
    Within an element the keys order the cells lexicographically, whatever its box: the same sorted order as one
    grid around every element."""
    total, dim = points.shape
    per_batch = total // batch_size
    lowest = np.empty((batch_size, dim), dtype=np.int64)
    highest = np.empty((batch_size, dim), dtype=np.int64)
    cells = np.empty((total, dim), dtype=np.int64)
    for e in range(batch_size):
        for c in range(dim):
            lowest[e, c] = np.iinfo(np.int64).max
            highest[e, c] = np.iinfo(np.int64).min
    for i in range(total):
        e = i // per_batch
        for c in range(dim):
            scaled = points[i, c] / radius
            if not abs(scaled) < _MAX_CELL:  # beyond int64 cell arithmetic: the PyTorch path clamps such cells
                return None
            cell = np.int64(np.floor(scaled))
            cells[i, c] = cell
            lowest[e, c] = min(lowest[e, c], cell)
            highest[e, c] = max(highest[e, c], cell)
    strides = np.empty((batch_size, dim), dtype=np.int64)
    base = np.zeros(batch_size + 1, dtype=np.int64)
    for e in range(batch_size):
        size = 1
        for c in range(dim - 1, -1, -1):
            strides[e, c] = size
            factor = highest[e, c] - lowest[e, c] + 3  # one empty layer on each side: ±1 offsets never wrap
            if size > (_KEY_LIMIT - base[e]) // factor:  # checked before every factor: nothing overflows
                return None
            size *= factor
        base[e + 1] = base[e] + size
    keys = np.empty(total, dtype=np.int64)
    for i in range(total):
        e = i // per_batch
        key = base[e]
        for c in range(dim):
            key += (cells[i, c] - lowest[e, c] + 1) * strides[e, c]
        keys[i] = key
    if base[batch_size] > max_cells:  # sparse: the occupied cells are found by bisection (see _dense_table)
        return keys, strides, base, np.empty(0, dtype=np.int64), _stable_argsort(keys)
    starts = np.zeros(base[batch_size] + 1, dtype=np.int64)
    for i in range(total):
        starts[keys[i] + 1] += 1
    for k in range(base[batch_size]):
        starts[k + 1] += starts[k]
    fill = starts[:-1].copy()
    order = np.empty(total, dtype=np.int64)
    for i in range(total):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return keys, strides, base, starts, order


@numba.njit(cache=True, parallel=True)
def _dense_table(sorted_points, sorted_keys, sorted_elements, starts, row_first, row_last, radius2, table):
    """One pass: the half-shell neighbours of each sorted particle into its row of ``table``.

    The half shell is walked row by row: the cells of a row differ only along the last axis (key stride 1), so
    their particles are one contiguous range of the sorted order, ``starts[key + row_first[e, r]]`` to
    ``starts[key + row_last[e, r] + 1]`` (``e`` the particle's batch element, whose grid's strides give the row's
    key offsets), or for a virtual grid (``starts`` empty) the slots of those keys found by bisection of
    ``sorted_keys``; row 0 is the particle's own row, from the particle after it. Every
    candidate is written to the next free column and kept by advancing the count when it is close (no branch on
    the distance: it is unpredictable). Returns the per-particle counts; a count above ``table.shape[1] − 1``
    marks an overflow (the last column is scratch).
    """
    total = sorted_points.shape[0]
    scratch = table.shape[1] - 1
    counts = np.zeros(total, dtype=np.int64)
    planar = sorted_points.shape[1] == 2
    dense = starts.shape[0] > 0
    for a in numba.prange(total):
        key = sorted_keys[a]
        e = sorted_elements[a]
        # the particle's coordinates in registers (a 2-D point has z = 0 here); an inner loop over the axes
        # inside the candidate loop would keep them in memory
        x = sorted_points[a, 0]
        y = sorted_points[a, 1]
        z = 0.0 if planar else sorted_points[a, 2]
        found = 0
        for r in range(row_first.shape[1]):
            if dense:
                low = a + 1 if r == 0 else starts[key + row_first[e, r]]
                high = starts[key + row_last[e, r] + 1]
            else:  # a virtual grid: the row's slots by bisection of the sorted keys
                low = a + 1 if r == 0 else _bisect(sorted_keys, key + row_first[e, r], False)
                high = _bisect(sorted_keys, key + row_last[e, r], True)
            for b in range(low, high):
                dx = x - sorted_points[b, 0]
                dy = y - sorted_points[b, 1]
                dz = 0.0 if planar else z - sorted_points[b, 2]
                table[a, min(found, scratch)] = b
                found += dx * dx + dy * dy + dz * dz < radius2
        counts[a] = found
    return counts


@numba.njit(cache=True, parallel=True)
def _compact_table(table, counts, offsets, order, first, second, reach):
    """The table's rows into the flat pair arrays (slot ``a``'s pairs at ``offsets[a]``, as original indices), and
    each slot's reach: how far ahead in the sorted order its farthest neighbour is (0 without any). A row lists its
    neighbours in ascending slot order (the half shell's rows in key order, each row's cells in order), so that is
    its last entry."""
    for a in numba.prange(table.shape[0]):
        out = offsets[a]
        for k in range(counts[a]):
            first[out + k] = order[a]
            second[out + k] = order[table[a, k]]
        reach[a] = table[a, counts[a] - 1] - a if counts[a] > 0 else 0


# Serial twins for small systems (a parallel region costs more than the work there); the parallel table pays from
# a few hundred particles on (docs/performance.md, "Neighbour search").
_dense_table_serial = compiled_twin(_dense_table, "_serial")
_compact_table_serial = compiled_twin(_compact_table, "_serial")
_PARALLEL_MIN_PARTICLES = 512

#: Row width of the one-pass neighbour table (half-shell neighbours per particle: ~13 at rest).
_TABLE_WIDTH = 48
#: The most entries (particles × row width) of the wider table that an overflowing search is repeated with, unless
#: the pairs alone are more (then 4 entries a pair): beyond, the PyTorch path. A block of 100k particles hitting
#: the floor overflows the first table for a few steps: the retry keeps those steps on the compiled search, which
#: is several times faster than the PyTorch one.
_RETRY_ENTRIES = 1 << 25


def _shell_rows(half_shell: np.ndarray, strides: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The half shell ``(K, D)`` as rows of cells that differ only along the last axis, in the shell's
    (lexicographic) order: each row's first and last cell as key offsets ``(B, R)`` for every element's grid
    strides ``(B, D)``; row 0 is the particle's own (its own cell and the next). Walking them visits the cells, and
    so lists the pairs, in the same order as the shell itself."""
    rows: dict[tuple[int, ...], list[int]] = {}
    for offset in half_shell.tolist():
        rows.setdefault(tuple(offset[:-1]), []).append(offset[-1])
    own = (0,) * (half_shell.shape[1] - 1)
    if next(iter(rows), None) != own or rows[own] != [1]:
        raise ValueError("the half shell must start with the particle's own row, (0, …, 0, 1)")
    heads, first, last = [], [], []
    for head, tail in rows.items():
        if tail != list(range(tail[0], tail[-1] + 1)):
            raise ValueError(f"half-shell row {head} is not contiguous along the last axis: {tail}")
        heads.append([*head, 0])
        first.append(tail[0])
        last.append(tail[-1])
    base = strides @ np.asarray(heads, dtype=np.int64).T  # (B, R): each row's key offset in each element's grid
    return base + np.asarray(first, dtype=np.int64), base + np.asarray(last, dtype=np.int64)


def dense_pairs(points: np.ndarray, batch_size: int, radius: float, half_shell: np.ndarray,
                max_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None:
    """All pairs closer than ``radius`` through a cell grid (virtual beyond ``max_cells`` cells), or ``None`` (see
    the module docs).

    Args:
        points: ``(B·N, D)`` flat positions (batch-major).
        batch_size: B.
        radius: cutoff [m].
        half_shell: ``(K, D)`` int64 half-shell cell offsets.
        max_cells: most cells (every element's grid together) to allocate; beyond, the grid is virtual.

    Returns:
        ``(first, second, batch_offsets, slot_offsets, reach)``: flat particle indices of every unordered pair,
        grouped by batch element (element ``b``'s pairs are ``batch_offsets[b]:batch_offsets[b + 1]``, ``(B + 1,)``);
        and their layout: the pairs are grouped by the sorted slot of one particle (slot ``s``'s pairs are
        ``slot_offsets[s]:slot_offsets[s + 1]``, ``(B·N + 1,)``), the other particle's slot at most ``reach`` ahead.
    """
    built = _dense_cells(points, batch_size, float(radius), max_cells)
    if built is None:
        return None
    keys, strides, base, starts, order = built
    row_first, row_last = _shell_rows(half_shell, strides)
    sorted_points = np.take(points, order, axis=0)  # not points[order]: NumPy's fancy indexing is the slower gather
    sorted_keys = keys[order]
    sorted_elements = order // (points.shape[0] // batch_size)
    radius2 = float(radius) * float(radius)
    parallel = sorted_points.shape[0] >= _PARALLEL_MIN_PARTICLES
    table_kernel = _dense_table if parallel else _dense_table_serial
    # + the scratch column; int32 slots (fewer bytes for the one write per candidate; 9k particles: 1.8 MB, not 3.5)
    table = np.empty((sorted_points.shape[0], _TABLE_WIDTH + 1), dtype=np.int32)
    counts = table_kernel(sorted_points, sorted_keys, sorted_elements, starts, row_first, row_last, radius2, table)
    total = int(counts.sum())
    widest = int(counts.max(initial=0))  # an overflowing row still counts all its neighbours
    if widest > _TABLE_WIDTH:
        if widest * sorted_points.shape[0] > max(_RETRY_ENTRIES, 4 * total):
            return None
        table = np.empty((sorted_points.shape[0], widest + 1), dtype=np.int32)
        counts = table_kernel(sorted_points, sorted_keys, sorted_elements, starts, row_first, row_last, radius2, table)
    offsets = np.zeros(counts.shape[0], dtype=np.int64)
    if counts.shape[0] > 1:
        offsets[1:] = np.cumsum(counts[:-1])
    first = np.empty(total, dtype=np.int64)
    second = np.empty(total, dtype=np.int64)
    reach = np.empty(counts.shape[0], dtype=np.int64)
    (_compact_table if parallel else _compact_table_serial)(table, counts, offsets, order, first, second, reach)
    # The keys are batch-major, so the sorted slots (and their pairs) are grouped by element: element b's slots
    # start at the first key of its grid.
    slot_offsets = np.append(offsets, total)
    return (first, second, slot_offsets[np.searchsorted(sorted_keys, base)], slot_offsets,
            int(reach.max(initial=0)))
