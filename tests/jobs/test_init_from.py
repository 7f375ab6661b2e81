"""``init_from``: a training run that starts from another run's policy network (fine-tuning a distilled policy
with analytic gradients), its ``{seed}`` placeholder, and the clear errors for what cannot be a start."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from spnets_gym import cli
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.jobs.train import TrainConfig, initial_policy
from spnets_gym.policies.apg import APGConfig, StartConfig, train_apg
from spnets_gym.policies.networks import NetworkConfig

from tests.jobs.test_run_safety import TINY_APG, TINY_POURING


def _weights(run: Path) -> dict[str, torch.Tensor]:
    saved = torch.load(run / "checkpoints/latest.pt", weights_only=True)
    return saved["trainer_state"]["policy"]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A finished tiny APG run on the tiny pouring scene (seed 1: not the fresh network of seed 0)."""
    out = tmp_path_factory.mktemp("init") / "seed_1"
    assert cli.main(["train", "apg", "--out", str(out), *TINY_POURING, *TINY_APG, "--set", "algorithm.seed=1"]) == 0
    return out


def test_training_starts_from_the_named_run_s_network(source: Path, tmp_path: Path) -> None:
    """With a vanishing learning rate the fine-tuned network stays the source's, not a fresh one; ``{seed}`` names
    the seed's own run, and the run's log says where it started."""
    pattern = str(source.parent / "seed_{seed}")
    tiny_lr = [*TINY_POURING, *TINY_APG, "--set", "algorithm.learning_rate=1e-12", "--set", "algorithm.seed=1"]
    assert cli.main(["train", "apg", "--out", str(tmp_path / "tuned"), *tiny_lr, "--set", f"init_from={pattern}"]) == 0
    assert cli.main(["train", "apg", "--out", str(tmp_path / "fresh"), *tiny_lr]) == 0
    start, tuned, fresh = _weights(source), _weights(tmp_path / "tuned"), _weights(tmp_path / "fresh")
    assert set(tuned) == set(start)
    for name, value in start.items():
        assert torch.allclose(tuned[name], value, atol=1e-6), name
    assert any(not torch.allclose(fresh[name], value, atol=1e-3) for name, value in start.items())
    assert f"starting from the policy network of {source}" in (tmp_path / "tuned/log.txt").read_text()


def test_what_cannot_be_a_start_is_a_clear_error_before_any_work(source: Path, tmp_path: Path, capsys) -> None:
    missing = tmp_path / "missing"
    code = cli.main(["train", "apg", "--out", str(tmp_path / "x"), *TINY_POURING, *TINY_APG,
                     "--set", f"init_from={missing}"])
    assert code == 2 and "init_from" in capsys.readouterr().err and not (tmp_path / "x").exists()
    config = TrainConfig(trainer="apg", env=EnvSpec(scene="catching", obs_mode="state"), init_from=str(source))
    with pytest.raises(Exception, match="init_from: .* env.scene = 'pouring'"):
        initial_policy(config)
    with pytest.raises(ValueError, match="init_from: ppo cannot start from a trained policy"):
        TrainConfig(trainer="ppo", env=EnvSpec(scene="pouring", obs_mode="state"), init_from=str(source))
    seeded = TrainConfig(trainer="apg", env=EnvSpec(scene="pouring", obs_mode="state"), init_from="runs/d/seed_{seed}",
                         algorithm={"seed": 3})
    assert seeded.init_run == Path("runs/d/seed_3")


def test_a_network_of_another_shape_is_refused_by_name(source: Path) -> None:
    spec = EnvSpec(scene="pouring", preset=None, obs_mode="state",
                   overrides={"spacing": 0.02, "target_grams_max": 200.0, "episode_steps": 8})
    config = APGConfig(iterations=1, batch_size=1, horizon=2, start=StartConfig(max_advance=1),
                       network=NetworkConfig(mlp_hidden=(8,)))
    with pytest.raises(ValueError, match="initial_policy does not fit the network of algorithm.network"):
        train_apg(spec, config, initial_policy=_weights(source))
