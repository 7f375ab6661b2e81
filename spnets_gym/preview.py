"""Preview a scene: a scripted run written as a video, with its metrics.

    python -m spnets_gym.preview pouring --out runs/preview/pouring.mp4 [--steps 300] [--config YAML]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from spnets_gym.config import ConfigError
from spnets_gym.render import write_video
from spnets_gym.scenes import SCENES, make_scene

__all__ = ["run_preview", "main"]


def run_preview(name: str, out: str | Path, *, steps: int | None = None, config: str | Path | None = None,
                frame_every: int = 2, fps: float = 30.0, seed: int = 0, progress: bool = True,
                width: int = 480, height: int = 360) -> dict:
    """Run scene ``name`` under its scripted controller; write the video to ``out`` and return the metrics."""
    if Path(out).suffix not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {Path(out).name!r}")
    if frame_every < 1:
        raise ValueError(f"frame_every must be >= 1, got {frame_every}")
    if steps is not None and steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    scene = make_scene(name, config)
    generator = torch.Generator().manual_seed(seed)
    state = scene.initial_state(1, generator=generator)
    steps = scene.config.episode_steps if steps is None else steps
    frames = [scene.render(state, width=width, height=height, text=f"{name}  t = 0.00 s")]
    started = time.perf_counter()
    with torch.no_grad():
        for _ in tqdm(range(steps), desc=f"preview {name}", disable=not progress, unit="step"):
            state = scene.step(state, scene.scripted_control(state))
            if state.step % frame_every == 0:
                frames.append(scene.render(state, width=width, height=height,
                                           text=f"{name}  t = {state.step * scene.timestep:4.2f} s"))
            if bool(scene.terminated(state).all()):
                break
        metrics = {key: float(value[0]) for key, value in scene.metrics(state).items()}
    wall = time.perf_counter() - started
    video = write_video(frames, out, fps=fps)
    summary = {"scene": name, "steps": state.step, "particles": state.positions.shape[1],
               "wall_seconds": wall, "video": str(video), "metrics": metrics}
    Path(video).with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m spnets_gym.preview", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", choices=sorted(SCENES))
    parser.add_argument("--out", type=Path, required=True, help="video path (.mp4 or .gif)")
    parser.add_argument("--steps", type=int, default=None, help="steps (default: the scene's episode length)")
    parser.add_argument("--config", type=Path, default=None, help="scene YAML (default: code defaults)")
    parser.add_argument("--every", type=int, default=2, help="write a frame every this many steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        summary = run_preview(args.scene, args.out, steps=args.steps, config=args.config, frame_every=args.every,
                              seed=args.seed, progress=not args.no_progress)
    except (ConfigError, ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
