"""One evaluation for every policy: the paper's variation sets, batched, with tables, plots and videos.

:func:`evaluate` runs any :class:`~spnets_gym.policies.base.Policy` (gradient MPC, the analytic-gradient
policy, SB3 models, the scripted controllers) on a batch of task variations of one scene, through the
env's own observations, rewards, termination and time limit (:class:`~spnets_gym.envs.task.SceneTask`,
the code the Gymnasium envs run), and returns one :class:`EpisodeResult` per variation. All variations run
in one batched simulation; finished episodes leave the batch, so late steps get cheaper.

The paper's sets (appendix D.2) are declared with each scene in :data:`spnets_gym.registry.SCENES` and read
with :func:`~spnets_gym.registry.variation_set`: plate — ``paper``, the 8 target bowls; pouring — ``paper``,
11 targets from 75 to 275 g; catching — ``paper``, the 8 counter-clockwise sequences (initial direction ±1 ×
switch times 3.3 / 4.4 / 5.6 / 6.7 s), and ``clockwise``, the 8 clockwise ones (generalisation).
:func:`write_report` writes the tables (markdown + JSON) in the paper's form (Figure 4), the matching plot and a
video.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from spnets_gym.envs.task import SceneTask
from spnets_gym.policies.base import Policy
from spnets_gym.registry import variation_set
from spnets_gym.scenes.base import SceneState

__all__ = ["EpisodeResult", "Evaluation", "variation_set", "stack_variations", "evaluate", "summarise", "write_report",
           "POUR_TOLERANCE_GRAMS"]

#: The paper's pouring band: every pour within 11 g of its target.
POUR_TOLERANCE_GRAMS = 11.0


@dataclass
class EpisodeResult:
    """One evaluated episode.

    Attributes:
        variation: the task variation (``{"target_bowl": 3}``, ...).
        metrics: the scene's metrics at the episode's last state.
        episode_return: sum of the rewards (minus the summed per-step loss).
        length: steps taken.
        terminated: the task ended it (else the time limit did).
        unstable: the simulation or reward became non-finite.
        seconds: wall time of the batch this episode ran in [s].
    """

    variation: dict[str, float]
    metrics: dict[str, float]
    episode_return: float
    length: int
    terminated: bool
    unstable: bool
    seconds: float = 0.0


@dataclass
class Evaluation:
    """The results of :func:`evaluate` and what ran them."""

    scene: str
    policy: str
    episodes: list[EpisodeResult]
    seconds: float
    frames: list[np.ndarray] = field(default_factory=list)
    label: str = ""


def stack_variations(variations: Sequence[Mapping[str, Any]]) -> dict[str, list[Any]]:
    """One batched variation ``{key: [value per copy]}`` from per-copy mappings (all with the same keys)."""
    keys = sorted(variations[0])
    if any(sorted(v) != keys for v in variations):
        raise ValueError(f"every variation must have the same keys, got {[sorted(v) for v in variations]}")
    return {key: [v[key] for v in variations] for key in keys}


def evaluate(policy: Policy, task: SceneTask, variations: Sequence[Mapping[str, Any]], *, max_steps: int | None = None,
             seed: int = 0, video_index: int | None = 0, render_size: tuple[int, int] = (320, 240),
             progress: bool = True, on_step: Callable[[int, SceneState], None] | None = None,
             label: str = "") -> Evaluation:
    """Run ``policy`` once on each variation, all in one batch; finished episodes leave the batch.

    Args:
        policy: any :class:`Policy` (it gets the observations of ``task.obs_mode`` and the states).
        task: the env task (scene, observation mode, rewards) — ``env.unwrapped.task``.
        variations: one mapping of the scene's variation keys per episode.
        max_steps: steps per episode (default: the scene's ``episode_steps``, the env's time limit).
        seed: seed of the initial states' jitter.
        video_index: record the frames of this episode (``None``: no video).
        render_size: ``(width, height)`` of the video frames [px].
        progress: show a progress bar (tqdm).
        on_step: called with ``(step, state)`` after every step (logging, custom metrics).
        label: a name for the report.
    """
    import time

    from tqdm import tqdm

    if not variations:
        raise ValueError("evaluate needs at least one variation")
    scene = task.scene
    limit = scene.config.episode_steps if max_steps is None else int(max_steps)
    if limit < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
    batch = len(variations)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        state = scene.initial_state(batch, variation=stack_variations(variations), generator=generator)
    policy.reset(batch)
    alive = np.arange(batch)  # original episode index of every row of the batch
    returns = np.zeros(batch)
    results: list[EpisodeResult | None] = [None] * batch
    actions_t = torch.zeros(batch, scene.control_dim, dtype=scene.dtype, device=scene.device)
    frames: list[np.ndarray] = []
    width, height = render_size
    start = time.perf_counter()
    bar = tqdm(total=limit, desc=f"evaluate {policy.name} on {scene.name}", disable=not progress, leave=False)
    for step in range(1, limit + 1):
        with torch.no_grad():
            metrics = task.metrics(state)
            observation = task.observations(state, metrics, actions_t)
            if video_index is not None and video_index in alive:
                row = int(np.flatnonzero(alive == video_index)[0])
                frames.append(scene.render(state, row, width=width, height=height,
                                           text=f"{policy.name}  t = {float(scene.time(state.index([row]))):.2f} s"))
        actions = np.asarray(policy.act(observation, state), dtype=np.float64)
        clipped = task.check_actions(actions, state.batch_size, single=False)
        actions_t = torch.as_tensor(clipped, dtype=scene.dtype, device=scene.device)
        with torch.no_grad():
            next_state, rewards = task.differentiable_step(state, actions_t)
            finite = task.finite(next_state, rewards).cpu().numpy()
            terminated = scene.terminated(next_state).cpu().numpy() & finite
        returns[alive] += np.where(finite, rewards.cpu().double().numpy(), 0.0)
        # A copy that went non-finite is reported from its last finite state.
        report = next_state if finite.all() else _where_finite(state, next_state, finite)
        done = terminated | ~finite | (step >= limit)
        if on_step is not None:
            on_step(step, next_state)
        if done.any():
            with torch.no_grad():
                final = task.metrics(report)
            values = {k: v.detach().cpu().double().numpy() for k, v in final.items()}
            for row in np.flatnonzero(done):
                index = int(alive[row])
                results[index] = EpisodeResult(
                    variation={k: _plain(v) for k, v in variations[index].items()},
                    metrics={k: float(v[row]) for k, v in values.items()},
                    episode_return=float(returns[index]), length=step, terminated=bool(terminated[row]),
                    unstable=not bool(finite[row]))
        keep = ~done
        if not keep.any():
            bar.update(1)
            break
        if not keep.all():
            rows = torch.as_tensor(np.flatnonzero(keep), device=scene.device)
            next_state = next_state.index(rows)
            actions_t = actions_t[rows]
            policy.keep(keep)
            alive = alive[keep]
        state = next_state
        bar.update(1)
    bar.close()
    seconds = time.perf_counter() - start
    episodes = [r for r in results if r is not None]
    for episode in episodes:
        episode.seconds = seconds
    return Evaluation(scene=scene.name, policy=policy.name, episodes=episodes, seconds=seconds, frames=frames,
                      label=label)


def _plain(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        value = value.item()
    if isinstance(value, np.generic):
        value = value.item()
    return value


def _where_finite(before: SceneState, after: SceneState, finite: np.ndarray) -> SceneState:
    from dataclasses import replace

    mask = torch.as_tensor(finite, device=after.positions.device)
    pick = lambda a, b: torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)  # noqa: E731
    return replace(after, positions=pick(after.positions, before.positions),
                   velocities=pick(after.velocities, before.velocities),
                   controlled=pick(after.controlled, before.controlled))


# ------------------------------------------------------------------------------------------ summaries
def summarise(evaluation: Evaluation) -> dict[str, Any]:
    """The scene's headline numbers in the paper's form (Figure 4), plus run time and episode counts."""
    episodes = evaluation.episodes
    out: dict[str, Any] = {"scene": evaluation.scene, "policy": evaluation.policy, "episodes": len(episodes),
                           "seconds": evaluation.seconds, "unstable": sum(e.unstable for e in episodes),
                           "mean_return": float(np.mean([e.episode_return for e in episodes]))}
    if evaluation.scene == "plate":
        fractions = [e.metrics["fraction_in_target"] for e in episodes]
        out.update({"per_bowl_percent": {int(e.variation["target_bowl"]): 100.0 * e.metrics["fraction_in_target"]
                                         for e in episodes},
                    "mean_percent_in_target": 100.0 * float(np.mean(fractions)),
                    "bowls_at_least_95_percent": int(sum(f >= 0.95 for f in fractions))})
    elif evaluation.scene == "pouring":
        errors = [e.metrics["grams_poured"] - e.metrics["target_grams"] for e in episodes]
        out.update({"poured_grams": {float(e.variation["target_grams"]): e.metrics["grams_poured"] for e in episodes},
                    "mean_abs_error_grams": float(np.mean(np.abs(errors))),
                    "max_abs_error_grams": float(np.max(np.abs(errors))),
                    "within_tolerance": int(sum(abs(x) <= POUR_TOLERANCE_GRAMS for x in errors)),
                    "max_spilled_grams": float(max(e.metrics["grams_spilled"] for e in episodes))})
    elif evaluation.scene == "catching":
        caught = [e.metrics["fraction_caught"] for e in episodes]
        out.update({"per_sequence_percent": {_sequence_name(e.variation): 100.0 * e.metrics["fraction_caught"]
                                             for e in episodes},
                    "mean_percent_caught": 100.0 * float(np.mean(caught))})
    return out


def _sequence_name(variation: Mapping[str, Any]) -> str:
    direction = "left" if variation["initial_direction"] < 0 else "right"
    sense = "CCW" if variation["rotation_sense"] > 0 else "CW"
    return f"{sense} {direction} {variation['switch_time']:.1f}s"


def _markdown(summary: Mapping[str, Any], evaluation: Evaluation) -> str:
    lines = [f"## {evaluation.label or evaluation.scene}: {evaluation.policy}", "",
             f"{summary['episodes']} episodes in one batch, {summary['seconds']:.1f} s wall time, "
             f"{summary['unstable']} unstable.", ""]
    scene = evaluation.scene
    if scene == "plate":
        lines += ["| target bowl | % in target | % on ground | % lost | steps |", "|---|---|---|---|---|"]
        for e in sorted(evaluation.episodes, key=lambda e: e.variation["target_bowl"]):
            m = e.metrics
            lines.append(f"| {int(e.variation['target_bowl'])} | {100 * m['fraction_in_target']:.1f} | "
                         f"{100 * m['fraction_on_ground']:.1f} | {100 * m.get('fraction_lost', 0.0):.1f} | {e.length} |")
        lines += ["", f"Mean {summary['mean_percent_in_target']:.1f} % in the target bowl; "
                      f"{summary['bowls_at_least_95_percent']} of {summary['episodes']} bowls at ≥ 95 %."]
    elif scene == "pouring":
        lines += ["| target [g] | poured [g] | error [g] | spilled [g] | left in cup [g] | steps |",
                  "|---|---|---|---|---|---|"]
        for e in sorted(evaluation.episodes, key=lambda e: e.variation["target_grams"]):
            m = e.metrics
            lines.append(f"| {m['target_grams']:.0f} | {m['grams_poured']:.0f} | "
                         f"{m['grams_poured'] - m['target_grams']:+.0f} | {m['grams_spilled']:.0f} | "
                         f"{m['grams_in_cup']:.0f} | {e.length} |")
        lines += ["", f"Mean |error| {summary['mean_abs_error_grams']:.1f} g, max {summary['max_abs_error_grams']:.1f} g; "
                      f"{summary['within_tolerance']} of {summary['episodes']} within ±{POUR_TOLERANCE_GRAMS:g} g; "
                      f"at most {summary['max_spilled_grams']:.0f} g spilled."]
    elif scene == "catching":
        lines += ["| sequence | % caught | % on ground | % lost | steps |", "|---|---|---|---|---|"]
        for e in evaluation.episodes:
            m = e.metrics
            lines.append(f"| {_sequence_name(e.variation)} | {100 * m['fraction_caught']:.1f} | "
                         f"{100 * m['fraction_on_ground']:.1f} | {100 * m.get('fraction_lost', 0.0):.1f} | {e.length} |")
        lines += ["", f"Mean {summary['mean_percent_caught']:.1f} % caught."]
    return "\n".join(lines) + "\n"


def _plot(evaluation: Evaluation, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
    episodes = evaluation.episodes
    if evaluation.scene == "plate":
        ordered = sorted(episodes, key=lambda e: e.variation["target_bowl"])
        ax.bar([str(int(e.variation["target_bowl"])) for e in ordered],
               [100 * e.metrics["fraction_in_target"] for e in ordered], color="tab:blue")
        ax.axhline(95, color="grey", ls="--", lw=1)
        ax.set(xlabel="target bowl", ylabel="% of the liquid in the target bowl", ylim=(0, 100))
    elif evaluation.scene == "pouring":
        ordered = sorted(episodes, key=lambda e: e.variation["target_grams"])
        target = np.array([e.metrics["target_grams"] for e in ordered])
        ax.fill_between(target, target - POUR_TOLERANCE_GRAMS, target + POUR_TOLERANCE_GRAMS, color="0.85",
                        label=f"±{POUR_TOLERANCE_GRAMS:g} g")
        ax.plot(target, target, color="grey", lw=1)
        ax.plot(target, [e.metrics["grams_poured"] for e in ordered], "r_", ms=14, mew=2, label="poured")
        ax.set(xlabel="target [g]", ylabel="poured [g]")
        ax.legend(loc="upper left")
    else:
        names = [_sequence_name(e.variation) for e in episodes]
        ax.barh(names, [100 * e.metrics["fraction_caught"] for e in episodes], color="tab:blue")
        ax.set(xlabel="% of the liquid caught", xlim=(0, 100))
    ax.set_title(f"{evaluation.label or evaluation.scene}: {evaluation.policy}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(evaluation: Evaluation, out_dir: str | Path, *, fps: int = 30) -> dict[str, Any]:
    """Write ``<label>.md``, ``<label>.json`` (summary and every episode), ``<label>.png`` and ``<label>.mp4``.

    Returns the summary (:func:`summarise`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = evaluation.label or evaluation.scene
    summary = summarise(evaluation)
    (out / f"{name}.md").write_text(_markdown(summary, evaluation))
    payload = {"summary": summary, "episodes": [asdict(e) for e in evaluation.episodes]}
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2, default=_json_default))
    _plot(evaluation, out / f"{name}.png")
    if evaluation.frames:
        from spnets_gym.render import write_video

        write_video(evaluation.frames, out / f"{name}.mp4", fps=fps)
    return summary


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    raise TypeError(f"not JSON serialisable: {value!r}")
