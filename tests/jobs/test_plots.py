"""The learning-curve plot labels each trainer's curves by what they are, against env steps and seconds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from spnets_gym.jobs.plots import learning_curve_figure, plot_learning_curve, trainer_of_rows


def apg_rows() -> list[dict]:
    rows = []
    for i in range(4):
        rows.append({"iteration": i, "train/loss": -0.1 * i, "train/reward": 0.1 * i, "train/action_abs": 0.5,
                     "train/skipped": False, "time/iteration_s": 2.0})
        if i % 2 == 1:
            rows.append({"iteration": i, "eval/mean_return": 10.0 * i})
    return rows


def ppo_rows() -> list[dict]:
    rows = []
    for k in range(1, 4):
        rows.append({"timesteps": 100 * k, "rollout/ep_rew_mean": -5.0 + k, "rollout/ep_len_mean": 30.0,
                     "time/fps": 50.0, "train/loss": 0.3 / k, "train/clip_fraction": 0.1, "train/value_loss": 1.0})
        rows.append({"timesteps": 100 * k, "eval/mean_return": -4.0 + k})
    return rows


def labels(fig) -> tuple[list[str], list[str]]:
    return [ax.get_ylabel() for ax in fig.axes], [ax.get_xlabel() for ax in fig.axes]


def line(fig, ylabel_part: str, xlabel_part: str) -> tuple[np.ndarray, np.ndarray]:
    (ax,) = [a for a in fig.axes if ylabel_part in a.get_ylabel() and xlabel_part in a.get_xlabel()]
    (curve,) = ax.get_lines()
    return np.asarray(curve.get_xdata(), dtype=float), np.asarray(curve.get_ydata(), dtype=float)


def test_apg_curves_are_the_reward_and_the_apg_objective_against_steps_and_seconds() -> None:
    rows = apg_rows()
    assert trainer_of_rows(rows) == "apg"
    fig = learning_curve_figure(rows, title="apg on pouring", env_steps_per_iteration=8 * 10)
    ylabels, xlabels = labels(fig)
    joined = " ".join(ylabels)
    assert "mean reward per step" in joined and "APG objective" in joined and "evaluation" in joined
    assert "PPO" not in joined and "SB3" not in joined
    assert len(fig.axes) == 6
    assert sum("env steps" in x for x in xlabels) == 3 and sum("seconds" in x for x in xlabels) == 3
    # Env steps: (iteration + 1) × batch × horizon; seconds: the running sum of time/iteration_s.
    xs, ys = line(fig, "training rollouts", "env steps")
    assert xs.tolist() == [80, 160, 240, 320] and ys.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])
    xs, _ = line(fig, "training rollouts", "seconds")
    assert xs.tolist() == [2.0, 4.0, 6.0, 8.0]
    xs, ys = line(fig, "evaluation", "seconds")  # the eval rows sit at the second of their iteration
    assert xs.tolist() == [4.0, 8.0] and ys.tolist() == [10.0, 30.0]
    # Without the steps per iteration the left axis is the iteration.
    fig = learning_curve_figure(rows)
    assert {ax.get_xlabel() for ax in fig.axes[::2]} == {"iteration"}


def test_ppo_curves_are_the_episode_return_and_the_ppo_loss() -> None:
    rows = ppo_rows()
    assert trainer_of_rows(rows) == "ppo"
    fig = learning_curve_figure(rows, title="ppo on pouring")
    ylabels, xlabels = labels(fig)
    joined = " ".join(ylabels)
    assert "mean episode return" in joined and "PPO loss" in joined and "evaluation" in joined
    assert "reward per step" not in joined and "APG" not in joined
    assert sum("env steps" in x for x in xlabels) == 3 and sum("seconds" in x for x in xlabels) == 3
    xs, ys = line(fig, "PPO loss", "env steps")
    assert xs.tolist() == [100, 200, 300] and ys.tolist() == pytest.approx([0.3, 0.15, 0.1])
    xs, _ = line(fig, "mean episode return", "seconds")  # timesteps / time/fps
    assert xs.tolist() == pytest.approx([2.0, 4.0, 6.0])
    xs, _ = line(fig, "evaluation", "seconds")
    assert xs.tolist() == pytest.approx([2.0, 4.0, 6.0])
    # The trainer can be named; SAC's own losses are labelled as such.
    sac = [{"timesteps": 100, "rollout/ep_rew_mean": 1.0, "time/fps": 10.0, "train/actor_loss": 0.5,
            "train/critic_loss": 2.0}]
    assert trainer_of_rows(sac) == "sac"
    joined = " ".join(labels(learning_curve_figure(sac, trainer="sac"))[0])
    assert "SAC actor loss" in joined and "SAC critic loss" in joined and "PPO" not in joined


def test_rows_without_times_plot_steps_only_and_the_png_is_written(tmp_path: Path) -> None:
    rows = [{"timesteps": 10, "rollout/ep_rew_mean": 1.0}, {"timesteps": 20, "rollout/ep_rew_mean": 2.0}]
    fig = learning_curve_figure(rows)
    assert [ax.get_xlabel() for ax in fig.axes] == ["env steps (timesteps)"]
    path = plot_learning_curve(apg_rows(), tmp_path / "learning_curve.png", title="t", trainer="apg",
                               env_steps_per_iteration=4)
    assert path.stat().st_size > 0
    assert len(learning_curve_figure([]).axes) == 1  # no rows yet: one empty panel
    with pytest.raises(ValueError, match="trainer"):
        learning_curve_figure(rows, trainer="dqn")
