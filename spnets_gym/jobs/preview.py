"""The preview job: a scene's scripted controller run once, written as a video, with the scene's metrics.

    python train.py preview pouring --out runs/preview/pouring [--steps 300] [--preset configs/scenes/pouring.yaml]
    python train.py preview pouring --out runs/preview/pouring.mp4      (the video named; the folder is its folder)

``--out`` is a run folder (:class:`spnets_gym.jobs.rundir.RunDir`; default ``runs/preview/<scene>``) that gets
``<scene>.mp4``, ``metrics.csv`` / ``metrics.jsonl`` (the scene's metrics at every video frame),
``config.yaml``, ``summary.json`` and ``log.txt``. An ``--out`` ending in ``.mp4`` or ``.gif`` names the
video itself: the run folder is then the video's folder, and the summary is also written beside the
video as ``<video>.json``. The job's config is a :class:`PreviewConfig` (``--config`` a YAML file of it,
``--set`` its keys); ``--preset`` is the scene's own YAML.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from tqdm.auto import tqdm

from spnets_gym.config import require_integers, require_numbers
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.rundir import RunDir, as_run_dir
from spnets_gym.registry import scene_entry
from spnets_gym.render import write_video
from spnets_gym.scenes import make_scene, resolve_scene_config
from spnets_gym.scenes.base import SceneConfig

__all__ = ["VIDEO_SUFFIXES", "PreviewConfig", "preview_paths", "run_preview", "default_out", "check", "run"]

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


@dataclass(frozen=True)
class PreviewConfig:
    """``train.py preview``: which scene, for how long, and the video.

    Attributes:
        scene: a scene of :data:`spnets_gym.registry.SCENES` (the ladle too).
        preset: the scene's YAML config (``None``: its code defaults).
        overrides: scene config values merged over the preset.
        steps: the most steps to run (``None``: the scene's ``episode_steps``; it stops earlier when the scene
            says it terminated).
        frame_every: a video frame and a metrics row every this many steps.
        fps: [1/s] video frame rate.
        seed: seeds the scene's initial state.
        width, height: [px] video size.
        video_format: ``"mp4"`` or ``"gif"`` when the run folder names no video.
    """

    scene: str = "pouring"
    preset: str | None = None
    overrides: Any = field(default_factory=dict)
    steps: int | None = None
    frame_every: int = 2
    fps: float = 30.0
    seed: int = 0
    width: int = 480
    height: int = 360
    video_format: Literal["mp4", "gif"] = "mp4"

    def __post_init__(self) -> None:
        scene_entry(self.scene)
        require_integers(self, ("frame_every", "width", "height"), minimum=1)
        require_integers(self, ("steps",), minimum=0, allow_none=True)
        require_integers(self, ("seed",), minimum=0)
        require_numbers(self, ("fps",), minimum=0.0, strict=True)
        if not isinstance(self.overrides, dict):
            raise ValueError(f"PreviewConfig.overrides must be a mapping of scene config keys, got {self.overrides!r}")

    def scene_config(self) -> SceneConfig:
        """The scene's resolved config (preset, then overrides)."""
        return resolve_scene_config(self.scene, self.preset, self.overrides)


def default_out(config: PreviewConfig) -> Path:
    """``runs/preview/<scene>``."""
    return Path("runs/preview") / config.scene


def check(config: PreviewConfig, out: str | Path) -> None:
    """Raise, before any work, a bad ``out`` or scene config."""
    preview_paths(config.scene, out, video_format=config.video_format)
    config.scene_config()


def run_preview(config: PreviewConfig, out: str | Path | RunDir, *, progress: bool = True,
                video: str | Path | None = None) -> dict:
    """Run the scene under its scripted controller until it terminates or ``config.steps`` have passed.

    Args:
        config: the scene and the video settings.
        out: the run folder, an open :class:`RunDir`, or a video path (see the module docstring).
        progress: show a progress bar.
        video: with an open :class:`RunDir`, the video path it names (``None``: ``<scene>.<format>`` inside).

    Returns:
        The summary (also ``summary.json``): scene, steps run, particle count, wall time [s], video path,
        the final metrics.

    Raises:
        ValueError: a bad ``out``.
        spnets_gym.config.ConfigError: a bad scene config.
    """
    name = config.scene
    folder, video_path, named_video = preview_paths(name, out, video_format=config.video_format)
    if video is not None:
        video_path, named_video = Path(video), True
    scene = make_scene(name, config.scene_config())
    steps = scene.config.episode_steps if config.steps is None else config.steps
    with as_run_dir(out if isinstance(out, RunDir) else folder, config=config) as run:
        generator = torch.Generator().manual_seed(config.seed)
        state = scene.initial_state(1, generator=generator)
        frames: list = []

        def record() -> None:
            time_s = state.step * scene.timestep
            frames.append(scene.render(state, width=config.width, height=config.height,
                                       text=f"{name}  t = {time_s:4.2f} s"))
            run.log_metrics({"step": state.step, "time_s": time_s,
                             **{key: float(value[0]) for key, value in scene.metrics(state).items()}})

        started = time.perf_counter()
        with torch.no_grad():
            record()
            for _ in tqdm(range(steps), desc=f"preview {name}", disable=not progress, unit="step"):
                state = scene.step(state, scene.scripted_control(state))
                if state.step % config.frame_every == 0:
                    record()
                if bool(scene.terminated(state).all()):
                    break
            metrics = {key: float(value[0]) for key, value in scene.metrics(state).items()}
        wall = time.perf_counter() - started
        video = write_video(frames, video_path, fps=config.fps)
        summary = {"scene": name, "steps": state.step, "particles": state.positions.shape[1],
                   "wall_seconds": wall, "video": str(video), "metrics": metrics,
                   "files": {"video": Path(video).name, "metrics": "metrics.csv"}}
        run.write_summary(summary)
        if named_video:
            run.write_json(Path(video).with_suffix(".json").name, summary)
        run.logger.info("%s: %d steps in %.1f s, %s", name, state.step, wall,
                        ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
    return summary


def run(config: PreviewConfig, out: str | Path, options: RunOptions) -> int:
    """Preview into ``out`` (a run folder or a video path) and print the summary."""
    import json

    folder, video, named = preview_paths(config.scene, out, video_format=config.video_format)
    with RunDir.create(folder, force=options.force) as run_dir:
        summary = run_preview(config, run_dir, progress=options.progress, video=video if named else None)
    print(json.dumps(summary, indent=2))
    return 0


def run_folder(config: PreviewConfig, out: str | Path) -> Path:
    """The run folder of ``out``: itself, or the folder of the video it names."""
    return preview_paths(config.scene, out, video_format=config.video_format)[0]
