"""The kernel manifest (``spnets_gym/physics/kernel_manifest.json``) and the parallel compile of the warm-up."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from numba.core import types

from spnets_gym.physics import kernel_manifest
from spnets_gym.physics.kernel_manifest import Entry

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("numba_type, text", [
    (types.Array(types.float32, 2, "C"), "float32[2d,C]"),
    (types.Array(types.int64, 1, "C", readonly=True), "int64[1d,C,readonly]"),
    (types.Array(types.boolean, 3, "A"), "bool[3d,A]"),
    (types.float64, "float64"), (types.uint64, "uint64"), (types.boolean, "bool"),
])
def test_argument_types_round_trip(numba_type, text) -> None:
    assert kernel_manifest.encode_type(numba_type) == text
    assert kernel_manifest.decode_type(text) == numba_type


@pytest.mark.parametrize("numba_type", [types.UniTuple(types.int64, 2), types.literal(3), types.none,
                                        types.Array(types.complex128, 1, "C")])
def test_types_the_kernels_do_not_take_are_refused(numba_type) -> None:
    with pytest.raises(ValueError, match="cannot write"):
        kernel_manifest.encode_type(numba_type)


@pytest.mark.parametrize("text", ["float16", "float32[2,C]", "float32[2d,Q]", "float32[2d,C,frozen]", "tuple"])
def test_unknown_type_text_is_refused(text) -> None:
    with pytest.raises(ValueError, match="unknown kernel argument type"):
        kernel_manifest.decode_type(text)


def test_version_keys_round_trip() -> None:
    key = kernel_manifest.version_key("m.kernel", ["float32[2d,C]", "int64"])
    assert key == "m.kernel|float32[2d,C];int64"
    assert kernel_manifest.split_key(key) == ("m.kernel", ("float32[2d,C]", "int64"))
    assert kernel_manifest.split_key("m.none|") == ("m.none", ())


def test_families_join_the_kernels_that_share_a_heavy_callee() -> None:
    """a and c share ``heavy`` (one family, named after the first), c and d share ``other`` (joined too), b links
    only a light function: alone."""
    links = {"a": {"heavy", "nrt"}, "b": {"nrt"}, "c": {"heavy", "other"}, "d": {"other"}, "e": set()}
    family = kernel_manifest.families(links, {"heavy", "other"})
    assert family == {"a": "a", "b": "b", "c": "a", "d": "a", "e": "e"}


def _entry(kernel: str, seconds: float, family: str) -> Entry:
    return Entry(kernel, ("float32[1d,C]",), seconds, family, ("p float32",))


def test_schedule_keeps_families_whole_and_balances_the_shares() -> None:
    entries = [_entry("k1", 10, "A"), _entry("k2", 30, "B"), _entry("k3", 15, "A"), _entry("k4", 20, "C"),
               _entry("k5", 5, "D")]
    shares = kernel_manifest.schedule(entries, 2)
    assert [[e.kernel for e in share] for share in shares] == [["k2", "k5"], ["k1", "k3", "k4"]]
    assert [sum(e.seconds for e in share) for share in shares] == [35, 45]
    assert kernel_manifest.schedule(entries, 1) == [entries]
    assert kernel_manifest.schedule(entries, 9)[5:] == [[], [], [], []]
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        kernel_manifest.schedule(entries, 0)


def test_failures_are_reported_and_counted(tmp_path) -> None:
    """A stale entry (a kernel the code no longer has) and a worker process that fails: both said, both counted,
    nothing raised (the kernels then compile on their first call)."""
    lines: list[str] = []
    entries = [Entry("spnets_gym.physics._pass_kernels_numba.gone", (), 2.0, "a", ()),
               Entry("spnets_gym.physics._pass_kernels_numba.gone_too", (), 1.0, "b", ())]
    failed = kernel_manifest.compile_in_parallel(
        entries, 2, lambda share: [sys.executable, "-c", "import sys; sys.stderr.write('boom'); sys.exit(3)"],
        lines.append)
    assert failed == 2
    assert any("gone: not compiled (KeyError" in line and "stale" in line for line in lines), lines
    assert any("worker process failed (exit 3): boom" in line for line in lines), lines


def test_the_manifest_is_readable_and_its_entries_name_kernels_of_the_code() -> None:
    entries = kernel_manifest.load_manifest()
    assert entries, "spnets_gym/physics/kernel_manifest.json is missing"
    dispatchers = kernel_manifest.kernel_dispatchers()
    for entry in entries:
        assert entry.kernel in dispatchers, entry.kernel
        [kernel_manifest.decode_type(text) for text in entry.signature]
        assert entry.parts and entry.seconds >= 0
    assert {part.split()[-1] for e in entries for part in e.parts} == {"float32", "float64"}


def test_a_bad_manifest_names_the_fix(tmp_path) -> None:
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps({"version": 0}))
    with pytest.raises(ValueError, match="--write-manifest"):
        kernel_manifest.load_manifest(path)
    assert kernel_manifest.load_manifest(tmp_path / "none.json") == []


@pytest.mark.parametrize("part", ["pouring float32", "pouring env float32", "pouring vector float32"])
def test_the_manifest_lists_what_a_part_calls(part, tmp_path) -> None:
    """The pouring parts call exactly the kernels (and argument types) the manifest gives them: a kernel whose
    arguments changed without ``--write-manifest`` fails here (seconds: the suite compiled these kernels). Recorded
    from a process that loads every kernel from the cache: one that compiles also holds its callees' versions, so a
    cold cache is warmed by a first run."""
    out = tmp_path / "used.json"
    for _ in range(2):
        result = subprocess.run([sys.executable, "-m", "spnets_gym.warmup", "--scenes", "pouring", "--jobs", "1",
                                 "--only-part", part, "--record-used", str(out)], capture_output=True,
                                text=True, cwd=ROOT, timeout=1800)
        assert result.returncode == 0, result.stdout + result.stderr
        if "everything was cached" in result.stdout:
            break
    assert "everything was cached" in result.stdout, result.stdout
    used = set(json.loads(out.read_text()))
    listed = {e.key for e in kernel_manifest.load_manifest() if part in e.parts}
    assert used == listed, ("rewrite the manifest: python -m spnets_gym.warmup --write-manifest",
                            sorted(used - listed), sorted(listed - used))


@pytest.fixture
def ahead(monkeypatch):
    """:func:`kernel_manifest.compile_ahead` without its once-a-process memory, its parallel compile recorded."""
    calls: list[tuple[list[Entry], int, bool]] = []
    monkeypatch.setattr(kernel_manifest, "compile_in_parallel",
                        lambda entries, jobs, *args, quiet=False, **kwargs: calls.append((list(entries), jobs, quiet)))
    monkeypatch.delenv(kernel_manifest.JOBS_ENV, raising=False)
    kernel_manifest.compile_ahead.cache_clear()
    yield calls
    kernel_manifest.compile_ahead.cache_clear()


def test_compile_ahead_compiles_what_is_not_cached(ahead, monkeypatch) -> None:
    """Nothing cached: the part's entries go to the parallel compile, quietly, on 2 processes; once a process."""
    monkeypatch.setattr(kernel_manifest, "is_cached", lambda entry: False)
    monkeypatch.setattr(kernel_manifest, "default_jobs", lambda: 2)
    listed = [e for e in kernel_manifest.load_manifest() if "catching env float32" in e.parts]
    assert kernel_manifest.compile_ahead(("catching env float32",)) == len(listed) > 0
    assert ahead == [(listed, 2, True)]
    assert kernel_manifest.compile_ahead(("catching env float32",)) == len(listed) and len(ahead) == 1


