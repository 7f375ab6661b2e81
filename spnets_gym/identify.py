"""Identify fluid parameters from observed sequences by gradient descent (paper §5.1, appendix D.1).

Each iteration samples ``B`` frames of a recorded sequence, rolls the model (the scene's SPNet) ``T``
steps forward from each, compares the predicted with the recorded state ``T`` frames later and takes an
Adam step on the logarithms of the chosen parameters (a positive parameterisation: Adam's step of
``lr = 1e-2`` is then a ~1 % relative change whatever the parameter's scale). Two losses:

* ``"l1"``: mean |P̃ − P| + w_v · mean |Ṽ − V| with known particle correspondence (:func:`l1_state_loss`);
* ``"projection"``: both states projected through the scene camera into soft images (a Gaussian per
  particle, then a sigmoid, :func:`soft_projection`), mean |I(P̃) − I(P)| over the pixels
  (:func:`projection_loss`); needs no correspondence and allows different particle counts;
* ``"moments"``: the per-axis mean and spread of the particle set at *every* frame of the ``T``-frame
  rollout against the recorded ones (:func:`moment_loss`): the bulk motion, which a viscosity changes
  without rewarding a damped, hedging prediction (not in the paper; ``docs/identify.md``).

The losses live in :mod:`spnets_gym.losses` (for trainers too) and are re-exported here.

``python train.py identify --config configs/identify/ladle.yaml --out runs/identify`` runs
the identify job (:mod:`spnets_gym.jobs.identify`), which writes the run folder and its reports;
``docs/identify.md`` reports what it measured.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from spnets_gym.datasets import (
    FluidSequence,
    TruthConfig,
    load_or_generate,
)
from spnets_gym.losses import (image_l1, l1_state_loss, moment_loss, particle_moments, projection_loss,
                               soft_projection)
from spnets_gym.physics.kernels import spiky
from spnets_gym.physics.pbf import FluidParams
from spnets_gym.scenes.base import Scene
from spnets_gym.scenes.ladle import LadleConfig, LadleScene

__all__ = [
    "PAPER_TRUTHS",
    "IdentifyConfig",
    "IdentifyHistory",
    "LOSS_NAMES",
    "LossName",
    "ObservationNoise",
    "batch_loss",
    "check_parameter_names",
    "expected_loss",
    "identify",
    "identify_jointly",
    "identify_sequence",
    "image_l1",
    "interpolate_poses",
    "l1_state_loss",
    "moment_loss",
    "particle_moments",
    "projection_loss",
    "rollout_frames",
    "soft_projection",
    "steps_per_frame",
    "viscosity_cap_fraction",
]

LossName = Literal["l1", "projection", "moments"]
#: The identification losses, in the order reports list them.
LOSS_NAMES: tuple[str, ...] = ("l1", "projection", "moments")

#: ``progress_fn(row)``: called once per iteration (and once more after the last step) with one metrics row.
ProgressFn = Callable[[dict], None]

#: The paper's 9 sequences: (λ_c, λ_v) ∈ {0.05, 0.1, 0.15} × {30, 60, 90}.
PAPER_TRUTHS: tuple[tuple[float, float], ...] = tuple((c, v) for c in (0.05, 0.1, 0.15) for v in (30.0, 60.0, 90.0))


@dataclass(frozen=True)
class ObservationNoise:
    """Corruption of the *observed* (true) states, drawn afresh every iteration (robustness studies).

    Attributes:
        position_noise: [m] std of Gaussian noise on the observed positions (both losses).
        velocity_noise: [m/s] std of Gaussian noise on the observed velocities (L1 loss).
        drop_fraction: fraction of the observed particles dropped per frame (L1: left out of the mean;
            projection: not drawn into the true image).
        pixel_noise: std of Gaussian noise added to the true soft image (projection loss), then clipped to [0, 1].
    """

    position_noise: float = 0.0
    velocity_noise: float = 0.0
    drop_fraction: float = 0.0
    pixel_noise: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position_noise", "velocity_noise", "pixel_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"ObservationNoise.{name} must be a finite number >= 0, got {value}")
        if not (math.isfinite(self.drop_fraction) and 0.0 <= self.drop_fraction < 1.0):
            raise ValueError(f"ObservationNoise.drop_fraction must lie in [0, 1), got {self.drop_fraction}")

    @property
    def active(self) -> bool:
        return any(getattr(self, name) > 0 for name in ("position_noise", "velocity_noise", "drop_fraction",
                                                          "pixel_noise"))


def check_parameter_names(parameters: Sequence[str]) -> None:
    """Raise ``ValueError`` unless ``parameters`` are distinct :class:`FluidParams` names (at least one)."""
    known = FluidParams.names
    if not parameters or len(set(parameters)) != len(parameters) or any(p not in known for p in parameters):
        raise ValueError(f"parameters must be distinct names from {list(known)}, got {list(parameters)}")


@dataclass(frozen=True)
class IdentifyConfig:
    """One identification study: a model scene, ground-truth sequences, and the optimiser.

    Attributes:
        scene: the model's ladle scene (its physics is the model's fidelity; its fluid fixes the
            parameters that are not identified).
        truth: fidelity and storage of the ground truth (higher than the model's; see :class:`TruthConfig`).
        parameters: names of the identified :class:`FluidParams` (``cohesion``, ``viscosity``,
            ``surface_tension``, ``pressure``).
        truths: one row of true values (in the order of ``parameters``) per sequence.
        sequences: indices into ``truths`` to run (empty: all).
        initial_factor: the initial guess of each parameter is its true value times this factor.
        losses: which losses to run, each on every sequence.
        iterations: Adam steps per run.
        batch_size: frames ``B`` sampled per iteration.
        horizon: model steps ``T`` rolled out from each sampled frame.
        learning_rate: Adam learning rate on ``log λ``.
        velocity_weight: [s] weight of the velocity term of the L1 loss.
        sigma_px: [px] Gaussian std of the soft images.
        noise: corruption of the observations.
        seed: seed of the frame sampling and the noise.
        dtype: the model's floating dtype.
        cache_dir: folder of the cached ground-truth sequences (default: ``sequences/`` under the cache
            root, :func:`spnets_gym.datasets.default_cache_dir`).
    """

    scene: LadleConfig = field(default_factory=LadleConfig)
    truth: TruthConfig = field(default_factory=TruthConfig)
    parameters: tuple[str, ...] = ("cohesion", "viscosity")
    truths: tuple[tuple[float, ...], ...] = PAPER_TRUTHS
    sequences: tuple[int, ...] = ()
    initial_factor: tuple[float, ...] = (1.5, 0.6)
    losses: tuple[LossName, ...] = ("l1", "projection")
    iterations: int = 200
    batch_size: int = 8
    horizon: int = 2
    learning_rate: float = 1e-2
    velocity_weight: float = 1.0
    sigma_px: float = 1.0
    noise: ObservationNoise = field(default_factory=ObservationNoise)
    seed: int = 0
    dtype: Literal["float32", "float64"] = "float32"
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        check_parameter_names(self.parameters)
        width = len(self.parameters)
        if not self.truths or any(len(row) != width for row in self.truths):
            raise ValueError(f"truths must be a non-empty list of rows of {width} values ({list(self.parameters)})")
        if any(not (math.isfinite(v) and v > 0) for row in self.truths for v in row):
            raise ValueError(f"true values must be finite and > 0 (log parameterisation), got {self.truths}")
        if len(self.initial_factor) != width or any(not (math.isfinite(f) and f > 0) for f in self.initial_factor):
            raise ValueError(f"initial_factor must be {width} finite numbers > 0, got {self.initial_factor}")
        if any(not 0 <= i < len(self.truths) for i in self.sequences):
            raise ValueError(f"sequences must index truths (0..{len(self.truths) - 1}), got {self.sequences}")
        if not self.losses or any(loss not in LOSS_NAMES for loss in self.losses):
            raise ValueError(f"losses must be a non-empty list of {' / '.join(map(repr, LOSS_NAMES))}, "
                             f"got {self.losses}")
        if "moments" in self.losses and self.noise.active:
            raise ValueError("the moments loss takes no observation noise: drop 'moments' from losses or the noise")
        for name, low in (("iterations", 0), ("batch_size", 1), ("horizon", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.horizon >= self.truth.frames:
            raise ValueError(f"horizon ({self.horizon}) must be smaller than truth.frames ({self.truth.frames})")
        for name in ("learning_rate", "sigma_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if not (math.isfinite(self.velocity_weight) and self.velocity_weight >= 0):
            raise ValueError(f"velocity_weight must be a finite number >= 0, got {self.velocity_weight}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.scene.episode_steps < 1:  # pragma: no cover - LadleConfig checks it
            raise ValueError("scene.episode_steps must be >= 1")

    @property
    def run_sequences(self) -> tuple[int, ...]:
        """The sequence indices that are run."""
        return self.sequences or tuple(range(len(self.truths)))


# ---------------------------------------------------------------------------------------------- rollouts
def steps_per_frame(scene: Scene, sequence: FluidSequence) -> int:
    """How many model steps of ``scene.timestep`` span one recorded frame interval ``sequence.timestep``.

    Raises:
        ValueError: the frame interval is not a whole number (≥ 1) of model steps.
    """
    ratio = sequence.timestep / scene.timestep
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-6 * ratio:
        raise ValueError(f"the sequence's frame interval ({sequence.timestep:.6g} s) is not a whole number of the "
                         f"model's steps ({scene.timestep:.6g} s): the ratio is {ratio:.6g}")
    return steps


def interpolate_poses(translation: Tensor, rotation: Tensor, next_translation: Tensor, next_rotation: Tensor,
                      fraction: float) -> tuple[Tensor, Tensor]:
    """Poses ``fraction`` ∈ [0, 1] of the way between two recorded poses: translations ``(B, M, 3)`` [m]
    linearly, rotations ``(B, M, 4)`` (unit quaternions) by normalised linear interpolation on the shorter arc."""
    if fraction >= 1.0:
        return next_translation, next_rotation
    sign = torch.where((rotation * next_rotation).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(rotation.dtype)
    blended = torch.lerp(rotation, sign * next_rotation, fraction)
    return torch.lerp(translation, next_translation, fraction), blended / blended.norm(dim=-1, keepdim=True)


def rollout_frames(scene: Scene, sequence: FluidSequence, index: Tensor | np.ndarray | Sequence[int],
                   horizon: int, *, every_frame: bool = False) -> tuple[Tensor, Tensor]:
    """Roll the scene's SPNet ``horizon`` frames from the recorded frames ``index`` ``(B,)`` (differentiable).

    Every batch element starts at its own frame; the object poses of each frame are the recorded ones. A model
    whose time step is a fraction ``1/K`` of the frame interval takes ``K`` steps a frame
    (:func:`steps_per_frame`), the poses between two frames interpolated (:func:`interpolate_poses`).

    Returns:
        Predicted positions and velocities ``horizon`` frames later, ``(B, N, 3)`` [m] and [m/s]; with
        ``every_frame``, those of every frame ``1 … horizon``, ``(horizon, B, N, 3)``.
    """
    index = np.asarray(index, dtype=np.int64)
    if index.size and index.max() + horizon >= sequence.frame_count:
        raise ValueError(f"rollout_frames: frame {int(index.max())} + horizon {horizon} is past the sequence's "
                         f"{sequence.frame_count} frames")
    steps = steps_per_frame(scene, sequence)
    kwargs = {"dtype": scene.dtype, "device": scene.device}
    positions, velocities, translation, rotation = sequence.frames(index, **kwargs)
    if positions.shape[1] == 0:
        raise ValueError("rollout_frames: the sequence has no particles")
    frames_p, frames_v = [], []
    for frame in range(1, horizon + 1):
        _, _, frame_translation, frame_rotation = sequence.frames(index + frame, **kwargs)
        start_translation, start_rotation = translation, rotation
        for step in range(1, steps + 1):
            next_translation, next_rotation = interpolate_poses(start_translation, start_rotation,
                                                                frame_translation, frame_rotation, step / steps)
            positions, velocities = scene.spnet(positions, velocities, next_translation, next_rotation,
                                                previous_translation=translation, previous_rotation=rotation)
            translation, rotation = next_translation, next_rotation
        if every_frame:
            frames_p.append(positions)
            frames_v.append(velocities)
    if every_frame:
        return torch.stack(frames_p), torch.stack(frames_v)
    return positions, velocities


def batch_loss(scene: Scene, sequence: FluidSequence, index: Tensor | np.ndarray | Sequence[int], *,
               loss: LossName, horizon: int = 2, velocity_weight: float = 1.0, sigma_px: float = 1.0,
               noise: ObservationNoise = ObservationNoise(), generator: np.random.Generator | None = None) -> Tensor:
    """The identification loss of one batch of frames ``index`` ``(B,)``, at the scene's current parameters."""
    index = np.asarray(index, dtype=np.int64)
    if loss == "moments":
        if noise.active:
            raise ValueError("the moments loss takes no observation noise (it is a study of the clean truths)")
        pred_p, _ = rollout_frames(scene, sequence, index, horizon, every_frame=True)
        true_p = torch.stack([sequence.frames(index + frame, dtype=scene.dtype, device=scene.device)[0]
                              for frame in range(1, horizon + 1)])
        return moment_loss(pred_p, true_p)
    pred_p, pred_v = rollout_frames(scene, sequence, index, horizon)
    true_p, true_v, _, _ = sequence.frames(index + horizon, dtype=scene.dtype, device=scene.device)
    observed = None
    if noise.active:
        rng = generator if generator is not None else np.random.default_rng()

        def gaussian(shape: tuple[int, ...], std: float) -> Tensor:
            return torch.as_tensor(rng.normal(0.0, std, size=shape), dtype=scene.dtype, device=scene.device)

        if noise.position_noise > 0:
            true_p = true_p + gaussian(tuple(true_p.shape), noise.position_noise)
        if noise.velocity_noise > 0:
            true_v = true_v + gaussian(tuple(true_v.shape), noise.velocity_noise)
        if noise.drop_fraction > 0:
            observed = torch.as_tensor(rng.random(tuple(true_p.shape[:2])) >= noise.drop_fraction, device=scene.device)
    if loss == "l1":
        return l1_state_loss(pred_p, pred_v, true_p, true_v, velocity_weight=velocity_weight, observed=observed)
    if loss == "projection":
        true_images = soft_projection(scene, true_p, sigma_px=sigma_px, visible=observed)
        if noise.pixel_noise > 0:
            image_l1(true_images, true_images)  # the empty-image check, before noise hides it
            true_images = (true_images + gaussian(tuple(true_images.shape), noise.pixel_noise)).clamp(0.0, 1.0)
            return image_l1(soft_projection(scene, pred_p, sigma_px=sigma_px), true_images, check_empty=False)
        return image_l1(soft_projection(scene, pred_p, sigma_px=sigma_px), true_images)
    raise ValueError(f"loss must be one of {list(LOSS_NAMES)}, got {loss!r}")


def expected_loss(scene: Scene, sequence: FluidSequence, frames: np.ndarray | Sequence[int], *, loss: LossName,
                  horizon: int, velocity_weight: float = 1.0, sigma_px: float = 1.0, chunk: int = 16) -> float:
    """The mean of :func:`batch_loss` over every frame of ``frames`` (no sampling, no gradient), at the scene's
    current parameters: the objective a fit's batches estimate. ``chunk`` frames are rolled out together."""
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size == 0:
        raise ValueError("expected_loss: no frames")
    total = 0.0
    with torch.no_grad():
        for part in np.array_split(frames, max(1, len(frames) // max(chunk, 1))):
            total += len(part) * float(batch_loss(scene, sequence, part, loss=loss, horizon=horizon,
                                                  velocity_weight=velocity_weight, sigma_px=sigma_px))
    return total / len(frames)


# ------------------------------------------------------------------------------------------ the optimiser
@dataclass
class IdentifyHistory:
    """One identification run: parameter values per iteration (entry 0 = the initial guess).

    Attributes:
        parameters: names of the identified parameters.
        truth: their true values.
        loss_name: ``"l1"`` or ``"projection"``.
        values: ``(iterations + 1, P)`` parameter values.
        losses: ``(iterations,)`` the sampled batch's loss at each iteration (before its step).
        seconds: wall time of the run [s].
        sequence: index of the sequence in the study's ``truths``.
    """

    parameters: tuple[str, ...]
    truth: tuple[float, ...]
    loss_name: str
    values: np.ndarray
    losses: np.ndarray
    seconds: float
    sequence: int = 0

    @property
    def abs_error(self) -> np.ndarray:
        """``(iterations + 1, P)`` |estimate − truth|."""
        return np.abs(self.values - np.asarray(self.truth))

    @property
    def rel_error(self) -> np.ndarray:
        """``(iterations + 1, P)`` |estimate − truth| / truth."""
        return self.abs_error / np.asarray(self.truth)

    @property
    def final(self) -> dict[str, float]:
        return {name: float(v) for name, v in zip(self.parameters, self.values[-1])}

    def summary(self) -> dict:
        return {"sequence": self.sequence, "loss": self.loss_name, "truth": dict(zip(self.parameters, self.truth)),
                "initial": {n: float(v) for n, v in zip(self.parameters, self.values[0])}, "final": self.final,
                "abs_error": {n: float(v) for n, v in zip(self.parameters, self.abs_error[-1])},
                "rel_error": {n: float(v) for n, v in zip(self.parameters, self.rel_error[-1])},
                "iterations": len(self.losses), "seconds": self.seconds}


def identify_sequence(scene: Scene, sequence: FluidSequence, parameters: Sequence[str], initial: Sequence[float], *,
                      truth: Sequence[float] | None = None, loss: LossName = "l1", iterations: int = 200,
                      batch_size: int = 8, horizon: int = 2, learning_rate: float = 1e-2,
                      velocity_weight: float = 1.0, sigma_px: float = 1.0, noise: ObservationNoise = ObservationNoise(),
                      seed: int = 0, progress: bool = False, sequence_index: int = 0,
                      progress_fn: ProgressFn | None = None,
                      start_frames: Sequence[int] | None = None) -> IdentifyHistory:
    """Fit ``parameters`` of ``scene.spnet.params`` to ``sequence`` with Adam on ``log λ`` (paper D.1).

    Each iteration draws ``batch_size`` frames uniformly from those with ``horizon`` frames after them (or from
    ``start_frames``),
    evaluates :func:`batch_loss`, and steps. The gradient of ``log λ`` is ``λ · ∂L/∂λ`` (chain rule), so
    the physics core keeps its plain ``nn.Parameter``\\ s. The scene's parameters are left at the final
    estimate. :func:`identify_jointly` fits several sequences at once.

    Args:
        scene: the model; its identified parameters must be non-zero when it was built (a zero λ switches
            its term off for good, see :attr:`SPNet.active_terms`).
        sequence: the observed frames (same particle count as the scene for the L1 loss).
        parameters: names of :class:`FluidParams` to identify.
        initial: their initial guesses (> 0).
        truth: their true values, for the history's errors (default: read from ``sequence.fluid``).
        loss: ``"l1"``, ``"projection"`` or ``"moments"``.
        seed: seeds the frame sampling and the observation noise.
        progress: show a progress bar.
        sequence_index: the sequence's index in the study (recorded in the history and the rows).
        start_frames: the frames a batch may start from (default: every frame with ``horizon`` after it).
        progress_fn: called with a row per iteration, ``{"sequence", "loss", "iteration", "batch_loss",
            <parameter>..., "abs_error_<parameter>"...}``: the estimate before that iteration's step and the
            batch loss there; a last row (``iteration == iterations``, ``batch_loss`` NaN) has the final estimate.

    Returns:
        The history: estimates at every iteration, batch losses, wall time.

    Raises:
        ValueError: unknown parameter, non-positive guess, a parameter whose term is off, or bad inputs.
    """
    return identify_jointly(
        scene, [sequence], parameters, initial, truths=None if truth is None else [truth], loss=loss,
        iterations=iterations, batch_size=batch_size, horizon=horizon, learning_rate=learning_rate,
        velocity_weight=velocity_weight, sigma_px=sigma_px, noise=noise, seed=seed, progress=progress,
        sequence_indices=[sequence_index], progress_fn=progress_fn,
        start_frames=None if start_frames is None else [start_frames])[0]


def identify_jointly(scene: Scene, sequences: Sequence[FluidSequence], parameters: Sequence[str],
                     initial: Sequence[float], *, shared: Sequence[str] = (),
                     truths: Sequence[Sequence[float]] | None = None, loss: LossName = "l1", iterations: int = 200,
                     batch_size: int = 8, horizon: int = 2, learning_rate: float = 1e-2,
                     velocity_weight: float = 1.0, sigma_px: float = 1.0,
                     noise: ObservationNoise = ObservationNoise(), seed: int = 0, progress: bool = False,
                     sequence_indices: Sequence[int] | None = None, progress_fn: ProgressFn | None = None,
                     start_frames: Sequence[Sequence[int] | None] | None = None) -> list[IdentifyHistory]:
    """Fit ``parameters`` to several sequences of one scene at once: the ``shared`` ones take one value for
    every sequence, the others one value per sequence (e.g. the same liquid's pressure and cohesion at several
    viscosities, one λ_v each).

    The objective is the mean over the sequences of :func:`batch_loss`; each iteration draws a batch of
    ``batch_size`` frames from every sequence (in order), backpropagates each sequence's loss at its own
    parameter values, and takes one Adam step on the logarithms of all the values. With one sequence and
    nothing shared this is :func:`identify_sequence` (the same draws, the same steps).

    Args:
        scene: the model of every sequence (its parameters are set to each sequence's values in turn and left
            at the last sequence's final estimate).
        sequences: the observed frames, one sequence per truth.
        parameters, initial: the identified :class:`FluidParams` and their initial guesses (> 0; every
            sequence starts from the same values).
        shared: the names of ``parameters`` that all sequences share.
        truths: per sequence, the true values of ``parameters`` for the histories' errors (default: read
            from each ``sequence.fluid``).
        start_frames: per sequence, the frames a batch may start from (``None``: every frame with ``horizon``
            after it).
        sequence_indices: each sequence's index in the study (default ``0, 1, …``).
        loss, iterations, batch_size, horizon, learning_rate, velocity_weight, sigma_px, noise, seed, progress,
            progress_fn: as :func:`identify_sequence` (one row per sequence and iteration).

    Returns:
        One history per sequence, in ``parameters`` order (the shared values are the same in each); each
        history's ``seconds`` is the whole fit's wall time.

    Raises:
        ValueError: unknown or inactive parameter, a shared name not in ``parameters``, non-positive guess,
            or bad inputs.
    """
    params = scene.spnet.params
    names = tuple(parameters)
    for name in names:
        if name not in FluidParams.names:
            raise ValueError(f"unknown parameter {name!r}; expected one of {list(FluidParams.names)}")
        if name not in scene.spnet.active_terms:
            raise ValueError(f"parameter {name!r} is not active in the scene's SPNet (its term is switched off or it "
                             "was 0 when the scene was built); build the scene with a non-zero initial value")
    if any(name not in names for name in shared) or len(set(shared)) != len(shared):
        raise ValueError(f"shared must be distinct names of parameters {list(names)}, got {list(shared)}")
    if len(initial) != len(names) or any(not (math.isfinite(v) and v > 0) for v in initial):
        raise ValueError(f"initial must be {len(names)} finite values > 0, got {list(initial)}")
    if loss not in LOSS_NAMES:
        raise ValueError(f"loss must be one of {list(LOSS_NAMES)}, got {loss!r}")
    count = len(sequences)
    if count == 0:
        raise ValueError("identify_jointly: no sequences")
    indices = list(range(count)) if sequence_indices is None else list(sequence_indices)
    starts = [None] * count if start_frames is None else list(start_frames)
    if len(indices) != count or len(starts) != count or (truths is not None and len(truths) != count):
        raise ValueError(f"sequence_indices, start_frames and truths must have one entry per sequence ({count})")
    candidates = []
    for sequence, frames in zip(sequences, starts):
        if sequence.frame_count <= horizon:
            raise ValueError(f"the sequence has {sequence.frame_count} frames, too few for horizon {horizon}")
        if frames is None:
            candidates.append(np.arange(sequence.frame_count - horizon))
            continue
        frames = np.asarray(frames, dtype=np.int64)
        if frames.size == 0 or frames.min() < 0 or frames.max() >= sequence.frame_count - horizon:
            raise ValueError(f"start_frames must be a non-empty list of frames in [0, "
                             f"{sequence.frame_count - horizon}), got {frames.tolist()[:10]}")
        candidates.append(frames)
    truth_rows = [tuple(float(getattr(s.fluid, n)) for n in names) for s in sequences] if truths is None \
        else [tuple(map(float, row)) for row in truths]
    # The optimised vector: the shared values, then each sequence's own values; slots[i][p] indexes it.
    own = [n for n in names if n not in shared]
    slot_of_shared = {n: k for k, n in enumerate(shared)}
    slots = [[slot_of_shared[n] if n in slot_of_shared else len(shared) + i * len(own) + own.index(n)
              for n in names] for i in range(count)]
    start = dict(zip(names, map(float, initial)))
    vector = [start[n] for n in shared] + [start[n] for _ in range(count) for n in own]
    log_values = nn.Parameter(torch.log(torch.tensor(vector, dtype=torch.float64)))
    optimizer = torch.optim.Adam([log_values], lr=learning_rate)
    rng = np.random.default_rng(seed)

    def current(i: int) -> np.ndarray:
        return log_values.detach().exp().numpy()[slots[i]].copy()

    values = [[current(i)] for i in range(count)]
    losses: list[list[float]] = [[] for _ in range(count)]
    started = time.perf_counter()
    label = f"seq {indices[0]}" if count == 1 else f"{count} seqs"
    bar = tqdm(range(iterations), desc=f"identify {label} {loss}", disable=not progress, unit="it", leave=False)
    for _ in bar:
        grad = torch.zeros_like(log_values, dtype=torch.float64)
        for i, sequence in enumerate(sequences):
            with torch.no_grad():
                for name, value in zip(names, log_values.exp()[slots[i]]):
                    getattr(params, name).copy_(value)
            params.zero_grad(set_to_none=True)
            index = candidates[i][rng.integers(0, len(candidates[i]), size=batch_size)]
            value = batch_loss(scene, sequence, index, loss=loss, horizon=horizon, velocity_weight=velocity_weight,
                               sigma_px=sigma_px, noise=noise, generator=rng)
            value.backward()
            grads = [getattr(params, n).grad for n in names]
            g = torch.stack([x.detach().double().cpu() if x is not None else torch.zeros((), dtype=torch.float64)
                             for x in grads])
            if not bool(torch.isfinite(g).all()):
                raise ValueError(f"non-finite gradient {g.tolist()} at "
                                 f"{dict(zip(names, values[i][-1].tolist()))} (sequence {indices[i]})")
            grad.index_add_(0, torch.tensor(slots[i]), g / count)
            losses[i].append(float(value.detach()))
            if progress_fn is not None:
                progress_fn(_row(indices[i], loss, len(losses[i]) - 1, losses[i][-1], names, values[i][-1],
                                 truth_rows[i]))
        optimizer.zero_grad(set_to_none=True)
        log_values.grad = grad * log_values.detach().exp()
        optimizer.step()
        for i in range(count):
            values[i].append(current(i))
        bar.set_postfix({n: f"{v:.4g}" for n, v in zip(names, values[-1][-1])})
    seconds = time.perf_counter() - started
    for i in range(count):
        if progress_fn is not None:
            progress_fn(_row(indices[i], loss, len(losses[i]), math.nan, names, values[i][-1], truth_rows[i]))
    with torch.no_grad():
        for name, value in zip(names, log_values.exp()[slots[-1]]):
            getattr(params, name).copy_(value)
    params.zero_grad(set_to_none=True)
    return [IdentifyHistory(names, truth_rows[i], loss, np.stack(values[i]), np.asarray(losses[i]), seconds,
                            indices[i]) for i in range(count)]


def _row(sequence: int, loss: str, iteration: int, batch_loss: float, names: Sequence[str], values: np.ndarray,
         truth: Sequence[float]) -> dict:
    row = {"sequence": sequence, "loss": loss, "iteration": iteration, "batch_loss": batch_loss}
    row.update({name: float(v) for name, v in zip(names, values)})
    row.update({f"abs_error_{name}": abs(float(v) - t) for name, v, t in zip(names, values, truth)})
    return row


def _truth_fluid(config: IdentifyConfig, row: Sequence[float]):
    return replace(config.scene.fluid, **dict(zip(config.parameters, map(float, row))))


def identify(config: IdentifyConfig, *, device: str = "cpu", progress: bool = False,
             progress_fn: ProgressFn | None = None) -> list[IdentifyHistory]:
    """Run ``config``: every selected sequence (generated and cached on demand) × every loss.

    The model scene is built once per (sequence, loss) with the identified parameters at their initial
    guesses (so that their terms are active) and the others from ``config.scene.fluid``.

    Args:
        device: torch device of the model and the truth simulation.
        progress: show progress bars.
        progress_fn: receives every run's rows (see :func:`identify_sequence`).

    Returns:
        One history per (sequence, loss), sequences in order, then losses in ``config.losses`` order.
    """
    dtype = getattr(torch, config.dtype)
    truth_scene = LadleScene(config.scene, dtype=dtype, device=device)
    histories = []
    for seq in config.run_sequences:
        row = config.truths[seq]
        sequence = load_or_generate(truth_scene, _truth_fluid(config, row), config.truth, cache_dir=config.cache_dir,
                                    progress=progress)
        initial = [v * f for v, f in zip(row, config.initial_factor)]
        for loss in config.losses:
            model_config = replace(config.scene, fluid=_truth_fluid(config, initial))
            scene = LadleScene(model_config, dtype=dtype, device=device)
            histories.append(identify_sequence(
                scene, sequence, config.parameters, initial, truth=row, loss=loss, iterations=config.iterations,
                batch_size=config.batch_size, horizon=config.horizon, learning_rate=config.learning_rate,
                velocity_weight=config.velocity_weight, sigma_px=config.sigma_px, noise=config.noise,
                seed=config.seed + 1000 * seq, progress=progress, sequence_index=seq, progress_fn=progress_fn))
    return histories


def viscosity_cap_fraction(scene: Scene, positions: Tensor, viscosity: float) -> float:
    """Fraction of particles ``(B, N, 3)`` [m] whose viscosity blend factor ``Δt λ_v Σ_{j≠i} W_ρ / ρ₀`` exceeds
    the scene's ``viscosity_limit`` (there ``∂/∂λ_v`` is zero: the cap, not λ_v, sets the blend)."""
    limit = scene.spnet.config.viscosity_limit
    if limit is None:
        return 0.0
    h = scene.spnet.config.smoothing_radius
    with torch.no_grad():
        rho = scene.spnet.density(positions)  # self included, walls excluded: the viscosity's weight sum + W(0)
        others = rho - spiky(torch.zeros((), dtype=rho.dtype), h)
        alpha = scene.timestep * viscosity * others / scene.spnet.rest_density
        return float((alpha > limit).to(torch.float64).mean())
