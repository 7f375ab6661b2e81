"""The analytic-policy-gradient trainer on a tiny pouring scene (27 particles, state observations, MLP)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from spnets_gym.envs.pouring import PouringTask
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.config import ConfigError
from spnets_gym.jobs.rundir import RunDir
from spnets_gym.jobs.train import TrainConfig, saved_state, train_in_run
from spnets_gym.policies.apg import APGConfig, StartConfig, clip_gradients, fused_adam, make_network, train_apg
from spnets_gym.policies.networks import NetworkConfig

TINY = {"spacing": 0.02, "target_grams_max": 200.0}
SPEC = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")
FIXED_START = StartConfig(max_advance=0, variation={"target_grams": 150.0})


def _train(path, config: APGConfig, *, resume: bool = False, spec: EnvSpec = SPEC):
    """Train in a run folder through the train job (checkpoints, resume, Ctrl-C); ``(policy, all rows)``."""
    run = RunDir.open(path, console=False) if resume else RunDir.create(path, console=False)
    with run:
        return train_in_run(TrainConfig(trainer="apg", env=spec, algorithm=config), run, progress=False)


def test_loss_goes_down() -> None:
    """A few Adam steps through the differentiable rollout lower the loss from the same start state."""
    config = APGConfig(iterations=4, batch_size=2, horizon=6, learning_rate=5e-2, start=FIXED_START)
    _, _, rows = train_apg(SPEC, config)
    losses = [r["train/loss"] for r in rows]
    assert len(rows) == 4 and all(r["train/grad_norm"] > 0 for r in rows[:2]) and not any(r["train/skipped"] for r in rows)
    assert min(losses[1:]) < losses[0] - 1e-4, losses


def test_clipping_keeps_an_exploding_gradient_finite() -> None:
    """A loss scaled by 1e30 gives a gradient norm far beyond float32's squares; clipping brings it to max_grad_norm."""
    config = APGConfig(iterations=1, batch_size=1, horizon=3, loss_scale=1e30, max_grad_norm=1.0, start=FIXED_START)
    policy, _, rows = train_apg(SPEC, config)
    row = rows[0]
    assert not row["train/skipped"] and 1e20 < row["train/grad_norm"] < float("inf")
    assert row["train/grad_norm_clipped"] == pytest.approx(1.0, rel=1e-4)
    assert all(bool(torch.isfinite(p).all()) for p in policy.network.parameters())
    # The float64 norm is what makes this work: float32 squares of 1e20 overflow; those of 1e-25 underflow.
    p = torch.nn.Parameter(torch.zeros(3))
    p.grad = torch.full((3,), 1e25)
    before, after = clip_gradients([p], 2.0)
    assert before == pytest.approx(3**0.5 * 1e25) and after == pytest.approx(2.0) and bool(torch.isfinite(p.grad).all())
    p.grad = torch.full((3,), 1e-25)
    assert clip_gradients([p], 2.0) == pytest.approx((3**0.5 * 1e-25, 3**0.5 * 1e-25), rel=1e-6)


def test_non_finite_gradient_skips_the_update(monkeypatch) -> None:
    """A NaN reward skips every update: counted in the metrics, parameters and Adam state untouched."""
    original = PouringTask.rewards
    monkeypatch.setattr(PouringTask, "rewards", lambda self, state, control: original(self, state, control) * float("nan"))
    config = APGConfig(iterations=2, batch_size=1, horizon=2, start=FIXED_START)
    policy, state, rows = train_apg(SPEC, config)
    assert [r["train/skipped"] for r in rows] == [True, True] and rows[-1]["train/skipped_total"] == 2
    initial = make_network(SPEC.task(), config)
    for a, b in zip(initial.state_dict().values(), policy.network.state_dict().values()):
        assert torch.equal(a, b)
    assert state["optimizer"]["state"] == {} and state["skipped_total"] == 2


