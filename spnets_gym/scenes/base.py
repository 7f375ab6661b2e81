"""Scenes: rigid objects, liquid, camera and task around one differentiable SPNet (no Gymnasium here).

A :class:`Scene` is a pure, batched, differentiable world. Its state is a :class:`SceneState`
(``B`` copies in one SPNet call); :meth:`Scene.step` maps ``(state, control)`` to the next state and is
differentiable w.r.t. the control, the fluid parameters and the state. Controls are **velocities**
that are integrated into the scene's controlled coordinates (plate tilt angles, cup angle, cup x, as
in the paper); :meth:`Scene.object_poses` maps those coordinates and the time (for scripted objects)
to the poses of every object. Each scene declares the physics terms it needs in its config and the
objects it has, and nothing else is computed.

The same state, step and :meth:`Scene.loss` are meant to serve Gymnasium environments (under
``no_grad``) and gradient trainers (with autograd) alike. Subclasses implement :meth:`build_objects`,
:meth:`liquid_points`, :meth:`object_poses`, :meth:`loss` and :meth:`metrics`, and declare their task
variation in :meth:`variation_specs`; the base class builds initial states, parses variations,
validates states and controls, and keeps the liquid inside the scene's world bounds.

**World bounds** (:class:`WorldBounds`, ``config.bounds``): a particle outside the box is *lost*. It
stops being simulated — it keeps its position, its velocity is zero and it interacts with nothing —
and every scene counts it (``fraction_lost``) and treats it as settled. Spilled liquid therefore no
longer slides across the ground for ever. ``bounds: null`` turns the check off (a closed container).

**Controls** are clamped to ``control_limits`` in :meth:`Scene.step` itself, so planners and trainers
that call the scene get the physics of the env (whose ``Box(-1, 1)`` actions map onto the limits).
"""

from __future__ import annotations

import abc
import functools
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
import trimesh
from torch import Tensor, nn

from spnets_gym.camera import CameraConfig, PinholeCamera
from spnets_gym.config import ConfigError, require_integers, require_numbers
from spnets_gym.physics.convsdf import scene_sdf
from spnets_gym.physics.pbf import Constraint, FluidConfig, FluidParams, SPNet, SPNetConfig, water_particle_mass
from spnets_gym.physics.sdf import SDF
from spnets_gym.physics.transforms import quaternion_to_matrix
from spnets_gym.scenes.lattice import jittered
from spnets_gym.scenes.variation import VariationSpec, parse_variation

__all__ = ["WorldBounds", "FrictionConfig", "ObjectFriction", "SceneConfig", "SceneObject", "SceneState", "Scene"]


@dataclass(frozen=True)
class WorldBounds:
    """An axis-aligned box [m] the liquid must stay in; a particle outside it is lost (see the module docs).

    Attributes:
        lower: ``(x, y, z)`` [m] smallest coordinates.
        upper: ``(x, y, z)`` [m] largest coordinates.
    """

    lower: tuple[float, float, float] = (-1.0, -0.1, -1.0)
    upper: tuple[float, float, float] = (1.0, 1.5, 1.0)

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (*self.lower, *self.upper)):
            raise ValueError(f"WorldBounds must be finite, got {self.lower}, {self.upper}")
        if not all(lo < hi for lo, hi in zip(self.lower, self.upper)):
            raise ValueError(f"WorldBounds.lower must be below upper on every axis, got {self.lower}, {self.upper}")


@dataclass(frozen=True)
class ObjectFriction:
    """Coulomb friction of one scene object, by name (dimensionless coefficients, finite, ≥ 0)."""

    name: str
    static: float
    kinetic: float

    def __post_init__(self) -> None:
        require_numbers(self, ("static", "kinetic"), minimum=0.0)


