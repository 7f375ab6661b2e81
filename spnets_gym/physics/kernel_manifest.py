"""The compiled kernels' manifest: which kernel the warm-up compiles for which argument types, and compiling them in
parallel processes.

Numba compiles a kernel in the process that first calls it, one kernel after another, on one core: ~2 minutes
for every float32 kernel of :mod:`spnets_gym.warmup` on this project's 2-core machine. Nothing in a kernel's
machine code depends on the process that compiled it, and the disk cache (``cache=True``) is shared, so other
processes can compile kernels while this one compiles others, once their argument types are known without
running the physics. ``kernel_manifest.json`` (next to this module) lists them: each kernel called from Python
(``module.name``), its argument types as text (:func:`encode_type`), the seconds it took to compile from an empty
cache, its *family* (kernels that share a separately compiled callee, e.g. every scene-SDF kernel calls
``_evaluate_one``: one process compiles a family, or both would compile the callee) and the warm-up parts that
call it. ``python -m spnets_gym.warmup --write-manifest`` regenerates it;
``tests/physics/test_kernel_manifest.py`` fails when it no longer matches what the pouring part calls.

:func:`compile_in_parallel` splits the entries into ``jobs`` shares (longest family first, onto the share with the
least work) and compiles one share here and the others in worker processes. An entry the code no longer has is
reported and skipped; a kernel the manifest lacks is compiled later, on its first call, as without the manifest.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

#: The manifest the warm-up reads (``python -m spnets_gym.warmup --write-manifest`` writes it).
MANIFEST = Path(__file__).with_name("kernel_manifest.json")
#: The modules whose Numba kernels the manifest covers.
KERNEL_MODULES = ("spnets_gym.physics._pass_kernels_numba", "spnets_gym.physics._sdf_kernels_numba",
                  "spnets_gym.physics._cell_list_numba", "spnets_gym.physics._pair_kernels_numba",
                  "spnets_gym._camera_kernels_numba")
#: Processes that compile a cold env's kernels at once (:func:`compile_ahead`); ``1`` leaves them to their first call.
JOBS_ENV = "SPNETS_GYM_COMPILE_JOBS"
#: Most processes that compile at once by default (each holds a Numba compiler: ~0.5 GB).
MAX_JOBS = 4
#: Compile seconds (from the manifest) below which :func:`compile_ahead` leaves the kernels to their first call:
#: a worker process takes ~3 s to import torch and the kernel modules.
MIN_AHEAD_SECONDS = 6.0
#: The environment variable that tells a worker process its number (``"2/2"``), for its output.
WORKER_ENV = "SPNETS_GYM_COMPILE_WORKER"
#: Scalar argument types the manifest writes by name (Numba's names).
SCALAR_TYPES = ("bool", "int32", "int64", "uint64", "float32", "float64")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One kernel and argument types to compile.

    Attributes:
        kernel: ``module.name`` of a Numba dispatcher in :data:`KERNEL_MODULES`.
        signature: its argument types, each as :func:`encode_type` writes it.
        seconds: how long it took to compile from an empty cache when the manifest was written [s] (with the
            callees it compiled first; only used to balance the shares).
        family: the kernels that share a separately compiled callee have the same family.
        parts: the warm-up parts (e.g. ``"pouring float32"``) that call it.
    """

    kernel: str
    signature: tuple[str, ...]
    seconds: float
    family: str
    parts: tuple[str, ...]

    @property
    def key(self) -> str:
        """``kernel|type;type;...``: the kernel version as one string (:func:`version_key`)."""
        return version_key(self.kernel, self.signature)


def version_key(kernel: str, signature: Sequence[str]) -> str:
    """One kernel version as a string: ``"module.name|float32[2d,C];int64"`` (:func:`split_key` reads it)."""
    return f"{kernel}|{';'.join(signature)}"


def split_key(key: str) -> tuple[str, tuple[str, ...]]:
    """The kernel and the encoded signature of a :func:`version_key`."""
    kernel, _, signature = key.partition("|")
    return kernel, tuple(filter(None, signature.split(";")))


def encode_type(numba_type: Any) -> str:
    """A kernel argument's Numba type as text: ``"float32[2d,C]"`` (a C-contiguous 2-D array; ``,readonly`` when
    not writable), or a scalar's name (:data:`SCALAR_TYPES`).

    Raises:
        ValueError: a type the manifest cannot write (a tuple, a literal, an object): the kernels do not take one.
    """
    from numba.core import types

    if isinstance(numba_type, types.Array) and str(numba_type.dtype) in SCALAR_TYPES:
        readonly = "" if numba_type.mutable else ",readonly"
        return f"{numba_type.dtype}[{numba_type.ndim}d,{numba_type.layout}{readonly}]"
    if isinstance(numba_type, (types.Boolean, types.Integer, types.Float)) and str(numba_type) in SCALAR_TYPES:
        return str(numba_type)
    raise ValueError(f"the kernel manifest cannot write the argument type {numba_type!r}")


