"""The compiled (Numba) kernel modules of :mod:`spnets_gym.physics`, imported once, or ``None`` without Numba."""

from __future__ import annotations

import functools
import importlib
from types import ModuleType


@functools.cache
def compiled_kernels(module: str) -> ModuleType | None:
    """The kernel module ``spnets_gym.physics.<module>`` (e.g. ``"_pair_kernels_numba"``), or ``None``
    where it cannot be imported (no Numba): the callers then take their PyTorch path."""
    try:
        return importlib.import_module(f"spnets_gym.physics.{module}")
    except ImportError:  # pragma: no cover - exercised only without numba
        return None