def test_resume_equals_uninterrupted(tmp_path) -> None:
    """4 iterations straight and 2 + resume 2 give identical parameters and metrics (random start states and a
    periodic evaluation row included)."""
    config = APGConfig(iterations=4, batch_size=2, horizon=3, learning_rate=1e-2, checkpoint_every=2,
                       start=StartConfig(max_advance=3), eval_every=3, eval_steps=2)
    straight, rows = _train(tmp_path / "straight", config)
    assert [r["iteration"] for r in rows if "eval/mean_return" in r] == [2]
    _train(tmp_path / "split", replace(config, iterations=2))
    resumed, resumed_rows = _train(tmp_path / "split", config, resume=True)
    for a, b in zip(straight.network.state_dict().values(), resumed.network.state_dict().values()):
        assert torch.equal(a, b)
    assert [r.get("train/loss") for r in rows] == [r.get("train/loss") for r in resumed_rows]
    assert [r.get("eval/mean_return") for r in rows] == [r.get("eval/mean_return") for r in resumed_rows]


def test_resume_refuses_a_changed_setting(tmp_path) -> None:
    """A resumed run may raise its budget; a changed learning rate (which the optimizer reload would silently
    override) is a ConfigError naming it, raised by the train job's check before any work."""
    config = APGConfig(iterations=1, batch_size=1, horizon=2, checkpoint_every=1, start=FIXED_START)
    _train(tmp_path / "run", config)
    run = RunDir.open(tmp_path / "run", console=False)
    saved_state(run, TrainConfig(env=SPEC, algorithm=replace(config, iterations=3)))  # a bigger budget is allowed
    with pytest.raises(ConfigError, match="algorithm.learning_rate is 0.5"):
        saved_state(run, TrainConfig(env=SPEC, algorithm=replace(config, learning_rate=0.5)))
    with pytest.raises(ConfigError, match="algorithm.horizon"):
        _train(tmp_path / "run", replace(config, horizon=3), resume=True)


def test_keyboard_interrupt_hands_over_the_last_iteration() -> None:
    """A KeyboardInterrupt between iterations hands the last finished iteration's state to on_checkpoint first;
    should_stop ends training after the current iteration and returns its state."""
    saved, rows = [], []

    def interrupt(row):
        rows.append(row)
        if row["iteration"] == 1:
            raise KeyboardInterrupt

    config = APGConfig(iterations=5, batch_size=1, horizon=2, checkpoint_every=10, start=FIXED_START)
    with pytest.raises(KeyboardInterrupt):
        train_apg(SPEC, config, on_metrics=interrupt, on_checkpoint=saved.append)
    assert [s["iteration"] for s in saved] == [1] and len(rows) == 2
    _, state, rows = train_apg(SPEC, config, should_stop=lambda: True)
    assert state["iteration"] == 0 and len(rows) == 1


@pytest.mark.parametrize("signals", [1, 2])
def test_ctrl_c_inside_an_iteration_resumes_exactly(tmp_path, monkeypatch, signals, python_sigint) -> None:
    """A real SIGINT inside an update: the first lets the iteration finish and checkpoints it there; a second
    stops at once and keeps the previous checkpoint (never one of a half-done update). Either way ``--resume``
    reproduces the uninterrupted run."""
    import os
    import signal

    config = APGConfig(iterations=5, batch_size=1, horizon=3, checkpoint_every=2, start=FIXED_START)
    _, full = _train(tmp_path / "full", config)
    original = PouringTask.differentiable_step
    calls = {"n": 0}

    def step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3 * 2 + 2:  # inside iteration 2 (its second step), before its update
            for _ in range(signals):
                os.kill(os.getpid(), signal.SIGINT)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(PouringTask, "differentiable_step", step)
    with pytest.raises(KeyboardInterrupt):
        _train(tmp_path / "cut", config)
    monkeypatch.setattr(PouringTask, "differentiable_step", original)
    run = RunDir.open(tmp_path / "cut", console=False)
    kept = 2 if signals == 1 else 1  # finished and checkpointed, or the periodic checkpoint before it
    assert run.load_checkpoint()["trainer_state"]["iteration"] == kept and len(run.read_metrics()) >= kept + 1
    _, resumed = _train(tmp_path / "cut", config, resume=True)
    assert [r["train/loss"] for r in resumed] == pytest.approx([r["train/loss"] for r in full], rel=1e-6)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_soft_image_gradient_reaches_the_cnn() -> None:
    """With pixels and soft_image the CNN policy trains through the differentiable projection (finite, non-zero gradient)."""
    spec = EnvSpec(scene="pouring", overrides=TINY, obs_mode="pixels")
    config = APGConfig(iterations=1, batch_size=1, horizon=2, soft_image=True, start=FIXED_START)
    _, _, rows = train_apg(spec, config)
    assert not rows[0]["train/skipped"] and 0 < rows[0]["train/grad_norm"] < float("inf")


