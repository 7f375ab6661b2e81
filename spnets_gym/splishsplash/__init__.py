"""Ground truth from a solver that is not ours: SPlisHSPlasH, through ``pysplishsplash`` (the ``identify`` extra).

The paper identified SPNets' parameters from liquid simulated by another position-based code (FleX). This
module records the same kind of data from SPlisHSPlasH (Bender et al.): any scene without controls (the
ladle's scripted scoop and pour, a dam break in its tank) is rebuilt there — its objects from their meshes as
volume-map boundaries (Bender 2019), the scripted ones animated along the scene's own poses, the liquid started as
SPlisHSPlasH's own lattice filling the box of the scene's initial liquid — and simulated with SPlisHSPlasH's
pressure solver (DFSPH by default), its physical viscosity (Weiler 2018, a kinematic viscosity ν in m²/s) and its
surface tension (Akinci 2013), at a fixed time step of ``Δt / substeps``. The result is a
:class:`~spnets_gym.datasets.FluidSequence` like those of :func:`spnets_gym.datasets.generate_sequence`, cached
on disk the same way (:func:`load_or_simulate`, through :func:`spnets_gym.datasets.cached_sequence`).

SPlisHSPlasH runs in a child process (:mod:`spnets_gym.splishsplash._worker`): ``pysplishsplash`` 2.19's wheel
bundles a ``libGLdispatch`` that clashes with the system's OpenGL libraries and crashes the interpreter on
import, which the system ``libGLdispatch.so.0`` preloaded avoids (:func:`worker_environment`); a crash there
is an error here, not a lost session. Install with ``pip install 'spnets-gym[identify]'``.
"""

from __future__ import annotations

import collections
import hashlib
import importlib.metadata
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from spnets_gym.config import require_integers, require_numbers, to_dict
from spnets_gym.datasets import FluidSequence, cached_sequence, default_cache_dir
from spnets_gym.scenes.base import Scene

__all__ = [
    "INSTALL_HINT",
    "SplishConfig",
    "SplishUnavailable",
    "load_or_simulate",
    "pose_schedule",
    "simulate_scene",
    "splishsplash_import_error",
    "splishsplash_missing",
    "splishsplash_sequence_key",
    "worker_environment",
]

#: What to run to get the solver.
INSTALL_HINT = "pip install 'spnets-gym[identify]' (or: pip install pysplishsplash)"

#: Environment variable naming the library to preload into the solver's process ("" preloads nothing).
PRELOAD_ENV_VAR = "SPNETS_GYM_SPLISH_PRELOAD"

#: Bump when the scene translation changes what is simulated (invalidates the cache).
_TRANSLATOR_VERSION = 2  # 2: SPlisHSPlasH's own starting lattice, 8 sub-steps

# SPlisHSPlasH's method indices in a scene file and the names its build must give them (checked by the worker).
_PRESSURE_SOLVERS = {"dfsph": 4, "pbf": 2}
_VISCOSITY_METHODS = {"none": (0, "None"), "standard": (1, "Standard viscosity"),
                      "weiler2018": (6, "Weiler et al. 2018")}
_SURFACE_TENSION_METHODS = {"none": (0, "None"), "akinci2013": (2, "Akinci et al. 2013")}


class SplishUnavailable(RuntimeError):
    """SPlisHSPlasH is not installed, or its process could not run."""