def decode_type(text: str) -> Any:
    """The Numba type :func:`encode_type` wrote as ``text``.

    Raises:
        ValueError: ``text`` is not such a type.
    """
    from numba.core import types

    def scalar(name: str) -> Any:
        if name not in SCALAR_TYPES:
            raise ValueError(f"unknown kernel argument type {text!r}")
        return types.boolean if name == "bool" else getattr(types, name)

    if "[" not in text:
        return scalar(text)
    name, _, rest = text.partition("[")
    shape, *flags = rest.rstrip("]").split(",")
    if not shape.endswith("d") or not shape[:-1].isdigit() or not flags or flags[0] not in ("C", "F", "A") \
            or flags[1:] not in ([], ["readonly"]):
        raise ValueError(f"unknown kernel argument type {text!r}")
    return types.Array(scalar(name), int(shape[:-1]), flags[0], readonly=flags[1:] == ["readonly"])


def part_label(what: str, dtype: Any) -> str:
    """A manifest part's label, e.g. ``part_label("pouring env", torch.float32) == "pouring env float32"``: the
    warm-up writes its parts under these, the envs and jobs ask for them (``dtype``: a torch dtype or its name)."""
    return f"{what} {str(dtype).removeprefix('torch.')}"


def parse_jobs(text: str) -> int:
    """A count of processes from text (``--jobs``, :data:`JOBS_ENV`).

    Raises:
        ValueError: ``text`` is not an integer >= 1.
    """
    try:
        jobs = int(text)
    except ValueError:
        jobs = 0
    if jobs < 1:
        raise ValueError(f"expected an integer >= 1, got {text!r}")
    return jobs


@functools.cache
def kernel_dispatchers() -> dict[str, Any]:
    """Every Numba dispatcher of :data:`KERNEL_MODULES` by ``module.name`` (importing them; once a process: they
    are the modules' constants)."""
    from numba.core.registry import CPUDispatcher

    found = {}
    for name in KERNEL_MODULES:
        module = importlib.import_module(name)
        found.update({f"{name}.{attribute}": value for attribute, value in vars(module).items()
                      if isinstance(value, CPUDispatcher) and value.py_func.__module__ == name})
    return found


def kernel_versions() -> dict[str, tuple[Any, tuple[Any, ...]]]:
    """Every kernel version this process compiled or loaded from the cache: ``(dispatcher, Numba signature)`` by
    :func:`version_key`.

    A kernel loaded from the cache brings its callees' code with it, so with a warm cache these are exactly the
    versions called from Python; compiled here, they include the callees' (except literal-typed ones)."""
    versions = {}
    for kernel, dispatcher in kernel_dispatchers().items():
        for signature in dispatcher.overloads:
            try:
                versions[version_key(kernel, [encode_type(t) for t in signature])] = (dispatcher, signature)
            except ValueError:  # a callee's literal-typed version, compiled for its caller
                continue
    return versions


def linked_functions(dispatcher: Any, signature: tuple[Any, ...]) -> set[str]:
    """The names of the separately compiled functions that ``dispatcher``'s version for ``signature`` links in
    (its callees, theirs, ...): what two kernels of one family share. Empty where Numba does not say (its
    private ``CodeLibrary._linking_libraries``)."""
    names: set[str] = set()
    pending = [dispatcher.overloads[signature].library]
    while pending:
        for library in getattr(pending.pop(), "_linking_libraries", ()):
            if library.name not in names:
                names.add(library.name)
                pending.append(library)
    return names


def families(links: dict[str, set[str]], shared: set[str]) -> dict[str, str]:
    """Group kernels that link one of the ``shared`` functions (the callees heavy enough to matter).

    Args:
        links: each kernel's :func:`linked_functions`, by any key.
        shared: the function names that tie two kernels into one family.

    Returns:
        each key's family: the first key (in ``links``' order) of its group.
    """
    parent = {key: key for key in links}

    def root(key: str) -> str:
        while parent[key] != key:
            parent[key] = parent[parent[key]]
            key = parent[key]
        return key

    position = {key: index for index, key in enumerate(links)}
    owner: dict[str, str] = {}
    for key, names in links.items():
        for name in sorted(names & shared):
            if name in owner:
                first, second = root(owner[name]), root(key)
                parent[max(first, second, key=position.get)] = min(first, second, key=position.get)
            else:
                owner[name] = key
    return {key: root(key) for key in links}


