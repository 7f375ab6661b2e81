"""The SHAC critic's pieces against brute-force references: TD(λ) returns, the running standardisation, the fit."""

from __future__ import annotations

import math

import pytest
import torch

from spnets_gym.config import ConfigError
from spnets_gym.envs.task import StateFeature

from spnets_gym.policies.critic import Critic, CriticConfig, RolloutRecord, lambda_returns
from spnets_gym.policies.networks import MLPPolicyNet, NetworkConfig, RunningNormalizer


def _brute_lambda_return(losses, values, end, ended, t, gamma, lam):
    """``G^λ_t`` as the λ-weighted mean of the n-step returns, one element; the episode ends with step ``end``
    (``ended``: nothing owed after it) or the rollout does (bootstrapped)."""
    last = end  # the last step of the episode within the rollout (inclusive)

    def n_step(n):  # G^(n)_t = Σ_{k<n} γ^k l_{t+k} + γ^n v_{t+n}
        total = sum(gamma**k * losses[t + k] for k in range(n))
        bootstrap = 0.0 if (t + n - 1 == last and ended) else values[t + n]
        return total + gamma**n * bootstrap

    horizon = last - t + 1  # the longest n-step return
    weights = [(1 - lam) * lam ** (n - 1) for n in range(1, horizon)]
    return sum(w * n_step(n) for w, n in zip(weights, range(1, horizon))) + lam ** (horizon - 1) * n_step(horizon)


@pytest.mark.parametrize("lam", [0.0, 0.6, 1.0])
@pytest.mark.parametrize("case", ["open", "ended"])
def test_lambda_returns_equal_the_weighted_n_step_returns(lam, case) -> None:
    steps, gamma = 6, 0.9
    generator = torch.Generator().manual_seed(3)
    losses = torch.rand(steps, 1, generator=generator, dtype=torch.float64)
    values = torch.rand(steps + 1, 1, generator=generator, dtype=torch.float64)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    end = steps - 1
    if case == "ended":
        end = 3
        done[end] = True
    targets = lambda_returns(losses, values, done, gamma, lam)
    for t in range(end + 1):
        expected = _brute_lambda_return(losses[:, 0].tolist(), values[:, 0].tolist(), end, case == "ended",
                                        t, gamma, lam)
        assert float(targets[t, 0]) == pytest.approx(expected, rel=1e-12)


def test_running_normalizer_equals_the_statistics_of_everything_it_saw() -> None:
    generator = torch.Generator().manual_seed(0)
    batches = [torch.randn(n, 3, generator=generator, dtype=torch.float64) * 4 + 2 for n in (5, 17, 1)]
    normalizer = RunningNormalizer(3).double()
    x = torch.randn(4, 3, dtype=torch.float64)
    assert torch.equal(normalizer(x), x)  # identity before the first update
    for batch in batches:
        normalizer.update(batch)
    seen = torch.cat(batches)
    assert torch.allclose(normalizer.mean, seen.mean(0)) and torch.allclose(normalizer.var, seen.var(0, unbiased=False))
    assert torch.allclose(normalizer(x), (x - seen.mean(0)) / seen.var(0, unbiased=False).sqrt())
    # a network keeps its statistics in its state dict
    net = MLPPolicyNet(3, 1, config=NetworkConfig(normalize_observations=True)).double()
    net.normalizer.update(seen)
    copy = MLPPolicyNet(3, 1, config=NetworkConfig(normalize_observations=True)).double()
    copy.load_state_dict(net.state_dict())
    assert torch.equal(copy(x), net(x))


def test_critic_fit_lowers_its_error_and_moves_the_target_by_tau() -> None:
    steps, batch, dim = 8, 4, 3
    generator = torch.Generator().manual_seed(1)
    record = RolloutRecord(inputs=[torch.randn(batch, dim, generator=generator) for _ in range(steps + 1)])
    for t in range(steps):
        record.losses.append(record.inputs[t][:, 0] ** 2)  # a cost the critic can learn from the state
        record.alive.append(torch.ones(batch, dtype=torch.bool))
        record.done.append(torch.zeros(batch, dtype=torch.bool))
    config = CriticConfig(hidden=(16,), learning_rate=1e-2, updates=20, minibatches=4, target_tau=0.5)
    features = [StateFeature("x", dim, -math.inf, math.inf, "test")]
    critic = Critic(features, config, seed=0, device="cpu", dtype=torch.float32)
    before = [p.clone() for p in critic.target_net.parameters()]
    errors = [critic.fit(record, 0.5, torch.Generator().manual_seed(k)) for k in range(5)]
    assert errors[-1] < 0.5 * errors[0]
    critic_two = Critic(features, config, seed=0, device="cpu", dtype=torch.float32)
    critic_two.fit(record, 0.5, torch.Generator().manual_seed(0))
    for old, target, current in zip(before, critic_two.target_net.parameters(), critic_two.net.parameters()):
        assert torch.allclose(target, 0.5 * old + 0.5 * current)
    # steps after an episode's end are not trained on: a record whose rows are all dead after step 0 fits 1 row
    record.alive = [torch.ones(batch, dtype=torch.bool)] + [torch.zeros(batch, dtype=torch.bool)] * (steps - 1)
    critic_two.fit(record, 0.5, torch.Generator().manual_seed(0))
    assert float(critic_two.normalizer.count) == steps * batch + batch


def test_critic_features_select_blocks_of_the_state_vector() -> None:
    """``features`` keeps only the named blocks: the value ignores the others and has no gradient w.r.t. them."""
    features = [StateFeature("a", 2, 0.0, 1.0, ""), StateFeature("b", 3, 0.0, 1.0, ""), StateFeature("c", 1, 0.0, 1.0, "")]
    critic = Critic(features, CriticConfig(hidden=(4,), features=("a", "c")), seed=0, device="cpu",
                    dtype=torch.float64)
    assert critic.columns.tolist() == [0, 1, 5] and critic.net.observation_dim == 3
    x = torch.rand(4, 6, dtype=torch.float64, requires_grad=True)
    critic.target(x).sum().backward()
    assert bool((x.grad[:, 2:5] == 0).all()) and bool((x.grad[:, [0, 1, 5]] != 0).any())
    with pytest.raises(ConfigError, match=r"unknown state-vector block\(s\) \['d'\]"):
        Critic(features, CriticConfig(features=("a", "d")), seed=0, device="cpu", dtype=torch.float64)
    with pytest.raises(ValueError, match="features"):
        CriticConfig(features=())