@dataclass(frozen=True)
class SplishConfig:
    """How SPlisHSPlasH simulates a scene (its own models; SI units).

    Attributes:
        frames: recorded frames ``F`` at the scene's ``Δt`` (frame 0 is the initial state).
        substeps: solver steps of ``Δt / substeps`` per frame (fixed; no CFL adaptation).
        pressure_solver: ``"dfsph"`` (divergence-free SPH, Bender & Koschier 2015) or ``"pbf"``.
        max_density_error: [%] the pressure solver's tolerance on the average density error.
        max_iterations: the pressure solver's iteration cap per step.
        viscosity_method: ``"weiler2018"`` (implicit, Weiler et al. 2018), ``"standard"`` (explicit) or ``"none"``.
        viscosity: [m²/s] kinematic viscosity ν (water: 1e-6; honey ~1e-2).
        surface_tension_method: ``"akinci2013"`` (cohesion and curvature, Akinci et al. 2013) or ``"none"``.
        surface_tension: Akinci's coefficient γ (dimensionless in SPlisHSPlasH's units).
        settle_frames: frames (>= 1) simulated before frame 0, the objects held at their first pose: a lattice
            is not a resting liquid, so it settles first and frame 0 is SPlisHSPlasH's liquid at rest.
        boundary_offset: [m] how far each volume-map boundary is pulled back into its solid (SPlisHSPlasH's
            ``mapThickness = −offset``; ``None``: the particle radius). Measured here: SPlisHSPlasH's volume maps
            hold resting fluid particles about 1.5 diameters off a surface, the SPNet half a diameter; pulling
            the boundary back by a radius leaves them a diameter off and keeps 1 cm walls solid (a whole
            diameter lets the liquid through them).
        map_cell: [m] cell size of the boundaries' volume maps (``None``: the particle radius).
        timeout_s: [s] wall-clock limit of one simulation.
    """

    frames: int = 620
    substeps: int = 8
    pressure_solver: Literal["dfsph", "pbf"] = "dfsph"
    max_density_error: float = 0.05
    max_iterations: int = 100
    viscosity_method: Literal["weiler2018", "standard", "none"] = "weiler2018"
    viscosity: float = 0.01
    surface_tension_method: Literal["akinci2013", "none"] = "akinci2013"
    surface_tension: float = 0.2
    settle_frames: int = 1
    boundary_offset: float | None = None
    map_cell: float | None = None
    timeout_s: float = 1800.0

    def __post_init__(self) -> None:
        require_integers(self, ("frames",), minimum=2)
        require_integers(self, ("substeps", "max_iterations"), minimum=1)
        require_integers(self, ("settle_frames",), minimum=1)
        require_numbers(self, ("max_density_error", "timeout_s"), minimum=0.0, strict=True)
        require_numbers(self, ("viscosity", "surface_tension"), minimum=0.0)
        for name, known in (("pressure_solver", _PRESSURE_SOLVERS), ("viscosity_method", _VISCOSITY_METHODS),
                            ("surface_tension_method", _SURFACE_TENSION_METHODS)):
            if getattr(self, name) not in known:
                raise ValueError(f"SplishConfig.{name} must be one of {sorted(known)}, got {getattr(self, name)!r}")
        if self.map_cell is not None:
            require_numbers(self, ("map_cell",), minimum=0.0, strict=True)
        if self.boundary_offset is not None:
            require_numbers(self, ("boundary_offset",), minimum=0.0)


# ------------------------------------------------------------------------------------------ availability
def splishsplash_missing() -> str | None:
    """Why SPlisHSPlasH cannot be used here (``None``: ``pysplishsplash`` is installed).

    Only looks for the package: importing it in this process could crash it (see the module's docs).
    """
    if importlib.util.find_spec("pysplishsplash") is None:
        return f"pysplishsplash (SPlisHSPlasH's Python bindings) is not installed: {INSTALL_HINT}"
    return None