def test_compile_ahead_leaves_cached_or_small_work_alone(ahead, monkeypatch) -> None:
    """The cache holds the part's kernels (compiled or loaded here first): nothing to do; a part of less than
    MIN_AHEAD_SECONDS of work, or one process, neither."""
    listed = [e for e in kernel_manifest.load_manifest() if "pouring env float32" in e.parts]
    assert kernel_manifest.compile_entries(listed, echo=lambda line: None) == 0  # loads them (the suite's cache)
    assert listed and all(kernel_manifest.is_cached(e) for e in listed)
    assert kernel_manifest.compile_ahead(("pouring env float32",)) == 0
    monkeypatch.setattr(kernel_manifest, "is_cached", lambda entry: False)
    monkeypatch.setattr(kernel_manifest, "MIN_AHEAD_SECONDS", 1e9)
    assert kernel_manifest.compile_ahead(("plate env float32",)) == 0
    monkeypatch.setattr(kernel_manifest, "MIN_AHEAD_SECONDS", 0.0)
    monkeypatch.setenv(kernel_manifest.JOBS_ENV, "1")
    assert kernel_manifest.compile_ahead(("catching env float32",)) == 0
    assert ahead == []


@pytest.mark.parametrize("value", ["0", "two", "-3"])
def test_compile_ahead_rejects_a_bad_job_count(ahead, monkeypatch, value) -> None:
    monkeypatch.setenv(kernel_manifest.JOBS_ENV, value)
    with pytest.raises(ValueError, match="SPNETS_GYM_COMPILE_JOBS must be an integer >= 1"):
        kernel_manifest.compile_ahead(("pouring env float32",))


def test_an_unknown_kernel_counts_as_cached() -> None:
    """A stale entry never triggers a compile ahead (it would only fail in the worker)."""
    assert kernel_manifest.is_cached(Entry("spnets_gym.physics._pass_kernels_numba.gone", (), 9.0, "x", ()))


