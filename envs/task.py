"""What the single and the vector environments of one scene share: spaces, actions, observations, rewards.

A :class:`SceneTask` wraps one :class:`~spnets_gym.scenes.base.Scene` and turns batches of its states into
Gymnasium data — observation arrays, rewards, info dictionaries — and Gymnasium actions into the
scene's physical controls. It keeps no episode state (that lives in the envs), so one batched code path
serves :class:`~spnets_gym.envs.base.SPNetsEnv` (``B = 1``) and
:class:`~spnets_gym.envs.vector.SPNetsVectorEnv` (``B`` copies in one SPNet call).

Scene-specific parts — the task's entries of the state vector — are declared by subclasses
(:class:`~spnets_gym.envs.plate.PlateTask`, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from spnets_gym.config import ConfigError, merge
from spnets_gym.physics.transforms import normalize_quaternion
from spnets_gym.scenes import load_scene_config, scene_class
from spnets_gym.scenes.base import Scene, SceneConfig, SceneState
from spnets_gym.scenes.variation import real_array

__all__ = ["OBS_MODES", "StateFeature", "SceneTask", "build_scene", "check_env_arguments", "check_render_size",
           "render_fps", "rows_of"]

#: Observation modes: the paper's camera labels, a state vector, or both in a ``Dict``.
OBS_MODES = ("pixels", "state", "dict")


@dataclass(frozen=True)
class StateFeature:
    """One named block of the ``obs_mode="state"`` vector.

    Attributes:
        name: the block's name (``"liquid_mean"``).
        size: number of entries.
        low: lower bound of every entry (``-inf`` if unbounded).
        high: upper bound of every entry (``inf`` if unbounded).
        description: what the entries are, with units.
    """

    name: str
    size: int
    low: float
    high: float
    description: str


def build_scene(scene: str, *, config: str | Path | Mapping[str, Any] | SceneConfig | None = None,
                resolution: float | None = None, fluid: Mapping[str, float] | None = None,
                camera_size: tuple[int, int] | None = None, episode_steps: int | None = None,
                device: torch.device | str | None = None, dtype: torch.dtype | str = torch.float32) -> Scene:
    """Build scene ``scene`` from a config (defaults, YAML path, mapping or object) and keyword overrides.

    Args:
        scene: registered scene name (``"plate"``, ``"pouring"``, ``"catching"``).
        config: the scene's base configuration; ``None`` = the code defaults.
        resolution: particle resolution multiplier (2 = half the spacing, 8× the particles).
        fluid: fluid parameters to override, e.g. ``{"viscosity": 30.0, "cohesion": 0.05}``.
        camera_size: observation image ``(width, height)`` [px].
        episode_steps: steps in one episode (the envs' time limit).
        device: torch device of the simulation.
        dtype: floating dtype of the simulation (float32, or float64 for gradient checks); a torch dtype or
            its name.

    Raises:
        ConfigError: an unknown key, wrong type or out-of-range value (the message names it).
        ValueError: a dtype other than float32 / float64.
    """
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype, None) if dtype in ("float32", "float64") else None
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64 (or their names), got {dtype!r}")
    base = load_scene_config(scene, config)
    overrides: dict[str, Any] = {}
    if resolution is not None:
        overrides["resolution"] = resolution
    if episode_steps is not None:
        overrides["episode_steps"] = episode_steps
    if fluid is not None:
        if not isinstance(fluid, Mapping):
            raise ConfigError(f"fluid: expected a mapping of fluid parameters, got {fluid!r}")
        overrides["fluid"] = dict(fluid)
    if camera_size is not None:
        if not isinstance(camera_size, (tuple, list)) or len(camera_size) != 2:
            raise ConfigError(f"camera_size: expected (width, height), got {camera_size!r}")
        overrides["camera"] = {"width": camera_size[0], "height": camera_size[1]}
    if overrides:
        base = merge(base, overrides)
    return scene_class(scene)(base, device=device, dtype=dtype)


def check_env_arguments(render_mode: str | None, render_modes: Sequence[str], unstable_penalty: float) -> None:
    """Raise ``ValueError`` for an unsupported render mode or a non-finite penalty (shared by the envs)."""
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be None or one of {list(render_modes)}, got {render_mode!r}")
    if (isinstance(unstable_penalty, bool) or not isinstance(unstable_penalty, (int, float))
            or not math.isfinite(unstable_penalty)):
        raise ValueError(f"unstable_penalty must be a finite number, got {unstable_penalty!r}")


def render_fps(timestep: float) -> int:
    """Frames per second of the env's videos: one frame per step, at least 1 (``RecordVideo`` rejects 0)."""
    return max(1, round(1.0 / timestep))


def check_render_size(render_size: Any) -> tuple[int, int]:
    """``render_size`` as ``(width, height)`` ints ≥ 1, or ``ValueError``."""
    if (not isinstance(render_size, (tuple, list)) or len(render_size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1 for v in render_size)):
        raise ValueError(f"render_size must be (width, height) with integers >= 1, got {render_size!r}")
    return int(render_size[0]), int(render_size[1])


class SceneTask:
    """Batched Gymnasium-facing logic of one scene (no episode state, no RNG).

    Subclasses set :attr:`scene_name`, :attr:`moving_objects` and implement :meth:`task_features` and
    :meth:`task_values`. The reset options are the scene's variation keys (:meth:`Scene.variation_specs`).

    Args:
        scene: the differentiable scene.
        obs_mode: ``"pixels"`` (``uint8`` ``(H, W, 1)`` liquid labels, 0 or 255), ``"state"`` (a
            ``float32`` vector, see :meth:`state_features`) or ``"dict"`` (both, keys ``"pixels"`` and
            ``"state"``).
    """

    #: Registered scene name.
    scene_name: str = ""
    #: Indices of the objects whose poses change (their poses enter the state vector).
    moving_objects: tuple[int, ...] = ()

    def __init__(self, scene: Scene, *, obs_mode: str = "pixels") -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {list(OBS_MODES)}, got {obs_mode!r}")
        self.scene = scene
        self.obs_mode = obs_mode
        self.limits = torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(scene.control_dim,), dtype=np.float32)
        self.features = self.state_features()
        low = np.concatenate([np.full(f.size, f.low, dtype=np.float32) for f in self.features])
        high = np.concatenate([np.full(f.size, f.high, dtype=np.float32) for f in self.features])
        camera = scene.config.camera
        pixels = spaces.Box(0, 255, shape=(camera.height, camera.width, 1), dtype=np.uint8)
        state = spaces.Box(low, high, dtype=np.float32)
        self.observation_space: spaces.Space = {"pixels": pixels, "state": state,
                                                "dict": spaces.Dict({"pixels": pixels, "state": state})}[obs_mode]
        #: Grams of liquid per particle.
        self.grams_per_particle = scene.particle_mass * 1000.0

    @property
    def variation_keys(self) -> tuple[str, ...]:
        """Variation keys that ``reset(options=...)`` accepts (the scene's)."""
        return tuple(spec.name for spec in self.scene.variation_specs())

    # ---------------------------------------------------------------- scene-specific
    def task_features(self) -> list[StateFeature]:
        """The scene's own blocks of the state vector (after the common ones)."""
        return []

    def task_values(self, state: SceneState, metrics: Mapping[str, Tensor]) -> list[Tensor]:
        """Values ``(B, size)`` of :meth:`task_features`, in order."""
        return []

    # ---------------------------------------------------------------- spaces
    def state_features(self) -> list[StateFeature]:
        """Every block of the state vector, in order: the common blocks, then :meth:`task_features`."""
        scene = self.scene
        controls = ", ".join(f"{n} (limit {limit:g})" for n, limit in zip(scene.control_names, scene.control_limits))
        names = ", ".join(scene.objects[m].name for m in self.moving_objects)
        moving = len(self.moving_objects)
        return [
            StateFeature("time", 1, 0.0, math.inf, "elapsed time / episode length (episode_steps × Δt) [-]"),
            StateFeature("controlled", scene.control_dim, -math.inf, math.inf,
                         "the controlled coordinates (integrated controls; rad or m)"),
            StateFeature("control", scene.control_dim, -1.0, 1.0, f"the last action after clipping: {controls}"),
            StateFeature("object_positions", 3 * moving, -math.inf, math.inf, f"positions of {names} [m]"),
            StateFeature("object_orientations", 4 * moving, -1.0, 1.0, f"unit quaternions (w, x, y, z) of {names}"),
            StateFeature("liquid_mean", 3, -math.inf, math.inf, "mean particle position [m]"),
            StateFeature("liquid_std", 3, 0.0, math.inf, "standard deviation of the particle positions per axis [m]"),
            StateFeature("liquid_velocity", 3, -math.inf, math.inf, "mean particle velocity [m/s]"),
            *self.task_features(),
        ]

    # ---------------------------------------------------------------- actions
    def check_actions(self, actions: Any, batch_size: int, *, single: bool) -> np.ndarray:
        """Validated, clipped actions ``(B, C)`` float64 in ``[-1, 1]``.

        Accepts real numbers (Python, NumPy or torch, ``requires_grad`` included); out-of-range values are
        clipped.

        Raises:
            ValueError: wrong shape, not real numbers (strings such as ``["1"]``, bools, complex, dates and
                durations, objects, masked arrays), NaN or ±inf. Nothing is changed before this check.
        """
        expected = (self.scene.control_dim,) if single else (batch_size, self.scene.control_dim)
        array = real_array(actions, f"{self.scene_name}: action (shape {expected})")
        if array.shape != expected:
            raise ValueError(f"{self.scene_name}: action must have shape {expected}, got {array.shape}")
        if not np.isfinite(array).all():
            raise ValueError(f"{self.scene_name}: action contains NaN or inf: {array.tolist()}")
        return np.clip(array, -1.0, 1.0).reshape(batch_size, self.scene.control_dim)

    def action_to_control(self, actions: Tensor) -> Tensor:
        """Physical velocity controls ``(B, C)`` from actions ``(B, C)``: clipped to ``[-1, 1]``, times the limits.

        Differentiable (the gradient is zero where an action is clipped).
        """
        return actions.clamp(-1.0, 1.0) * self.limits.to(actions.dtype)

    # ---------------------------------------------------------------- observations
    def state_vector(self, state: SceneState, metrics: Mapping[str, Tensor], actions: Tensor) -> Tensor:
        """The state observation ``(B, D)`` (same dtype as the scene; float32 in the env)."""
        scene = self.scene
        batch = state.batch_size
        dtype = state.positions.dtype
        duration = scene.config.episode_steps * scene.timestep
        time = torch.as_tensor(scene.time(state), dtype=dtype, device=state.positions.device).expand(batch)
        moving = list(self.moving_objects)
        positions = state.positions
        blocks = [
            (time / duration)[:, None],
            state.controlled,
            actions.to(dtype),
            state.translation[:, moving].reshape(batch, -1),
            normalize_quaternion(state.rotation[:, moving]).clamp(-1.0, 1.0).reshape(batch, -1),
            positions.mean(dim=1),
            positions.std(dim=1, unbiased=False),
            state.velocities.mean(dim=1),
            *self.task_values(state, metrics),
        ]
        return torch.cat([b.reshape(batch, -1) for b in blocks], dim=1)

    def pixels(self, state: SceneState) -> np.ndarray:
        """Camera labels ``(B, H, W, 1)`` uint8 (255 = liquid)."""
        labels = self.scene.observe(state)
        return (labels.to(torch.uint8) * 255).unsqueeze(-1).cpu().numpy()

    def observations(self, state: SceneState, metrics: Mapping[str, Tensor], actions: Tensor) -> Any:
        """Batched observations for :attr:`obs_mode`: an array ``(B, ...)`` or a dict of them."""
        result: dict[str, np.ndarray] = {}
        if self.obs_mode in ("pixels", "dict"):
            result["pixels"] = self.pixels(state)
        if self.obs_mode in ("state", "dict"):
            vector = self.state_vector(state, metrics, actions).detach().cpu().numpy().astype(np.float32)
            space = self.observation_space["state"] if self.obs_mode == "dict" else self.observation_space
            # Bounded blocks are bounded by construction; clip float32 rounding (|q| = 1 + 1e-7).
            result["state"] = np.clip(vector, space.low, space.high)
        return result if self.obs_mode == "dict" else result[self.obs_mode]

    # ---------------------------------------------------------------- dynamics, rewards, infos
    def rewards(self, state: SceneState, control: Tensor) -> Tensor:
        """``(B,)`` rewards: minus the scene's per-step loss (differentiable)."""
        return -self.scene.loss(state, control)

    def differentiable_step(self, state: SceneState, actions: Tensor, *,
                            checkpoint: bool = False) -> tuple[SceneState, Tensor]:
        """``(next_state, rewards (B,))`` from a state and actions ``(B, C)`` in ``[-1, 1]``, with autograd.

        What every env's ``step`` computes (under ``no_grad``); gradients flow to the actions, the state
        and the fluid parameters (``scene.spnet.params``).
        """
        control = self.action_to_control(actions)
        next_state = self.scene.step(state, control, checkpoint=checkpoint)
        return next_state, self.rewards(next_state, control)

    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        """The scene's task metrics ``{name: (B,)}``."""
        return self.scene.metrics(state)

    @staticmethod
    def finite(state: SceneState, rewards: Tensor | None = None) -> Tensor:
        """``(B,)`` bool: positions, velocities, controlled coordinates (and ``rewards``, if given) are finite.

        A non-finite reward from a finite state (gravity −1e25, say) is as unusable as a non-finite state:
        the envs take the unstable path for both.
        """
        finite = (torch.isfinite(state.positions).flatten(1).all(1) & torch.isfinite(state.velocities).flatten(1).all(1)
                  & torch.isfinite(state.controlled).all(1))
        return finite if rewards is None else finite & torch.isfinite(rewards)

    def infos(self, state: SceneState, metrics: Mapping[str, Tensor], unstable: np.ndarray) -> list[dict[str, Any]]:
        """One info dict per element: the metrics (floats), the variation, ``time`` [s] and ``sim_unstable``."""
        values = {name: value.detach().cpu().double().numpy() for name, value in metrics.items()}
        variation = {key: value.detach().cpu().numpy() for key, value in state.variation.items()}
        steps = state.steps().cpu().numpy()
        infos = []
        for i in range(state.batch_size):
            info: dict[str, Any] = {name: float(value[i]) for name, value in values.items()}
            info.update({key: value[i].item() for key, value in variation.items()})
            info["time"] = float(steps[i]) * self.scene.timestep
            info["sim_unstable"] = bool(unstable[i])
            infos.append(info)
        return infos

    # ---------------------------------------------------------------- resets
    def variation_from_options(self, options: Mapping[str, Any] | None) -> dict[str, Any] | None:
        """The variation that ``reset(options=...)`` selects (``None``: sample it).

        Raises:
            ValueError: ``options`` is not a mapping or has a key that is not a variation key.
        """
        if options is None:
            return None
        if not isinstance(options, Mapping):
            raise ValueError(f"{self.scene_name}: reset options must be a mapping, got {type(options).__name__}")
        unknown = sorted(set(options) - set(self.variation_keys))
        if unknown:
            raise ValueError(f"{self.scene_name}: unknown reset option(s) {unknown}; "
                             f"expected some of {list(self.variation_keys)}")
        return dict(options) or None

    def initial_state(self, rng: np.random.Generator, options: Mapping[str, Any] | None) -> SceneState:
        """One initial state (``B = 1``) drawn from ``rng`` with the variation chosen by ``options``."""
        generator = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
        return self.scene.initial_state(1, variation=self.variation_from_options(options), generator=generator)


def rows_of(options: Mapping[str, Any] | None, batch_size: int, keys: Sequence[str]) -> list[dict[str, Any] | None]:
    """Split vector-env reset options into one options mapping per element.

    A value is a scalar (every element) or a sequence of ``batch_size`` values (one each); the scene
    validates each value (a ``None``, string or complex value is rejected there, naming its key).
    """
    if options is None:
        return [None] * batch_size
    rows: list[dict[str, Any]] = [{} for _ in range(batch_size)]
    for key in keys:
        if key not in options:
            continue
        value = options[key]
        array = np.asarray(value.detach().cpu() if isinstance(value, Tensor) else value, dtype=object)
        if array.ndim == 0:
            for row in rows:
                row[key] = value
        elif array.shape == (batch_size,):
            for row, item in zip(rows, array.tolist()):
                row[key] = item
        else:
            raise ValueError(f"reset option {key!r} must be a scalar or have shape ({batch_size},), got {array.shape}")
    return [row or None for row in rows]