def splishsplash_import_error(timeout_s: float = 120.0) -> str | None:
    """Why ``pysplishsplash`` cannot be imported in the solver's process (``None``: it can).

    Tries the import in a child process with :func:`worker_environment` (a crash there is a reason, not a
    crash here); used by the tests to skip with that reason on a machine where the wheel does not load.
    """
    missing = splishsplash_missing()
    if missing:
        return missing
    try:
        result = subprocess.run([sys.executable, "-c", "import pysplishsplash"], env=worker_environment(),
                                capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"importing pysplishsplash took more than {timeout_s} s"
    if result.returncode != 0:
        return (f"importing pysplishsplash failed (exit status {result.returncode}; "
                f"${PRELOAD_ENV_VAR} names a library to preload): {result.stderr.strip()[-500:]}")
    return None


def _system_gl_dispatch() -> str | None:
    for folder in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib"):
        path = Path(folder) / "libGLdispatch.so.0"
        if path.is_file():
            return str(path)
    return None


def worker_environment() -> dict[str, str]:
    """The environment of the solver's process: this one, plus ``LD_PRELOAD`` of the system ``libGLdispatch.so.0``.

    ``pysplishsplash`` 2.19's wheel bundles its own ``libGLdispatch``; against a system ``libGLX`` the import
    then segfaults. Preloading the system's copy makes both use one. ``$SPNETS_GYM_SPLISH_PRELOAD`` names
    another library to preload, or, empty, none.
    """
    env = dict(os.environ)
    preload = os.environ.get(PRELOAD_ENV_VAR)
    preload = _system_gl_dispatch() if preload is None else preload
    if preload:
        env["LD_PRELOAD"] = ":".join(p for p in (preload, env.get("LD_PRELOAD", "")) if p)
    env.setdefault("OMP_NUM_THREADS", str(torch.get_num_threads()))
    return env


# --------------------------------------------------------------------------------------- the translation
def _quaternion_log_rate(q0: np.ndarray, q1: np.ndarray, dt: float) -> np.ndarray:
    """Angular velocity ``(..., 3)`` [rad/s] turning ``q0`` into ``q1`` (w, x, y, z) in ``dt`` (world frame)."""
    w0, v0 = q0[..., :1], -q0[..., 1:]  # conj(q0)
    w1, v1 = q1[..., :1], q1[..., 1:]
    w = w1 * w0 - (v1 * v0).sum(-1, keepdims=True)
    v = w1 * v0 + w0 * v1 + np.cross(v1, v0)
    v = np.where(w < 0, -v, v)  # the short way round
    w = np.abs(w)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(norm, w)
    axis = np.divide(v, norm, out=np.zeros_like(v), where=norm > 1e-12)
    return axis * angle / dt


def pose_schedule(scene: Scene, config: SplishConfig, controlled: torch.Tensor,
                  variation: dict | None = None) -> dict[str, np.ndarray]:
    """The objects' poses at every sub-step ``k = 0..K`` (``K = (F − 1) · substeps``) and the motion into each.

    Returns:
        ``translation`` ``(K+1, M, 3)`` [m], ``rotation`` ``(K+1, M, 4)`` (w, x, y, z), ``velocity`` and
        ``angular_velocity`` ``(K+1, M, 3)`` [m/s, rad/s] from sub-step ``k − 1`` to ``k`` (zero at ``k = 0``).
    """
    dt = scene.timestep / config.substeps
    steps = (config.frames - 1) * config.substeps
    translation, rotation = [], []
    for k in range(steps + 1):
        t, q = scene.object_poses(controlled, k * dt, variation or {})
        translation.append(t[0].double().cpu().numpy())
        rotation.append(q[0].double().cpu().numpy())
    translation, rotation = np.stack(translation), np.stack(rotation)
    velocity = np.zeros_like(translation)
    angular = np.zeros_like(translation)
    velocity[1:] = (translation[1:] - translation[:-1]) / dt
    angular[1:] = _quaternion_log_rate(rotation[:-1], rotation[1:], dt)
    return {"translation": translation, "rotation": rotation, "velocity": velocity, "angular_velocity": angular}


def _axis_angle(q: np.ndarray) -> tuple[list[float], float]:
    w, v = float(q[0]), np.asarray(q[1:], dtype=np.float64)
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        return [1.0, 0.0, 0.0], 0.0
    return (v / norm).tolist(), 2.0 * math.atan2(norm, w)


def _starting_block(scene: Scene) -> tuple[dict, int]:
    """SPlisHSPlasH's fluid block for the scene's initial liquid, and the particles it makes.

    The scene's liquid must be a full lattice filling a box (the ladle's tank is): SPlisHSPlasH fills the same
    box with its own lattice, which is at rest there (the scene's lattice, half a spacing off the walls, is not:
    SPlisHSPlasH's walls act further out, see :attr:`SplishConfig.boundary_offset`, and starting from it blows
    the liquid apart). SPlisHSPlasH puts ``round(L / d) − 1`` particles along a side of length ``L``, one fewer
    than the scene's ``L / d``: the same space holds fewer particles, a spacing's gap at every face.
    """
    points = scene.rest_liquid.double().cpu().numpy()
    spacing = scene.config.particle_spacing
    lower, upper = points.min(axis=0) - 0.5 * spacing, points.max(axis=0) + 0.5 * spacing
    sides = np.rint((upper - lower) / spacing).astype(int)
    if int(np.prod(sides)) != points.shape[0]:
        raise ValueError(f"simulate_scene: scene {scene.name!r}'s initial liquid ({points.shape[0]} particles) does "
                         f"not fill its bounding box ({' x '.join(map(str, sides))} lattice sites); SPlisHSPlasH "
                         "starts from a box of liquid")
    if (sides < 3).any():
        raise ValueError(f"simulate_scene: the initial liquid is {' x '.join(map(str, sides))} particles; "
                         "SPlisHSPlasH needs at least 3 along every side (it places one fewer, and drops a block "
                         "one particle thin)")
    return {"id": "Fluid", "denseMode": 0, "start": lower.tolist(), "end": upper.tolist()}, int(np.prod(sides - 1))


def _scene_description(scene: Scene, config: SplishConfig, schedule: dict[str, np.ndarray],
                       folder: Path) -> tuple[dict, list[int], int]:
    """SPlisHSPlasH's scene file for ``scene`` (meshes written to ``folder``), the animated bodies' indices and
    the particle count."""
    radius = 0.5 * scene.config.particle_spacing
    cell = config.map_cell or radius
    offset = radius if config.boundary_offset is None else config.boundary_offset
    animated = [m for m in range(schedule["translation"].shape[1])
                if np.ptp(schedule["translation"][:, m], axis=0).max() > 0
                or np.ptp(schedule["rotation"][:, m], axis=0).max() > 0]
    bodies = []
    for m, obj in enumerate(scene.objects):
        mesh_path = folder / f"object{m}_{obj.name}.obj"
        obj.mesh.export(mesh_path)
        extent = np.asarray(obj.mesh.extents, dtype=np.float64) + 8 * radius
        axis, angle = _axis_angle(schedule["rotation"][0, m])
        bodies.append({"geometryFile": str(mesh_path), "translation": schedule["translation"][0, m].tolist(),
                       "rotationAxis": axis, "rotationAngle": angle, "scale": [1.0, 1.0, 1.0],
                       "isDynamic": False, "isWall": False, "isAnimated": m in animated, "mapInvert": False,
                       "mapThickness": -offset, "mapResolution": [int(math.ceil(e / cell)) for e in extent]})
    block, count = _starting_block(scene)
    viscosity_index, _ = _VISCOSITY_METHODS[config.viscosity_method]
    tension_index, _ = _SURFACE_TENSION_METHODS[config.surface_tension_method]
    dt = scene.timestep / config.substeps
    gravity = list(scene.spnet.config.gravity)
    description = {
        "Configuration": {
            "particleRadius": radius, "timeStepSize": dt, "cflMethod": 0, "gravitation": gravity,
            "simulationMethod": _PRESSURE_SOLVERS[config.pressure_solver], "boundaryHandlingMethod": 2,
            "enableZSort": False, "stopAt": (config.settle_frames + config.frames + 1) * scene.timestep,
            "numberOfStepsPerRenderUpdate": 1, "enablePartioExport": False, "enableVTKExport": False,
            "enableRigidBodyExport": False, "enableStateExport": False,
            "enableDivergenceSolver": True,
        },
        "Materials": [{"id": "Fluid", "density0": 1000.0, "viscosityMethod": viscosity_index,
                       "surfaceTensionMethod": tension_index}],
        "RigidBodies": bodies,
        "FluidBlocks": [block],
    }
    return description, animated, count


# ---------------------------------------------------------------------------------------- the simulation
def simulate_scene(scene: Scene, config: SplishConfig = SplishConfig(), *, progress: bool = False) -> FluidSequence:
    """Simulate ``scene`` (no controls) in SPlisHSPlasH from its initial state; ``F`` frames at its ``Δt``.

    The objects follow the scene's :meth:`~spnets_gym.scenes.base.Scene.object_poses` (sampled at every
    sub-step); the recorded poses are those of the frames, as the SPNet model replays them. The liquid is
    SPlisHSPlasH's own lattice in the box of the scene's initial liquid (one particle fewer along every side,
    see :func:`_starting_block`), settled for ``settle_frames`` before frame 0.

    Returns:
        The sequence (positions and velocities float32, poses float64). Its ``fluid`` is the scene's own
        :class:`~spnets_gym.physics.pbf.FluidConfig` (the model's, not the truth's: SPlisHSPlasH's parameters
        are in ``solver``, a JSON object that also holds the solver's wall time, its mean pressure iterations
        and ``particles_left_bounds``: how many particles ever left the scene's world bounds, through a wall
        or over the rim, which the SPNet would have stopped simulating).

    Raises:
        SplishUnavailable: ``pysplishsplash`` is missing, or its process crashed or timed out (with its output).
        ValueError: the scene has controls, its liquid is not a box, or the result is not finite.
    """
    if scene.control_dim != 0:
        raise ValueError(f"simulate_scene: scene {scene.name!r} has {scene.control_dim} controls; only scenes "
                         "without controls (scripted objects) are supported")
    missing = splishsplash_missing()
    if missing:
        raise SplishUnavailable(missing)
    state = scene.initial_state(1)
    schedule = pose_schedule(scene, config, state.controlled, state.variation)
    settle_steps = config.settle_frames * config.substeps
    # While the liquid settles the objects hold their first pose, at rest.
    held = {name: np.repeat(value[:1], settle_steps, axis=0) for name, value in schedule.items()}
    for name in ("velocity", "angular_velocity"):
        held[name][:] = 0.0
    schedule = {name: np.concatenate([held[name], value]) for name, value in schedule.items()}
    with tempfile.TemporaryDirectory(prefix="spnets_splish_") as tmp:
        folder = Path(tmp)
        description, animated, count = _scene_description(scene, config, schedule, folder)
        (folder / "scene.json").write_text(json.dumps(description, indent=1))
        np.savez(folder / "inputs.npz", **schedule)
        _, viscosity_name = _VISCOSITY_METHODS[config.viscosity_method]
        _, tension_name = _SURFACE_TENSION_METHODS[config.surface_tension_method]
        settings: dict[str, float] = {"max_error": config.max_density_error, "max_iterations": config.max_iterations}
        if config.viscosity_method != "none":
            settings["viscosity"] = config.viscosity
        if config.surface_tension_method != "none":
            settings["surface_tension"] = config.surface_tension
        spec = {"scene_file": str(folder / "scene.json"), "inputs": str(folder / "inputs.npz"),
                "output": str(folder / "frames.npz"), "output_dir": str(folder / "out"), "animated": animated,
                "count": count,
                "substeps": config.substeps, "frames": config.frames, "settle_steps": settle_steps,
                "methods": {"viscosity": viscosity_name, "surface_tension": tension_name}, "settings": settings}
        (folder / "spec.json").write_text(json.dumps(spec))
        recorded = _run_worker(folder / "spec.json", config, progress=progress, label=scene.name)
        with np.load(folder / "frames.npz") as data:
            frames = {k: data[k] for k in data.files}
    if not (np.isfinite(frames["positions"]).all() and np.isfinite(frames["velocities"]).all()):
        raise ValueError("simulate_scene: SPlisHSPlasH produced non-finite particle states")
    inside = scene.inside_bounds(torch.as_tensor(frames["positions"], dtype=torch.float64))  # (F, N)
    outside = int((~inside).any(dim=0).sum())
    solver = {"name": "SPlisHSPlasH", "version": _version(), "config": to_dict(config),
              "particles_left_bounds": outside,
              "seconds": float(frames["seconds"]), "mean_pressure_iterations": float(frames["mean_iterations"]),
              "frames_reported": recorded}
    return FluidSequence(frames["positions"], frames["velocities"], frames["translation"], frames["rotation"],
                         scene.config.fluid, scene.timestep, key=splishsplash_sequence_key(scene, config),
                         solver=json.dumps(solver, sort_keys=True))


def _worker_command(spec: Path) -> list[str]:
    return [sys.executable, "-m", "spnets_gym.splishsplash._worker", str(spec)]


def _run_worker(spec: Path, config: SplishConfig, *, progress: bool, label: str) -> int:
    """Run the worker on ``spec``; return the frames it reported. Its output's tail goes into any error."""
    command = _worker_command(spec)
    tail: collections.deque[str] = collections.deque(maxlen=30)
    frames = 0
    bar = tqdm(total=config.frames, desc=f"SPlisHSPlasH {label}", unit="frame", disable=not progress, leave=False)
    timed_out = threading.Event()
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=worker_environment(), cwd=spec.parent) as child:
        watchdog = threading.Timer(config.timeout_s, lambda: (timed_out.set(), child.kill()))
        watchdog.start()
        try:
            assert child.stdout is not None
            for line in child.stdout:
                if line.startswith("@@frame "):
                    frames += 1
                    bar.update(1)
                elif line.strip():
                    tail.append(line.rstrip())
            code = child.wait()
        finally:
            watchdog.cancel()
            bar.close()
            if child.poll() is None:
                child.kill()
    if timed_out.is_set():
        raise SplishUnavailable(f"SPlisHSPlasH ran past timeout_s = {config.timeout_s} s "
                                f"({frames} of {config.frames} frames)")
    if code != 0:
        reason = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        hint = (" A segmentation fault on import is the OpenGL library clash described in "
                f"spnets_gym.splishsplash.worker_environment (set ${PRELOAD_ENV_VAR}).") if code == -11 else ""
        output = "\n".join(tail)
        raise SplishUnavailable(f"SPlisHSPlasH's process failed ({reason}) after {frames} of {config.frames} "
                                f"frames.{hint} Its last output:\n{output}")
    return frames


