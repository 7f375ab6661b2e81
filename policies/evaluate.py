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
:func:`write_report` writes the tables (markdown + JSON) in the paper's form (Figure 4), each with a legend
that defines its columns, the matching plot and a real-time video; a ``quick`` evaluation is labelled a smoke
test in both.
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

__all__ = ["EpisodeResult", "Evaluation", "variation_set", "stack_variations", "evaluate", "summarise", "quick_evaluation",
           "write_report",
           "POUR_TOLERANCE_GRAMS", "QUICK_NOTE"]

#: The paper's pouring band: every pour within 11 g of its target.
POUR_TOLERANCE_GRAMS = 11.0

#: What a ``quick`` evaluation is (the report's heading and the JSON summary's ``note``).
QUICK_NOTE = "smoke test: a few variations for a few steps, not a result"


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
    """The results of :func:`evaluate` and what ran them.

    Attributes:
        frames: the video of one episode (RGB ``(H, W, 3)`` uint8), one frame every ``frame_seconds`` of
            simulated time.
        frame_seconds: simulated time between two frames [s] (0: no video); played at ``1 / frame_seconds``
            frames per second the video is real time.
    """

    scene: str
    policy: str
    episodes: list[EpisodeResult]
    seconds: float
    frames: list[np.ndarray] = field(default_factory=list)
    label: str = ""
    frame_seconds: float = 0.0


def stack_variations(variations: Sequence[Mapping[str, Any]]) -> dict[str, list[Any]]:
    """One batched variation ``{key: [value per copy]}`` from per-copy mappings (all with the same keys)."""
    keys = sorted(variations[0])
    if any(sorted(v) != keys for v in variations):
        raise ValueError(f"every variation must have the same keys, got {[sorted(v) for v in variations]}")
    return {key: [v[key] for v in variations] for key in keys}


