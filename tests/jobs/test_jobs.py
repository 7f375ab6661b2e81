"""The jobs table and the one resolver: every command's flags are config keys, resolved the same way."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from spnets_gym import cli
from spnets_gym.config import ConfigError, from_dict
from spnets_gym.jobs import JOBS
from spnets_gym.jobs.base import parse_set_options, resolve_config
from spnets_gym.registry import import_object

ROOT = Path(__file__).resolve().parents[2]


def _has_key(cls: type, key: str) -> bool:
    head, _, rest = key.partition(".")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if head not in fields:
        return False
    if not rest:
        return True
    default = from_dict(cls, {})
    return _has_key(type(getattr(default, head)), rest)


@pytest.mark.parametrize("name", sorted(JOBS))
def test_every_job_has_its_parts_and_its_flags_are_config_keys(name: str) -> None:
    """Each job module has run and default_out; each shortcut flag names a field of the job's config."""
    import importlib

    job = JOBS[name]
    module = importlib.import_module(job.module)
    assert callable(module.run) and callable(module.default_out)
    cls = import_object(job.config_class)
    for flag in job.flags:
        assert _has_key(cls, flag.key), (name, flag.key)
    assert isinstance(module.default_out(from_dict(cls, {"scene": "plate"} if name == "preview" else {})), Path)


def test_resolver_merges_file_then_overrides() -> None:
    """``--set`` merges over the file's mapping by the one merge rule (a section's other keys are kept)."""
    from spnets_gym.jobs.train import TrainConfig

    data = {"trainer": "apg", "env": {"scene": "pouring", "obs_mode": "state"},
            "algorithm": {"iterations": 7, "start": {"max_advance": 3}}}
    config = resolve_config(TrainConfig, data, parse_set_options(["algorithm.start.noise=0.1"]))
    assert config.algorithm.iterations == 7 and config.algorithm.start.max_advance == 3
    assert config.algorithm.start.noise == 0.1
    with pytest.raises(ConfigError, match="here.yaml: unknown key"):
        resolve_config(TrainConfig, {"trainer": "apg", "algorithm": {"iteratons": 1}}, source="here.yaml")
    with pytest.raises(ValueError, match="both as a value and as a section"):
        parse_set_options(["a=1", "a.b=2"])


def test_the_algorithm_is_data_and_the_command_must_agree(tmp_path: Path, capsys) -> None:
    """TrainConfig reads ``algorithm`` as its trainer's config; ``train ppo`` with an apg file is a usage error."""
    from spnets_gym.jobs.train import TrainConfig
    from spnets_gym.policies.sb3 import PPOConfig

    assert isinstance(from_dict(TrainConfig, {"trainer": "ppo", "algorithm": {"n_steps": 4}}).algorithm, PPOConfig)
    with pytest.raises(ConfigError, match="trainer must be one of"):
        from_dict(TrainConfig, {"trainer": "dqn"})
    argv = ["train", "ppo", "--config", str(ROOT / "configs/train/catching_apg_quick.yaml"), "--out", str(tmp_path / "x")]
    assert cli.main(argv) == 2 and "is for trainer 'apg', not 'ppo'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_python_dash_m_runs_the_same_command_line() -> None:
    """``python -m spnets_gym --help`` lists every command."""
    result = subprocess.run([sys.executable, "-m", "spnets_gym", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0 and all(name in result.stdout for name in JOBS)