def _version() -> str:
    try:
        return importlib.metadata.version("pysplishsplash")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - checked before
        return ""


# --------------------------------------------------------------------------------------------- the cache
#: The SPNet settings that the translation to SPlisHSPlasH reads (the rest of ``physics`` and the scene's ``fluid``
#: are the SPNet model's own and do not change what SPlisHSPlasH simulates).
_TRANSLATED_PHYSICS = ("timestep", "gravity", "particle_spacing", "smoothing_radius")


def splishsplash_sequence_key(scene: Scene, config: SplishConfig) -> str:
    """Hash (hex, 16 digits) of everything that determines a SPlisHSPlasH sequence of ``scene``: its scene values
    without the SPNet model's fluid parameters and solver settings (:data:`_TRANSLATED_PHYSICS` kept), the solver's
    settings, the translator and the package versions."""
    scene_values = to_dict(scene.config)
    scene_values.pop("fluid", None)
    physics = scene_values.pop("physics", None)
    if isinstance(physics, dict):
        scene_values["physics"] = {k: physics[k] for k in _TRANSLATED_PHYSICS if k in physics}
    blob = json.dumps({"scene": scene.name, "config": scene_values, "solver": to_dict(config),
                       "translator": _TRANSLATOR_VERSION, "version": _version()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def load_or_simulate(scene: Scene, config: SplishConfig = SplishConfig(), *, cache_dir: str | Path | None = None,
                     use_cache: bool = True, progress: bool = False) -> FluidSequence:
    """The cached SPlisHSPlasH sequence of ``scene`` under ``config``, simulated (and cached) if missing.

    Files are ``<cache_dir>/<scene>-splish-<key>.npz`` (default folder: ``sequences/`` under the cache root,
    :func:`spnets_gym.datasets.default_cache_dir`); an unreadable file is simulated again.
    """
    if not use_cache:
        return simulate_scene(scene, config, progress=progress)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    path = folder / f"{scene.name}-splish-{splishsplash_sequence_key(scene, config)}.npz"
    return cached_sequence(path, lambda: simulate_scene(scene, config, progress=progress))
