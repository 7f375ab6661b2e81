"""Compiled (Numba) kernel behind :meth:`spnets_gym.camera.PinholeCamera.label_image` on the CPU.

The PyTorch path builds every particle's ``(2k + 1)²`` pixel window as tensors (~30 operations on ``(B, N, K, K)``
arrays) and scatters it into a padded canvas: at the paper scenes' sizes that cost ~10 % of a vector env's step.
:func:`label_disc` walks the same windows particle by particle and sets the hit pixels inside the image. It
computes in the projections' dtype with the PyTorch path's operations (the clamp of ``nan_to_num``, ``floor(u +
0.5)``, ``(c − u)² + (r − v)² <= radius²``), so the images are the same bit for bit (tested).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _centre(x, low, high, half_pixel):
    """The nearest pixel of a projection coordinate, as a float: ``floor(clamp(nan_to_num(x)) + 0.5)``."""
    if math.isnan(x):
        x = low
    x = min(max(x, low), high)  # nan_to_num's ±inf → ±max float, then the clamp: the same bound
    return np.floor(x + half_pixel)


@numba.njit(cache=True, parallel=True)
def label_disc(uv, valid, offsets, radius2, contain, low_u, high_u, low_v, high_v, half_pixel, out):
    """Sets ``out[b, r, c]`` (``(B, H, W)`` bool, cleared by the caller) where a ``valid (B, N)`` particle's
    projection ``uv (B, N, 2)`` [px] is within ``sqrt(radius2)`` of pixel centre ``(c, r)``, or (with ``contain``)
    ``(c, r)`` is its nearest pixel. ``offsets (K,)`` are the window's pixel offsets ``−k … k`` in ``uv``'s dtype;
    ``low_*``, ``high_*`` the clamp bounds of the projection and ``half_pixel`` 0.5, all scalars of that dtype. The
    batch elements are shared between the threads."""
    batch, count = valid.shape
    height, width = out.shape[1], out.shape[2]
    half = offsets.shape[0] // 2
    for b in numba.prange(batch):
        for n in range(count):
            if not valid[b, n]:
                continue
            u = uv[b, n, 0]
            v = uv[b, n, 1]
            cu = _centre(u, low_u, high_u, half_pixel)
            cv = _centre(v, low_v, high_v, half_pixel)
            first_col = np.int64(cu) - half
            first_row = np.int64(cv) - half
            for i in range(offsets.shape[0]):
                row = first_row + i
                if row < 0 or row >= height:
                    continue
                dv = (cv + offsets[i]) - v
                for j in range(offsets.shape[0]):
                    col = first_col + j
                    if col < 0 or col >= width:
                        continue
                    du = (cu + offsets[j]) - u
                    if dv * dv + du * du <= radius2 or (contain and i == half and j == half):
                        out[b, row, col] = True
