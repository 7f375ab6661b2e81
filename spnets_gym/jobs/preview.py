"""Preview a scene: its scripted controller run once, written as a video, with the scene's metrics.

    python train.py preview pouring --out runs/preview/pouring [--steps 300] [--config YAML]
    python -m spnets_gym.preview pouring --out runs/preview/pouring.mp4      (the same command)

``--out`` is a run folder (:class:`spnets_gym.runs.RunDir`; default ``runs/preview/<scene>``) that gets
``<scene>.mp4``, ``metrics.csv`` / ``metrics.jsonl`` (the scene's metrics at every video frame),
``config.yaml``, ``summary.json`` and ``log.txt``. An ``--out`` ending in ``.mp4`` or ``.gif`` names the
video itself: the run folder is then the video's folder, and the summary is also written beside the
video as ``<video>.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from spnets_gym.render import write_video
from spnets_gym.runs import RunDir, as_run_dir
from spnets_gym.scenes.base import SceneConfig
from spnets_gym.scenes import load_scene_config, make_scene

__all__ = ["VIDEO_SUFFIXES", "main", "preview_paths", "run_preview"]

#: Video formats a preview can write.
VIDEO_SUFFIXES = (".mp4", ".gif")
#: Suffixes that look like a video path in a format we do not write (an error, not a folder name).
_OTHER_VIDEO_SUFFIXES = (".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".ogv")


def preview_paths(name: str, out: str | Path | RunDir, *, video_format: str = "mp4") -> tuple[Path, Path, bool]:
    """Where a preview of scene ``name`` writes: ``(run folder, video path, video named by out)``.

    Raises:
        ValueError: ``out`` looks like a video in another format, or ``video_format`` is not mp4/gif.
    """
    if f".{video_format}" not in VIDEO_SUFFIXES:
        raise ValueError(f"video format must be 'mp4' or 'gif', got {video_format!r}")
    if isinstance(out, RunDir):
        return out.path, out.path / f"{name}.{video_format}", False
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        return out.parent, out, True
    if suffix in _OTHER_VIDEO_SUFFIXES:
        raise ValueError(f"video path must end in .mp4 or .gif (or be a run folder), got {out.name!r}")
    return out, out / f"{name}.{video_format}", False


def run_preview(name: str, out: str | Path | RunDir, *, steps: int | None = None,
                config: str | Path | SceneConfig | None = None, frame_every: int = 2, fps: float = 30.0,
                seed: int = 0, progress: bool = True, width: int = 480, height: int = 360,
                video_format: str = "mp4") -> dict:
    """Run scene ``name`` under its scripted controller until it terminates or ``steps`` have passed.

    Args:
        name: a scene of :data:`spnets_gym.scenes.SCENES`.
        out: the run folder, an open :class:`RunDir`, or a video path (see the module docstring).
        steps: the most steps to run (default: the scene's ``episode_steps``).
        config: the scene's config: a YAML path or a config object (default: code defaults).
        frame_every: a video frame and a metrics row every this many steps.
        fps: [1/s] video frame rate.
        seed: seeds the scene's initial state.
        width, height: [px] video size.
        video_format: ``"mp4"`` or ``"gif"`` when ``out`` is a folder.

    Returns:
        The summary (also ``summary.json``): scene, steps run, particle count, wall time [s], video path,
        the final metrics.

    Raises:
        ValueError: a bad ``out``, ``frame_every < 1`` or ``steps < 0``.
        spnets_gym.config.ConfigError: a bad scene config.
    """
    folder, video_path, named_video = preview_paths(name, out, video_format=video_format)
    if frame_every < 1:
        raise ValueError(f"frame_every must be >= 1, got {frame_every}")
    if steps is not None and steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    scene_config = load_scene_config(name, config)
    scene = make_scene(name, scene_config)
    steps = scene.config.episode_steps if steps is None else steps
    settings = {"scene": name, "steps": steps, "frame_every": frame_every, "fps": fps, "seed": seed,
                "width": width, "height": height, "scene_config": scene_config}
    with as_run_dir(out if isinstance(out, RunDir) else folder, config=settings) as run:
        generator = torch.Generator().manual_seed(seed)
        state = scene.initial_state(1, generator=generator)
        frames: list = []

        def record() -> None:
            time_s = state.step * scene.timestep
            frames.append(scene.render(state, width=width, height=height, text=f"{name}  t = {time_s:4.2f} s"))
            run.log_metrics({"step": state.step, "time_s": time_s,
                             **{key: float(value[0]) for key, value in scene.metrics(state).items()}})

        started = time.perf_counter()
        with torch.no_grad():
            record()
            for _ in tqdm(range(steps), desc=f"preview {name}", disable=not progress, unit="step"):
                state = scene.step(state, scene.scripted_control(state))
                if state.step % frame_every == 0:
                    record()
                if bool(scene.terminated(state).all()):
                    break
            metrics = {key: float(value[0]) for key, value in scene.metrics(state).items()}
        wall = time.perf_counter() - started
        video = write_video(frames, video_path, fps=fps)
        summary = {"scene": name, "steps": state.step, "particles": state.positions.shape[1],
                   "wall_seconds": wall, "video": str(video), "metrics": metrics,
                   "files": {"video": Path(video).name, "metrics": "metrics.csv"}}
        run.write_summary(summary)
        if named_video:
            run.write_json(Path(video).with_suffix(".json").name, summary)
        run.logger.info("%s: %d steps in %.1f s, %s", name, state.step, wall,
                        ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
    return summary


def main(argv: list[str] | None = None) -> int:
    """``python -m spnets_gym.preview ...``: the same as ``python train.py preview ...``."""
    from spnets_gym.cli import command_main

    return command_main("preview", argv, prog="python -m spnets_gym.preview")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
