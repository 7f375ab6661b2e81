"""Ray, the optional engine of ``train.py sweep`` and ``--seeds --engine ray``: whether it is installed, one way to
connect to it, and one way to fan jobs out as Ray tasks (:func:`run_tasks`).

Ray is never a dependency of the core: ``pip install "spnets-gym[ray]"`` (or ``scripts/setup.sh ray``) installs
it. :func:`ray_session` joins the cluster at ``address`` (or ``RAY_ADDRESS``), else starts a local Ray on this
machine; a Ray the caller already started (``ray.init()`` in a script) is used as it is and left running.
"""

from __future__ import annotations

import os
import dataclasses
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

__all__ = ["ENGINES", "RAY_MISSING", "ray_available", "ray_missing", "require_engine", "ray_session", "enter_task",
           "run_tasks", "job_outcome", "task_device", "task_gpus", "run_jobs"]

#: Where fanned-out jobs run: ``local`` (one after another in this process) or ``ray`` (as Ray tasks).
ENGINES = ("local", "ray")

#: What a command that needs Ray says without it (``{what}``: the command).
RAY_MISSING = '{what} runs on Ray, which is not installed: pip install "spnets-gym[ray]" (or scripts/setup.sh ray)'


def ray_available() -> bool:
    """Whether Ray Tune can be imported."""
    try:
        import ray.tune  # noqa: F401
    except ImportError:
        return False
    return True


def ray_missing(what: str) -> str:
    """:data:`RAY_MISSING` for the command ``what``."""
    return RAY_MISSING.format(what=what)


@contextmanager
def ray_session(address: str | None = None) -> Iterator[None]:
    """Ray connected for the block: the cluster at ``address`` or ``RAY_ADDRESS``, else a local Ray (no dashboard;
    the workers' output is not echoed). Shut down at the end only if this call started it."""
    import ray

    started = not ray.is_initialized()
    if started:
        address = address or os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def require_engine(engine: str, what: str) -> None:
    """Raise before any work when ``engine`` is unknown (``ValueError``) or is ``ray`` without Ray installed
    (:class:`~spnets_gym.config.ConfigError` saying how to install it)."""
    from spnets_gym.config import ConfigError

    if engine not in ENGINES:
        raise ValueError(f"--engine must be one of {list(ENGINES)}, got {engine!r}")
    if engine == "ray" and not ray_available():
        raise ConfigError(ray_missing(what))


def enter_task(cwd: str, threads: int) -> None:
    """What a Ray task or trial does first: work in the driver's working directory ``cwd`` (relative config paths
    resolve as they did there) with ``threads`` torch/Numba threads (the CPUs Ray gave it)."""
    from spnets_gym.physics import set_threads

    os.chdir(cwd)
    set_threads(threads)


def _in_directory(cwd: str, threads: int, function: Callable[..., Any], arguments: tuple) -> Any:
    """A Ray task's body: :func:`enter_task`, then ``function(*arguments)``."""
    enter_task(cwd, threads)
    return function(*arguments)


def run_tasks(function: Callable[..., Any], arguments: Sequence[tuple], *, engine: str = "local",
              address: str | None = None, cpus_per_task: int = 1, gpus_per_task: float = 0.0) -> list[Any]:
    """``function(*a)`` for every ``a`` of ``arguments``, one after another (``local``) or as Ray tasks at once
    (``ray``: ``cpus_per_task`` CPUs and torch/Numba threads and ``gpus_per_task`` GPUs each, in this process's
    working directory, no retries). ``function`` must be importable by name (a module-level function).

    Returns one entry per task, in the order of ``arguments``: its return value, or the exception it raised (an
    error in one task never loses the others' results; under Ray a killed worker is a
    ``ray.exceptions.RayError``), or ``KeyboardInterrupt()`` for a task a Ctrl-C stopped or kept from running
    (locally the tasks after it do not run; under Ray the unfinished tasks are cancelled and the finished ones
    kept).
    """
    if engine == "local":
        results: list[Any] = []
        for a in arguments:
            try:
                results.append(function(*a))
            except KeyboardInterrupt:
                return results + [KeyboardInterrupt()] * (len(arguments) - len(results))
            except Exception as error:  # noqa: BLE001 - the caller records it; the other tasks still run
                results.append(error)
        return results
    import ray

    with ray_session(address):
        task = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_task, max_retries=0)(_in_directory)
        pending = {task.remote(os.getcwd(), cpus_per_task, function, tuple(a)): k for k, a in enumerate(arguments)}
        done: dict[int, Any] = {}

        def collect(refs: Sequence[Any]) -> None:
            for ref in refs:
                try:
                    done[pending.pop(ref)] = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - RayTaskError subclasses the task's own error
                    done[pending.pop(ref)] = error

        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                collect(ready)
        except KeyboardInterrupt:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0)
            collect(ready)
            for ref, k in pending.items():
                ray.cancel(ref, force=True)
                done[k] = KeyboardInterrupt()
        return [done[k] for k in range(len(arguments))]


def job_outcome(entry: Any) -> tuple[int | None, str | None]:
    """``(exit code, error)`` of a :func:`run_tasks` entry of a job function that returns ``(exit code, error)``:
    the entry itself; ``(130, None)`` for a Ctrl-C; ``(None, "Type: message")`` for an exception (a Ray error's
    cause where it has one).

    Raises:
        ConfigError: the task's own (a usage error: every task would meet it).
    """
    from spnets_gym.config import ConfigError

    if isinstance(entry, KeyboardInterrupt):
        return 130, None
    if isinstance(entry, BaseException):
        cause = getattr(entry, "cause", None) or entry
        if isinstance(cause, ConfigError):
            raise ConfigError(str(cause)) from None
        return None, f"{type(cause).__name__}: {cause}"
    return entry


def task_device(device: str) -> str:
    """The torch device a Ray task uses for the job's ``device``: ``cuda`` (the GPU Ray gave the task, the only one
    it sees) for any CUDA device, else ``device``."""
    return "cuda" if device.startswith("cuda") else device


def task_gpus(device: str) -> float:
    """The GPUs a Ray task asks for to run on ``device``: one for CUDA (Ray hides the GPUs of tasks that ask for
    none), else none."""
    return 1.0 if device.startswith("cuda") else 0.0


def run_jobs(function: Callable[..., tuple[int | None, str | None]], jobs: Sequence[tuple[Any, Any, Any]], *,
             engine: str = "local", address: str | None = None, cpus_per_task: int = 1
             ) -> list[tuple[int | None, str | None]]:
    """:func:`run_tasks` of a job function ``function(config, folder, options) -> (exit code, error)`` over
    ``jobs``, each entry read by :func:`job_outcome`. Under Ray each job's ``options.device`` becomes
    :func:`task_device`'s and each task asks for :func:`task_gpus` GPUs.

    Raises:
        ConfigError: a job's usage error (every job would meet it).
    """
    gpus = 0.0
    if engine == "ray":
        gpus = max((task_gpus(options.device) for _, _, options in jobs), default=0.0)
        jobs = [(config, folder, dataclasses.replace(options, device=task_device(options.device)))
                for config, folder, options in jobs]
    entries = run_tasks(function, jobs, engine=engine, address=address, cpus_per_task=cpus_per_task,
                        gpus_per_task=gpus)
    return [job_outcome(entry) for entry in entries]