def test_pool_start_states_come_from_the_recorded_steps() -> None:
    """source: pool records episodes once; samples lie at steps in [min_advance, max_advance], and noise moves
    the controlled coordinates with the object poses recomputed from them."""
    import dataclasses

    from spnets_gym.policies.apg import record_pool, sample_start_states

    task = SPEC.task()
    config = StartConfig(source="pool", min_advance=2, max_advance=4, pool_episodes=2, noise=0.05)
    pool = record_pool(task, config, torch.Generator().manual_seed(0))
    assert len(pool) == 3 and pool[0].batch_size == 2 and pool[0].step == 2
    state = sample_start_states(task, config, 5, torch.Generator().manual_seed(1), pool)
    steps = state.steps()
    assert state.batch_size == 5 and bool(((steps >= 2) & (steps <= 4)).all())
    quiet = sample_start_states(task, dataclasses.replace(config, noise=0.0), 5, torch.Generator().manual_seed(1), pool)
    assert not torch.equal(state.controlled, quiet.controlled) and torch.equal(state.positions, quiet.positions)
    translation, _ = task.scene.object_poses(state.controlled, task.scene.time(state), state.variation)
    assert torch.allclose(translation, state.translation)


def test_non_finite_state_aborts_the_rollout_and_skips(monkeypatch) -> None:
    """A non-finite observation (a blown-up state) ends the rollout early and skips the update instead of crashing."""
    original = PouringTask.state_vector
    monkeypatch.setattr(PouringTask, "state_vector",
                        lambda self, *args: original(self, *args) + float("inf"))
    policy, _, rows = train_apg(SPEC, APGConfig(iterations=1, batch_size=1, horizon=3, start=FIXED_START))
    assert rows[0]["train/skipped"] and all(bool(torch.isfinite(p).all()) for p in policy.network.parameters())


def test_checkpointed_steps_give_the_same_gradient_and_truncation_cuts_it() -> None:
    """checkpoint_steps recomputes the physics in the backward pass without changing the gradient; truncate=1
    (detach every step) changes it but keeps it finite."""
    base = APGConfig(iterations=1, batch_size=1, horizon=3, start=FIXED_START, max_grad_norm=None)
    norms = {}
    for name, config in {"plain": base, "checkpointed": replace(base, checkpoint_steps=True),
                         "truncated": replace(base, truncate=1)}.items():
        _, _, rows = train_apg(SPEC, config)
        norms[name] = rows[0]["train/grad_norm"]
    assert norms["checkpointed"] == pytest.approx(norms["plain"], rel=1e-5)
    assert 0 < norms["truncated"] < float("inf") and norms["truncated"] != pytest.approx(norms["plain"], rel=1e-6)


def test_pool_recorded_under_gradient_mpc() -> None:
    """behaviour: mpc (the paper's recorded MPC sequences) records a finite pool in which the planner moved the cup."""
    from spnets_gym.policies.apg import record_pool

    pool = record_pool(SPEC.task(), StartConfig(source="pool", behaviour="mpc", max_advance=1, pool_episodes=1),
                       torch.Generator().manual_seed(0))
    assert len(pool) == 2 and bool(torch.isfinite(pool[1].positions).all())
    assert float(pool[1].controlled.abs().max()) > 0


