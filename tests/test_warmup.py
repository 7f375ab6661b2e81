"""The warm-up (``python -m spnets_gym.warmup``) and the one-time compilation notice of the compiled kernels."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from spnets_gym.physics import _compiled

ROOT = Path(__file__).resolve().parents[1]
NOTICE_START = "spnets_gym: compiling the CPU kernels of the physics step"


def _fake_dispatcher(module: str = "spnets_gym.physics._pass_kernels_numba", name: str = "correction"):
    def function():
        pass

    function.__module__, function.__name__ = module, name
    return SimpleNamespace(py_func=function, _cache=SimpleNamespace(_cache_path="/some/where/__pycache__"))


@pytest.fixture
def fresh_notice(monkeypatch):
    """A process that has not given the notice yet (restored afterwards), without SPNETS_GYM_QUIET_COMPILE."""
    monkeypatch.setattr(_compiled, "_announced", False)
    monkeypatch.setattr(_compiled, "_compilations", 0)
    monkeypatch.delenv(_compiled.QUIET_COMPILE_ENV, raising=False)


def _notices(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == "spnets_gym.physics.compile" and r.levelno >= logging.WARNING]


def test_the_notice_is_logged_once_per_process(fresh_notice, caplog) -> None:
    """Three real compilations (cache misses) in one process: one WARNING, saying what, why, how long, where
    it is cached and how to warm up or silence; every compilation is counted."""
    caplog.set_level(logging.DEBUG, logger="spnets_gym.physics.compile")
    for name in ("correction", "backward", "correction"):
        _compiled._on_compile(_fake_dispatcher(name=name))
    notices = _notices(caplog)
    assert len(notices) == 1, notices
    text = notices[0]
    assert text.startswith(NOTICE_START) and "spnets_gym.physics._pass_kernels_numba.correction" in text
    for part in ("Numba JIT", "first use on this machine", "edit of the kernel modules", "a few minutes for every kernel of a float type",
                 "cached in /some/where/__pycache__", "python -m spnets_gym.warmup", "SPNETS_GYM_QUIET_COMPILE=1"):
        assert part in text, part
    assert _compiled.compilations() == 3
    assert not _compiled.announce_compilation("again")  # given already


def test_the_notice_is_silenced_by_the_environment(fresh_notice, caplog, monkeypatch) -> None:
    """``SPNETS_GYM_QUIET_COMPILE=1``: no notice (``0`` or empty: the notice)."""
    caplog.set_level(logging.WARNING, logger="spnets_gym.physics.compile")
    monkeypatch.setenv(_compiled.QUIET_COMPILE_ENV, "1")
    _compiled._on_compile(_fake_dispatcher())
    assert _notices(caplog) == [] and _compiled.compilations() == 1
    monkeypatch.setattr(_compiled, "_announced", False)
    monkeypatch.setenv(_compiled.QUIET_COMPILE_ENV, "0")
    assert _compiled.announce_compilation("spnets_gym.physics.x") and len(_notices(caplog)) == 1


def test_other_libraries_compilations_are_ignored(fresh_notice, caplog) -> None:
    """A Numba function of another package neither counts nor announces."""
    caplog.set_level(logging.WARNING, logger="spnets_gym.physics.compile")
    _compiled._on_compile(_fake_dispatcher(module="somebody_else.kernels"))
    _compiled._on_compile(None)
    assert _notices(caplog) == [] and _compiled.compilations() == 0 and not _compiled._announced


_KERNEL = textwrap.dedent("""
    import numba

    @numba.njit(cache=True)
    def add_one(x):
        return x + 1
""")

_PROGRAM = textwrap.dedent("""
    import importlib.util, sys
    from spnets_gym.physics import _compiled
    assert _compiled.watch_compilation()
    spec = importlib.util.spec_from_file_location("spnets_gym._warmup_test_kernel", sys.argv[1])
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)  # importable: the cache pickles by name
    spec.loader.exec_module(module)
    module.add_one(1), module.add_one(1.5)  # two signatures: compiled twice, or loaded twice
    print("compilations", _compiled.compilations())
