"""The compiled (Numba) kernel modules of :mod:`spnets_gym.physics`, imported once, or ``None`` without Numba."""

from __future__ import annotations

import functools
import importlib
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor


@functools.cache
def compiled_kernels(module: str) -> ModuleType | None:
    """The kernel module ``spnets_gym.physics.<module>`` (e.g. ``"_pair_kernels_numba"``; a dotted name is taken
    whole, e.g. ``"spnets_gym._camera_kernels_numba"``), or ``None`` where it cannot be imported (no Numba): the
    callers then take their PyTorch path. The first one loaded also tunes the allocator
    (:func:`retain_freed_memory`)."""
    try:
        kernels = importlib.import_module(module if "." in module else f"spnets_gym.physics.{module}")
    except ImportError:  # pragma: no cover - exercised only without numba
        return None
    retain_freed_memory()
    return kernels


#: Set to ``0`` to leave the C allocator's settings alone (see :func:`retain_freed_memory`).
MALLOC_ENV = "SPNETS_GYM_RETAIN_MEMORY"
#: glibc ``mallopt`` parameters and the values :func:`retain_freed_memory` sets: freed memory up to 1 GiB stays in
#: the process (``M_TRIM_THRESHOLD``), and blocks up to 32 MiB (the most glibc allows) come from the heap, not
#: from fresh pages (``M_MMAP_THRESHOLD``).
MALLOPT = {-1: 1 << 30, -3: 32 << 20}


@functools.cache
def retain_freed_memory() -> bool:
    """Keep the memory the kernels free for their next call, instead of handing it back to the OS (glibc only;
    once per process; returns whether it was set).

    Every step allocates its pair arrays afresh: 10–25 MB at 9k–30k particles. glibc returns such blocks to the
    OS when they are freed, and the next step touches new pages, thousands of page faults a step, each costly in a
    virtual machine (figures in ``docs/performance.md``, "Memory"). The settings are the process's, so this is done
    once, and not at all where ``SPNETS_GYM_RETAIN_MEMORY=0``, on other C libraries, or where ``mallopt`` refuses.
    """
    import ctypes
    import ctypes.util
    import os

    if os.environ.get(MALLOC_ENV, "1") == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False
    return all(mallopt(parameter, value) == 1 for parameter, value in MALLOPT.items())


def compiled_twin(dispatcher: Any, suffix: str, *, calls: dict[str, Any] | None = None, **options: Any) -> Any:
    """``dispatcher``'s Python function compiled again with other options (e.g. ``parallel=True``), as a copy named
    ``<name><suffix>``: Numba's on-disk cache keys a function by its name and bytecode, not by its options, so a
    twin compiled from the same function would load the other's machine code. ``calls`` maps global names the
    function calls to other kernels for the twin (e.g. a serial twin's callees: their serial twins)."""
    import types

    import numba

    function = dispatcher.py_func
    name = function.__name__ + suffix
    code = function.__code__.replace(co_name=name, co_qualname=function.__qualname__ + suffix)
    namespace = function.__globals__ if not calls else {**function.__globals__, **calls}
    twin = types.FunctionType(code, namespace, name, function.__defaults__, function.__closure__)
    twin.__qualname__ = function.__qualname__ + suffix
    twin.__doc__ = function.__doc__
    return numba.njit(cache=True, **options)(twin)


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
