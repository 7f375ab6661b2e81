"""Compiled (Numba) kernels behind :mod:`spnets_gym.physics.pair_ops` (CPU only, no autograd here).

``scatter``: ``out[first[p]] += v[p]; out[second[p]] += sign·v[p]`` (serial: writes collide).
``gather``:  ``out[p] = x[first[p]] + sign·x[second[p]]`` (parallel over pairs).
The two are each other's adjoints, which is how pair_ops differentiates them exactly.
"""

from __future__ import annotations

import numba
import numpy as np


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