@dataclass(frozen=True)
class FrictionConfig:
    """Coulomb friction between the liquid and the scene's objects (see :mod:`spnets_gym.physics.convsdf`).

    Attributes:
        static: ``μ_s`` of every object without an override (0 = frictionless).
        kinetic: ``μ_k`` of every object without an override.
        objects: per-object overrides, by :attr:`SceneObject.name`.
    """

    static: float = 0.0
    kinetic: float = 0.0
    objects: tuple[ObjectFriction, ...] = ()

    def __post_init__(self) -> None:
        require_numbers(self, ("static", "kinetic"), minimum=0.0)
        names = [override.name for override in self.objects]
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"FrictionConfig.objects names {', '.join(duplicates)} more than once")

    def coefficients(self, names: Sequence[str]) -> list[tuple[float, float]] | None:
        """``(static, kinetic)`` per object of ``names`` (in that order), or ``None`` when all are 0.

        Raises:
            ConfigError: an override names an object that is not in ``names``.
        """
        overrides = {override.name: (override.static, override.kinetic) for override in self.objects}
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise ConfigError(f"friction.objects: unknown object(s) {', '.join(map(repr, unknown))}; "
                              f"the scene's objects are {', '.join(map(repr, names))}")
        pairs = [overrides.get(name, (self.static, self.kinetic)) for name in names]
        return pairs if any(mu for pair in pairs for mu in pair) else None