def evaluate(policy: Policy, task: SceneTask, variations: Sequence[Mapping[str, Any]], *, max_steps: int | None = None,
             seed: int = 0, video_index: int | None = 0, render_size: tuple[int, int] = (320, 240),
             progress: bool = True, on_step: Callable[[int, SceneState], None] | None = None,
             label: str = "", video_fps: float = 30.0) -> Evaluation:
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
        video_fps: the video's playback rate it aims at [frames/s]: a frame is recorded every
            ``k = max(1, round(1 / (timestep · video_fps)))`` steps (every 2nd at 60 Hz and 30 fps), so that
            the video is real time at ``1 / (k · timestep)`` fps (``Evaluation.frame_seconds = k · timestep``).
    """
    import time

    from tqdm import tqdm

    if not variations:
        raise ValueError("evaluate needs at least one variation")
    scene = task.scene
    limit = scene.config.episode_steps if max_steps is None else int(max_steps)
    if limit < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
    if not (isinstance(video_fps, (int, float)) and math.isfinite(video_fps) and video_fps > 0):
        raise ValueError(f"video_fps must be a positive number, got {video_fps!r}")
    stride = max(1, int(round(1.0 / (scene.timestep * video_fps))))  # steps per video frame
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
            if video_index is not None and video_index in alive and (step - 1) % stride == 0:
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
                      label=label, frame_seconds=stride * scene.timestep if frames else 0.0)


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
        if all("grams_in_flight" in e.metrics for e in episodes):
            out["max_in_flight_grams"] = float(max(e.metrics["grams_in_flight"] for e in episodes))
    elif evaluation.scene == "catching":
        caught = [e.metrics["fraction_caught"] for e in episodes]
        out.update({"per_sequence_percent": {_sequence_name(e.variation): 100.0 * e.metrics["fraction_caught"]
                                             for e in episodes},
                    "mean_percent_caught": 100.0 * float(np.mean(caught))})
    return out


def quick_evaluation(policy: Policy, task: SceneTask, max_steps: int | None) -> dict[str, Any]:
    """``eval/*`` headline numbers of ``policy`` on the scene's quick variation set (no video; the trainers'
    periodic evaluation rows): ``eval/mean_return`` and the scene's numbers of :func:`summarise`."""
    result = evaluate(policy, task, variation_set(task.scene.name, quick=True), max_steps=max_steps,
                      video_index=None, progress=False)
    return {f"eval/{k}": v for k, v in summarise(result).items() if isinstance(v, (int, float))}


def _sequence_name(variation: Mapping[str, Any]) -> str:
    direction = "left" if variation["initial_direction"] < 0 else "right"
    sense = "CCW" if variation["rotation_sense"] > 0 else "CW"
    return f"{sense} {direction} {variation['switch_time']:.1f}s"


def _percent(metrics: Mapping[str, float], key: str) -> str:
    """``metrics[key]`` as a percentage with one decimal, or ``–`` where the scene did not report it."""
    value = metrics.get(key)
    return "–" if value is None else f"{100 * value:.1f}"


def _grams(metrics: Mapping[str, float], key: str) -> str:
    value = metrics.get(key)
    return "–" if value is None else f"{value:.0f}"


def _other_bowls(metrics: Mapping[str, float]) -> float | None:
    """Plate: the fraction in the bowls other than the target (``None`` without the per-bowl metrics)."""
    bowls = [v for k, v in metrics.items() if k.startswith("fraction_in_bowl_")]
    return sum(bowls) - metrics["fraction_in_target"] if bowls else None


#: The legend under each scene's table: what every column counts, and whether the columns add up.
_LEGENDS = {
    "plate": (
        "Columns, in % of the liquid's particles at the episode's end: **in target** — inside the target "
        "bowl's cavity (inside its inner sphere, below its rim plane); **other bowls** — inside any other "
        "bowl's cavity; **on plate** — within the plate's radius and at most its rim height plus 2 spacings "
        "above its top face (plate frame); **on ground** — in no bowl, within 2.5 spacings of the ground and "
        "inside the world bounds; **in flight** — none of these and not lost (in the air, or on an object's "
        "outside); **lost** — left the world bounds and stopped being simulated (wherever it stopped, below "
        "the ground included). Each particle is in exactly one column (the plate's region lies above the "
        "bowls' rims), so a row adds up to 100 % (± rounding). **steps** — the episode's length."),
    "pouring": (
        "Columns, in grams of liquid at the episode's end: **poured** — in the bowl's cavity (up to one "
        "spacing above its rim plane); **error** — poured − target; **spilled** — outside the cup and the "
        "bowl and no higher than one spacing above the bowl's rim plane (on the ground, on the bowl's outside "
        "or rim), or lost beyond the world bounds: it can no longer get into the bowl; **in flight** — "
        "outside the cup and the bowl, higher up and not lost (falling from the cup, or still on the cup's "
        "outside): it may still land in the bowl; **left in cup** — in the cup's cavity (up to two spacings "
        "above its rim plane). poured + spilled + in flight + left in cup = the liquid's mass. **steps** — the "
        "episode's length."),
    "catching": (
        "Columns, in % of the liquid's particles at the episode's end: **caught** — inside the target cup's "
        "cavity (radius below its inner radius, between its floor and its rim, cup frame); **in source** — "
        "inside the source cup's cavity (not poured yet); **on ground** — in neither cup, below the scene's "
        "`ground_layer` (3 cm by default) and inside the world bounds; **in the air** — in neither cup, above "
        "that layer and inside the world bounds (falling, or on a cup's outside or rim); **lost** — left the "
        "world bounds and stopped being simulated (wherever it stopped). Each particle is in exactly one "
        "column, so a row adds up to 100 % (± rounding). **steps** — the episode's length."),
}


def _heading(evaluation: Evaluation, quick: bool) -> str:
    heading = f"## {evaluation.label or evaluation.scene}: {evaluation.policy}"
    return f"{heading} — smoke test (--quick), not a result" if quick else heading


def _markdown(summary: Mapping[str, Any], evaluation: Evaluation, *, quick: bool = False,
              video: str | None = None) -> str:
    lines = [_heading(evaluation, quick), ""]
    if quick:
        longest = max((e.length for e in evaluation.episodes), default=0)
        lines += [f"> **Smoke test** (`--quick`): {summary['episodes']} variation(s) of the set, at most {longest} "
                  "steps each — this checks that the evaluation runs; its numbers are not a result. Run without "
                  "`--quick` for the full set and episode length.", ""]
    lines += [f"{summary['episodes']} episodes in one batch, {summary['seconds']:.1f} s wall time, "
              f"{summary['unstable']} unstable.", ""]
    scene = evaluation.scene
    if scene == "plate":
        lines += ["| target bowl | % in target | % other bowls | % on plate | % on ground | % in flight | % lost "
                  "| steps |", "|---|---|---|---|---|---|---|---|"]
        for e in sorted(evaluation.episodes, key=lambda e: e.variation["target_bowl"]):
            m = e.metrics
            other = _other_bowls(m)
            lines.append(f"| {int(e.variation['target_bowl'])} | {100 * m['fraction_in_target']:.1f} | "
                         f"{'–' if other is None else f'{100 * other:.1f}'} | {_percent(m, 'fraction_on_plate')} | "
                         f"{_percent(m, 'fraction_on_ground_not_lost')} | {_percent(m, 'fraction_in_flight')} | "
                         f"{_percent(m, 'fraction_lost')} | {e.length} |")
        lines += ["", f"Mean {summary['mean_percent_in_target']:.1f} % in the target bowl; "
                      f"{summary['bowls_at_least_95_percent']} of {summary['episodes']} bowls at ≥ 95 %."]
    elif scene == "pouring":
        lines += ["| target [g] | poured [g] | error [g] | spilled [g] | in flight [g] | left in cup [g] | steps |",
                  "|---|---|---|---|---|---|---|"]
        for e in sorted(evaluation.episodes, key=lambda e: e.variation["target_grams"]):
            m = e.metrics
            lines.append(f"| {m['target_grams']:.0f} | {m['grams_poured']:.0f} | "
                         f"{m['grams_poured'] - m['target_grams']:+.0f} | {m['grams_spilled']:.0f} | "
                         f"{_grams(m, 'grams_in_flight')} | {m['grams_in_cup']:.0f} | {e.length} |")
        lines += ["", f"Mean |error| {summary['mean_abs_error_grams']:.1f} g, max {summary['max_abs_error_grams']:.1f} g; "
                      f"{summary['within_tolerance']} of {summary['episodes']} within ±{POUR_TOLERANCE_GRAMS:g} g; "
                      f"at most {summary['max_spilled_grams']:.0f} g spilled."]
    elif scene == "catching":
        lines += ["| sequence | % caught | % in source | % on ground | % in the air | % lost | steps |",
                  "|---|---|---|---|---|---|---|"]
        for e in evaluation.episodes:
            m = e.metrics
            lines.append(f"| {_sequence_name(e.variation)} | {100 * m['fraction_caught']:.1f} | "
                         f"{_percent(m, 'fraction_in_source')} | {_percent(m, 'fraction_on_ground_not_lost')} | "
                         f"{_percent(m, 'fraction_in_air_not_lost')} | {_percent(m, 'fraction_lost')} | "
                         f"{e.length} |")
        lines += ["", f"Mean {summary['mean_percent_caught']:.1f} % caught."]
    if scene in _LEGENDS:
        lines += ["", _LEGENDS[scene]]
    if video is not None:
        lines += ["", video]
    return "\n".join(lines) + "\n"


def _plot(evaluation: Evaluation, path: Path, *, quick: bool = False) -> None:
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
    ax.set_title(f"{evaluation.label or evaluation.scene}: {evaluation.policy}"
                 + (" — smoke test, not a result" if quick else ""))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _video_info(evaluation: Evaluation, name: str, fps: float | None) -> dict[str, Any]:
    """The video's file, frame count, rate and playback speed (``speed`` 1: real time) for the summary."""
    step = evaluation.frame_seconds
    rate = (1.0 / step if step > 0 else 30.0) if fps is None else float(fps)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    count = len(evaluation.frames)
    info: dict[str, Any] = {"file": f"{name}.mp4", "frames": count, "fps": rate, "seconds": count / rate}
    if step > 0:
        speed = rate * step
        info["simulated_seconds"] = count * step
        info["speed"] = speed
        info["playback"] = (f"real time, {rate:.3g} fps" if abs(speed - 1.0) < 1e-6
                            else f"{speed:.3g}× real time, {rate:.3g} fps")
    else:
        info["playback"] = f"{rate:.3g} fps (simulated time per frame unknown)"
    return info


def write_report(evaluation: Evaluation, out_dir: str | Path, *, fps: float | None = None,
                 quick: bool = False) -> dict[str, Any]:
    """Write ``<label>.md``, ``<label>.json`` (summary and every episode), ``<label>.png`` and ``<label>.mp4``.

    Args:
        evaluation: what :func:`evaluate` returned.
        out_dir: the folder of the files.
        fps: the video's frame rate; ``None`` (default): real time, ``1 / evaluation.frame_seconds`` (30 fps
            for a 60 Hz scene at :func:`evaluate`'s default ``video_fps``). Another rate plays faster or
            slower, and the report says by how much.
        quick: the evaluation was a ``--quick`` one (a few variations, a few steps): the markdown's heading
            and the JSON summary (``"quick": true`` and ``"note"``) say it is a smoke test, not a result.

    Returns:
        The summary (:func:`summarise`) plus ``quick``, with ``quick`` its ``note``, and with a video its
        ``video`` (file, frames, fps, playback speed).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = evaluation.label or evaluation.scene
    summary = summarise(evaluation)
    summary["quick"] = bool(quick)
    if quick:
        summary["note"] = QUICK_NOTE
    video_line = None
    if evaluation.frames:
        video = _video_info(evaluation, name, fps)
        summary["video"] = video
        video_line = (f"Video `{video['file']}` (one episode): {video['frames']} frames, {video['seconds']:.1f} s, "
                      f"{video['playback']}.")
    (out / f"{name}.md").write_text(_markdown(summary, evaluation, quick=quick, video=video_line))
    payload = {"summary": summary, "episodes": [asdict(e) for e in evaluation.episodes]}
    (out / f"{name}.json").write_text(json.dumps(payload, indent=2, default=_json_default))
    _plot(evaluation, out / f"{name}.png", quick=quick)
    if evaluation.frames:
        from spnets_gym.render import write_video

        write_video(evaluation.frames, out / f"{name}.mp4", fps=summary["video"]["fps"])
    return summary


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    raise TypeError(f"not JSON serialisable: {value!r}")
