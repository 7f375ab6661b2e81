"""What every job shares: the command-line options, the one config resolver, resume checks and Ctrl-C deferral.

A job (:mod:`spnets_gym.jobs`) is a config dataclass and ``run(config, run_dir, options) -> exit status``.
:func:`resolve_config` turns ``--config`` (a YAML file of that dataclass), ``--set key=value`` overrides
and, for a resumed run, the run's own ``config.yaml`` into the config, by the one merge rule of
:mod:`spnets_gym.config`. :func:`check_device` checks ``--device``.

Resuming a training run: a checkpoint records :func:`run_settings` — the env spec, its resolved scene config
and the trainer config without the fields the trainer lets a resume change (its budget and its logging,
evaluation and checkpoint cadence). :func:`check_settings` compares them with the resumed run's settings and
raises a :class:`~spnets_gym.config.ConfigError` naming the first field that differs: a resumed run that
silently kept the saved learning rate, or silently took a new one, would not continue the interrupted run.

Ctrl-C: :func:`ctrl_c_stops_at_update_end` makes the first Ctrl-C a request (:class:`StopRequest`) that a
trainer reads at the end of its current update (``should_stop``), so the checkpoint written there is of a
whole update; a second Ctrl-C stops at once (``KeyboardInterrupt``), except while a checkpoint is written.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml

from spnets_gym.config import ConfigError, from_dict, load_yaml_text, merge, read_yaml, to_dict

__all__ = ["RunOptions", "check_device", "set_dotted", "parse_set_options", "resolve_config", "read_run_yaml", "first_difference",
           "check_settings", "run_settings", "StopRequest", "ctrl_c_stops_at_update_end"]

T = TypeVar("T")
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOptions:
    """How a job runs, as opposed to what it computes (its config): never part of a run's ``config.yaml``.

    Attributes:
        device: torch device of the simulation and the networks (checked by :func:`check_device`).
        progress: show progress bars.
        resume: go on with the run in the output folder from its checkpoint (training).
        force: replace an earlier run in the output folder (its files are cleared first).
        command: the command line that ran the job (for its results file; ``None`` from Python).
    """

    device: str = "cpu"
    progress: bool = True
    resume: bool = False
    force: bool = False
    command: str | None = None


def check_device(device: str) -> str:
    """``device`` if torch knows it and it is available here; else a :class:`ConfigError` naming it."""
    import torch

    try:
        kind = torch.device(device).type
    except RuntimeError as error:
        raise ConfigError(f"--device {device!r} is not a torch device (e.g. cpu, cuda, cuda:1): {error}") from None
    if kind not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"--device {device!r}: the simulation runs on cpu, cuda or mps, not {kind!r}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available in this torch build or on this machine")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device!r}: MPS is not available on this machine")
    return device


def set_dotted(tree: dict[str, Any], key: str, value: Any, *, what: str) -> None:
    """Put ``value`` at the dotted ``key`` of the nested mapping ``tree`` (``"a.b"`` → ``tree["a"]["b"]``).

    Raises:
        ValueError: a part of ``key`` is already a value where a section is needed, or ``key`` is already a
            section (``what`` names the option in the message).
    """
    node = tree
    *parents, leaf = key.split(".")
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ValueError(f"{what}: {part!r} is set both as a value and as a section")
    if isinstance(node.get(leaf), dict):
        raise ValueError(f"{what}: {leaf!r} is set both as a value and as a section")
    node[leaf] = value


def parse_set_options(pairs: Sequence[str]) -> dict[str, Any]:
    """``["a.b=3", "c=[1, 2]"]`` → ``{"a": {"b": 3}, "c": [1, 2]}`` (values in YAML syntax); ``ValueError`` if malformed."""
    result: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise ValueError(f"--set expects KEY=VALUE with a dotted key, got {pair!r}")
        try:
            value = load_yaml_text(text)
        except yaml.YAMLError as error:
            problem = getattr(error, "problem", None) or str(error).splitlines()[0]
            raise ValueError(f"--set {pair!r}: {text!r} is not a YAML value ({problem})") from None
        set_dotted(result, key, value, what=f"--set {pair!r}")
    return result


def resolve_config(cls: type[T], data: Mapping[str, Any] | None = None,
                   overrides: Mapping[str, Any] | None = None, *, source: str | Path | None = None) -> T:
    """The job config ``cls``: its code defaults, then ``data`` (a ``--config`` file's mapping, a resumed run's
    ``config.yaml``, or what a job derived), then ``overrides`` (``--set``), each merged over the last.

    Args:
        source: where ``data`` came from, for error messages.

    Raises:
        ConfigError: an unknown key or a bad value, named by its key path.
    """
    try:
        config = from_dict(cls, dict(data or {}))
    except ConfigError as error:
        raise ConfigError(f"{source}: {error}" if source is not None else str(error)) from error
    return merge(config, overrides) if overrides else config


def read_run_yaml(path: str | Path) -> dict[str, Any]:
    """The ``config.yaml`` of the run folder ``path`` as a mapping.

    Raises:
        FileNotFoundError: no run folder or no ``config.yaml``.
        ConfigError: the file is not a YAML mapping.
    """
    file = Path(path) / "config.yaml"
    if not file.is_file():
        raise FileNotFoundError(f"no run at {path} (no config.yaml)")
    return read_yaml(file)


def run_settings(env_spec: Any, config: Any, may_change: Sequence[str]) -> dict[str, Any]:
    """What decides a run's training, as plain data: the env spec, its resolved scene config and the trainer
    config ``config`` (a dataclass) without its fields ``may_change``."""
    algorithm = {k: v for k, v in to_dict(config).items() if k not in may_change}
    return {"env": to_dict(env_spec), "env.scene_config": to_dict(env_spec.scene_config()), "algorithm": algorithm}


def first_difference(saved: Any, current: Any, path: str = "") -> tuple[str, Any, Any] | None:
    """``(dotted path, saved value, current value)`` of the first difference of two plain configs, else ``None``."""
    if isinstance(saved, Mapping) and isinstance(current, Mapping):
        for key in list(saved) + [k for k in current if k not in saved]:
            found = first_difference(saved.get(key), current.get(key), f"{path}.{key}".lstrip("."))
            if found is not None:
                return found
        return None
    return None if saved == current else (path, saved, current)


def check_settings(saved: Mapping[str, Any], current: Mapping[str, Any], may_change: Sequence[str],
                   run_path: str | Path) -> None:
    """Raise a ConfigError naming the first setting of ``current`` that differs from the checkpoint's ``saved``
    (both from :func:`run_settings`); ``may_change`` is listed in the message as what a resume may change."""
    found = first_difference(saved, current)
    if found is not None:
        name, old, new = found
        raise ConfigError(f"--resume: {name} is {new!r}, but the run was trained with {old!r} "
                          f"({run_path}); a resumed run keeps every setting that decides its training (it may "
                          f"change only algorithm.{{{', '.join(may_change)}}})")


class StopRequest:
    """The first Ctrl-C of a training loop: read by the trainer at its update's end (``should_stop``).

    Attributes:
        stop_requested: set by the first Ctrl-C.
        saving: true while the job writes a checkpoint (a second Ctrl-C then waits for it).
    """

    def __init__(self, what: str = "update") -> None:
        self.what = what
        self.stop_requested = False
        self.saving = False

    def __call__(self) -> bool:
        """Whether a stop was asked for (what a trainer's ``should_stop`` calls)."""
        return self.stop_requested

    def request_stop(self) -> None:
        self.stop_requested = True
        logger.warning("Ctrl-C: stopping after the current %s with a checkpoint; Ctrl-C again stops at once and "
                       "keeps the previous checkpoint", self.what)

    @contextlib.contextmanager
    def saving_checkpoint(self) -> Iterator[None]:
        """While a checkpoint is written: a Ctrl-C waits for it."""
        self.saving = True
        try:
            yield
        finally:
            self.saving = False


@contextlib.contextmanager
def ctrl_c_stops_at_update_end(target: StopRequest) -> Iterator[None]:
    """While training: the first Ctrl-C asks ``target`` to stop at the end of the current update (so the
    checkpoint written there is of a whole update), a second one stops at once (``KeyboardInterrupt``; not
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
            logger.warning("Ctrl-C: writing the checkpoint, stopping right after it")
        else:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