def test_paper_set_pool_records_each_paper_variation_once() -> None:
    """paper_set: the pool's episodes are the scene's paper set (pouring: the 11 targets), fresh starts draw from it."""
    from spnets_gym.policies.apg import record_pool, sample_start_states
    from spnets_gym.registry import variation_set

    task = EnvSpec(scene="pouring", obs_mode="state").task()  # the default cup holds the 275 g target
    targets = [v["target_grams"] for v in variation_set("pouring")]
    config = StartConfig(source="pool", max_advance=1, paper_set=True)
    pool = record_pool(task, config, torch.Generator().manual_seed(0))
    assert pool[0].batch_size == len(targets) == 11
    assert pool[0].variation["target_grams"].tolist() == pytest.approx(targets)
    fresh = sample_start_states(task, StartConfig(max_advance=1, paper_set=True), 4, torch.Generator().manual_seed(1))
    assert all(any(abs(g - t) < 1e-9 for t in targets) for g in fresh.variation["target_grams"].tolist())
    with pytest.raises(ValueError, match="paper_set or variation"):
        StartConfig(paper_set=True, variation={"target_grams": 100.0})
    # variation_set names any of the scene's sets (paper_set is variation_set: paper); an unknown one is named.
    named = record_pool(task, StartConfig(source="pool", max_advance=1, variation_set="paper"),
                        torch.Generator().manual_seed(0))
    assert torch.equal(named[1].positions, pool[1].positions)
    with pytest.raises(ValueError, match="no evaluation set 'both_senses'; its sets: \\['paper'\\]"):
        record_pool(task, StartConfig(source="pool", max_advance=1, variation_set="both_senses"),
                    torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="one of variation_set, paper_set and variation"):
        StartConfig(paper_set=True, variation_set="paper")


