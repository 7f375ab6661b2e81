"""Data without a robot: "real" pouring sequences from mismatched spnets-gym physics, with noisy labels.

The paper tracks real liquid seen by a robot's camera (appendix E.2: 12 pouring sequences, a cup and a
bottle, 30 %, 60 % and 90 % full, a fixed trajectory each). Here the "real" liquid is spnets-gym itself
with physics the tracker does not have (:class:`RealLiquidConfig`: more particles, more solver passes,
a smaller timestep, other fluid parameters, cohesion and wall friction), observed through the scene
camera. The *true* labels are the projection of the real particles the camera sees (objects occlude
them; :func:`~spnets_gym.perception.occlusion.visible_points`); the *observed* labels the tracker gets
are the true ones with label noise (:class:`LabelNoiseConfig`: pixel flips, blobs added or erased,
dropped frames). No label network is trained on rendered RGB frames (the paper's LSTM-FCN): the noise
model stands in for its errors.

The tracker knows what the paper's robot knows: the source container, the initial amount of liquid
(its own particles fill the same height of the same container, at its own resolution), and the
object poses at every frame (Δt = 1/30 s); its scene is :func:`tracker_scene`.

Shapes: ``T`` frames after ``T`` steps (frame ``t`` is the state after step ``t + 1``), labels
``(T, H, W)`` bool, controls ``(T, 1)`` [rad/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from spnets_gym.camera import CameraConfig
from spnets_gym.config import require_integers, require_numbers
from spnets_gym.perception.occlusion import visible_points
from spnets_gym.physics.pbf import FluidConfig
from spnets_gym.scenes.base import FrictionConfig
from spnets_gym.scenes.pouring import PouringConfig, PouringScene

__all__ = ["RealLiquidConfig", "LabelNoiseConfig", "SequenceConfig", "Sequence", "tracker_scene", "real_scene",
           "pour_controls", "make_sequence", "evaluation_sequences", "training_sequences", "add_label_noise"]

FRAME_RATE = 30.0  # [Hz] the paper's observations and tracker steps


def _perception_camera() -> CameraConfig:
    # Steeply from above the bowl's near rim: sees the stream, the bowl's inside and into the cup.
    return CameraConfig(width=128, height=96, fov_deg=40.0, eye=(-0.04, 0.62, 0.32), target=(-0.04, 0.13, 0.0))


@dataclass(frozen=True)
class RealLiquidConfig:
    """How the "real" liquid differs from the tracker's model.

    Attributes:
        resolution: particle resolution multiplier of the real liquid (the tracker's is 1).
        substeps: real steps per frame (its Δt is 1/30 s divided by this).
        iterations: real solver passes per step.
        pressure: real λ_ω (the tracker's is the pouring scene's, 4).
        viscosity: real λ_v (the tracker's: 60).
        cohesion: real λ_c, with the cohesion term on (the tracker's is off).
        friction: kinetic (and static) Coulomb friction of the real liquid on every object (the tracker's: none).
    """

    resolution: float = 1.25
    substeps: int = 2
    iterations: int = 4
    pressure: float = 6.0
    viscosity: float = 20.0
    cohesion: float = 0.1
    friction: float = 0.2

    def __post_init__(self) -> None:
        require_numbers(self, ("resolution",), minimum=0.0, strict=True)
        require_numbers(self, ("pressure", "viscosity", "cohesion", "friction"), minimum=0.0)
        require_integers(self, ("substeps", "iterations"), minimum=1)


@dataclass(frozen=True)
class LabelNoiseConfig:
    """Label noise of the observed frames (the true labels stay clean).

    Attributes:
        flip: probability that a pixel's label is flipped.
        blobs: mean number (Poisson) of discs per frame that are set or cleared (half each).
        blob_min_px: smallest blob radius [px].
        blob_max_px: largest blob radius [px].
        drop: probability that a frame is dropped (the tracker gets no observation then).
    """

    flip: float = 0.002
    blobs: float = 1.0
    blob_min_px: float = 2.0
    blob_max_px: float = 5.0
    drop: float = 0.1

    def __post_init__(self) -> None:
        require_numbers(self, ("flip", "blobs", "blob_min_px", "blob_max_px", "drop"), minimum=0.0)
        if self.flip > 1 or self.drop > 1:
            raise ValueError(f"LabelNoiseConfig.flip and drop are probabilities in [0, 1], got {self.flip}, "
                             f"{self.drop}")
        if self.blob_min_px > self.blob_max_px:
            raise ValueError(f"LabelNoiseConfig.blob_min_px ({self.blob_min_px}) must not exceed blob_max_px "
                             f"({self.blob_max_px})")


@dataclass(frozen=True)
class SequenceConfig:
    """The pouring sequences: the paper's 12 for evaluation, and others (other fills, another pour) for training.

    Attributes:
        sources: source containers of the evaluation sequences.
        fills: fill fractions of the evaluation sequences.
        frames: frames (= tracker steps) per sequence, at 30 Hz.
        tilt_rates: [rad/s] one fixed trajectory per rate: it turns the source towards the bowl at that rate ...
            Each source × fill × rate is one evaluation sequence (2 × 3 × 2 = 12, as in the paper).
        tilt_angle: [rad] ... up to this angle, then holds it.
        training_fills: fill fractions of the training sequences (with every source).
        training_tilt_rate: [rad/s] tilt rate of the training sequences' trajectory.
        true_radius_px: disc radius [px] of each visible real particle in the true labels.
        tracker_resolution: the tracker's particle resolution multiplier.
        tracker_substeps: collision sub-steps of a tracker step (Δt = 1/30 s: a 2.5 m/s stream moves 8 cm).
        camera: the observing camera.
        real: the real liquid's physics.
        noise: the observed labels' noise.
        seed: seed of the jitter and the label noise (each sequence derives its own).
    """

    sources: tuple[str, ...] = ("cup", "bottle")
    fills: tuple[float, ...] = (0.3, 0.6, 0.9)
    frames: int = 90
    tilt_rates: tuple[float, ...] = (1.5, 1.2)
    tilt_angle: float = 2.0
    training_fills: tuple[float, ...] = (0.45, 0.75)
    training_tilt_rate: float = 1.35
    true_radius_px: float = 1.5
    tracker_resolution: float = 1.0
    tracker_substeps: int = 12
    camera: CameraConfig = field(default_factory=_perception_camera)
    real: RealLiquidConfig = field(default_factory=RealLiquidConfig)
    noise: LabelNoiseConfig = field(default_factory=LabelNoiseConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        for source in self.sources:
            if source not in ("cup", "bottle"):
                raise ValueError(f"SequenceConfig.sources: expected 'cup' or 'bottle', got {source!r}")
        for name in ("fills", "training_fills"):
            for fill in getattr(self, name):
                if not (isinstance(fill, (int, float)) and 0.0 < fill < 1.0):
                    raise ValueError(f"SequenceConfig.{name}: fill fractions must lie in (0, 1), got {fill!r}")
        if not self.sources or not self.fills or not self.tilt_rates:
            raise ValueError("SequenceConfig.sources, fills and tilt_rates must not be empty")
        if not all(isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0 for rate in self.tilt_rates):
            raise ValueError(f"SequenceConfig.tilt_rates must be finite numbers > 0, got {self.tilt_rates!r}")
        require_numbers(self, ("tilt_angle", "training_tilt_rate", "true_radius_px", "tracker_resolution"),
                        minimum=0.0, strict=True)
        require_integers(self, ("frames", "tracker_substeps"), minimum=1)


@dataclass
class Sequence:
    """One pouring sequence: what the tracker is given, and the truth it is scored against.

    Attributes:
        name: e.g. ``"cup_60"``.
        source: ``"cup"`` or ``"bottle"``.
        fill: fill fraction.
        controls: ``(T, 1)`` [rad/s] the source's angular velocity per frame (its poses follow from it).
        true: ``(T, H, W)`` bool true liquid labels.
        observed: ``(T, H, W)`` bool noisy labels (meaningless where ``dropped``).
        dropped: ``(T,)`` bool frames without an observation.
        real_positions: ``(T, N_real, 3)`` float32 [m] the real particles (for pre-training's random particles).
    """

    name: str
    source: str
    fill: float
    controls: Tensor
    true: Tensor
    observed: Tensor
    dropped: Tensor
    real_positions: Tensor

    @property
    def frames(self) -> int:
        return int(self.controls.shape[0])


def _scene_config(config: SequenceConfig, source: str, fill: float, *, resolution: float) -> PouringConfig:
    base = PouringConfig()
    return PouringConfig(source=source, fill_fraction=fill, resolution=resolution, camera=config.camera,
                         target_grams_min=0.0, target_grams_max=0.0, episode_steps=config.frames,
                         physics=replace(base.physics, timestep=1.0 / FRAME_RATE,
                                         collision_substeps=config.tracker_substeps))


def tracker_scene(config: SequenceConfig, source: str, fill: float, *,
                  dtype: torch.dtype = torch.float32) -> PouringScene:
    """The tracker's pouring scene: the pouring scene's physics at Δt = 1/30 s, its own particle count."""
    return PouringScene(_scene_config(config, source, fill, resolution=config.tracker_resolution), dtype=dtype)


def real_scene(config: SequenceConfig, source: str, fill: float) -> PouringScene:
    """The "real" liquid's scene: the same objects and camera, the physics of :class:`RealLiquidConfig`."""
    real = config.real
    cfg = _scene_config(config, source, fill, resolution=config.tracker_resolution * real.resolution)
    physics = replace(cfg.physics, timestep=1.0 / (FRAME_RATE * real.substeps), iterations=real.iterations,
                      collision_substeps=max(math.ceil(config.tracker_substeps / real.substeps), 1),
                      terms=replace(cfg.physics.terms, cohesion=real.cohesion > 0))
    fluid = FluidConfig(pressure=real.pressure, viscosity=real.viscosity, cohesion=real.cohesion,
                        surface_tension=0.0)
    return PouringScene(replace(cfg, physics=physics, fluid=fluid,
                                friction=FrictionConfig(static=real.friction, kinetic=real.friction)))


def pour_controls(frames: int, rate: float, angle: float) -> Tensor:
    """``(T, 1)`` [rad/s]: turn at ``rate`` until ``angle`` [rad] is reached, then hold (the last step lands on it)."""
    controls = torch.zeros(frames, 1)
    reached = 0.0
    for t in range(frames):
        step = min(rate, (angle - reached) * FRAME_RATE)
        controls[t, 0] = max(step, 0.0)
        reached += controls[t, 0].item() / FRAME_RATE
    return controls


def add_label_noise(labels: Tensor, noise: LabelNoiseConfig, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Noisy copies ``(T, H, W)`` of clean labels ``(T, H, W)`` bool, and the dropped frames ``(T,)`` bool."""
    frames, height, width = labels.shape
    noisy = labels.clone()
    noisy ^= torch.rand(labels.shape, generator=generator) < noise.flip
    rows = torch.arange(height, dtype=torch.float32)[:, None]
    cols = torch.arange(width, dtype=torch.float32)[None, :]
    counts = torch.poisson(torch.full((frames,), float(noise.blobs)), generator=generator).long()
    for t in range(frames):
        for _ in range(int(counts[t])):
            centre = torch.rand(2, generator=generator) * torch.tensor([height - 1.0, width - 1.0])
            spread = noise.blob_max_px - noise.blob_min_px
            radius = noise.blob_min_px + float(torch.rand((), generator=generator)) * spread
            disc = (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= radius**2
            noisy[t] = noisy[t] | disc if bool(torch.rand((), generator=generator) < 0.5) else noisy[t] & ~disc
    dropped = torch.rand(frames, generator=generator) < noise.drop
    return noisy, dropped


@torch.no_grad()
def make_sequence(config: SequenceConfig, source: str, fill: float, *, rate: float, seed: int,
                  name: str | None = None) -> Sequence:
    """Simulate the real liquid along the fixed pour and label what the camera sees (the truth and the noisy copy)."""
    scene = real_scene(config, source, fill)
    generator = torch.Generator().manual_seed(seed)
    state = scene.initial_state(1, generator=generator)
    controls = pour_controls(config.frames, rate, config.tilt_angle)
    sdfs = [obj.sdf for obj in scene.objects]
    true, positions = [], []
    for t in range(config.frames):
        for _ in range(config.real.substeps):
            state = scene.step(state, controls[t][None])
        visible = visible_points(state.positions, scene.camera, sdfs, state.translation, state.rotation)
        true.append(scene.camera.label_image(state.positions, visible=visible, radius_px=config.true_radius_px)[0])
        positions.append(state.positions[0].float())
    true_labels = torch.stack(true)
    observed, dropped = add_label_noise(true_labels, config.noise, generator)
    return Sequence(name=name or f"{source}_{round(100 * fill)}", source=source, fill=fill, controls=controls,
                    true=true_labels, observed=observed, dropped=dropped, real_positions=torch.stack(positions))


def evaluation_sequences(config: SequenceConfig, *, progress: bool = False) -> list[Sequence]:
    """The evaluation set: every source × fill × tilt rate (12 with the defaults, as in the paper)."""
    return _sequences(config, config.fills, config.tilt_rates, 0, progress, "evaluation sequences")


def training_sequences(config: SequenceConfig, *, progress: bool = False) -> list[Sequence]:
    """The training set: every source × training fill on another pour, with other noise (never evaluated on)."""
    return _sequences(config, config.training_fills, (config.training_tilt_rate,), 1000, progress,
                      "training sequences")


def _sequences(config: SequenceConfig, fills: tuple[float, ...], rates: tuple[float, ...], offset: int,
               progress: bool, what: str) -> list[Sequence]:
    from tqdm.auto import tqdm

    keys = [(source, fill, k) for source in config.sources for fill in fills for k in range(len(rates))]
    return [make_sequence(config, source, fill, rate=rates[k], seed=config.seed + offset + n,
                          name=f"{source}_{round(100 * fill)}" + (f"_{chr(ord('a') + k)}" if len(rates) > 1 else ""))
            for n, (source, fill, k) in enumerate(tqdm(keys, desc=what, disable=not progress, leave=False))]