def test_a_single_env_compiles_its_part_ahead(monkeypatch) -> None:
    """``gym.make`` of a single env asks for its scene's env part in its float type."""
    import gymnasium as gym
    import torch

    import spnets_gym  # noqa: F401
    from spnets_gym.envs import base

    asked: list[tuple[str, ...]] = []
    monkeypatch.setattr(base, "compile_ahead", asked.append)
    gym.make("SPNets/Pouring-v0", dtype=torch.float64, obs_mode="state").close()
    assert asked == [("pouring env float64",)]


@pytest.mark.parametrize("num_envs, part", [(3, "pouring vector float64"), (1, "pouring env float64")])
def test_a_vector_env_compiles_its_part_ahead(monkeypatch, num_envs, part) -> None:
    """A vector env asks for its scene's vector part (one copy: the single env's)."""
    import gymnasium as gym
    import torch

    import spnets_gym  # noqa: F401
    from spnets_gym.envs import vector

    asked: list[tuple[str, ...]] = []
    monkeypatch.setattr(vector, "compile_ahead", asked.append)
    gym.make_vec("SPNets/Pouring-v0", num_envs=num_envs, vectorization_mode="vector_entry_point",
                 dtype=torch.float64, obs_mode="state").close()
    assert asked == [(part,)]


def test_a_worker_imports_no_torch() -> None:
    """A compile worker imports the kernel modules and Numba only (~1 s), not torch (~2 s more at every start)."""
    probe = ("import atexit, runpy, sys\n"
             "atexit.register(lambda: print(sorted(name for name in ('torch', 'numba', "
             "'spnets_gym.physics._sdf_kernels_numba', 'spnets_gym.physics._pass_kernels_numba') "
             "if name in sys.modules)))\n"
             "sys.argv = ['spnets_gym.warmup', '--compile-worker', sys.argv[1]]\n"
             "runpy.run_module('spnets_gym.warmup', run_name='__main__')\n")
    share = kernel_manifest._write_share([])
    try:
        result = subprocess.run([sys.executable, "-c", probe, str(share)], capture_output=True, text=True, cwd=ROOT,
                                timeout=120, env=kernel_manifest._worker_environment("2/2"))
    finally:
        share.unlink(missing_ok=True)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == str(["numba", "spnets_gym.physics._pass_kernels_numba",
                                                          "spnets_gym.physics._sdf_kernels_numba"])


def test_workers_import_this_tree_first() -> None:
    """Numba keeps its cache per source file: a worker must compile the kernel modules this process runs."""
    import os

    environment = kernel_manifest._worker_environment("2/2")
    assert environment["PYTHONPATH"].split(os.pathsep)[0] == str(ROOT)
    assert environment[kernel_manifest.WORKER_ENV] == "2/2" and environment["SPNETS_GYM_QUIET_COMPILE"] == "1"


def test_an_interrupted_parallel_compile_stops_its_workers(monkeypatch) -> None:
    """Ctrl-C while this process compiles its share: the workers are killed, not left compiling."""
    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def popen(*args, **kwargs):
        started.append(real_popen(*args, **kwargs))
        return started[-1]

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(kernel_manifest.subprocess, "Popen", popen)
    monkeypatch.setattr(kernel_manifest, "compile_entries", interrupted)
    entries = [_entry("a", 2, "A"), _entry("b", 1, "B")]
    with pytest.raises(KeyboardInterrupt):
        kernel_manifest.compile_in_parallel(entries, 2, lambda share: [sys.executable, "-c",
                                                                       "import time; time.sleep(60)"])
    assert len(started) == 1 and started[0].poll() is not None


def test_a_training_run_compiles_its_scene_ahead(monkeypatch, tmp_path) -> None:
    """``train.py train`` asks for its scene's env and scene parts and the camera's, in its float type, before
    training (a tiny APG run on the tiny pouring scene)."""
    from spnets_gym import cli
    from spnets_gym.jobs import train

    from tests.jobs.test_run_safety import TINY_APG, TINY_POURING

    asked: list[tuple[str, ...]] = []
    monkeypatch.setattr(train, "compile_ahead", asked.append)
    assert cli.main(["train", "apg", "--out", str(tmp_path / "run"), *TINY_POURING, *TINY_APG]) == 0
    assert asked == [("pouring env float32", "pouring float32", "camera float32")]


def test_processes_compiling_ahead_take_turns(tmp_path, monkeypatch) -> None:
    """The compile lock is exclusive between processes: another process cannot take it while this one holds it."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    probe = ("import fcntl, hashlib, sys, tempfile, pathlib\n"
             "digest = hashlib.sha256(sys.argv[1].encode()).hexdigest()[:16]\n"
             "path = pathlib.Path(tempfile.gettempdir()) / f'spnets-gym-compile-{digest}.lock'\n"
             "handle = open(path, 'w')\n"
             "try:\n    fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n"
             "    sys.exit(3)\n")
    with kernel_manifest._compile_lock():
        held = subprocess.run([sys.executable, "-c", probe, str(tmp_path)])
    free = subprocess.run([sys.executable, "-c", probe, str(tmp_path)])
    assert (held.returncode, free.returncode) == (3, 0)
