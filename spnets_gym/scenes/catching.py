"""The catching scene (paper appendix D.2/D.3): catch a moving, dumping cup's stream in a cup on the ground."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import torch
from torch import Tensor

from spnets_gym import geometry
from spnets_gym.camera import CameraConfig
from spnets_gym.config import require_numbers
from spnets_gym.physics.pbf import FluidConfig, PhysicsTerms, SPNetConfig
from spnets_gym.physics.sdf import RevolvedSDF
from spnets_gym.physics.transforms import axis_angle_to_quaternion, identity_rotation, world_to_local
from spnets_gym.scenes.base import (Scene, SceneConfig, SceneObject, SceneState, WorldBounds,
                                    memoized_on_state)
from spnets_gym.scenes.parts import GROUND_TRANSLATION, fall_time, ground_object, lattice_count, liquid_lattice
from spnets_gym.scenes.variation import VariationSpec

__all__ = ["CatchingConfig", "CatchingScene"]

#: The paper's switch times [s] (appendix D.2).
PAPER_SWITCH_TIMES = (3.3, 4.4, 5.6, 6.7)


def _physics() -> SPNetConfig:
    # A particle falls ~0.45 m (≈ 3 m/s, 5 cm per 1/60 s step); 12 sub-steps move it ≈ 4 mm < half of
    # the 1 cm walls. Cohesion and surface tension are not needed for the task and are switched off.
    return SPNetConfig(collision_substeps=12,
                       terms=PhysicsTerms(cohesion=False, surface_tension=False))


def _fluid() -> FluidConfig:
    return FluidConfig(cohesion=0.0, surface_tension=0.0)


def _bounds() -> WorldBounds:
    # The source cup travels up to 0.67 m and the target cup follows it: 1.2 m leaves room for both.
    return WorldBounds(lower=(-1.2, -0.1, -0.5), upper=(1.2, 1.0, 0.5))


def _camera() -> CameraConfig:
    # Eye 1.3 m in front of the target cup, looking at the middle of the 0.5 m column between the
    # cups: the 60° view spans ≈ ±0.75 m vertically and ±1 m horizontally around the cup.
    return CameraConfig(eye=(0.0, 0.3, 1.3), target=(0.0, 0.25, 0.0))


@dataclass(frozen=True)
class CatchingConfig(SceneConfig):
    """The catching scene (SI units; angles in radians).

    Attributes:
        episode_steps: 480 = 8 s at 60 Hz (long enough for every paper switch time).
        source_inner_radius, source_height, source_wall: the source cup [m] (floor = wall).
        target_inner_radius, target_height, target_wall: the wider target cup on the ground [m].
        fill_height: liquid level above the source cup's inner floor [m].
        source_center_height: height of the source cup's centre (its rotation pivot) [m].
        source_start_x: the source cup's initial x [m].
        source_speed: the source cup's x speed [m/s].
        tilt_angle: the source cup first tilts linearly to this angle [rad] (about where it starts to spill)...
        tilt_time: ...reaching it at this time [s],
        rotation_rate: then keeps rotating at this rate [rad/s]...
        max_rotation: ...up to this final tilt [rad].
        target_start_x: the target cup's initial x [m].
        max_velocity: limit of the control ``target_cup_velocity_x`` [m/s].
        switch_times: switch times [s] sampled (uniformly) when no variation is given.
        rotation_senses: rotation senses sampled (+1 = CCW, pours from the left; −1 = CW).
        loss: ``"landing"`` (default) or ``"paper"``: which x the loss compares with the cup's (see the
            scene's docs).
        loss_height_scale: height scale of the loss weight ``1/(1 + max(y − rim, 0)/scale)`` [m].
        settle_speed: speed below which a particle counts as settled (termination) [m/s].
        ground_layer: particles below this height outside both cups are "on the ground" [m].
    """

    episode_steps: int = 480
    physics: SPNetConfig = field(default_factory=_physics)
    fluid: FluidConfig = field(default_factory=_fluid)
    camera: CameraConfig = field(default_factory=_camera)
    bounds: WorldBounds | None = field(default_factory=_bounds)
    source_inner_radius: float = 0.04
    source_height: float = 0.1
    source_wall: float = 0.01
    target_inner_radius: float = 0.08
    target_height: float = 0.1
    target_wall: float = 0.01
    fill_height: float = 0.07
    source_center_height: float = 0.5
    source_start_x: float = 0.0
    source_speed: float = 0.1
    tilt_angle: float = 0.9
    tilt_time: float = 1.0
    rotation_rate: float = 0.2
    max_rotation: float = 2.6
    target_start_x: float = 0.0
    max_velocity: float = 0.5
    switch_times: tuple[float, ...] = PAPER_SWITCH_TIMES
    rotation_senses: tuple[int, ...] = (1,)
    loss: Literal["landing", "paper"] = "landing"
    loss_height_scale: float = 0.1
    settle_speed: float = 0.3
    ground_layer: float = 0.03

    def __post_init__(self) -> None:
        super().__post_init__()
        positive = ("source_inner_radius", "source_height", "source_wall", "target_inner_radius", "target_height",
                    "target_wall", "fill_height", "source_center_height", "max_velocity", "loss_height_scale",
                    "settle_speed", "ground_layer", "tilt_time")
        require_numbers(self, positive, minimum=0.0, strict=True)
        require_numbers(self, ("source_speed", "tilt_angle", "rotation_rate", "max_rotation"), minimum=0.0)
        require_numbers(self, ("source_start_x", "target_start_x"))
        for prefix in ("source", "target"):
            radius, wall = getattr(self, f"{prefix}_inner_radius"), getattr(self, f"{prefix}_wall")
            if wall >= radius or wall >= getattr(self, f"{prefix}_height"):
                raise ValueError(f"CatchingConfig.{prefix}_wall must be below {prefix}_inner_radius and "
                                 f"{prefix}_height, got {wall}")
        if self.fill_height > self.source_height - self.source_wall:
            raise ValueError(f"CatchingConfig.fill_height must fit the source cavity "
                             f"({self.source_height - self.source_wall} m), got {self.fill_height}")
        if self.source_center_height - 0.5 * self.source_height <= self.target_height:
            raise ValueError("CatchingConfig.source_center_height: the source cup must hang above the target cup")
        if self.tilt_angle > self.max_rotation:
            raise ValueError(f"CatchingConfig.tilt_angle must not exceed max_rotation, got {self.tilt_angle}")
        duration = self.episode_steps * self.physics.timestep
        if not self.switch_times or not all(0.0 < t < duration for t in self.switch_times):
            raise ValueError(f"CatchingConfig.switch_times must be non-empty and within (0, {duration:g}) s, "
                             f"got {self.switch_times}")
        if not self.rotation_senses or not all(s in (-1, 1) for s in self.rotation_senses):
            raise ValueError(f"CatchingConfig.rotation_senses must be a non-empty list of ±1, got {self.rotation_senses}")


class CatchingScene(Scene):
    """Catching (paper D.2): move a cup on the ground under the stream of a moving, dumping cup.

    **Geometry** (y up, ground y = 0; default config): object 0, the *source cup*
    (``geometry.cup``: cavity radius 4 cm, 10 cm tall, 1 cm walls and floor; physics
    ``RevolvedSDF(cup_profile)``) is scripted: its centre hangs at y = 0.5 m and moves along x at
    0.1 m/s in ``initial_direction`` until ``switch_time`` and back afterwards; it rotates about z
    (about its centre), first linearly to 0.9 rad at t = 1 s, then at 0.2 rad/s (up to 2.6 rad);
    ``rotation_sense`` +1 = counter-clockwise = pouring out of its left side (−x), −1 = clockwise.
    The liquid starts to leave at t ≈ 1.5 s and the cup is empty at t ≈ 5.5 s (≈ 1.8 rad), so the
    stream runs through the 3.3 / 4.4 s switches; at 5.6 / 6.7 s only the last drops are in the air. Object 1, the *target cup* (cavity radius 8 cm, 10 cm tall, 1 cm walls), stands on
    the ground at x = ``controlled[:, 0]``; its outer foot is chamfered by one wall thickness so that
    liquid sliding on the ground is not wedged into the 90° corner between cup and ground. Object 2 is the ground (a solid box below y = 0,
    2 × 0.5 × 2 m half extents). Liquid: 259 particles at 1 cm spacing (1 g each, 259 g) on a
    jittered lattice filling the source cavity 7 cm deep. Physics: pressure, viscosity and
    collisions (boundary density on); cohesion and surface tension are switched off (not needed to
    catch a stream); ``collision_substeps = 12`` so that a sub-step moves a falling particle
    (≈ 3 m/s) less than half of the 1 cm walls.

    **Control**: ``target_cup_velocity_x`` [m/s], limit 0.5 m/s (integrated into the cup's x).

    **Variation** (``state.variation``, ``(B,)`` tensors): ``initial_direction`` ∈ {−1, +1} (long),
    ``switch_time`` [s] (float; sampled from ``config.switch_times`` = the paper's 3.3 / 4.4 / 5.6 /
    6.7 s, any value in (0, episode length) accepted when given), ``rotation_sense`` ∈ {+1 (CCW),
    −1 (CW)} (long; sampled from ``config.rotation_senses`` = (+1,) as in the paper's training).
    Missing keys of a given variation are sampled; unknown keys and bad values raise ``ValueError``
    (:mod:`spnets_gym.scenes.variation`).

    **Loss** (paper D.2: the x distance of the liquid to the target cup's centre line, weighted inversely by
    height above the cup), per step, over the particles ``i`` that are *on their way*: out of the source
    cavity, not caught, not lost, above the target cup's rim (liquid that is caught or already on the ground
    no longer pulls the cup):
    ``l = Σ_i a_i w_i d_i / max(Σ_i a_i, 1)`` with ``d_i = sqrt((x̂_i − x_cup)² + δ²) − δ`` (δ = 1 mm, a
    smooth |·|) and ``w_i = 1 / (1 + max(y_i − y_rim, 0)/s)`` (``y_rim`` the rim height, ``s`` =
    ``loss_height_scale`` = 0.1 m). ``x̂_i`` is where particle ``i`` will cross the rim height on its
    ballistic path, ``x̂_i = x_i + v_x,i t_i`` with ``y_i + v_y,i t_i − g t_i²/2 = y_rim`` (``loss = "landing"``,
    the default): a stream takes ~17 steps to fall from the source, longer than the planner's 10-step
    horizon, so the paper's current-x distance (``loss = "paper"``, where ``x̂_i = x_i`` and every released
    particle counts, caught or not) pulls the cup towards where the stream *was*. The membership ``a_i`` is
    detached (a piecewise-constant set indicator); gradients flow through the particles' positions and
    velocities and ``x_cup``. The loss is exactly 0 while no liquid is in the air.

    **Metrics** (``(B,)``): ``fraction_caught`` (inside the target cavity: r < inner radius and
    floor ≤ y ≤ rim, in the cup's frame), ``fraction_in_source`` (inside the source cavity),
    ``fraction_on_ground`` (in neither and below ``ground_layer`` = 3 cm), ``fraction_in_air``
    (the rest), ``fraction_lost`` (beyond the world bounds; also counted on the ground or in the air), and
    ``caught_grams``, ``on_ground_grams``. The first four partition the liquid; so do ``fraction_caught``,
    ``fraction_in_source``, ``fraction_on_ground_not_lost``, ``fraction_in_air_not_lost`` (on the ground,
    in the air, and within the world bounds) and ``fraction_lost`` (a lost particle is frozen outside the
    bounds, so it is in no cup unless a cup is driven out of the bounds itself).

    **Termination**: the source cup holds no particle and every particle is either on the ground, lost
    (beyond the world bounds ``|x| ≤ 1.2 m``, ``|z| ≤ 0.5 m``, ``−0.1 ≤ y ≤ 1 m``, where it stops being
    simulated), or caught and slower than ``settle_speed`` (0.3 m/s).

    **Camera**: eye (0, 0.3, 1.3) m looking at (0, 0.25, 0) m, 60°, 160 × 120, following the target
    cup's x (:meth:`camera_offset`).

    **Scripted control**: a proportional controller (gain 6 /s, clipped to the limit) moving the cup
    under the predicted landing point (ballistic, at rim height) of the falling particles, weighted
    towards those landing soonest; with nothing in the air it aims under the source cup's pouring lip.
    """

    name = "catching"
    config_class = CatchingConfig
    control_names = ("target_cup_velocity_x",)
    control_limits = (0.5,)

    config: CatchingConfig

    def __init__(self, config: CatchingConfig | None = None, **kwargs: Any) -> None:
        config = config if config is not None else CatchingConfig()
        if not isinstance(config, CatchingConfig):
            raise ValueError(f"catching needs a CatchingConfig, got {type(config).__name__}")
        self.control_limits = (float(config.max_velocity),)
        super().__init__(config, **kwargs)

    # ------------------------------------------------------------------ geometry
    def build_objects(self) -> list[SceneObject]:
        c = self.config
        source = dict(inner_radius=c.source_inner_radius, height=c.source_height, wall=c.source_wall,
                      bottom=c.source_wall)
        target = dict(inner_radius=c.target_inner_radius, height=c.target_height, wall=c.target_wall,
                      bottom=c.target_wall)
        # The target cup stands on the ground: its foot is chamfered (see geometry.cup_profile).
        target = dict(target, foot_chamfer=c.target_wall)
        return [
            SceneObject("source_cup", RevolvedSDF(geometry.cup_profile(**source)), geometry.cup(**source), (200, 120, 60)),
            SceneObject("target_cup", RevolvedSDF(geometry.cup_profile(**target)), geometry.cup(**target),
                        (60, 120, 200)),
            ground_object(),
        ]

    # ------------------------------------------------------------------ script
    def source_angle(self, time: float | Tensor, rotation_sense: Tensor) -> Tensor:
        """The source cup's tilt about z ``(B,)`` [rad] at ``time`` [s] (a float or ``(B,)``; positive = CCW)."""
        c = self.config
        t = torch.as_tensor(time, dtype=self.dtype, device=rotation_sense.device)
        ramp = c.tilt_angle * t.clamp_min(0.0) / c.tilt_time
        turning = (c.tilt_angle + c.rotation_rate * (t - c.tilt_time)).clamp_max(c.max_rotation)
        angle = torch.where(t <= c.tilt_time, ramp, turning)
        return rotation_sense.to(self.dtype) * angle

    def source_x(self, time: float | Tensor, initial_direction: Tensor, switch_time: Tensor) -> Tensor:
        """The source cup's x ``(B,)`` [m] at ``time`` [s]: out at ``source_speed``, back after ``switch_time``."""
        c = self.config
        t = torch.as_tensor(time, dtype=switch_time.dtype, device=switch_time.device).expand_as(switch_time)
        travelled = torch.minimum(t, switch_time) - torch.clamp(t - switch_time, min=0.0)
        return c.source_start_x + c.source_speed * initial_direction.to(self.dtype) * travelled

    def object_poses(self, controlled: Tensor, time: float | Tensor,
                     variation: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Poses ``(B, 3, 3)``, ``(B, 3, 4)`` of source cup, target cup and ground at ``time`` [s] (float or ``(B,)``)."""
        c = self.config
        batch = controlled.shape[0]
        dtype, device = controlled.dtype, controlled.device
        angle = self.source_angle(time, variation["rotation_sense"]).to(device=device, dtype=dtype)
        x = self.source_x(time, variation["initial_direction"], variation["switch_time"]).to(device=device, dtype=dtype)
        half = 0.5 * c.source_height  # pivot = the cup's centre, (0, half, 0) in its frame
        source_t = torch.stack([x + half * torch.sin(angle), c.source_center_height - half * torch.cos(angle),
                                torch.zeros_like(x)], dim=-1)
        zeros = torch.zeros_like(angle)
        source_q = axis_angle_to_quaternion(torch.stack([zeros, zeros, angle], dim=-1))
        target_t = torch.stack([controlled[:, 0], torch.zeros_like(controlled[:, 0]),
                                torch.zeros_like(controlled[:, 0])], dim=-1)
        ground_t = torch.tensor(GROUND_TRANSLATION, dtype=dtype, device=device).expand(batch, 3)
        translation = torch.stack([source_t, target_t, ground_t], dim=1)
        identity = identity_rotation(batch, dtype=dtype, device=device)
        rotation = torch.stack([source_q, identity, identity], dim=1)
        return translation, rotation

    # ------------------------------------------------------------------ variation and initial state
    def variation_specs(self) -> tuple[VariationSpec, ...]:
        c = self.config
        duration = c.episode_steps * self.timestep
        return (VariationSpec("initial_direction", "int", choices=(-1, 1)),
                VariationSpec("switch_time", "float", low=0.0, high=duration, exclusive=True,
                              sample_from=c.switch_times, unit="s"),
                VariationSpec("rotation_sense", "int", choices=(-1, 1), sample_from=c.rotation_senses))

    def liquid_points(self) -> Tensor:
        """The initial liquid ``(N, 3)`` float64 [m]: a lattice at the rest spacing filling the source cavity.

        Lattice points with ``r ≤ inner_radius − spacing/2`` and ``wall + spacing/2 ≤ y ≤ wall +
        fill_height − spacing/2`` (source-cup frame, upright at t = 0), placed at the cup's initial pose
        (its x at t = 0 is ``source_start_x`` whatever the variation).
        """
        c = self.config
        s = c.particle_spacing
        radius = c.source_inner_radius - 0.5 * s
        reach = lattice_count(radius, s)
        base = c.source_center_height - 0.5 * c.source_height

        def in_cavity(points: Tensor) -> Tensor:
            return (points[:, 0] - c.source_start_x) ** 2 + points[:, 2] ** 2 <= radius**2 + 1e-12

        return liquid_lattice((c.source_start_x - reach * s, base + c.source_wall + 0.5 * s, -reach * s),
                              (2 * reach + 1, lattice_count(c.fill_height, s), 2 * reach + 1), s, keep=in_cavity,
                              min_particles=c.min_particles, max_particles=c.max_particles,
                              what="catching: the source cup's liquid")

    def initial_controlled(self, batch_size: int, variation: Mapping[str, Tensor]) -> Tensor:
        """The target cup starts at ``target_start_x``."""
        return torch.full((batch_size, 1), self.config.target_start_x, dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ task
    def _local(self, positions: Tensor, state: SceneState, index: int) -> Tensor:
        """Particles ``(B, N, 3)`` in the frame of object ``index``."""
        return world_to_local(positions, state.translation[:, index:index + 1],
                              state.rotation[:, index:index + 1])[:, 0]

    @memoized_on_state
    def _in_cups(self, state: SceneState) -> tuple[Tensor, Tensor]:
        """``(B, N)`` bool each: inside the source cup's cavity, inside the target cup's (once a step: the loss, the
        metrics and the termination ask)."""
        positions = state.positions.detach()
        return self._in_cup(positions, state, 0), self._in_cup(positions, state, 1)

    def _in_cup(self, positions: Tensor, state: SceneState, index: int) -> Tensor:
        """``(B, N)`` bool: inside the cavity of cup ``index`` (r < inner radius, floor ≤ y ≤ rim)."""
        c = self.config
        radius, height, wall = ((c.source_inner_radius, c.source_height, c.source_wall) if index == 0
                                else (c.target_inner_radius, c.target_height, c.target_wall))
        local = self._local(positions, state, index)
        r2 = local[..., 0] ** 2 + local[..., 2] ** 2
        return (r2 < radius**2) & (local[..., 1] >= wall) & (local[..., 1] <= height)

    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        """Height-weighted x distance of the liquid on its way to the target cup's centre line ``(B,)`` [m].

        See the class docs (``config.loss`` selects the predicted landing x or the paper's current x).
        """
        c = self.config
        positions = state.positions
        rim = c.target_height
        with torch.no_grad():
            in_source_cup, caught = self._in_cups(state.detach())
            released = ~in_source_cup
            if c.loss == "paper":
                counted = released
            else:
                counted = released & ~caught & ~self.lost(state) & (positions.detach()[..., 1] > rim)
            counted = counted.to(positions.dtype)
        x_cup = state.translation[:, 1, 0].unsqueeze(-1)
        height = torch.relu(positions[..., 1] - rim)
        if c.loss == "paper":
            x = positions[..., 0]
        else:
            time = fall_time(state.velocities[..., 1], height, -float(self.spnet.config.gravity[1]))  # to the rim
            x = positions[..., 0] + state.velocities[..., 0] * time
        dx = x - x_cup
        delta = 1e-3
        distance = torch.sqrt(dx * dx + delta * delta) - delta
        weight = 1.0 / (1.0 + height / c.loss_height_scale)
        return (counted * weight * distance).sum(-1) / counted.sum(-1).clamp_min(1.0)

    @memoized_on_state
    def _classify(self, state: SceneState) -> tuple[Tensor, Tensor, Tensor]:
        positions = state.positions.detach()
        in_cup, caught = self._in_cups(state)
        in_source = in_cup & ~caught
        on_ground = ~caught & ~in_source & (positions[..., 1] < self.config.ground_layer)
        return caught, in_source, on_ground

    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        """``fraction_caught``, ``fraction_in_source``, ``fraction_on_ground``, ``fraction_in_air`` (with lost
        particles), ``fraction_on_ground_not_lost``, ``fraction_in_air_not_lost``, ``fraction_lost``, grams."""
        with torch.no_grad():
            caught, in_source, on_ground = self._classify(state)
            lost = self.lost(state)
            count = max(state.positions.shape[1], 1)
            grams = self.particle_mass * 1000.0
            f = lambda mask: mask.to(self.dtype).sum(-1) / count  # noqa: E731
            in_air = ~(caught | in_source | on_ground)
            return {
                "fraction_caught": f(caught),
                "fraction_in_source": f(in_source),
                "fraction_on_ground": f(on_ground),
                "fraction_in_air": f(in_air),
                "fraction_on_ground_not_lost": f(on_ground & ~lost),
                "fraction_in_air_not_lost": f(in_air & ~lost),
                "caught_grams": caught.to(self.dtype).sum(-1) * grams,
                "on_ground_grams": on_ground.to(self.dtype).sum(-1) * grams,
                "fraction_lost": f(lost),
            }

    def terminated(self, state: SceneState) -> Tensor:
        """``(B,)``: the source is empty and every particle is on the ground (lost) or caught and slower than ``settle_speed``."""
        with torch.no_grad():
            caught, in_source, on_ground = self._classify(state)
            slow = state.velocities.detach().norm(dim=-1) < self.config.settle_speed
            return ~in_source.any(-1) & ((caught & slow) | on_ground | self.lost(state)).all(-1)

    def camera_offset(self, state: SceneState) -> Tensor:
        """The camera follows the target cup's x: ``(B, 3)`` [m]."""
        return self.camera.follow_offset(state.translation[:, 1, 0].detach())

    def scripted_control(self, state: SceneState) -> Tensor:
        """P-control of the cup's x towards the predicted landing point of the falling liquid ``(B, 1)`` [m/s]."""
        c = self.config
        with torch.no_grad():
            positions = state.positions.detach()
            velocities = state.velocities.detach()
            cup_x = state.controlled[:, 0].detach()
            rim = c.target_height
            g = -float(self.spnet.config.gravity[1])
            caught, in_source, _ = self._classify(state)
            height = positions[..., 1] - rim
            falling = ~caught & ~in_source & (height > 0)
            t_land = fall_time(velocities[..., 1], height.clamp_min(0.0), g, eps=0.0)  # to the rim
            landing = positions[..., 0] + velocities[..., 0] * t_land
            weight = falling.to(self.dtype) * torch.exp(-t_land / 0.1)
            total = weight.sum(-1)
            aim_fall = (weight * landing).sum(-1) / total.clamp_min(1e-30)
            # Nothing in the air: aim under the source cup's pouring lip (the rim point lowest in y).
            angle = self.source_angle(self.time(state), state.variation["rotation_sense"])
            source_x = state.translation[:, 0, 0] - 0.5 * c.source_height * torch.sin(angle)
            lip_x = source_x - torch.sign(angle) * c.source_inner_radius * torch.cos(angle) \
                - c.source_height * 0.5 * torch.sin(angle)
            aim = torch.where(total > 1e-12, aim_fall, lip_x)
            control = 6.0 * (aim - cup_x)
            limit = c.max_velocity
            return control.clamp(-limit, limit).unsqueeze(-1).to(self.dtype)
