"""benchmarks/kernel_profile.py's names for the compiled functions perf samples (the profile itself needs perf
and minutes of compiling: it is a benchmark, not a test)."""

from __future__ import annotations

from benchmarks.kernel_profile import _demangle, _label

REVOLVED = "_ZN10spnets_gym7physics18_sdf_kernels_numba9_revolvedB3v32B38c8tJTIeFIjxB2IKSgI4CrvQClQZ6FczSBAA_3dEfffxx5ArrayIdLi2E1C7"
CELLS = "_ZN10spnets_gym7physics16_cell_list_numba12_dense_cellsB3v19B38c8tJTIeFIjxB2IKSgI4CrvQClQZ6FczSBAA_3dE5ArrayIfLi2E1C7"
LOOP = "_ZN13_3cdynamic_3e36__numba_parfor_gufunc_0x7fea604df0d0B3v67B114c8tJTC_2fWQAliW1xhDEoY6EEMEUOEMISPGsAQ"


def test_numba_symbols_read_as_their_python_names() -> None:
    """The nested names of a mangled symbol, with only <dynamic>'s escapes undone (``_ce`` in ``_cell_list`` is
    not one); a symbol that is not mangled stays as it is."""
    assert _demangle(REVOLVED) == "spnets_gym.physics._sdf_kernels_numba._revolved"
    assert _demangle(CELLS) == "spnets_gym.physics._cell_list_numba._dense_cells"
    assert _demangle(LOOP) == "<dynamic>.__numba_parfor_gufunc_0x7fea604df0d0"
    assert _demangle("NRT_incref") == "NRT_incref"


def test_rows_name_the_module_and_function_and_a_loop_body_by_its_kernel() -> None:
    assert _label(REVOLVED, "_sdf_kernels_numba.sweep") == "_sdf_kernels_numba._revolved"
    assert _label(LOOP, "_sdf_kernels_numba.sweep") == "_sdf_kernels_numba.sweep [loop body]"
    assert _label("_ZN7cpython10spnets_gym5sweepB3v1E", "_sdf_kernels_numba.sweep") == "(call wrappers)"
