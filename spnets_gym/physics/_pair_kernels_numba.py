"""Compiled (Numba) kernels behind :mod:`spnets_gym.physics.pair_ops` (CPU only, no autograd here).

``scatter``: ``out[first[p]] += v[p]; out[second[p]] += sign·v[p]`` (serial: writes collide).
``gather``:  ``out[p] = x[first[p]] + sign·x[second[p]]`` (parallel over pairs).
The two are each other's adjoints, which is how pair_ops differentiates them exactly.
"""

from __future__ import annotations

import numba
import numpy as np

from spnets_gym.physics._compiled import compiled_twin


@numba.njit(cache=True)
def scatter(values: np.ndarray, first: np.ndarray, second: np.ndarray, sign: float, out: np.ndarray) -> None:
    columns = values.shape[1]
    for p in range(values.shape[0]):
        a = first[p]
        b = second[p]
        for c in range(columns):
            v = values[p, c]
            out[a, c] += v
            out[b, c] += sign * v


@numba.njit(cache=True, parallel=True)
def gather(values: np.ndarray, first: np.ndarray, second: np.ndarray, sign: float, out: np.ndarray) -> None:
    columns = values.shape[1]
    for p in numba.prange(first.shape[0]):
        a = first[p]
        b = second[p]
        for c in range(columns):
            out[p, c] = values[a, c] + sign * values[b, c]


@numba.njit(cache=True)
def run_time(flag, array):
    """``flag`` as a bool known only at run time (``array`` always has a shape). A constant ``True`` or ``False``
    passed to a compiled function is typed as a literal, and each literal compiles the callee apart: kernels that
    must share one version of a large callee (the scene SDF's ``_evaluate_one``, the pass's ``intermediates``) pass
    their flags through this."""
    return flag if array.shape[0] >= 0 else not flag


@numba.njit(cache=True, inline="always")
def pair_offset(points, a, b, floor2, delta, p, dim):
    """Writes ``delta[p] = x[a] − x[b]`` (``dim`` axes) and returns the floored distance
    ``sqrt(max(|delta|², floor²))``. Inlined: a constant ``dim`` unrolls the loop."""
    total = 0.0
    for c in range(dim):
        d = points[a, c] - points[b, c]
        delta[p, c] = d
        total += d * d
    return np.sqrt(total if total > floor2 else floor2)


@numba.njit(cache=True, inline="always")
def pair_distance(points, a, b, floor2, dim):
    """:func:`pair_offset`'s floored distance (the same arithmetic, bit for bit), without writing the offset."""
    total = 0.0
    for c in range(dim):
        d = points[a, c] - points[b, c]
        total += d * d
    return np.sqrt(total if total > floor2 else floor2)


@numba.njit(cache=True, parallel=True)
def geometry(points: np.ndarray, first: np.ndarray, second: np.ndarray, floor2: float,
             delta: np.ndarray, distance: np.ndarray) -> None:
    """``delta[p] = x[first] − x[second]``, ``distance[p] = sqrt(max(|delta|², floor²))``."""
    for p in numba.prange(first.shape[0]):
        distance[p] = pair_offset(points, first[p], second[p], floor2, delta, p, points.shape[1])


@numba.njit(cache=True)
def scatter_scaled(vectors: np.ndarray, scale: np.ndarray, first: np.ndarray, second: np.ndarray,
                   out: np.ndarray) -> None:
    """``out[first] += s·v``, ``out[second] −= s·v`` (antisymmetric; serial: writes collide)."""
    dim = vectors.shape[1]
    for p in range(vectors.shape[0]):
        a = first[p]
        b = second[p]
        s = scale[p]
        for c in range(dim):
            v = s * vectors[p, c]
            out[a, c] += v
            out[b, c] -= v


@numba.njit(cache=True)
def convolve(values: np.ndarray, weight: np.ndarray, first: np.ndarray, second: np.ndarray, out: np.ndarray) -> None:
    """``out[first] += w·x[second]``, ``out[second] += w·x[first]`` (symmetric weights; serial)."""
    columns = values.shape[1]
    for p in range(first.shape[0]):
        a = first[p]
        b = second[p]
        w = weight[p]
        for c in range(columns):
            out[a, c] += w * values[b, c]
            out[b, c] += w * values[a, c]


@numba.njit(cache=True, parallel=True)
def cross_dot(grad: np.ndarray, values: np.ndarray, first: np.ndarray, second: np.ndarray, out: np.ndarray) -> None:
    """``out[p] = g[first]·x[second] + g[second]·x[first]`` (the weight gradient of :func:`convolve`)."""
    columns = values.shape[1]
    for p in numba.prange(first.shape[0]):
        a = first[p]
        b = second[p]
        total = 0.0
        for c in range(columns):
            total += grad[a, c] * values[b, c] + grad[b, c] * values[a, c]
        out[p] = total


# Serial twins of the parallel kernels: below a few thousand pairs a parallel region costs more
# than the work (and under CPU contention a thread wake-up can take longer than the whole call).
geometry_serial = compiled_twin(geometry, "_serial")
gather_serial = compiled_twin(gather, "_serial")
cross_dot_serial = compiled_twin(cross_dot, "_serial")

#: Pair count from which the parallel kernels are used.
PARALLEL_MIN_PAIRS = 16384
