"""The plots a job writes for people to look at (matplotlib, headless).

:func:`plot_learning_curve` draws a training run's metric rows (``metrics.jsonl``) as ``learning_curve.png``:
one row of panels per curve, each against environment steps (left) and wall-clock seconds (right), every
axis labelled with what the curve is for that trainer:

* **apg** rows (:func:`~spnets_gym.policies.apg.train_apg`): ``iteration``, ``train/reward`` (the mean
  reward per step of the training rollouts), ``train/loss`` (the APG objective: minus the discounted mean
  reward per step, scaled, plus a critic's tail), ``time/iteration_s``. Env steps are ``(iteration + 1) ×
  env_steps_per_iteration`` (batch size × horizon: not in the rows, the caller passes it; without it the
  x-axis is the iteration); seconds are the running sum of ``time/iteration_s`` (training only: the
  evaluations and checkpoints between iterations are not counted).
* **distill** rows (:func:`~spnets_gym.policies.distill.train_distill`): as apg's, one per DAgger round, with
  ``train/loss`` the mean squared action error of the fit and ``train/env_steps`` the steps simulated so far
  (the env-step axis).
* **ppo** / **sac** rows (:mod:`~spnets_gym.policies.sb3`): ``timesteps``, ``rollout/ep_rew_mean`` (the
  mean return of SB3's last 100 training episodes), PPO's ``train/loss`` (its surrogate: clipped policy
  loss + value loss + entropy term) or SAC's ``train/actor_loss`` and ``train/critic_loss``, ``time/fps``.
  Env steps are ``timesteps``; seconds are ``timesteps / time/fps`` (``time/fps`` is the rate since the
  training call started, evaluations and checkpoints included): the wall-clock time of a run that was not
  resumed; after a ``--resume`` the rows do not say where it happened, and the steps before it are counted at
  the resumed call's rate.
* **eval** rows (``eval/mean_return``, every ``eval_every``): the mean return of the quick variation set,
  at the step and second of the training row they follow.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["plot_learning_curve", "learning_curve_figure", "trainer_of_rows", "row_axes", "CURVES"]

#: trainer -> the curves it plots, ``(metric key, axis label)``, the score first.
CURVES: dict[str, tuple[tuple[str, str], ...]] = {
    "apg": (("train/reward", "mean reward per step\n(training rollouts)"),
            ("train/loss", "APG objective (train/loss):\n−mean reward per step"),
            ("eval/mean_return", "evaluation: mean\nepisode return")),
    "distill": (("train/reward", "mean reward per step\n(the round's episodes, expert/student mix)"),
                ("train/loss", "distillation loss (train/loss):\nmean squared action error"),
                ("eval/mean_return", "evaluation: mean\nepisode return")),
    "ppo": (("rollout/ep_rew_mean", "mean episode return\n(SB3 training episodes)"),
            ("train/loss", "PPO loss (SB3 train/loss):\npolicy + value + entropy"),
            ("eval/mean_return", "evaluation: mean\nepisode return")),
    "sac": (("rollout/ep_rew_mean", "mean episode return\n(SB3 training episodes)"),
            ("train/actor_loss", "SAC actor loss\n(SB3 train/actor_loss)"),
            ("train/critic_loss", "SAC critic loss\n(SB3 train/critic_loss)"),
            ("eval/mean_return", "evaluation: mean\nepisode return")),
}

_APG_SECONDS = "training seconds\n(Σ time/iteration_s; evaluations not counted)"
_SB3_SECONDS = "wall-clock seconds\n(timesteps ÷ time/fps)"


def trainer_of_rows(rows: Sequence[dict[str, Any]]) -> str:
    """``"distill"`` (rows with ``train/expert_share``), ``"apg"`` (other rows with ``iteration``), ``"sac"``
    (``timesteps`` and SAC's ``train/actor_loss``) or ``"ppo"`` (other ``timesteps`` rows, and rows of neither kind)."""
    if any("train/expert_share" in r for r in rows):
        return "distill"
    if any("iteration" in r for r in rows):
        return "apg"
    if any("train/actor_loss" in r or "train/ent_coef" in r for r in rows):
        return "sac"
    return "ppo"


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _axes_values(rows: Sequence[dict[str, Any]], trainer: str,
                 env_steps_per_iteration: int | None) -> tuple[list[float | None], list[float | None], str, str | None]:
    """Per row: its env-step x and its seconds x (``None`` where unknown), and the two axes' labels (the seconds
    label ``None`` when no row has a time)."""
    if trainer in ("apg", "distill"):
        elapsed: dict[int, float] = {}
        counted: dict[int, float] = {}  # rows that count their env steps (distill's train/env_steps)
        total = 0.0
        for row in rows:
            if _number(row.get("time/iteration_s")) and _number(row.get("iteration")):
                total += float(row["time/iteration_s"])
                elapsed[int(row["iteration"])] = total
            if _number(row.get("train/env_steps")) and _number(row.get("iteration")):
                counted[int(row["iteration"])] = float(row["train/env_steps"])
        steps: list[float | None] = []
        seconds: list[float | None] = []
        for row in rows:
            iteration = row.get("iteration")
            if not _number(iteration):
                steps.append(None)
                seconds.append(None)
                continue
            if counted:
                steps.append(counted.get(int(iteration)))
            else:
                steps.append(float(iteration) if env_steps_per_iteration is None
                             else float((int(iteration) + 1) * env_steps_per_iteration))
            seconds.append(elapsed.get(int(iteration)))
        step_label = ("env steps (train/env_steps)" if counted else "iteration" if env_steps_per_iteration is None
                      else "env steps (iterations × batch × horizon)")
        return steps, seconds, step_label, _APG_SECONDS if elapsed else None
    steps = [float(r["timesteps"]) if _number(r.get("timesteps")) else None for r in rows]
    timed = [(float(r["timesteps"]), float(r["timesteps"]) / float(r["time/fps"])) for r in rows
             if _number(r.get("timesteps")) and _number(r.get("time/fps")) and r["time/fps"] > 0]
    if not timed:
        return steps, [None] * len(rows), "env steps (timesteps)", None
    known_steps, known_seconds = (np.asarray(v) for v in zip(*sorted(timed)))
    seconds = [None if s is None else float(np.interp(s, known_steps, known_seconds)) for s in steps]
    return steps, seconds, "env steps (timesteps)", _SB3_SECONDS


def row_axes(rows: Sequence[dict[str, Any]], trainer: str,
             env_steps_per_iteration: int | None = None) -> tuple[list[float | None], list[float | None]]:
    """Per row of ``rows``: its env steps and its seconds (``None`` where unknown), as the learning curve's two
    x-axes count them (the module docstring); ``eval/*`` rows sit at the step and second of their training row.

    Args:
        rows: a run's metric rows.
        trainer: ``"apg"``, ``"ppo"`` or ``"sac"``.
        env_steps_per_iteration: apg: ``batch_size × horizon`` (``None``: the iteration is the step).
    """
    steps, seconds, _, _ = _axes_values(rows, trainer, env_steps_per_iteration)
    return steps, seconds


def learning_curve_figure(rows: Sequence[dict[str, Any]], *, title: str = "", trainer: str | None = None,
                          env_steps_per_iteration: int | None = None) -> Figure:
    """The learning-curve figure (not saved): a row of panels per curve of ``trainer``'s :data:`CURVES` that the
    rows hold, against env steps (left column) and seconds (right column, where the rows give times).

    Args:
        rows: the run's metric rows (training and ``eval/*`` rows, as ``metrics.jsonl`` holds them).
        title: the figure's title.
        trainer: ``"apg"``, ``"ppo"`` or ``"sac"`` (``None``: :func:`trainer_of_rows`).
        env_steps_per_iteration: apg: env steps one iteration simulates (``batch_size × horizon``); ``None``:
            the x-axis is the iteration.
    """
    from matplotlib.figure import Figure

    trainer = trainer_of_rows(rows) if trainer is None else trainer
    if trainer not in CURVES:
        raise ValueError(f"trainer must be one of {list(CURVES)}, got {trainer!r}")
    if env_steps_per_iteration is not None and (not isinstance(env_steps_per_iteration, int)
                                                or env_steps_per_iteration < 1):
        raise ValueError(f"env_steps_per_iteration must be a positive integer, got {env_steps_per_iteration!r}")
    steps, seconds, step_label, seconds_label = _axes_values(rows, trainer, env_steps_per_iteration)
    present = [(key, label) for key, label in CURVES[trainer] if any(_number(r.get(key)) for r in rows)]
    columns = [(steps, step_label)] + ([(seconds, seconds_label)] if seconds_label is not None else [])
    count = max(1, len(present))
    fig = Figure(figsize=(5.2 * len(columns), 2.6 * count + 0.4), dpi=110)
    axes = fig.subplots(count, len(columns), squeeze=False)
    for row_axes, (key, label) in zip(axes, present):
        for ax, (xs_of_rows, x_label) in zip(row_axes, columns):
            points = [(x, float(r[key])) for x, r in zip(xs_of_rows, rows) if x is not None and _number(r.get(key))]
            if points:
                xs, ys = zip(*points)
                ax.plot(xs, ys, marker="." if len(xs) < 50 else None)
            ax.set(xlabel=x_label, ylabel=label)
            ax.grid(alpha=0.3)
    if not present:
        axes[0, 0].text(0.5, 0.5, "no metrics yet", ha="center", va="center")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_learning_curve(rows: Sequence[dict[str, Any]], path: Path, *, title: str = "", trainer: str | None = None,
                        env_steps_per_iteration: int | None = None) -> Path:
    """Write ``learning_curve.png`` (:func:`learning_curve_figure`) to ``path``; returns ``path``."""
    fig = learning_curve_figure(rows, title=title, trainer=trainer, env_steps_per_iteration=env_steps_per_iteration)
    fig.savefig(path)
    return path
