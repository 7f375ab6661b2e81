"""What a resumed training run may change: the settings a checkpoint records, and the check against them.

A checkpoint stores :func:`run_settings` — the env spec, its resolved scene config and the trainer config
without the fields the trainer lets a resume change (its budget and its logging, evaluation and checkpoint
cadence). :func:`check_settings` compares them with the settings of the resumed run and raises a
:class:`~spnets_gym.config.ConfigError` naming the first field that differs: a resumed run that silently kept
the saved learning rate, or silently took a new one, would not continue the interrupted run.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from spnets_gym.config import ConfigError, to_dict
from spnets_gym.envs.spec import EnvSpec

__all__ = ["check_settings", "run_settings", "StopTarget", "StopRequest", "ctrl_c_stops_at_update_end"]


def run_settings(env_spec: EnvSpec, config: Any, may_change: Sequence[str]) -> dict[str, Any]:
    """What decides a run's training, as plain data: the env spec, its resolved scene config and the trainer
    config ``config`` (a dataclass) without its fields ``may_change``."""
    algorithm = {k: v for k, v in to_dict(config).items() if k not in may_change}
    return {"env": to_dict(env_spec), "env.scene_config": to_dict(env_spec.scene_config()), "algorithm": algorithm}


def _first_difference(saved: Any, current: Any, path: str) -> tuple[str, Any, Any] | None:
    """``(dotted path, saved value, current value)`` of the first difference of two plain configs, else ``None``."""
    if isinstance(saved, Mapping) and isinstance(current, Mapping):
        for key in list(saved) + [k for k in current if k not in saved]:
            found = _first_difference(saved.get(key), current.get(key), f"{path}.{key}")
            if found is not None:
                return found
        return None
    return None if saved == current else (path, saved, current)


def check_settings(saved: Mapping[str, Any], current: Mapping[str, Any], may_change: Sequence[str],
                   run_path: str | Path) -> None:
    """Raise a ConfigError naming the first setting of ``current`` that differs from the checkpoint's ``saved``
    (both from :func:`run_settings`); ``may_change`` is listed in the message as what a resume may change."""
    found = _first_difference(saved, current, "")
    if found is not None:
        name, old, new = found
        raise ConfigError(f"--resume: {name.lstrip('.')} is {new!r}, but the run was trained with {old!r} "
                          f"({run_path}); a resumed run keeps every setting that decides its training (it may "
                          f"change only algorithm.{{{', '.join(may_change)}}})")


class StopTarget(Protocol):
    """What :func:`ctrl_c_stops_at_update_end` needs of a training loop."""

    #: Set by the first Ctrl-C: the loop checkpoints at the end of the current update and stops.
    stop_requested: bool
    #: True while the loop writes its checkpoint (a second Ctrl-C then waits for it).
    saving: bool
    #: The run folder (its logger).
    run: Any

    def request_stop(self) -> None:
        """Ask the loop to stop at the end of its current update."""


class StopRequest:
    """A plain :class:`StopTarget` for a loop of iterations (the analytic-gradient trainer)."""

    def __init__(self, run: Any, what: str = "iteration") -> None:
        self.run, self.what = run, what
        self.stop_requested = False
        self.saving = False

    def request_stop(self) -> None:
        self.stop_requested = True
        self.run.logger.warning("Ctrl-C: stopping after the current %s with a checkpoint; Ctrl-C again stops at "
                                "once and keeps the previous checkpoint", self.what)


@contextlib.contextmanager
def ctrl_c_stops_at_update_end(target: StopTarget) -> Iterator[None]:
    """While training: the first Ctrl-C asks ``target`` to stop at the end of the current update (so the
    checkpoint it writes there is of a whole update), a second one stops at once (``KeyboardInterrupt``; not
    while a checkpoint is being written). Only in the main thread, where Python delivers signals, and not
    where SIGINT is ignored."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is signal.SIG_IGN:
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        if not target.stop_requested:
            target.request_stop()
        elif target.saving:
            target.run.logger.warning("Ctrl-C: writing the checkpoint, stopping right after it")
        else:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