def load_manifest(path: Path = MANIFEST) -> list[Entry]:
    """The manifest's entries (none where it is missing).

    Raises:
        ValueError: the file is not a manifest this version wrote.
    """
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or data.get("version") != 1 or not isinstance(data.get("entries"), list):
        raise ValueError(f"{path} is not a version-1 kernel manifest; rewrite it with "
                         "`python -m spnets_gym.warmup --write-manifest`")
    return [_entry(item) for item in data["entries"]]


def _entry(item: dict[str, Any]) -> Entry:
    return Entry(item["kernel"], tuple(item["signature"]), float(item["seconds"]), item["family"],
                 tuple(item["parts"]))


def write_manifest(entries: Sequence[Entry], path: Path = MANIFEST, *, command: str = "") -> None:
    """Write ``entries`` as the manifest (one entry a line, so that a change reads as a diff)."""
    lines = [json.dumps(dataclasses.asdict(entry), separators=(", ", ": ")) for entry in entries]
    head = json.dumps({"version": 1, "written_by": command})[:-1]
    path.write_text(head + ', "entries": [\n' + ",\n".join(lines) + "\n]}\n")


def schedule(entries: Sequence[Entry], jobs: int) -> list[list[Entry]]:
    """``entries`` in ``jobs`` shares: each family whole, the longest first onto the share with the least work;
    within a share the manifest's order (a family's kernels in the order the warm-up first compiled them)."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    work: dict[str, float] = {}
    for entry in entries:
        work[entry.family] = work.get(entry.family, 0.0) + entry.seconds
    load = [0.0] * jobs
    share_of = {}
    for family in sorted(work, key=lambda f: -work[f]):
        share = load.index(min(load))
        share_of[family] = share
        load[share] += work[family]
    shares: list[list[Entry]] = [[] for _ in range(jobs)]
    for entry in entries:
        shares[share_of[entry.family]].append(entry)
    return shares


def compile_entries(entries: Iterable[Entry], echo: Callable[[str], None] = print, prefix: str = "") -> int:
    """Compile (or load from the cache) each entry in this process; returns how many failed, each reported."""
    dispatchers = kernel_dispatchers()
    failed = 0
    entries = list(entries)
    for index, entry in enumerate(entries, 1):
        started = time.perf_counter()
        try:
            dispatchers[entry.kernel].compile(tuple(decode_type(t) for t in entry.signature))
        except Exception as error:  # a stale entry: report it, the kernel compiles on its first call instead
            failed += 1
            echo(f"{prefix}{index}/{len(entries)} {entry.kernel}: not compiled ({type(error).__name__}: "
                 f"{str(error).splitlines()[0] if str(error) else ''}); the manifest may be stale")
            continue
        echo(f"{prefix}{index}/{len(entries)} {entry.kernel.rsplit('.', 1)[-1]}: "
             f"{time.perf_counter() - started:.1f} s")
    return failed


def default_jobs() -> int:
    """The cores this process may use, at most :data:`MAX_JOBS`: how many processes compile at once by default."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_JOBS))


