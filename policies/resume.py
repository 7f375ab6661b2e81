"""What a resumed training run may change: the settings a checkpoint records, and the check against them.

A checkpoint stores :func:`run_settings` — the env spec, its resolved scene config and the trainer config
without the fields the trainer lets a resume change (its budget and its logging, evaluation and checkpoint
cadence). :func:`check_settings` compares them with the settings of the resumed run and raises a
:class:`~spnets_gym.config.ConfigError` naming the first field that differs: a resumed run that silently kept
the saved learning rate, or silently took a new one, would not continue the interrupted run.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from spnets_gym.config import ConfigError, to_dict
from spnets_gym.envs.spec import EnvSpec

__all__ = ["check_settings", "run_settings"]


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