def test_critic_fits_the_returns_and_shapes_the_actor_gradient(tmp_path) -> None:
    """SHAC-style tail: the critic's error falls over iterations, a resumed run equals an uninterrupted one,
    and a critic adds the tail's gradient (a truncated window gets a different actor gradient with one)."""
    from spnets_gym.policies.apg import CriticConfig, _rollout_loss, sample_start_states
    from spnets_gym.policies.critic import Critic

    config = APGConfig(iterations=6, batch_size=2, horizon=4, truncate=2, discount=0.95, checkpoint_every=3,
                       start=FIXED_START, critic=CriticConfig(hidden=(16,), learning_rate=1e-2, updates=10,
                                                              minibatches=2))
    _, rows = _train(tmp_path / "full", config)
    errors = [r["train/critic_loss"] for r in rows if "train/critic_loss" in r]
    assert len(errors) == 6 and all(math.isfinite(e) for e in errors) and errors[-1] < errors[0]
    _train(tmp_path / "half", replace(config, iterations=3))
    _, resumed = _train(tmp_path / "half", config, resume=True)
    assert [r["train/loss"] for r in resumed] == pytest.approx([r["train/loss"] for r in rows], rel=1e-6)
    assert [r["train/critic_loss"] for r in resumed] == pytest.approx(errors, rel=1e-6)

    task = SPEC.task()
    network = make_network(task, config)
    state = sample_start_states(task, FIXED_START, 2, torch.Generator().manual_seed(0))
    grads = []
    critic = Critic(task.features, CriticConfig(hidden=(8,)), seed=0, device="cpu",
                    dtype=task.scene.dtype)
    for tail in (None, critic):
        network.zero_grad()
        _rollout_loss(task, network, config, state, tail)
        grads.append(torch.cat([p.grad.flatten() for p in network.parameters()]))
    assert not torch.allclose(grads[0], grads[1])
    with pytest.raises(ValueError, match="discount < 1"):
        APGConfig(critic=CriticConfig())
    for bad in ({"td_lambda": 1.5}, {"target_tau": 0.0}, {"minibatches": 0}, {"normalize": "yes"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            CriticConfig(**bad)


def test_continue_source_carries_episodes_and_replaces_the_ended(tmp_path) -> None:
    """``source: continue``: each iteration starts where the last one stopped; an episode that reaches the time
    limit inside a rollout stops counting there and is replaced by a fresh start; resuming is exact."""
    from spnets_gym.policies.apg import CriticConfig, _continued_states, _rollout_loss
    from spnets_gym.policies.critic import RolloutRecord

    spec = EnvSpec(scene="pouring", overrides={**TINY, "episode_steps": 5}, obs_mode="state")
    start = StartConfig(source="continue", max_advance=0, variation={"target_grams": 150.0})
    config = APGConfig(iterations=4, batch_size=2, horizon=3, discount=0.9, checkpoint_every=2, start=start,
                       critic=CriticConfig(hidden=(8,), updates=2, minibatches=1),
                       network=NetworkConfig(normalize_observations=True))
    task = spec.task()
    network = make_network(task, config)
    state = _continued_states(task, config, None, None, [torch.Generator().manual_seed(0)], 2)
    assert state.steps().tolist() == [0, 0]
    record = RolloutRecord()
    first = _rollout_loss(task, network, config, state, None, record, ends=True)
    assert first.state.steps().tolist() == [3, 3] and first.ended.tolist() == [False, False]
    assert first.observations.shape == (3 * 2, network.observation_dim) and record.complete
    carried = _continued_states(task, config, first.state, first.ended, [torch.Generator().manual_seed(1)], 2)
    assert carried.steps().tolist() == [3, 3]
    record = RolloutRecord()
    second = _rollout_loss(task, network, config, carried, None, record, ends=True)
    # steps 4 and 5: the episode ends with the second step of this rollout (step 5 = the time limit)
    assert [a.tolist() for a in record.alive] == [[True, True], [True, True], [False, False]]
    assert [d.tolist() for d in record.done] == [[False, False], [True, True], [False, False]]
    assert second.ended.tolist() == [True, True] and second.observations.shape[0] == 2 * 2
    replaced = _continued_states(task, config, second.state, torch.tensor([True, False]),
                                 [torch.Generator().manual_seed(2)], 2)
    assert replaced.steps().tolist() == [0, 6]

    _, rows = _train(tmp_path / "full", config, spec=spec)
    assert [r["train/episodes_ended"] for r in rows if "train/episodes_ended" in r] == [0, 2, 0, 2]
    _train(tmp_path / "half", replace(config, iterations=2), spec=spec)
    _, resumed = _train(tmp_path / "half", config, resume=True, spec=spec)
    keys = ("train/loss", "train/critic_loss", "train/grad_norm")
    assert [r[k] for r in resumed for k in keys] == pytest.approx([r[k] for r in rows for k in keys], rel=1e-6)


def test_action_noise_explores_reproducibly_and_keeps_the_gradient() -> None:
    """``action_noise``: the same generator seed gives the same rollout, another seed another one; gradients flow."""
    from spnets_gym.policies.apg import _rollout_loss, sample_start_states

    config = APGConfig(batch_size=2, horizon=3, action_noise=0.3, start=FIXED_START)
    task = SPEC.task()
    network = make_network(task, config)
    state = sample_start_states(task, FIXED_START, 2, torch.Generator().manual_seed(0))
    losses = []
    for seed in (1, 1, 2):
        network.zero_grad()
        losses.append(_rollout_loss(task, network, config, state, generators=[torch.Generator().manual_seed(seed)]).loss)
        assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in network.parameters())
    assert losses[0] == losses[1] != losses[2]
    with pytest.raises(ValueError, match="action_noise"):
        APGConfig(action_noise=-0.1)


def test_termination_ends_a_continued_episode_only_when_asked(monkeypatch) -> None:
    """``stop_at_termination``: a terminated episode stops counting (nothing owed after it); by default the
    episode runs on to the time limit (the scenes' costs are >= 0: ending with nothing owed rewards ending)."""
    from spnets_gym.policies.apg import _continued_states, _rollout_loss
    from spnets_gym.policies.critic import RolloutRecord
    from spnets_gym.scenes.pouring import PouringScene

    monkeypatch.setattr(PouringScene, "terminated", lambda self, state: torch.tensor([True, False]))
    for stop in (False, True):
        start = StartConfig(source="continue", max_advance=0, variation={"target_grams": 150.0},
                            stop_at_termination=stop)
        config = APGConfig(batch_size=2, horizon=2, start=start)
        task = SPEC.task()
        state = _continued_states(task, config, None, None, [torch.Generator().manual_seed(0)], 2)
        record = RolloutRecord()
        result = _rollout_loss(task, make_network(task, config), config, state, None, record, ends=True)
        assert result.ended.tolist() == [stop, False]
        assert [d.tolist() for d in record.done] == ([[True, False], [False, False]] if stop else [[False, False]] * 2)
        assert record.alive[1].tolist() == [not stop, True]


def test_a_dead_policy_is_reported_not_trained_silently(caplog) -> None:
    """Every row carries the network's health; a policy whose hidden units all died (zero gradient) is reported
    in the metrics (train/dead_units = 1) and by a warning, once, rather than trained on zero gradients in silence."""
    config = APGConfig(iterations=1, batch_size=2, horizon=2, start=FIXED_START)
    _, state, rows = train_apg(SPEC, config)
    assert rows[0]["train/dead_units"] == 0.0 and rows[0]["train/saturated_actions"] == 0.0
    for name, value in state["policy"].items():
        if name == "out.bias":
            value.fill_(6.0)  # every action saturated: tanh'(6) = 2.5e-5
    with caplog.at_level("WARNING", logger="spnets_gym.policies.apg"):
        _, _, rows = train_apg(SPEC, replace(config, iterations=3), state=state)
    assert [r["train/saturated_actions"] for r in rows] == [1.0, 1.0]
    assert rows[0]["train/grad_norm"] < 1e-3
    warnings = [r.message for r in caplog.records if "saturated" in r.message]
    assert len(warnings) == 1 and "iteration 1" in warnings[0]


def test_time_limit_ends_training_with_a_checkpoint(tmp_path) -> None:
    """run.time_limit_s stops training at the end of the update that passes it, with a checkpoint there and no
    Ctrl-C exit (the budget of equal-wall-clock comparisons); a bad value is a named error."""
    from spnets_gym.jobs.rundir import RunConfig

    config = APGConfig(iterations=10_000, batch_size=1, horizon=2, checkpoint_every=10_000, start=FIXED_START)
    with RunDir.create(tmp_path / "run", console=False) as run:
        _, rows = train_in_run(TrainConfig(trainer="apg", env=SPEC, algorithm=config,
                                           run=RunConfig(time_limit_s=1.0)), run, progress=False)
    assert 1 <= len(rows) < 10_000
    saved = RunDir.open(tmp_path / "run", console=False).load_checkpoint()
    assert saved["trainer_state"]["iteration"] == rows[-1]["iteration"] == len(rows) - 1
    assert "time_limit_s (1 s) reached" in (tmp_path / "run" / "log.txt").read_text()
    from spnets_gym.jobs.train import training_budget

    assert training_budget(TrainConfig(env=SPEC, algorithm=config, run=RunConfig(time_limit_s=1.0))) == \
        "10000 iterations or 1 s"  # what the results record says was run
    with pytest.raises(ValueError, match="time_limit_s"):
        RunConfig(time_limit_s=0)


def test_fused_adam_steps_like_adam() -> None:
    """The trainer's Adam (fused where torch has it) takes the same steps as torch's default Adam, up to rounding,
    and ``clip_gradients`` reports the clipped norm as ``norm × scale``."""
    generator = torch.Generator().manual_seed(0)
    start = torch.randn(1000, generator=generator)
    fused, plain = torch.nn.Parameter(start.clone()), torch.nn.Parameter(start.clone())
    optimizers = fused_adam([fused], 1e-2), torch.optim.Adam([plain], lr=1e-2)
    for _ in range(5):
        gradient = 1e3 * torch.randn(1000, generator=generator)
        for parameter, optimizer in zip((fused, plain), optimizers):
            parameter.grad = gradient.clone()
            before, after = clip_gradients([parameter], 1.0)
            assert before == pytest.approx(float(gradient.double().norm()), rel=1e-7)  # float32's pairwise sum
            assert after == pytest.approx(float(parameter.grad.double().norm()), rel=1e-6)
            optimizer.step()
    assert not torch.equal(fused, start)
    torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-6)
