"""Smoothing kernels ``W(d, h)`` of SPNets, all in one place.

Every kernel takes distances ``d`` [m] (any shape) and the cutoff radius ``h`` [m] and is zero for
``d >= h``. The 3-D normalisations of Macklin & Müller (2013) are used in every dimension; the rest
density is computed from a rest lattice with the same kernel (see :func:`rest_lattice_constants`), so
the normalisation cancels in the physics.

* ``spiky``    ``W_ρ(d, h) = 15/(π h³) (1 − d/h)²``          (density; integrates to 2 over the ball)
* ``dspiky``   ``W_ω(d, h) = 30/(π h³) (1 − d/h) / h``       (pressure; ``= −∂W_ρ/∂d``)
* ``cohesion`` ``W_c(d, h) = −(1+d₀)/d₀² x³ + (d₀²+d₀+1)/d₀² x² − 1``, ``x = d/h``
  (the paper's cohesion kernel with its sign corrected: −1 at 0, zero at ``d₀ h`` and at ``h``;
  the printed one is 4 at ``h``)
* ``constant`` ``1`` inside the support (neighbour counting, the surface-tension indicator)
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

__all__ = [
    "Kernel",
    "KERNELS",
    "spiky",
    "dspiky",
    "cohesion",
    "constant",
    "get_kernel",
    "DEFAULT_REST_FRACTION",
]

Kernel = Callable[[Tensor, float], Tensor]

#: Rest distance of the cohesion kernel as a fraction of ``h`` (the paper fixes it to 0.5).
DEFAULT_REST_FRACTION = 0.5


def _falloff(d: Tensor, h: float) -> Tensor:
    """``max(1 − d/h, 0)``: the shared factor of the spiky kernels."""
    return (1.0 - d / h).clamp_min(0.0)


def spiky(d: Tensor, h: float) -> Tensor:
    """Density kernel ``W_ρ(d, h) = 15/(π h³) (1 − d/h)²`` [1/m³]."""
    q = _falloff(d, h)
    return (15.0 / (math.pi * h**3)) * q * q


def dspiky(d: Tensor, h: float) -> Tensor:
    """Pressure kernel ``W_ω(d, h) = 30/(π h⁴) (1 − d/h)`` [1/m⁴], the negative derivative of :func:`spiky`."""
    return (30.0 / (math.pi * h**4)) * _falloff(d, h)


def cohesion(d: Tensor, h: float, rest_fraction: float = DEFAULT_REST_FRACTION) -> Tensor:
    """Cohesion kernel ``W_c(d, h)`` (dimensionless): repulsive below ``rest_fraction·h``, attractive above."""
    d0 = rest_fraction
    x = d / h
    a = -(1.0 + d0) / d0**2
    b = (d0**2 + d0 + 1.0) / d0**2
    value = (a * x + b) * x * x - 1.0
    return torch.where(x < 1.0, value, torch.zeros_like(value))


def constant(d: Tensor, h: float) -> Tensor:
    """Indicator ``I(d < h)`` (dimensionless)."""
    return (d < h).to(d.dtype)


KERNELS: dict[str, Kernel] = {
    "spiky": spiky,
    "dspiky": dspiky,
    "cohesion": cohesion,
    "constant": constant,
}


def get_kernel(name: str) -> Kernel:
    """Look a kernel up by name; raises ``ValueError`` listing the known names."""
    try:
        return KERNELS[name]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r}; expected one of {sorted(KERNELS)}") from None