@dataclass(frozen=True)
class SceneConfig:
    """Settings every scene shares (SI units). Scene configs subclass this and add their own fields.

    Attributes:
        spacing: rest spacing of the liquid particles at ``resolution = 1`` [m]; the kernel radius
            is twice the spacing.
        resolution: particle resolution multiplier (2 = half the spacing, 8× the particles).
        episode_steps: steps in one episode (the env's time limit).
        jitter: uniform jitter of the initial particles as a fraction of the spacing (symmetry breaking).
        min_particles: fewest liquid particles a scene accepts (``resolution`` too low is an error).
        max_particles: most liquid particles a scene accepts, checked before anything is allocated.
        physics: SPNet settings; ``smoothing_radius`` and ``particle_spacing`` are overridden from
            ``spacing`` and ``resolution``.
        fluid: fluid parameters.
        camera: the observation camera.
        bounds: the world bounds (lost liquid, see the module docs); ``None`` = no bounds.
        friction: Coulomb friction of the objects (default: frictionless).
    """

    spacing: float = 0.01
    resolution: float = 1.0
    episode_steps: int = 300
    jitter: float = 0.05
    min_particles: int = 8
    max_particles: int = 1_000_000
    physics: SPNetConfig = field(default_factory=SPNetConfig)
    fluid: FluidConfig = field(default_factory=FluidConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    bounds: WorldBounds | None = field(default_factory=WorldBounds)
    friction: FrictionConfig = field(default_factory=FrictionConfig)

    def __post_init__(self) -> None:
        owner = type(self).__name__
        require_numbers(self, ("spacing", "resolution"), minimum=0.0, strict=True)
        require_numbers(self, ("jitter",), minimum=0.0)
        if self.jitter >= 0.5:
            raise ValueError(f"{owner}.jitter must lie in [0, 0.5) (a fraction of the spacing), got {self.jitter}")
        require_integers(self, ("episode_steps", "min_particles", "max_particles"), minimum=1)
        if self.min_particles > self.max_particles:
            raise ValueError(f"{owner}.min_particles ({self.min_particles}) must not exceed max_particles "
                             f"({self.max_particles})")
        if self.physics.dim != 3:
            raise ValueError(f"{owner}: scenes are 3-D, physics.gravity needs three components")

    @property
    def particle_spacing(self) -> float:
        """Actual rest spacing [m] after the resolution multiplier."""
        return self.spacing / self.resolution

    def spnet_config(self) -> SPNetConfig:
        """The physics configuration with the scene's spacing and kernel radius filled in."""
        spacing = self.particle_spacing
        return replace(self.physics, particle_spacing=spacing, smoothing_radius=2.0 * spacing)


@dataclass
class SceneObject:
    """A rigid object: its SDF (physics), its mesh (pictures), a name and a colour (RGB 0–255)."""

    name: str
    sdf: SDF
    mesh: trimesh.Trimesh
    color: tuple[int, int, int] = (170, 170, 170)


@dataclass(frozen=True)
class SceneState:
    """A batch of B scene states.

    Attributes:
        positions: ``(B, N, 3)`` [m] particle positions.
        velocities: ``(B, N, 3)`` [m/s] particle velocities.
        controlled: ``(B, C)`` the controlled coordinates (integrated controls; units per scene).
        translation: ``(B, M, 3)`` [m] object positions at this time.
        rotation: ``(B, M, 4)`` object orientations (quaternions w, x, y, z).
        step: steps taken since the initial state: an ``int`` shared by the batch, or a ``(B,)`` long
            tensor when the elements are at different times (a vector env after an autoreset, frames
            sampled from a sequence). The time is ``step × timestep``.
        variation: per-batch task variation, e.g. ``{"target_bowl": (B,) long}``.
    """

    positions: Tensor
    velocities: Tensor
    controlled: Tensor
    translation: Tensor
    rotation: Tensor
    step: int | Tensor = 0
    variation: Mapping[str, Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return self.positions.shape[0]

    def detach(self) -> "SceneState":
        """The same state with every tensor cut from the autograd graph."""
        return replace(self, positions=self.positions.detach(), velocities=self.velocities.detach(),
                       controlled=self.controlled.detach(), translation=self.translation.detach(),
                       rotation=self.rotation.detach(),
                       variation={k: v.detach() for k, v in self.variation.items()})

    def index(self, items: Tensor | slice | Sequence[int]) -> "SceneState":
        """The batch elements ``items`` as a new state."""
        step = self.step[items] if isinstance(self.step, Tensor) else self.step
        return replace(self, positions=self.positions[items], velocities=self.velocities[items],
                       controlled=self.controlled[items], translation=self.translation[items],
                       rotation=self.rotation[items], step=step,
                       variation={k: v[items] for k, v in self.variation.items()})

    def steps(self) -> Tensor:
        """The step of every element, ``(B,)`` long (whether ``step`` is shared or per element)."""
        if isinstance(self.step, Tensor):
            return self.step
        return torch.full((self.batch_size,), self.step, dtype=torch.long, device=self.positions.device)

    def to_dict(self) -> dict[str, Any]:
        """The state as a mapping of detached tensor copies (``step`` as a ``(B,)`` long tensor, ``variation`` a
        mapping); :func:`torch.load` with ``weights_only=True`` reads it back, :meth:`from_dict` rebuilds it."""
        values: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        values["step"] = self.steps()
        values["variation"] = {k: v.detach().clone() for k, v in self.variation.items()}
        return {k: (v if k == "variation" else v.detach().clone()) for k, v in values.items()}

    @staticmethod
    def from_dict(values: Mapping[str, Any], device: torch.device | str | None = None) -> "SceneState":
        """The state saved by :meth:`to_dict`, its tensors on ``device`` (``None``: where they are)."""
        values = dict(values)
        variation = {k: v.to(device) for k, v in values.pop("variation").items()}
        return SceneState(**{k: v.to(device) for k, v in values.items()}, variation=variation)

    def with_rows(self, rows: Mapping[int, "SceneState"]) -> "SceneState":
        """This batch with element ``i`` replaced by ``rows[i]`` (a batch of one) for every key of ``rows``; itself
        when there are none."""
        if not rows:
            return self
        return SceneState.concatenate([rows[i] if i in rows else self.index([i]) for i in range(self.batch_size)])

    @staticmethod
    def concatenate(states: Sequence["SceneState"]) -> "SceneState":
        """Stack states (same variation keys) into one batch; different steps give a per-element ``step``."""
        first = states[0]
        cat = lambda name: torch.cat([getattr(s, name) for s in states])  # noqa: E731
        shared = all(not isinstance(s.step, Tensor) and s.step == first.step for s in states)
        step = first.step if shared else torch.cat([s.steps() for s in states])
        return replace(first, positions=cat("positions"), velocities=cat("velocities"), controlled=cat("controlled"),
                       translation=cat("translation"), rotation=cat("rotation"), step=step,
                       variation={k: torch.cat([s.variation[k] for s in states]) for k in first.variation})


def _state_key(state: SceneState) -> tuple | None:
    """What identifies a state's positions and object poses: each tensor's storage address, view geometry and
    version counter (bumped by every in-place change, shared with its views and detached aliases); ``None`` for
    inference-mode tensors, which have no version counter."""
    tensors = (state.positions, state.translation, state.rotation)
    if any(t.is_inference() for t in tensors):
        return None
    return tuple((t.data_ptr(), t.shape, t.stride(), t.dtype, t.device, t._version) for t in tensors)


def memoized_on_state(method: Callable[[Any, SceneState], Any]) -> Callable[[Any, SceneState], Any]:
    """A one-slot memo for a scene method that computes masks from a state's positions and object poses alone
    (no gradient): a step's reward, metrics and termination ask for them of the same state, and get them once.

    The memo keeps detached aliases of the keyed tensors, so their storage cannot be freed and reused by another
    state while the key is held (an address is then only ever this storage); an in-place change misses. The
    result is shared between the callers: they must not change it in place."""
    slot = f"_memo_{method.__name__}"

    @functools.wraps(method)
    def memoized(self: Any, state: SceneState) -> Any:
        key = _state_key(state)
        held = self.__dict__.get(slot)
        if key is not None and held is not None and held[0] == key:
            return held[2]
        with torch.no_grad():
            value = method(self, state)
        if key is not None:
            self.__dict__[slot] = (key, (state.positions.detach(), state.translation.detach(),
                                         state.rotation.detach()), value)
        return value

    return memoized


class Scene(nn.Module, abc.ABC):
    """Base class of the differentiable scenes.

    Class attributes a subclass sets:
        name: the scene's name (``"pouring"``...).
        config_class: its :class:`SceneConfig` subclass (the YAML schema).
        control_names: names of the controlled coordinates, ``C = len(control_names)``.
        control_limits: largest |control| per coordinate, in its units per second (the env's
            ``Box(-1, 1)`` maps onto ``[-limit, limit]``; :meth:`step` clamps to it).

    Args:
        config: the scene's configuration.
        device: torch device of every tensor the scene makes.
        dtype: floating dtype (float32 default; float64 for gradient checks).
    """

    name: str = "scene"
    config_class: type[SceneConfig] = SceneConfig
    control_names: tuple[str, ...] = ()
    control_limits: tuple[float, ...] = ()

    def __init__(self, config: SceneConfig, *, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise ValueError(f"{self.name} needs a {self.config_class.__name__}, got {type(config).__name__}")
        self.config = config
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.objects: list[SceneObject] = self.build_objects()
        friction = config.friction.coefficients([obj.name for obj in self.objects])
        self.spnet = SPNet(config.spnet_config(), FluidParams.from_config(config.fluid, dtype=dtype, device=self.device),
                           sdfs=[obj.sdf for obj in self.objects], friction=friction).to(device=self.device, dtype=dtype)
        self.camera = PinholeCamera(config.camera)
        limits = torch.tensor(self.control_limits, dtype=dtype, device=self.device)
        self.register_buffer("_control_limits", limits, persistent=False)
        #: The initial liquid, unjittered: ``(N, 3)`` float64 [m] (checked against the particle limits).
        self.rest_liquid: Tensor = self.liquid_points()
        if config.bounds is not None and not bool(self._inside(self.rest_liquid).all()):
            raise ValueError(f"{self.name}: the initial liquid lies outside bounds {config.bounds}")

    # ---------------------------------------------------------------- scene-specific
    @abc.abstractmethod
    def build_objects(self) -> list[SceneObject]:
        """The rigid objects, in the order of the poses of :meth:`object_poses`."""

    @abc.abstractmethod
    def liquid_points(self) -> Tensor:
        """The initial liquid without jitter, ``(N, 3)`` float64 [m] in the world frame.

        Built with :func:`spnets_gym.scenes.parts.liquid_lattice` (which checks the particle count);
        called once, by the constructor, after :meth:`build_objects`.
        """

    def variation_specs(self) -> tuple[VariationSpec, ...]:
        """The scene's task variation, one :class:`VariationSpec` per key. Default: none."""
        return ()

    def initial_controlled(self, batch_size: int, variation: Mapping[str, Tensor]) -> Tensor:
        """The controlled coordinates ``(B, C)`` at the start of an episode. Default: zeros."""
        return torch.zeros(batch_size, self.control_dim, dtype=self.dtype, device=self.device)

    @abc.abstractmethod
    def object_poses(self, controlled: Tensor, time: float | Tensor,
                     variation: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Poses ``(B, M, 3)``, ``(B, M, 4)`` of every object for controlled coordinates ``(B, C)`` at ``time`` [s].

        ``time`` is a float shared by the batch or a ``(B,)`` tensor (see :attr:`SceneState.step`);
        ``variation`` is the state's per-batch task variation (scripted objects may depend on both).
        """

    @abc.abstractmethod
    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        """The paper's per-step task loss ``(B,)`` (differentiable; the env's reward is its negative)."""

    @abc.abstractmethod
    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        """Task metrics ``{name: (B,)}`` (grams, fractions), computed without gradients."""

    def scripted_control(self, state: SceneState) -> Tensor:
        """A hand-written control ``(B, C)`` for previews and tests (a pour, a tilt, a catch). Default: zero."""
        return torch.zeros(state.batch_size, self.control_dim, dtype=self.dtype, device=self.device)

    def terminated(self, state: SceneState) -> Tensor:
        """``(B,)`` bool: the task is decided. Default: never (the time limit ends episodes)."""
        return torch.zeros(state.batch_size, dtype=torch.bool, device=self.device)

    def camera_offset(self, state: SceneState) -> Tensor | None:
        """Per-batch camera translation ``(B, 3)`` [m] (e.g. following an object), or ``None``."""
        return None

    # ---------------------------------------------------------------- shared machinery
    @property
    def control_dim(self) -> int:
        return len(self.control_names)

    @property
    def particle_count(self) -> int:
        """Liquid particles ``N`` of every state of this scene."""
        return int(self.rest_liquid.shape[0])

    def variation(self, batch_size: int, variation: Mapping[str, Any] | None = None, *,
                  generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Checked ``(B,)`` tensors of the task variation: the keys given, the others sampled from ``generator``.

        Raises:
            ValueError: an unknown key, or a value that is not a real number of the key's kind and range
                (see :mod:`spnets_gym.scenes.variation`); the message names the key.
        """
        return parse_variation(self.variation_specs(), variation, batch_size, generator=generator, dtype=self.dtype,
                               device=self.device, scene=self.name)

    def initial_state(self, batch_size: int = 1, *, variation: Mapping[str, Any] | None = None,
                      generator: torch.Generator | None = None) -> SceneState:
        """``batch_size`` copies of the initial state; ``variation`` fixes the task (missing keys are sampled).

        The variation is drawn first, then each copy's jitter of the liquid (``jitter × spacing``), both from
        ``generator``; without one the jitter is a fixed pattern shared by the batch.
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"{self.name}: batch_size must be an integer >= 1, got {batch_size!r}")

        checked = self.variation(batch_size, variation, generator=generator)
        amplitude = self.config.jitter * self.config.particle_spacing
        positions = jittered(self.rest_liquid, batch_size, amplitude, generator=generator, dtype=self.dtype,
                             device=self.device)
        return self.make_state(positions, self.initial_controlled(batch_size, checked), variation=checked)

    def check_state(self, state: SceneState) -> None:
        """Raise ``ValueError`` unless ``state`` is a state this scene can step (shapes, dtype, variation).

        Checks the particle count ``N``, the controlled width ``C``, the ``M`` object poses, the dtype and
        device, the step, and the variation's keys and values (e.g. ``target_bowl`` in 0–7).
        """
        if not isinstance(state, SceneState):
            raise ValueError(f"{self.name}: expected a SceneState, got {type(state).__name__}")
        batch = state.batch_size
        objects = len(self.objects)
        expected = {"positions": (batch, self.particle_count, 3), "velocities": (batch, self.particle_count, 3),
                    "controlled": (batch, self.control_dim), "translation": (batch, objects, 3),
                    "rotation": (batch, objects, 4)}
        for name, shape in expected.items():
            tensor = getattr(state, name)
            if not isinstance(tensor, Tensor) or tuple(tensor.shape) != shape:
                got = tuple(tensor.shape) if isinstance(tensor, Tensor) else type(tensor).__name__
                raise ValueError(f"{self.name}: state.{name} must have shape {shape}, got {got}")
            if tensor.dtype != self.dtype or tensor.device.type != self.device.type:
                raise ValueError(f"{self.name}: state.{name} must be {self.dtype} on {self.device}, "
                                 f"got {tensor.dtype} on {tensor.device}")
        steps = state.steps()
        if tuple(steps.shape) != (batch,) or bool((steps < 0).any()):
            raise ValueError(f"{self.name}: state.step must be an int >= 0 or a ({batch},) tensor of them")
        names = sorted(spec.name for spec in self.variation_specs())
        if sorted(state.variation) != names:
            raise ValueError(f"{self.name}: state.variation must have the keys {names}, got {sorted(state.variation)} "
                             "(a state of another scene?)")
        self.variation(batch, {key: value for key, value in state.variation.items()})

    @memoized_on_state
    def lost(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: particles outside the world bounds (no longer simulated; none without bounds). Computed
        once a state (the step, the loss, the metrics and the termination ask); callers must not change it in place."""
        if self.config.bounds is None:
            return torch.zeros(state.positions.shape[:2], dtype=torch.bool, device=state.positions.device)
        return ~self._inside(state.positions.detach())

    def fraction_lost(self, state: SceneState) -> Tensor:
        """``(B,)`` fraction of the liquid outside the world bounds."""
        return self.lost(state).to(self.dtype).mean(dim=1)

    def inside_bounds(self, positions: Tensor) -> Tensor:
        """``(B, N)`` bool: positions ``(B, N, 3)`` [m] inside the world bounds (all of them without bounds)."""
        if self.config.bounds is None:
            return torch.ones(positions.shape[:-1], dtype=torch.bool, device=positions.device)
        return self._inside(positions)

    def _inside(self, positions: Tensor) -> Tensor:
        bounds = self.config.bounds
        lower = torch.tensor(bounds.lower, dtype=positions.dtype, device=positions.device)
        upper = torch.tensor(bounds.upper, dtype=positions.dtype, device=positions.device)
        return ((positions >= lower) & (positions <= upper)).all(dim=-1)

    @property
    def timestep(self) -> float:
        return self.spnet.config.timestep

    @property
    def particle_mass(self) -> float:
        """Mass of one particle [kg] (water at the rest spacing)."""
        return water_particle_mass(self.config.particle_spacing)

    def check_control(self, control: Tensor, batch_size: int) -> None:
        """Raise ``ValueError`` unless ``control`` is a finite ``(B, C)`` tensor."""
        expected = (batch_size, self.control_dim)
        if not isinstance(control, Tensor) or tuple(control.shape) != expected:
            shape = tuple(control.shape) if isinstance(control, Tensor) else type(control).__name__
            raise ValueError(f"{self.name}: control must have shape {expected}, got {shape}")
        if not bool(torch.isfinite(control).all()):
            raise ValueError(f"{self.name}: control contains NaN or inf: {control.detach().cpu().tolist()}")

    def time(self, state: SceneState) -> float | Tensor:
        """The state's time [s]: a float, or ``(B,)`` in the scene's dtype when the elements' steps differ."""
        return self._step_time(state.step)

    def _step_time(self, step: int | Tensor) -> float | Tensor:
        if isinstance(step, Tensor):  # the scene's dtype, not float64: some devices (MPS) have no float64
            return step.to(self.dtype) * self.timestep
        return step * self.timestep

    def make_state(self, positions: Tensor, controlled: Tensor, *, variation: Mapping[str, Tensor] | None = None,
                   velocities: Tensor | None = None, step: int | Tensor = 0) -> SceneState:
        """A state with object poses filled in from ``controlled`` at the step's time."""
        variation = dict(variation or {})
        translation, rotation = self.object_poses(controlled, self._step_time(step), variation)
        return SceneState(positions=positions, velocities=torch.zeros_like(positions) if velocities is None else velocities,
                          controlled=controlled, translation=translation, rotation=rotation, step=step,
                          variation=variation)

    def step(self, state: SceneState, control: Tensor, *, checkpoint: bool = False,
             constraints: Sequence[Constraint] | None = None) -> SceneState:
        """Advance by one timestep under velocity controls ``(B, C)`` (units per second); differentiable.

        Controls beyond ``control_limits`` are clamped (zero gradient there); lost particles (outside the
        world bounds) stay where they are, at rest. ``constraints`` are extra solver constraints of this
        step (e.g. :class:`spnets_gym.perception.SolvePerception`; see :mod:`spnets_gym.physics.pbf`).
        """
        self.check_control(control, state.batch_size)
        control = torch.maximum(torch.minimum(control, self._control_limits), -self._control_limits)
        controlled = state.controlled + self.timestep * control
        translation, rotation = self.object_poses(controlled, self._step_time(state.step + 1), state.variation)
        active = None if self.config.bounds is None else ~self.lost(state)
        positions, velocities = self.spnet(state.positions, state.velocities, translation, rotation,
                                           previous_translation=state.translation, previous_rotation=state.rotation,
                                           active=active, checkpoint=checkpoint, constraints=constraints)
        return SceneState(positions=positions, velocities=velocities, controlled=controlled, translation=translation,
                          rotation=rotation, step=state.step + 1, variation=state.variation)

    def rollout(self, state: SceneState, controls: Tensor, *, checkpoint: bool = False) -> list[SceneState]:
        """States after each of the controls ``(T, B, C)`` (``T`` states, the initial one excluded)."""
        if controls.dim() != 3:
            raise ValueError(f"{self.name}: controls must have shape (T, B, C), got {tuple(controls.shape)}")
        states = []
        for control in controls:
            state = self.step(state, control, checkpoint=checkpoint)
            states.append(state)
        return states

    def horizon_loss(self, state: SceneState, controls: Tensor, *, checkpoint: bool = False,
                     discount: float = 1.0) -> tuple[Tensor, list[SceneState]]:
        """Roll ``controls`` ``(T, B, C)`` out from ``state``; ``(Σ_t γ^t loss(s_{t+1}, u_t) (B,), states)``.

        The summed per-step task loss over the horizon that gradient MPC and policy trainers minimise
        (differentiable w.r.t. the controls, the state and the fluid parameters), and the ``T`` states.
        """
        states = self.rollout(state, controls, checkpoint=checkpoint)
        total = torch.zeros(state.batch_size, dtype=self.dtype, device=self.device)
        for t, (next_state, control) in enumerate(zip(states, controls)):
            total = total + (discount**t) * self.loss(next_state, control)
        return total, states

    def object_distance(self, state: SceneState) -> Tensor:
        """Signed distance ``(B, N)`` [m] of every particle to the nearest object (negative: inside a wall)."""
        return scene_sdf(state.positions, state.translation, state.rotation, [obj.sdf for obj in self.objects])

    def observe(self, state: SceneState, *, radius_px: float = 1.0) -> Tensor:
        """Binary liquid labels ``(B, H, W)`` bool through the scene camera."""
        return self.camera.label_image(state.positions, radius_px=radius_px, eye_offset=self.camera_offset(state))

    def soft_observe(self, state: SceneState, *, sigma_px: float = 1.0) -> Tensor:
        """The differentiable projection ``(B, H, W)`` (paper D.1) through the scene camera."""
        return self.camera.soft_image(state.positions, sigma_px=sigma_px, eye_offset=self.camera_offset(state))

    def object_meshes(self, state: SceneState, index: int = 0) -> list[tuple[np.ndarray, np.ndarray, tuple[int, int, int]]]:
        """World-frame ``(vertices, faces, colour)`` of every object of batch element ``index`` (for pictures)."""
        meshes = []
        rotation = quaternion_to_matrix(state.rotation[index].detach().double()).cpu().numpy()
        translation = state.translation[index].detach().double().cpu().numpy()
        for m, obj in enumerate(self.objects):
            vertices = np.asarray(obj.mesh.vertices) @ rotation[m].T + translation[m]
            meshes.append((vertices, np.asarray(obj.mesh.faces), obj.color))
        return meshes

    def render(self, state: SceneState, index: int = 0, *, width: int = 480, height: int = 360,
               text: str | None = None) -> np.ndarray:
        """An RGB picture ``(height, width, 3)`` uint8 of batch element ``index``: liquid and objects.

        Seen from the observation camera's pose (following it when the scene's camera follows).
        """
        from spnets_gym.render import View, render_frame

        camera = self.config.camera
        shift = np.zeros(3)
        offset = self.camera_offset(state)
        if offset is not None:
            shift = offset[index].detach().double().cpu().numpy()
        view = View(eye=tuple(np.add(camera.eye, shift)), target=tuple(np.add(camera.target, shift)), up=camera.up,
                    fov_deg=camera.fov_deg, width=width, height=height)
        positions = state.positions[index].detach().double().cpu().numpy()
        speeds = state.velocities[index].detach().norm(dim=-1).double().cpu().numpy()
        return render_frame(positions, view, particle_radius=0.5 * self.config.particle_spacing,
                            meshes=self.object_meshes(state, index), speeds=speeds, text=text)
