"""The compiled (Numba) kernel modules of :mod:`spnets_gym.physics`, imported once, or ``None`` without Numba.

It imports no torch, nor do the kernel modules (the tensor side is :mod:`spnets_gym.physics._host`): a process that
only compiles kernels, a warm-up worker, starts in ~0.6 s instead of ~3 s.

**Compilation notice.** Numba compiles a kernel on its first call for each argument types (float32 and float64
apart) and keeps the machine code in ``__pycache__`` next to the kernel modules (``cache=True``); a later
process loads it in milliseconds. Compiling them all takes minutes, so the first time in a process that a
kernel of this package is really compiled (not loaded from the cache) a notice is logged once, as a
``WARNING`` of the logger ``spnets_gym.physics.compile`` (:data:`COMPILE_NOTICE`). Set
``SPNETS_GYM_QUIET_COMPILE=1`` to silence it; ``python -m spnets_gym.warmup`` compiles ahead of time what the
scenes, MPC and the trainers use, and a single env compiles its step's kernels when it is made, both in parallel
processes (:mod:`spnets_gym.physics.kernel_manifest`; ``SPNETS_GYM_COMPILE_JOBS=1``: in the process, on first use).
"""

from __future__ import annotations

import functools
import importlib
import logging
import os
from types import ModuleType
from typing import Any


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
    watch_compilation()
    retain_freed_memory()
    return kernels


#: Set to ``1`` to silence the one-time compilation notice (:func:`announce_compilation`).
QUIET_COMPILE_ENV = "SPNETS_GYM_QUIET_COMPILE"
#: The notice's logger: under ``spnets_gym``, so a run folder's log handlers write it to ``log.txt``.
compile_logger = logging.getLogger("spnets_gym.physics.compile")
#: What the notice says (``kernel``: the first kernel compiled, ``cache``: where Numba keeps the machine code).
COMPILE_NOTICE = (
    "spnets_gym: compiling the CPU kernels of the physics step (Numba JIT, first kernel: {kernel}). This happens "
    "on their first use on this machine, for each float type, and after an edit of the kernel modules. It takes "
    "under a minute for a scene's first step and a few minutes for every kernel of a float type (more under load); "
    "the result is cached in {cache}, so later runs start in seconds. `python -m spnets_gym.warmup` does this "
    f"ahead of time; {QUIET_COMPILE_ENV}=1 hides this message."
)

# One flag, set by the first real compilation of a kernel of this package in this process. Only Numba's
# compile path looks at it (see watch_compilation): calls that find their machine code never do.
_announced = False
_compilations = 0  # real compilations (cache misses) of this package's kernels in this process


def compilations() -> int:
    """How many times a kernel of this package was compiled (not loaded from the cache) in this process."""
    return _compilations


def announce_compilation(kernel: str, cache: str | None = None) -> bool:
    """Log :data:`COMPILE_NOTICE` unless it was already given in this process or ``SPNETS_GYM_QUIET_COMPILE`` is
    set (not ``0``); returns whether it was logged. Called by Numba's compile path (:func:`watch_compilation`).

    A ``WARNING`` of :data:`compile_logger`, not a ``warnings.warn`` or a ``print``: with no logging configured
    (a plain ``gym.make`` script) Python's ``logging.lastResort`` handler prints warnings to stderr, so the user
    sees it by default; a run folder's handlers (on ``spnets_gym``) write it to its log and console; ``-W error``
    or pytest's warning filters cannot turn it into an exception in the middle of a step; and a program that
    configures logging decides itself where it goes.
    """
    global _announced
    if _announced:
        return False
    _announced = True
    if os.environ.get(QUIET_COMPILE_ENV, "").strip() not in ("", "0"):
        return False
    compile_logger.warning(COMPILE_NOTICE.format(kernel=kernel, cache=cache or "__pycache__"))
    return True


def skip_compile_notice() -> None:
    """Count the notice as given in this process (the warm-up, which says the same in its own words)."""
    global _announced
    _announced = True


def cache_directory(dispatcher: Any) -> str | None:
    """Where Numba keeps ``dispatcher``'s machine code (``None`` if it does not say: Numba's private API)."""
    return getattr(getattr(dispatcher, "_cache", None), "_cache_path", None)


def _on_compile(dispatcher: Any) -> None:
    """Numba is about to compile ``dispatcher`` for new argument types, its cache having none for them."""
    global _compilations
    function = getattr(dispatcher, "py_func", None)
    module = getattr(function, "__module__", None) or ""
    if not module.startswith("spnets_gym."):  # another library's Numba function
        return
    _compilations += 1
    kernel = f"{module}.{getattr(function, '__name__', '?')}"
    compile_logger.debug("compiling %s", kernel)
    if not _announced:
        announce_compilation(kernel, cache_directory(dispatcher))


@functools.cache
def watch_compilation() -> bool:
    """Listen to Numba's ``"numba:compile"`` event (once per process; returns whether it could).

    Numba broadcasts it only where a dispatcher really compiles: after its on-disk cache was searched for the
    argument types and had nothing (or stale code: an edited module), before the compiler runs. A call that
    finds its machine code in memory, or loads it from ``__pycache__``, broadcasts nothing, so the listener
    costs the step nothing and says nothing where the cache is warm.
    """
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover - exercised only without numba
        return False

    class _CompileListener(event.Listener):
        def on_start(self, ev: Any) -> None:
            try:
                _on_compile((ev.data or {}).get("dispatcher"))
            except Exception:  # pragma: no cover - a notice must never break a compilation
                compile_logger.debug("compile notice failed", exc_info=True)

        def on_end(self, ev: Any) -> None:
            pass

    try:
        event.register("numba:compile", _CompileListener())
    except Exception:  # pragma: no cover - another Numba's event API
        return False
    return True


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

    watch_compilation()  # the kernel modules call this at import: before any kernel runs
    function = dispatcher.py_func
    name = function.__name__ + suffix
    code = function.__code__.replace(co_name=name, co_qualname=function.__qualname__ + suffix)
    namespace = function.__globals__ if not calls else {**function.__globals__, **calls}
    twin = types.FunctionType(code, namespace, name, function.__defaults__, function.__closure__)
    twin.__qualname__ = function.__qualname__ + suffix
    twin.__doc__ = function.__doc__
    return numba.njit(cache=True, **options)(twin)