def is_cached(entry: Entry) -> bool:
    """Whether Numba's disk cache holds fresh machine code for ``entry`` (reads the kernel's cache index).

    Uses Numba's private cache API (``_Cache._index_key``, ``IndexDataCacheFile._load_index``, as
    ``Dispatcher.compile`` does); where that is missing it answers ``True``, so that nothing is compiled ahead and
    the kernels compile on their first call, as without the manifest. An unknown kernel is ``True`` too."""
    dispatcher = kernel_dispatchers().get(entry.kernel)
    cache = getattr(dispatcher, "_cache", None)
    try:
        signature = tuple(decode_type(text) for text in entry.signature)
        key = cache._index_key(signature, dispatcher.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - another Numba, or no cache (NullCache): leave it to the first call
        return True


@functools.cache
def compile_ahead(parts: tuple[str, ...]) -> int:
    """Compile the manifest's kernels for ``parts`` (e.g. ``("pouring env float32",)``) in parallel processes if
    they are not cached and worth it (:data:`MIN_AHEAD_SECONDS`); returns how many it compiled or loaded (0: none
    needed, or :data:`JOBS_ENV` is ``1``). Once a process for each ``parts``; what fails compiles on its first
    call (each failure logged at ``DEBUG`` on ``spnets_gym.physics.compile``).

    The envs call it when they are made, so that a fresh machine's first ``env.step()`` does not compile its
    kernels one after another (``python -m spnets_gym.warmup`` does the same for every kernel)."""
    text = os.environ.get(JOBS_ENV, "").strip()
    try:
        jobs = parse_jobs(text) if text else default_jobs()
    except ValueError:
        raise ValueError(f"{JOBS_ENV} must be an integer >= 1, got {text!r}") from None
    if jobs == 1:
        return 0
    try:
        entries = [entry for entry in load_manifest() if set(entry.parts) & set(parts)]
    except ValueError:  # a broken manifest: the warm-up says so; here the kernels compile on their first call
        return 0
    if sum(entry.seconds for entry in entries if not is_cached(entry)) < MIN_AHEAD_SECONDS:
        return 0
    with _compile_lock():  # several processes made at once (a SubprocVecEnv): one compiles, the others wait
        missing = [entry for entry in entries if not is_cached(entry)]
        if sum(entry.seconds for entry in missing) < MIN_AHEAD_SECONDS:
            return 0
        logger = logging.getLogger("spnets_gym.physics.compile")
        compile_in_parallel(missing, jobs, echo=logger.debug, quiet=True)
    return len(missing)


@contextlib.contextmanager
def _compile_lock() -> Iterator[None]:
    """An exclusive lock that processes compiling ahead into one kernel cache take in turn (``flock`` on a file in
    the temporary folder named after the cache; none where ``fcntl`` is missing)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    cache = os.environ.get("NUMBA_CACHE_DIR") or str(MANIFEST.parent)
    digest = hashlib.sha256(cache.encode()).hexdigest()[:16]
    with open(Path(tempfile.gettempdir()) / f"spnets-gym-compile-{digest}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _write_share(entries: Sequence[Entry]) -> Path:
    handle, name = tempfile.mkstemp(prefix="spnets-kernels-", suffix=".json")
    with os.fdopen(handle, "w") as file:
        json.dump([dataclasses.asdict(entry) for entry in entries], file)
    return Path(name)


def read_share(path: Path) -> list[Entry]:
    """A worker's share, as :func:`compile_in_parallel` wrote it."""
    return [_entry(item) for item in json.loads(Path(path).read_text())]


def worker_command(share: Path) -> list[str]:
    """The command of a worker process that compiles the share in the file ``share`` (:func:`worker_main`)."""
    return [sys.executable, "-m", "spnets_gym.warmup", "--compile-worker", str(share)]


def _worker_environment(number: str) -> dict[str, str]:
    """This process's environment for a worker, with this ``spnets_gym`` first on its path: Numba's cache is kept
    per source file, so the worker must compile the very kernel modules this process imported."""
    root = str(Path(__file__).resolve().parents[2])
    path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH", "")]))
    return dict(os.environ, PYTHONPATH=path, SPNETS_GYM_QUIET_COMPILE="1", **{WORKER_ENV: number})


def compile_in_parallel(entries: Sequence[Entry], jobs: int, command: Callable[[Path], list[str]] = worker_command,
                        echo: Callable[[str], None] = print, *, quiet: bool = False) -> int:
    """Compile ``entries`` in ``jobs`` processes: the first share here, each other one in a process started with
    ``command(share_file)`` (by default :func:`worker_command`; its output goes to this process's, or nowhere with
    ``quiet``). Returns the number of shares or entries that failed (each reported through ``echo``); nothing is
    lost by a failure: what was not compiled compiles on its first call. An exception here (e.g. Ctrl-C) stops
    the workers."""
    shares = [share for share in schedule(entries, jobs) if share]
    workers = []
    failed = 0
    try:
        for number, share in enumerate(shares[1:], 2):
            path = _write_share(share)
            log = tempfile.TemporaryFile(mode="w+")
            try:
                process = subprocess.Popen(command(path), env=_worker_environment(f"{number}/{len(shares)}"),
                                           stderr=log, stdin=subprocess.DEVNULL,
                                           stdout=subprocess.DEVNULL if quiet else None)
            except OSError as error:  # no processes here (a sandbox): this share compiles on its first call
                echo(f"[compile {number}/{len(shares)}] no worker process ({error})")
                path.unlink(missing_ok=True)
                log.close()
                failed += 1
                continue
            workers.append((number, process, path, log))
        if shares:
            failed += compile_entries(shares[0], echo, prefix=f"[compile 1/{len(shares)}] ")
        for number, process, _, log in workers:
            code = process.wait()
            if code:
                failed += 1
                log.seek(0)
                tail = "".join(log.readlines()[-5:]).rstrip()
                echo(f"[compile {number}/{len(shares)}] the worker process failed (exit {code}): {tail}")
    finally:
        for _, process, path, log in workers:
            if process.poll() is None:
                process.kill()
                process.wait()
            path.unlink(missing_ok=True)
            log.close()
    return failed


def worker_main(share: Path) -> int:
    """A worker process's body: compile the share in ``share`` (a file :func:`compile_in_parallel` wrote);
    the exit status is 1 if an entry failed."""
    number = os.environ.get(WORKER_ENV, "?")
    failed = compile_entries(read_share(share), lambda line: print(line, flush=True),
                             prefix=f"[compile {number}] ")
    sys.stdout.flush()
    return 1 if failed else 0
