"""The simulate job: a block of liquid falls into a box; writes a picture, a video and metrics.

``python train.py simulate --config configs/simulate/falling_block.yaml --out runs/falling_block`` runs
:func:`run` (or, from Python, :func:`run_falling_block`), which writes a run folder
(:class:`spnets_gym.jobs.rundir.RunDir`): ``config.yaml``,
``metrics.csv`` / ``metrics.jsonl`` (one row per video frame), ``first.png``, ``final.png``,
``falling_block.mp4`` (or ``.gif``), ``summary.json`` and ``log.txt``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from spnets_gym.config import require_integers
from spnets_gym.jobs.base import RunOptions
from spnets_gym.physics.pbf import FluidConfig, FluidParams, SPNet, SPNetConfig, water_particle_mass
from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.render import View, render_frame, write_video
from spnets_gym.jobs.rundir import RunDir, as_run_dir

__all__ = ["FallingBlockConfig", "block_positions", "run_falling_block", "default_out", "run"]


@dataclass(frozen=True)
class FallingBlockConfig:
    """A block of liquid released above the floor of a closed box (SI units).

    Attributes:
        block_particles: particles along x, y, z (spaced ``physics.particle_spacing``).
        block_origin: lower corner of the block [m] (the box's lower corner is the origin).
        box_size: inner size of the box [m].
        steps: timesteps to simulate.
        frame_every: write a video frame every this many steps.
        fps: video frame rate [1/s].
        image_width / image_height: picture size [px].
        video_format: ``"mp4"`` or ``"gif"``.
        dtype: ``"float32"`` or ``"float64"``.
        physics / fluid: the SPNet configuration and the fluid parameters.
    """

    block_particles: tuple[int, int, int] = (14, 14, 14)
    block_origin: tuple[float, float, float] = (0.05, 0.45, 0.05)
    box_size: tuple[float, float, float] = (1.5, 1.5, 0.8)
    steps: int = 240
    frame_every: int = 2
    fps: float = 30.0
    image_width: int = 640
    image_height: int = 480
    video_format: str = "mp4"
    dtype: str = "float32"
    physics: SPNetConfig = field(default_factory=SPNetConfig)
    fluid: FluidConfig = field(default_factory=FluidConfig)

    def __post_init__(self) -> None:
        if min(self.block_particles) < 1:
            raise ValueError(f"block_particles must be >= 1 along every axis, got {self.block_particles}")
        if min(self.box_size) <= 0:
            raise ValueError(f"box_size must be > 0, got {self.box_size}")
        spacing = self.physics.particle_spacing
        for axis in range(3):
            top = self.block_origin[axis] + self.block_particles[axis] * spacing
            if self.block_origin[axis] < 0 or top > self.box_size[axis]:
                raise ValueError(f"the block does not fit in the box along axis {'xyz'[axis]}: "
                                 f"[{self.block_origin[axis]}, {top}] vs [0, {self.box_size[axis]}]")
        require_integers(self, ("steps", "frame_every"), minimum=1)
        if self.video_format not in ("mp4", "gif"):
            raise ValueError(f"video_format must be 'mp4' or 'gif', got {self.video_format!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.physics.dim != 3:
            raise ValueError("the falling-block job is 3-D: physics.gravity needs three components")


def block_positions(counts: tuple[int, ...], spacing: float, origin: tuple[float, ...], *,
                    dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """Particle centres of a lattice block, ``(1, prod(counts), D)`` [m]; cells of edge ``spacing`` from ``origin``."""
    from spnets_gym.scenes.parts import liquid_lattice  # the scenes' one lattice filler

    points = liquid_lattice([o + spacing / 2 for o in origin], counts, spacing, min_particles=0,
                            max_particles=math.prod(counts), what="the falling block")
    return points.to(dtype=dtype, device=device).unsqueeze(0)


def run_falling_block(config: FallingBlockConfig, out: str | Path | RunDir, *, device: str = "cpu",
                      progress: bool = True) -> dict:
    """Simulate ``config``, writing the run folder ``out`` (a path, or an open :class:`RunDir`).

    Every ``frame_every`` steps a metrics row (``step``, ``time_s``, density ratios, speeds [m/s], top of
    the liquid [m]) and a video frame are recorded.

    Returns:
        The summary (also ``summary.json``): particle count, grams, wall time, whether the state stayed
        finite and inside the box, the last metrics row and the names of the files written.
    """
    with as_run_dir(out, config=config) as run:
        return _run_falling_block(config, run, device=device, progress=progress)


def _run_falling_block(config: FallingBlockConfig, run: RunDir, *, device: str, progress: bool) -> dict:
    dtype = getattr(torch, config.dtype)
    size = torch.tensor(config.box_size, dtype=dtype, device=device)
    net = SPNet(config.physics, FluidParams.from_config(config.fluid, dtype=dtype, device=device),
                sdfs=[BoxSDF((size / 2).tolist(), inside_out=True).to(device=device, dtype=dtype)])
    translation = (size / 2).reshape(1, 1, 3)
    rotation = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=device).reshape(1, 1, 4)
    positions = block_positions(config.block_particles, config.physics.particle_spacing, config.block_origin,
                                dtype=dtype, device=device)
    velocities = torch.zeros_like(positions)
    view = View(eye=(0.75 + 1.4, 1.25, 0.375 + 3.2), target=(0.75, 0.45, 0.375),
                width=config.image_width, height=config.image_height)
    box = [((0.0, 0.0, 0.0), tuple(config.box_size))]
    spacing = config.physics.particle_spacing
    dt = config.physics.timestep

    def frame(step: int) -> np.ndarray:
        p = positions[0].detach().cpu().numpy()
        s = velocities[0].norm(dim=-1).detach().cpu().numpy()
        return render_frame(p, view, particle_radius=spacing / 2, boxes=box, speeds=s, text=f"t = {step * dt:4.2f} s")

    frames = [frame(0)]
    rows = []
    started = time.perf_counter()
    with torch.no_grad():
        for step in tqdm(range(1, config.steps + 1), desc="simulating", disable=not progress, unit="step"):
            positions, velocities = net(positions, velocities, translation, rotation)
            if step % config.frame_every == 0 or step == config.steps:
                rho = net.density(positions, translation, rotation) / net.rest_density
                speed = velocities.norm(dim=-1)
                row = {
                    "step": step, "time_s": step * dt,
                    "mean_density_ratio": float(rho.mean()), "max_density_ratio": float(rho.max()),
                    "mean_speed_m_s": float(speed.mean()), "max_speed_m_s": float(speed.max()),
                    "top_m": float(positions[..., 1].max()),
                }
                run.log_metrics(row)
                rows.append(row)
                frames.append(frame(step))
    wall = time.perf_counter() - started
    finite = bool(torch.isfinite(positions).all())
    inside = bool(((positions >= 0) & (positions <= size)).all())

    video = write_video(frames, run.video_path(f"falling_block.{config.video_format}"), fps=config.fps)
    import cv2

    cv2.imwrite(str(run.plot_path("first.png")), cv2.cvtColor(frames[0], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(run.plot_path("final.png")), cv2.cvtColor(frames[-1], cv2.COLOR_RGB2BGR))
    count = positions.shape[1]
    summary = {
        "particles": count,
        "liquid_grams": 1000.0 * count * water_particle_mass(spacing),
        "steps": config.steps,
        "simulated_seconds": config.steps * dt,
        "wall_seconds": wall,
        "ms_per_step": 1000.0 * wall / config.steps,
        "finite": finite,
        "inside_box": inside,
        "final": rows[-1],
        "active_terms": sorted(net.active_terms),
        "files": {"video": video.name, "picture": "final.png", "metrics": "metrics.csv"},
    }
    if not math.isfinite(summary["ms_per_step"]):  # pragma: no cover - defensive
        summary["ms_per_step"] = None
    run.write_summary(summary)
    run.logger.info("%d particles, %d steps in %.1f s (%.1f ms/step); finite %s, inside the box %s",
                    count, config.steps, wall, summary["ms_per_step"] or float("nan"), finite, inside)
    return summary


def default_out(config: FallingBlockConfig) -> Path:
    """``runs/falling_block``."""
    return Path("runs/falling_block")


def run(config: FallingBlockConfig, out: str | Path, options: RunOptions) -> int:
    """Simulate into the run folder ``out`` and print the headline; 1 if the liquid went non-finite or left the box."""
    import json

    with RunDir.create(out, force=options.force) as run_dir:
        summary = run_falling_block(config, run_dir, device=options.device, progress=options.progress)
    print(json.dumps({k: summary[k] for k in ("particles", "liquid_grams", "steps", "ms_per_step", "finite",
                                               "inside_box")}, indent=2))
    out = Path(out)
    print(f"wrote {out / summary['files']['video']}, {out / 'final.png'}, {out / 'metrics.csv'}")
    return 0 if summary["finite"] and summary["inside_box"] else 1
