"""benchmarks/kernel_ab.py's parts: which module, the other version from git, the recording, the check and the
timing (the A/B itself compiles a module's kernels twice: it is a benchmark, not a test)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.kernel_ab import compare, load_version, module_source, resolve_module, same_outputs
from benchmarks.kernel_calls import record

PAIRS = "spnets_gym.physics._pair_kernels_numba"


def test_a_module_is_named_by_a_part_of_its_name() -> None:
    assert resolve_module("sdf") == "spnets_gym.physics._sdf_kernels_numba"
    assert resolve_module(PAIRS) == PAIRS
    with pytest.raises(ValueError, match="matches 5 kernel modules"):
        resolve_module("numba")
    with pytest.raises(ValueError, match="matches 0 kernel modules; choose one of"):
        resolve_module("no such module")


def test_the_other_version_comes_from_git_and_a_bad_revision_says_so() -> None:
    assert "def scatter(" in module_source(PAIRS, "HEAD")
    with pytest.raises(ValueError, match="git cannot show spnets_gym/physics/_pair_kernels_numba.py"):
        module_source(PAIRS, "no-such-revision")


def _double(values: np.ndarray, out: np.ndarray) -> None:
    out[:] = 2.0 * values


def _twice(values: np.ndarray, out: np.ndarray) -> None:
    out[:] = values + values


def _triple(values: np.ndarray, out: np.ndarray) -> np.ndarray:
    out[:] = 3.0 * values
    return out


def test_the_check_compares_what_each_call_wrote_and_returned() -> None:
    arguments = [np.arange(5.0), np.full(5, np.nan)]
    assert same_outputs(_double, _twice, arguments)  # the same bits by another route
    assert not same_outputs(_double, _triple, arguments)
    assert np.isnan(arguments[1]).all()  # each version ran on its own copy
    result = compare(_double, _twice, [arguments, [np.ones(3), np.empty(3)]], rounds=3)
    assert result["calls"] == 2 and result["differing"] == 0
    assert len(result["round_ratios"]) == 3 and result["ratio"] > 0 and result["base_us"] > 0
    assert compare(_double, _triple, [arguments], rounds=2)["differing"] == 1


def test_a_recorded_kernel_call_replays_on_another_version_of_its_module(tmp_path) -> None:
    """The workload's call is recorded with copies of its arguments (the kernel then writes only its own), and the
    module's version at HEAD, imported apart, gives the same outputs."""
    import importlib

    tree = importlib.import_module(PAIRS)
    values = np.array([[1.0], [4.0]])  # a column a pair
    first, second = np.array([0, 1]), np.array([1, 2])
    out = np.zeros((3, 1))

    def workload() -> None:
        out[:] = 0.0
        tree.scatter(values, first, second, -1.0, out)

    calls = [call for call in record(workload) if call[0] == PAIRS]
    assert [(module, name) for module, name, _ in calls] == [(PAIRS, "scatter")]
    recorded = calls[0][2]
    assert recorded[4] is not out and not recorded[4].any()  # copied before the call wrote it
    assert np.array_equal(out[:, 0], [1.0, 3.0, -4.0])  # first + v, second − v
    assert tree.scatter is not None and type(tree.scatter).__name__ == "CPUDispatcher"  # unwrapped again
    base = load_version(module_source(PAIRS, "HEAD"), tmp_path, "kernel_ab_test_base")
    assert base.scatter is not tree.scatter
    result = compare(base.scatter, tree.scatter, [recorded], rounds=2)
    assert result["differing"] == 0 and result["calls"] == 1