""")


def _run_program(kernel: Path, cache: Path, **env: str) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k != _compiled.QUIET_COMPILE_ENV}
    environment.update(NUMBA_CACHE_DIR=str(cache), **env)
    return subprocess.run([sys.executable, "-c", _PROGRAM, str(kernel)], capture_output=True, text=True, cwd=ROOT,
                          env=environment, timeout=300)


def test_the_notice_fires_on_a_real_compilation_only(tmp_path) -> None:
    """End to end, through Numba's compile event in fresh processes with no logging configured (a plain script):
    an uncached kernel of the package prints the notice once on stderr; the next process loads it from the cache
    and says nothing; ``SPNETS_GYM_QUIET_COMPILE=1`` silences a real compilation."""
    kernel = tmp_path / "kernel.py"
    kernel.write_text(_KERNEL)
    first = _run_program(kernel, tmp_path / "cache")
    assert first.returncode == 0, first.stderr
    assert "compilations 2" in first.stdout and first.stderr.count(NOTICE_START) == 1, first.stderr
    assert "spnets_gym._warmup_test_kernel.add_one" in first.stderr
    second = _run_program(kernel, tmp_path / "cache")
    assert second.returncode == 0, second.stderr
    assert "compilations 0" in second.stdout and NOTICE_START not in second.stderr, second.stderr
    quiet = _run_program(kernel, tmp_path / "other_cache", SPNETS_GYM_QUIET_COMPILE="1")
    assert quiet.returncode == 0, quiet.stderr
    assert "compilations 2" in quiet.stdout and NOTICE_START not in quiet.stderr, quiet.stderr


def test_warmup_pouring_runs_and_reports_its_parts() -> None:
    """``python -m spnets_gym.warmup --scenes pouring --jobs 2``: the manifest's kernels in two processes, then
    every part reported with its time, all from the cache (the manifest lacks none), the total, exit 0 (seconds
    once the rest of the suite compiled the kernels; a cold cache takes minutes, hence the timeout)."""
    environment = {k: v for k, v in os.environ.items() if k != _compiled.QUIET_COMPILE_ENV}
    result = subprocess.run([sys.executable, "-m", "spnets_gym.warmup", "--scenes", "pouring", "--jobs", "2"],
                            capture_output=True, text=True, cwd=ROOT, env=environment, timeout=1800)
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("spnets_gym.warmup: compiling the CPU kernels") and "6 parts, 2 processes" in lines[0]
    assert lines[1].startswith("spnets_gym.warmup: ") and " kernels in 2 processes" in lines[1], result.stdout
    assert any(line.startswith("[compile 2/2] ") for line in lines), result.stdout  # the worker's own lines
    assert any(line.startswith("spnets_gym.warmup: compiled or loaded in ") and "failed" not in line
               for line in lines), result.stdout
    assert "the kernel manifest lacks" not in result.stdout
    parts = ("pouring env float32", "pouring vector float32", "pouring float32", "large float32", "mpc float32",
             "camera float32")
    for index, part in enumerate(parts, 1):
        assert f"[{index}/6] {part} ..." in lines, result.stdout
        done = [line for line in lines if line.startswith(f"[{index}/6] {part}: ")]
        assert len(done) == 1 and done[0].endswith("s (all from the cache)"), result.stdout
    assert "pouring: one plan" in result.stdout and "label image" in result.stdout
    assert "SPNets/Pouring-v0: make, reset and 2 steps" in result.stdout
    assert "SPNets/Pouring-v0: make_vec of 16, reset and 2 steps" in result.stdout
    assert lines[-1].startswith("spnets_gym.warmup: done in ")
    assert NOTICE_START not in result.stderr  # the warm-up says it itself


@pytest.mark.parametrize("argv, message", [(["--jobs", "0"], "--jobs"), (["--jobs", "two"], "--jobs"),
                                           (["--only-part", "teapot float32"], "no part")])
def test_warmup_rejects_bad_options(argv, message, capsys) -> None:
    from spnets_gym.warmup import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_warmup_rejects_an_unknown_scene(capsys) -> None:
    from spnets_gym.warmup import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--scenes", "pouring,teapot"])
    assert exit_info.value.code == 2 and "teapot" in capsys.readouterr().err
