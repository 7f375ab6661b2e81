"""compiled_twin: a kernel compiled again with other options has its own name, and so its own disk-cache entry."""

from __future__ import annotations

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from spnets_gym.physics import _cell_list_numba, _pair_kernels_numba, _pass_kernels_numba  # noqa: E402
from spnets_gym.physics._compiled import MALLOC_ENV, compiled_twin, retain_freed_memory  # noqa: E402

TWINS = [(_cell_list_numba._dense_table, _cell_list_numba._dense_table_serial),
         (_cell_list_numba._compact_table, _cell_list_numba._compact_table_serial),
         (_pair_kernels_numba.geometry, _pair_kernels_numba.geometry_serial),
         (_pair_kernels_numba.gather, _pair_kernels_numba.gather_serial),
         (_pair_kernels_numba.cross_dot, _pair_kernels_numba.cross_dot_serial),
         (_pass_kernels_numba.intermediates, _pass_kernels_numba.intermediates_serial),
         (_pass_kernels_numba.backward, _pass_kernels_numba.backward_serial),
         (_pass_kernels_numba.viscosity_intermediates, _pass_kernels_numba.viscosity_intermediates_serial),
         (_pass_kernels_numba.viscosity_backward, _pass_kernels_numba.viscosity_backward_serial)]


@pytest.mark.parametrize("parallel, serial", TWINS, ids=lambda d: d.py_func.__name__)
def test_the_serial_twins_are_copies_under_their_own_names(parallel, serial) -> None:
    """Numba's disk cache keys a function by its name and bytecode, not by its options: a twin compiled from the
    same function loaded the other's machine code (the parallel neighbour table ran serially in every process
    whose first search was small). The twins are copies with the same code under another name."""
    assert parallel.targetoptions.get("parallel") and not serial.targetoptions.get("parallel")
    assert serial.py_func.__qualname__ == parallel.py_func.__qualname__ + "_serial"
    assert serial.py_func.__code__.co_code == parallel.py_func.__code__.co_code


def _axpy(a, x, out):
    for i in numba.prange(x.shape[0]):
        out[i] = a * x[i] + 1.0


def test_a_twin_computes_what_the_original_computes() -> None:
    original = numba.njit(parallel=True)(_axpy)
    twin = compiled_twin(original, "_serial")
    x = np.arange(10.0)
    expected, got = np.empty(10), np.empty(10)
    original(2.0, x, expected)
    twin(2.0, x, got)
    assert np.array_equal(expected, got) and twin.py_func.__name__ == "_axpy_serial"
    assert twin.py_func.__globals__ is _axpy.__globals__


@pytest.mark.skipif(not retain_freed_memory(), reason="glibc's mallopt only")
def test_freed_kernel_memory_is_reused_without_page_faults() -> None:
    """With the allocator tuned (as loading the kernels does), a 16 MB block freed and allocated again reuses
    its pages; glibc's default hands it back to the OS (its heap is trimmed) and faults ~500 fresh pages in."""
    import resource

    size = 2 * 1024 * 1024  # float64: 16 MB
    np.ones(size)  # allocated, touched and freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    np.ones(size)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 100  # glibc alone: ~500 here


def test_the_allocator_is_left_alone_when_asked(monkeypatch) -> None:
    monkeypatch.setenv(MALLOC_ENV, "0")
    assert retain_freed_memory.__wrapped__() is False
