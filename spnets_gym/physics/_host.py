"""The tensor side of the compiled kernels: NumPy views of CPU tensors for a kernel to read, buffers for it to write,
and the threads the step uses. Apart from :mod:`spnets_gym.physics._compiled` (the Numba side, which imports no
torch), so that a process that only compiles kernels (a warm-up worker) does not import torch."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.int64: np.int64, torch.bool: np.bool_}


def needs_grad(*tensors: Tensor) -> bool:
    """Whether autograd will ask for a gradient of a result computed from ``tensors`` (else a kernel is called
    straight, without an autograd node and what it saves)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def host_array(tensor: Tensor) -> np.ndarray:
    """A C-contiguous NumPy view of a CPU tensor for a kernel (no autograd; a copy only if not contiguous)."""
    if tensor.requires_grad:
        tensor = tensor.detach()
    return tensor.contiguous().numpy()


def host_tensor(shape: tuple[int, ...], dtype: torch.dtype, *, zero: bool = False) -> Tensor:
    """A new CPU tensor for a kernel to write, allocated by NumPy (no ATen operation: per-call overhead
    matters at the paper scenes' sizes); zero-filled with ``zero``."""
    return host_buffer(shape, dtype, zero=zero)[0]


def host_buffer(shape: tuple[int, ...], dtype: torch.dtype, *, zero: bool = False) -> tuple[Tensor, np.ndarray]:
    """:func:`host_tensor` and its NumPy array (the same memory): for a kernel to write and autograd to keep, with
    one conversion instead of two (a differentiable scene step makes ~10 such buffers a kernel call, and each
    conversion has a fixed cost)."""
    allocate = np.zeros if zero else np.empty
    array = allocate(shape, dtype=_NUMPY_DTYPES[dtype])
    return torch.from_numpy(array), array


def set_threads(count: int) -> None:
    """Use ``count`` threads for the step: torch's intra-op pool and the compiled kernels' (Numba's) pool.

    Numba's pool is capped at the threads it started with (``NUMBA_NUM_THREADS``, the core count by default).
    Several jobs sharing a machine should each ask for fewer threads than cores: a parallel kernel whose
    threads wait for a busy core runs several times slower than a serial one.
    """
    if not isinstance(count, int) or isinstance(count, bool) or count < 1:
        raise ValueError(f"threads must be an integer >= 1, got {count!r}")
    torch.set_num_threads(count)
    try:
        import numba
    except ImportError:  # pragma: no cover - exercised only without numba
        return
    numba.set_num_threads(min(count, numba.config.NUMBA_NUM_THREADS))
