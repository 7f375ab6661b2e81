"""Ground-truth fluid sequences for parameter identification (paper §5.1, appendix D.1).

The paper recorded its sequences with FleX, which is not available here. They are generated with
spnets-gym itself at a *higher fidelity* than the model that is fitted to them (more solver iterations,
optionally sub-stepped time, float64), so that the fit is not an inverse crime: the model cannot
reproduce the data exactly at any parameter value. See ``docs/identify.md`` for what that costs.

A :class:`FluidSequence` holds ``F`` recorded frames of one scene: particle positions and velocities
and the object poses at every frame. Sequences are generated on demand by :func:`load_or_generate`
and cached as ``<scene>-<key>.npz`` files, keyed by a hash of everything that determines them, in
``sequences/`` under the cache root of :mod:`spnets_gym.cache` (``$SPNETS_GYM_CACHE``, default
``~/.cache/spnets_gym``). A truncated or unreadable cache file is regenerated.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from spnets_gym import cache
from spnets_gym.cache import UNREADABLE_CACHE_ERRORS, save_npz_atomic
from spnets_gym.config import require_integers, to_dict
from spnets_gym.physics.pbf import FluidConfig, FluidParams, SPNet
from spnets_gym.scenes.base import Scene

__all__ = [
    "FluidSequence",
    "TruthConfig",
    "cached_sequence",
    "default_cache_dir",
    "generate_sequence",
    "load_or_generate",
    "sequence_key",
]

#: Bump when the generator changes in a way that changes its output (invalidates the cache).
_GENERATOR_VERSION = 2  # 2: the truth's initial state and poses are computed in the truth's dtype


@dataclass(frozen=True)
class TruthConfig:
    """How the ground truth is simulated and stored.

    Attributes:
        frames: recorded frames ``F`` (frame 0 is the initial state; ``F − 1`` model steps follow).
        iterations: solver passes per step of the truth simulator (the model uses the scene's value).
        substeps: the truth advances ``substeps`` steps of ``Δt / substeps`` per recorded frame.
            The default truth (3 passes at Δt/2) is finer than the model (3 passes at Δt); see
            ``docs/identify.md`` for what either kind of higher fidelity does to the fitted λ.
        dtype: floating dtype of the truth simulation.
        storage_dtype: dtype of the stored positions and velocities. ``float16`` halves the file but
            rounds coordinates of 0.125–0.5 m by up to 0.06–0.12 mm and speeds of 1–2 m/s by up to
            0.5 mm/s; ``float32`` (default) keeps rounding far below what one step of λ changes.
        seed: seed of the initial lattice jitter.
    """

    frames: int = 620
    iterations: int = 3
    substeps: int = 2
    dtype: Literal["float32", "float64"] = "float64"
    storage_dtype: Literal["float16", "float32"] = "float32"
    seed: int = 0

    def __post_init__(self) -> None:
        require_integers(self, ("frames",), minimum=2)
        require_integers(self, ("iterations", "substeps"), minimum=1)
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"TruthConfig.dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.storage_dtype not in ("float16", "float32"):
            raise ValueError(f"TruthConfig.storage_dtype must be 'float16' or 'float32', got {self.storage_dtype!r}")


@dataclass(frozen=True)
class FluidSequence:
    """``F`` recorded frames of one scene (numpy arrays, SI units).

    Attributes:
        positions: ``(F, N, 3)`` [m] particle positions.
        velocities: ``(F, N, 3)`` [m/s] particle velocities.
        translation: ``(F, M, 3)`` [m] object positions.
        rotation: ``(F, M, 4)`` object orientations (quaternions w, x, y, z).
        fluid: the fluid parameters the sequence was generated with (the truth).
        timestep: ``Δt`` [s] between frames.
        key: the cache key (hash of the generating configuration).
        solver: JSON describing the solver that made the sequence when it is not this project's
            (:mod:`spnets_gym.splishsplash`; ``fluid`` is then the model scene's, not the truth's); ``""``
            for :func:`generate_sequence`.
    """

    positions: np.ndarray
    velocities: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray
    fluid: FluidConfig
    timestep: float
    key: str = ""
    solver: str = ""

    @property
    def frame_count(self) -> int:
        return int(self.positions.shape[0])

    @property
    def particle_count(self) -> int:
        return int(self.positions.shape[1])

    def frames(self, index: Tensor | np.ndarray | list[int], *, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Frames ``index`` ``(B,)`` as tensors: positions, velocities ``(B, N, 3)``, poses ``(B, M, 3|4)``."""
        index = np.asarray(index.cpu() if isinstance(index, Tensor) else index, dtype=np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.frame_count):
            raise ValueError(f"frame index out of range [0, {self.frame_count}): {index.tolist()}")
        return tuple(torch.as_tensor(np.asarray(a[index], dtype=np.float64), dtype=dtype, device=device)
                     for a in (self.positions, self.velocities, self.translation, self.rotation))  # type: ignore[return-value]

    def save(self, path: str | Path) -> None:
        """Write the sequence as an uncompressed ``.npz`` (atomic: a reader sees the old file or the whole new one)."""
        save_npz_atomic(path, positions=self.positions, velocities=self.velocities, translation=self.translation,
                        rotation=self.rotation, fluid=json.dumps(to_dict(self.fluid)), timestep=self.timestep,
                        key=self.key, solver=self.solver)

    @classmethod
    def load(cls, path: str | Path) -> FluidSequence:
        """Read a sequence written by :meth:`save`."""
        with np.load(Path(path)) as data:
            return cls(positions=data["positions"], velocities=data["velocities"], translation=data["translation"],
                       rotation=data["rotation"], fluid=FluidConfig(**json.loads(str(data["fluid"]))),
                       timestep=float(data["timestep"]), key=str(data["key"]),
                       solver=str(data["solver"]) if "solver" in data.files else "")


def sequence_key(scene: Scene, fluid: FluidConfig, truth: TruthConfig) -> str:
    """Hash (hex, 16 digits) of everything that determines a generated sequence."""
    blob = json.dumps({"scene": scene.name, "config": to_dict(replace(scene.config, fluid=fluid)),
                       "truth": to_dict(truth), "version": _GENERATOR_VERSION}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def generate_sequence(scene: Scene, fluid: FluidConfig | Mapping[str, float], truth: TruthConfig = TruthConfig(), *,
                      progress: bool = False) -> FluidSequence:
    """Simulate a ground-truth sequence of ``scene`` with parameters ``fluid`` at the fidelity ``truth``.

    The scene supplies the initial state (jitter seeded by ``truth.seed``), the object poses at any time,
    and its physics settings; the truth simulator replaces ``iterations`` and ``timestep`` (``Δt /
    substeps``). Poses are evaluated at the sub-step times, so scripted objects follow the same path.

    Args:
        scene: a scene without controls (``control_dim == 0``), e.g. the ladle.
        fluid: the true fluid parameters (a :class:`FluidConfig` or a mapping of its fields).
        truth: fidelity and storage of the truth.
        progress: show a progress bar.

    Raises:
        ValueError: the scene has controls, or the simulation produced non-finite values.
    """
    if scene.control_dim != 0:
        raise ValueError(f"generate_sequence: scene {scene.name!r} has {scene.control_dim} controls; only scenes "
                         "without controls (scripted objects) are supported")
    fluid = fluid if isinstance(fluid, FluidConfig) else FluidConfig(**dict(fluid))
    dtype = getattr(torch, truth.dtype)
    dt = scene.timestep
    physics = replace(scene.spnet.config, iterations=truth.iterations, timestep=dt / truth.substeps)
    # The initial state, the poses and the SDFs come from a scene in the truth's dtype, so that the truth
    # does not depend on the dtype of the model that asks for it (the cache key does not hold it).
    source = scene if scene.dtype == dtype else type(scene)(scene.config, device=scene.device, dtype=dtype)
    # Copies: moving the SDFs to the truth's dtype must not change the scene's own.
    sdfs = copy.deepcopy([obj.sdf for obj in source.objects])
    net = SPNet(physics, FluidParams.from_config(fluid, dtype=dtype, device=scene.device), sdfs=sdfs)
    net = net.to(device=scene.device, dtype=dtype)
    state = source.initial_state(1, generator=torch.Generator().manual_seed(truth.seed))
    controlled = state.controlled.to(dtype)
    positions = state.positions.to(dtype)
    velocities = state.velocities.to(dtype)

    def poses(time: float) -> tuple[Tensor, Tensor]:
        translation, rotation = source.object_poses(controlled, time, state.variation)
        return translation.to(dtype), rotation.to(dtype)

    store = np.dtype(truth.storage_dtype)
    count, objects = positions.shape[1], len(scene.objects)
    out_p = np.empty((truth.frames, count, 3), dtype=store)
    out_v = np.empty((truth.frames, count, 3), dtype=store)
    out_t = np.empty((truth.frames, objects, 3), dtype=np.float64)
    out_r = np.empty((truth.frames, objects, 4), dtype=np.float64)
    translation, rotation = poses(0.0)

    def record(frame: int) -> None:
        out_p[frame] = positions[0].cpu().numpy()
        out_v[frame] = velocities[0].cpu().numpy()
        out_t[frame] = translation[0].cpu().numpy()
        out_r[frame] = rotation[0].cpu().numpy()

    record(0)
    with torch.no_grad():
        for frame in tqdm(range(1, truth.frames), desc=f"truth {scene.name}", disable=not progress, unit="frame"):
            for sub in range(1, truth.substeps + 1):
                new_translation, new_rotation = poses((frame - 1 + sub / truth.substeps) * dt)
                positions, velocities = net(positions, velocities, new_translation, new_rotation,
                                            previous_translation=translation, previous_rotation=rotation)
                translation, rotation = new_translation, new_rotation
            if not bool(torch.isfinite(positions).all() and torch.isfinite(velocities).all()):
                raise ValueError(f"generate_sequence: non-finite state at frame {frame} with {fluid}")
            record(frame)
    sequence = FluidSequence(out_p, out_v, out_t, out_r, fluid, dt, key=sequence_key(scene, fluid, truth))
    if not (math.isfinite(float(np.abs(out_p).max())) and math.isfinite(float(np.abs(out_v).max()))):
        raise ValueError("generate_sequence: the stored sequence overflows its storage dtype")
    return sequence


def default_cache_dir() -> Path:
    """Folder of the cached sequences: ``sequences/`` under :func:`spnets_gym.cache.cache_root`."""
    return cache.cache_dir("sequences")


def load_or_generate(scene: Scene, fluid: FluidConfig | Mapping[str, float], truth: TruthConfig = TruthConfig(), *,
                     cache_dir: str | Path | None = None, use_cache: bool = True,
                     progress: bool = False) -> FluidSequence:
    """The cached sequence for ``(scene, fluid, truth)``, generated (and cached) if missing or unreadable.

    Args:
        cache_dir: folder of the ``<scene>-<key>.npz`` files (default: :func:`default_cache_dir`).
        use_cache: ``False`` always generates and writes nothing.
        progress: show a progress bar while generating.
    """
    fluid = fluid if isinstance(fluid, FluidConfig) else FluidConfig(**dict(fluid))
    if not use_cache:
        return generate_sequence(scene, fluid, truth, progress=progress)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    path = folder / f"{scene.name}-{sequence_key(scene, fluid, truth)}.npz"
    return cached_sequence(path, lambda: generate_sequence(scene, fluid, truth, progress=progress))


def cached_sequence(path: str | Path, make: Callable[[], FluidSequence]) -> FluidSequence:
    """The sequence cached at ``path``, else ``make()``'s, saved there (an unreadable file is made again)."""
    path = Path(path)
    if path.is_file():
        try:
            return FluidSequence.load(path)
        except UNREADABLE_CACHE_ERRORS:  # truncated or foreign: regenerate (the atomic save replaces it)
            pass
    sequence = make()
    sequence.save(path)
    return sequence
