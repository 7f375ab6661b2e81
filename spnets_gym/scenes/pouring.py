"""The *pouring* scene (paper §5.2, appendix D.2): tilt a cup of liquid about z to pour a target mass into a bowl."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Mapping

import numpy as np
import torch
import trimesh
from torch import Tensor

from spnets_gym import geometry
from spnets_gym.camera import CameraConfig
from spnets_gym.config import ConfigError, require_numbers
from spnets_gym.physics.pbf import FluidConfig, PhysicsTerms, SPNetConfig
from spnets_gym.physics.sdf import RevolvedSDF
from spnets_gym.physics.transforms import axis_angle_to_quaternion, identity_rotation, quaternion_to_matrix, world_to_local
from spnets_gym.scenes.base import (Scene, SceneConfig, SceneObject, SceneState, WorldBounds,
                                    memoized_on_state)
from spnets_gym.scenes.parts import GROUND_TRANSLATION, ground_object, lattice_count, liquid_lattice
from spnets_gym.scenes.variation import VariationSpec

__all__ = ["PouringConfig", "PouringScene"]


def _default_physics() -> SPNetConfig:
    # Cohesion and surface tension are off (the task needs a stream, not droplets holding together).
    # A falling stream reaches ~2.4 m/s (0.3 m drop); capped at 2.5 m/s, one step moves ≤ 4.2 cm, so
    # 6 collision sub-steps move ≤ 7 mm < half the 1.5 cm walls (no tunnelling through the bowl).
    return SPNetConfig(terms=PhysicsTerms(cohesion=False, surface_tension=False), max_speed=2.5,
                       collision_substeps=6)


def _default_camera() -> CameraConfig:
    return CameraConfig(eye=(-0.02, 0.22, 0.75), target=(-0.02, 0.15, 0.0))


def _default_bounds() -> WorldBounds:
    # Liquid beyond 0.4 m of the pivot has missed the 9 cm bowl for good.
    return WorldBounds(lower=(-0.4, -0.1, -0.4), upper=(0.4, 0.8, 0.4))


@dataclass(frozen=True)
class PouringConfig(SceneConfig):
    """Settings of :class:`PouringScene` (SI units; angles in radians; masses in grams).

    Attributes:
        cup_inner_radius: [m] radius of the cup's cavity.
        cup_height: [m] outer height of the cup (floor included).
        cup_wall: [m] side-wall thickness of the cup.
        cup_floor: [m] floor thickness of the cup.
        cup_elevation: [m] height of the upright cup's outer bottom above the ground.
        bowl_inner_radius: [m] radius of the bowl's opening.
        bowl_depth: [m] inner depth of the bowl.
        bowl_wall: [m] shell thickness of the bowl.
        bowl_x: [m] x of the bowl's axis; the pivot (the cup's outer lip on the bowl side) is at x = 0.
        fill_height: [m] height of the liquid column in the upright cup (lattice layers below it).
        source: the source container: ``"cup"`` (default) or ``"bottle"`` (:func:`~spnets_gym.geometry.bottle`:
            body, shoulder and narrow neck; wall and floor thickness ``cup_wall``, ``cup_floor``).
        fill_fraction: when set, the fill height is this fraction of the source's inner height (floor to
            mouth) instead of ``fill_height``, in (0, 1) (the perception sequences' 30/60/90 % full).
        bottle_inner_radius: [m] inner radius of the bottle's body.
        bottle_height: [m] outer height of the bottle (floor and neck included).
        bottle_neck_radius: [m] inner radius of the bottle's neck (the mouth).
        bottle_neck_length: [m] length of the bottle's straight neck.
        bottle_shoulder: [m] height of the bottle's conical shoulder.
        target_grams_min: [g] smallest target mass (sampling range and validation).
        target_grams_max: [g] largest target mass.
        switch_grams: [g] width of the smooth loss switch (sigmoid) at the target mass (default 1 g, about one
            particle: the paper's switch is a step). The regulariser's gradient is ~50× the lip term's, so
            even a weight w ≈ 0.02 turns a planner back: with 5 g, w reached that 20 g before the target,
            and gradient MPC undershot every one of the 11 paper targets (mean error 7 g, 10 of 11 within
            11 g); with 1 g, 4 g before it (mean 2.5 g, all 11 within 5 g; ``docs/control.md``).
        rotation_weight: [1/rad²·m] weight ``λ_θ`` of the rotation regulariser ``λ_θ θ²`` after the switch
            (the paper's form is 1).
        overshoot_weight: [m] weight ``λ_o`` of a per-step penalty ``λ_o · max(0, m_out − m*) / m_total`` on
            the liquid that has left the cup beyond the target (0, the paper: its loss does not see an
            overshoot, a planner that turns back in time does not need it). A hard count, so it adds no
            gradient: it is the task's real cost for learners that estimate values (a critic), which the
            paper's loss alone would teach to pour out everything.
        loss: ``"in_cup"`` (default): the lip term averages over the liquid still in the cup;
            ``"paper"``: over all the liquid (see the scene's docs).
        settle_speed: [m/s] liquid outside the cup counts as settled below this speed.
        upright_angle: [rad] the cup counts as upright when its tilt is below this.
        scripted_rate: [rad/s] tilt rate of the scripted controller (≤ the 1.5 rad/s limit).
        scripted_lead_grams: [g] the scripted controller starts turning back this much before the target.
    """

    episode_steps: int = 360
    physics: SPNetConfig = field(default_factory=_default_physics)
    fluid: FluidConfig = field(default_factory=lambda: FluidConfig(cohesion=0.0))
    camera: CameraConfig = field(default_factory=_default_camera)
    bounds: WorldBounds | None = field(default_factory=_default_bounds)
    jitter: float = 0.02
    cup_inner_radius: float = 0.045
    cup_height: float = 0.11
    cup_wall: float = 0.015
    cup_floor: float = 0.01
    cup_elevation: float = 0.18
    bowl_inner_radius: float = 0.09
    bowl_depth: float = 0.06
    bowl_wall: float = 0.015
    bowl_x: float = -0.06
    fill_height: float = 0.07
    source: Literal["cup", "bottle"] = "cup"
    fill_fraction: float | None = None
    bottle_inner_radius: float = 0.045
    bottle_height: float = 0.15
    bottle_neck_radius: float = 0.018
    bottle_neck_length: float = 0.03
    bottle_shoulder: float = 0.03
    target_grams_min: float = 75.0
    target_grams_max: float = 275.0
    switch_grams: float = 1.0
    rotation_weight: float = 1.0
    overshoot_weight: float = 0.0
    loss: Literal["in_cup", "paper"] = "in_cup"
    settle_speed: float = 0.15
    upright_angle: float = 0.1
    scripted_rate: float = 0.6
    scripted_lead_grams: float = 30.0

    def __post_init__(self) -> None:
        super().__post_init__()
        positive = ("cup_inner_radius", "cup_height", "cup_wall", "cup_floor", "cup_elevation", "bowl_inner_radius",
                    "bowl_depth", "bowl_wall", "fill_height", "switch_grams", "rotation_weight", "settle_speed",
                    "upright_angle", "scripted_rate", "bottle_inner_radius", "bottle_height", "bottle_neck_radius",
                    "bottle_neck_length", "bottle_shoulder")
        require_numbers(self, positive, minimum=0.0, strict=True)
        require_numbers(self, ("bowl_x", "target_grams_min", "target_grams_max", "scripted_lead_grams"))
        require_numbers(self, ("overshoot_weight",), minimum=0.0)
        if self.cup_wall >= self.cup_inner_radius:
            raise ValueError("PouringConfig.cup_wall must be smaller than cup_inner_radius")
        if self.bowl_wall >= self.bowl_inner_radius:
            raise ValueError("PouringConfig.bowl_wall must be smaller than bowl_inner_radius")
        if self.source not in ("cup", "bottle"):
            raise ValueError(f"PouringConfig.source must be 'cup' or 'bottle', got {self.source!r}")
        if self.fill_fraction is not None:
            require_numbers(self, ("fill_fraction",), minimum=0.0, strict=True)
            if self.fill_fraction >= 1.0:
                raise ValueError(f"PouringConfig.fill_fraction must lie in (0, 1), got {self.fill_fraction}")
        if self.source == "bottle":
            self.source_profile()  # raises for a bottle whose parts do not fit
        if self.cup_floor + self.source_fill_height >= self.source_height:
            raise ValueError("PouringConfig.fill_height must leave room below the rim: cup_floor + fill_height "
                             f"< the source's height, got {self.cup_floor} + {self.source_fill_height} >= "
                             f"{self.source_height}")
        if self.source_fill_height < self.particle_spacing:
            raise ValueError(f"PouringConfig.fill_height must hold at least one layer ({self.particle_spacing} m)")
        if self.cup_inner_radius < self.particle_spacing:
            raise ValueError("PouringConfig.cup_inner_radius must be at least one particle spacing")
        if not 0 <= self.target_grams_min <= self.target_grams_max:
            raise ValueError("PouringConfig.target_grams_min must satisfy 0 <= target_grams_min <= target_grams_max, "
                             f"got {self.target_grams_min}, {self.target_grams_max}")
        reach = math.hypot(self.source_height, 2 * (self.source_radius + self.cup_wall))
        if self.cup_elevation + self.source_height - reach <= self.bowl_wall + self.bowl_depth:
            raise ValueError("PouringConfig.cup_elevation is too low: the swinging cup would hit the bowl")

    # The source container: the cup's fields or the bottle's, by `source`.
    @property
    def source_height(self) -> float:
        """[m] outer height of the source container."""
        return self.cup_height if self.source == "cup" else self.bottle_height

    @property
    def source_radius(self) -> float:
        """[m] inner radius of the source's body (the liquid's lattice)."""
        return self.cup_inner_radius if self.source == "cup" else self.bottle_inner_radius

    @property
    def mouth_radius(self) -> float:
        """[m] inner radius of the source's opening (the cup's cavity, the bottle's neck)."""
        return self.cup_inner_radius if self.source == "cup" else self.bottle_neck_radius

    @property
    def source_fill_height(self) -> float:
        """[m] height of the liquid column in the upright source (``fill_fraction`` of its inner height, if set)."""
        if self.fill_fraction is None:
            return self.fill_height
        return self.fill_fraction * (self.source_height - self.cup_floor)

    def source_profile(self) -> np.ndarray:
        """The source container's wall cross-section ``(K, 2)`` in ``(r, y)`` [m] (cup or bottle profile)."""
        if self.source == "cup":
            return geometry.cup_profile(inner_radius=self.cup_inner_radius, height=self.cup_height,
                                        wall=self.cup_wall, bottom=self.cup_floor)
        return geometry.bottle_profile(**self._bottle_args())

    def _bottle_args(self) -> dict[str, float]:
        return dict(inner_radius=self.bottle_inner_radius, height=self.bottle_height, wall=self.cup_wall,
                    bottom=self.cup_floor, neck_radius=self.bottle_neck_radius, neck_length=self.bottle_neck_length,
                    shoulder=self.bottle_shoulder)

    def source_mesh(self) -> trimesh.Trimesh:
        """The source container's mesh (object frame: outer bottom at the origin, y up)."""
        if self.source == "cup":
            return geometry.cup(inner_radius=self.cup_inner_radius, height=self.cup_height, wall=self.cup_wall,
                                bottom=self.cup_floor)
        return geometry.bottle(**self._bottle_args())

    def cavity_profile(self) -> np.ndarray:
        """The source's cavity as a closed ``(r, y)`` polygon [m] (the inner surface, closed by the axis and mouth)."""
        profile = self.source_profile()
        inner = profile[5:] if self.source == "bottle" else profile[3:]  # from the mouth's inner edge to the axis
        return np.concatenate([[(0.0, self.source_height)], inner])


class PouringScene(Scene):
    """Pour a target mass of liquid from a cup into a bowl by turning the cup about z (paper D.2).

    **Geometry** (y up, ground ``y = 0``; defaults): a cup (:func:`~spnets_gym.geometry.cup`, exact
    :class:`RevolvedSDF` of its profile; cavity radius 4.5 cm, outer height 11 cm, 1.5 cm wall, 1 cm floor)
    held in the air, its outer bottom 18 cm above the ground when upright. It turns about a pivot at
    its **outer lip on the −x side** (world ``(0, 0.29, 0)``), so a positive angle (counter-clockwise
    seen from +z) tips it toward the bowl. A bowl (:func:`~spnets_gym.geometry.bowl`, opening radius
    9 cm, depth 6 cm, 1.5 cm shell, ~0.88 l; physics profile with 24 arc segments per turn) stands on
    the ground with its axis at ``x = −0.06``, under
    the pour. The ground is a solid box below ``y = 0`` (:func:`~spnets_gym.scenes.parts.ground_object`).
    Objects, in pose order: ``cup``, ``bowl``, ``ground``.

    **Liquid**: 343 particles (7 lattice layers of 49 at the 1 cm rest spacing, clipped to the cavity
    half a spacing from the walls, jittered by 2 % of the spacing) = 343 g at 1 g per particle. Pressure
    (with solid boundary density) and viscosity are on; cohesion and surface tension are off (not
    needed for a pour). ``max_speed = 2.5 m/s`` (a 0.3 m fall reaches ~2.4 m/s) and
    ``collision_substeps = 6`` keep a sub-step's travel (≤ 7 mm) under half the thinnest (1.5 cm) wall,
    so nothing tunnels into or through the bowl (checked in the tests: every particle stays outside
    every solid during a scripted pour).

    **Control**: ``cup_angular_velocity`` [rad/s] about world z, limit 1.5 rad/s; the controlled
    coordinate is the cup angle θ [rad] (0 = upright, unbounded, positive toward the bowl).

    **Variation**: ``target_grams`` (B,) ∈ [75, 275] g, uniform when sampled. ``target_grams_max`` must not
    exceed what the cup holds (343 g at the default resolution): a config that asks for more is an error.

    **Loss** (paper D.2, per step): with ``m_out`` the grams outside the cup's cavity and ``m*`` the target,
    ``w = sigmoid((m_out − m*) / switch_grams)`` computed from the *hard* particle count and **detached**
    (a piecewise-constant function of the controls, so gradients stay finite and exact), and

        ``l = (1 − w) · mean_i |p_i − p_lip| + w · λ_θ θ²``  (``λ_θ`` = ``rotation_weight``, 1 in the paper)

    plus, with ``overshoot_weight`` ``λ_o`` > 0 (not the paper's), ``λ_o · max(0, m_out − m*) / m_total``

    where the mean runs over the particles still in the cup (``loss = "in_cup"``, the default; membership
    detached) or over all of them (``loss = "paper"``, the paper's "all the liquid particles"). With the
    paper's form the liquid already in the bowl keeps pulling the lip towards the bowl: a planner stops
    tilting once that pull balances the pull of the liquid still in the cup, short of the target (89 g of
    a 100 g target in a first MPC run, the episode then settled), and nothing poured needs a pull.

    where ``p_lip`` is the point of the cup's inner rim nearest the bowl (world frame, follows the cup).
    Before the target has left the cup the loss pulls the liquid toward the lip (tilting the cup);
    after, it is the rotation regulariser that turns the cup upright.

    **Metrics** [g]: ``grams_poured`` (in the bowl's cavity, up to one spacing above the rim plane),
    ``grams_in_cup`` (in the cup's cavity, up to two spacings above its rim plane), and the rest, outside
    both cavities, in two parts: ``grams_spilled`` (lost beyond the world bounds, or below one spacing
    above the bowl's rim plane: on the ground, on the bowl's outside or rim — it can no longer fall into
    the bowl) and ``grams_in_flight`` (higher up and not lost: falling from the cup towards the bowl, or
    still on the cup's outside; it may yet land in the bowl). The four add up to the liquid's mass.
    ``target_grams``, ``pour_error_grams = |grams_poured − target_grams|``, and ``fraction_lost``.

    **Termination**: some liquid has left the cup, every particle outside the cup is slower than
    ``settle_speed`` (0.15 m/s), and the cup is upright (``cos θ > cos(upright_angle)``) or empty.

    **Scripted control**: tilt toward the bowl at ``scripted_rate`` (0.6 rad/s) until
    ``target − scripted_lead_grams`` have left the cup, then turn back (``−2θ`` rad/s, clipped to the limit).

    **World bounds**: ``|x|, |z| ≤ 0.4 m``, ``−0.1 ≤ y ≤ 0.8 m``: liquid that runs off that far has missed
    the bowl and is lost (it counts as spilled and settled).
    """

    name = "pouring"
    config_class = PouringConfig
    control_names = ("cup_angular_velocity",)
    control_limits = (1.5,)

    config: PouringConfig

    def __init__(self, config: PouringConfig | None = None, *, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        cfg = config if config is not None else PouringConfig()
        outer = cfg.mouth_radius + cfg.cup_wall
        #: Pivot (world) and the cup-frame point that sits on it: the outer lip on the −x (bowl) side.
        self.pivot = (0.0, cfg.cup_elevation + cfg.source_height, 0.0)
        self.pivot_local = (-outer, cfg.source_height, 0.0)
        #: Cup-frame lip point of the loss: the inner rim edge nearest the bowl.
        self.lip_local = (-cfg.mouth_radius, cfg.source_height, 0.0)
        # The bottle's cavity (its liquid lattice and what counts as in the source); None for the cup. Set
        # before nn.Module.__init__ (liquid_points needs it), so kept out of the module's registry (its
        # forward casts its buffers to the points' device and dtype).
        object.__setattr__(self, "_cavity", RevolvedSDF(cfg.cavity_profile()) if cfg.source == "bottle" else None)
        rho = (cfg.bowl_inner_radius**2 + cfg.bowl_depth**2) / (2.0 * cfg.bowl_depth)
        self._bowl_sphere = (rho, cfg.bowl_wall + rho)  # inner radius, centre height (bowl frame)
        self._bowl_top = cfg.bowl_wall + cfg.bowl_depth
        super().__init__(cfg, device=device, dtype=dtype)
        held = self.particle_count * self.particle_mass * 1000.0
        if cfg.target_grams_max > held:
            raise ConfigError(f"pouring: target_grams_max = {cfg.target_grams_max:g} g is more than the cup holds "
                              f"({held:g} g at resolution {cfg.resolution:g}); lower it or fill the cup higher")

    # ---------------------------------------------------------------- objects and poses
    def build_objects(self) -> list[SceneObject]:
        cfg = self.config
        bowl_args = dict(inner_radius=cfg.bowl_inner_radius, depth=cfg.bowl_depth, wall=cfg.bowl_wall)
        return [
            SceneObject(cfg.source, RevolvedSDF(cfg.source_profile()), cfg.source_mesh(), (200, 200, 210)),
            SceneObject("bowl", RevolvedSDF(geometry.bowl_profile(**bowl_args, segments=24)),
                        geometry.bowl(**bowl_args), (190, 150, 110)),
            ground_object(),
        ]

    def object_poses(self, controlled: Tensor, time: float,
                     variation: Mapping[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Cup turned by θ = ``controlled[:, 0]`` about the pivot; bowl and ground fixed."""
        angle = controlled[:, 0]
        batch = angle.shape[0]
        zeros = torch.zeros_like(angle)
        cup_rotation = axis_angle_to_quaternion(torch.stack([zeros, zeros, angle], dim=-1))
        cos, sin = torch.cos(angle), torch.sin(angle)
        a, b, _ = self.pivot_local
        px, py, _ = self.pivot
        cup_translation = torch.stack([px - (a * cos - b * sin), py - (a * sin + b * cos), zeros], dim=-1)
        fixed = torch.tensor([[self.config.bowl_x, 0.0, 0.0], GROUND_TRANSLATION], dtype=self.dtype, device=self.device)
        translation = torch.cat([cup_translation[:, None], fixed.expand(batch, 2, 3)], dim=1)
        rotation = torch.cat([cup_rotation[:, None],
                              identity_rotation(batch, 2, dtype=self.dtype, device=self.device)], dim=1)
        return translation, rotation

    # ---------------------------------------------------------------- initial state
    def liquid_points(self) -> Tensor:
        """The rest lattice in the upright cup's cavity ``(N, 3)`` float64 [m] (world frame).

        Lattice points (spacing ``s``, one on the axis) with radius ≤ ``cup_inner_radius − s/2`` and
        heights ``cup_floor + s/2 + k·s < cup_floor + fill_height`` (cup frame), moved to the world.
        """
        cfg = self.config
        s = cfg.particle_spacing
        reach = lattice_count(cfg.source_radius, s)
        layers = max(int(math.ceil(cfg.source_fill_height / s - 0.5 - 1e-9)), 1)
        # Upright cup: its frame is the world translated so that the pivot sits on the lip corner.
        offset = [p - q for p, q in zip(self.pivot, self.pivot_local)]
        radius = cfg.source_radius - 0.5 * s + 1e-9

        def in_cavity(points: Tensor) -> Tensor:
            keep = ((points[:, 0] - offset[0]) ** 2 + (points[:, 2] - offset[2]) ** 2).sqrt() <= radius
            if self._cavity is not None:  # the bottle's shoulder narrows the cavity: half a spacing from its walls
                local = points - torch.tensor(offset, dtype=points.dtype)
                keep = keep & (self._cavity(local) <= -0.5 * s + 1e-9)
            return keep

        return liquid_lattice((offset[0] - reach * s, offset[1] + cfg.cup_floor + 0.5 * s, offset[2] - reach * s),
                              (2 * reach + 1, layers, 2 * reach + 1), s, keep=in_cavity,
                              min_particles=cfg.min_particles, max_particles=cfg.max_particles,
                              what="pouring: the cup's liquid")

    def variation_specs(self) -> tuple[VariationSpec, ...]:
        cfg = self.config
        return (VariationSpec("target_grams", "float", low=cfg.target_grams_min, high=cfg.target_grams_max, unit="g"),)

    # ---------------------------------------------------------------- task
    def _grams(self, mask: Tensor) -> Tensor:
        """Grams ``(B,)`` of the particles selected by the ``(B, N)`` mask."""
        return mask.sum(dim=1).to(self.dtype) * (self.particle_mass * 1000.0)

    @memoized_on_state
    def _regions(self, state: SceneState) -> tuple[Tensor, Tensor]:
        """``(B, N)`` bool masks: particles in the cup's cavity, and in the bowl's cavity."""
        cfg = self.config
        local = world_to_local(state.positions, state.translation[:, :2], state.rotation[:, :2])  # (B, 2, N, 3)
        cup, bowl = local[:, 0], local[:, 1]
        cup_r2 = cup[..., 0] ** 2 + cup[..., 2] ** 2
        # Up to two spacings above the rim plane still counts as in the cup: in a tilted cup the liquid bulges
        # over the rim plane before it flows out (and falls back when the cup turns back); counting it as
        # poured would switch the loss to "turn back" early.
        top = cfg.source_height + 2.0 * cfg.particle_spacing
        if self._cavity is None:
            in_cup = (cup_r2 < cfg.cup_inner_radius**2) & (cup[..., 1] > cfg.cup_floor - 1e-6) & (cup[..., 1] < top)
        else:  # in the bottle's cavity, or bulging out of the mouth
            mouth = (cup_r2 < cfg.mouth_radius**2) & (cup[..., 1] >= cfg.source_height - 1e-6) & (cup[..., 1] < top)
            in_cup = (self._cavity(cup) < 0) | mouth
        rho, centre = self._bowl_sphere
        bowl_d2 = bowl[..., 0] ** 2 + (bowl[..., 1] - centre) ** 2 + bowl[..., 2] ** 2
        in_bowl = (bowl_d2 < rho**2) & (bowl[..., 1] < self._bowl_top + cfg.particle_spacing)
        return in_cup, in_bowl & ~in_cup

    def lip_point(self, state: SceneState) -> Tensor:
        """World position ``(B, 3)`` [m] of the cup's inner rim point nearest the bowl (differentiable)."""
        lip = torch.tensor(self.lip_local, dtype=self.dtype, device=self.device)
        rotation = quaternion_to_matrix(state.rotation[:, 0])  # (B, 3, 3)
        return state.translation[:, 0] + rotation @ lip

    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        """``(1 − w)·mean_i |p_i − p_lip| + w·λ_θ θ²`` with the detached switch ``w`` (see the class docs); ``(B,)``."""
        with torch.no_grad():
            in_cup, _ = self._regions(state)
            left = self._grams(~in_cup)
            excess = left - state.variation["target_grams"]
            weight = torch.sigmoid(excess / self.config.switch_grams)
            total = in_cup.shape[1] * self.particle_mass * 1000.0
            overshoot = self.config.overshoot_weight * excess.clamp_min(0.0) / total
            counted = torch.ones_like(in_cup) if self.config.loss == "paper" else in_cup
            counted = counted.to(state.positions.dtype)
        offset = state.positions - self.lip_point(state)[:, None]
        distance = (offset * offset).sum(-1).clamp_min(1e-18).sqrt()
        distance = (counted * distance).sum(dim=1) / counted.sum(dim=1).clamp_min(1.0)
        angle = state.controlled[:, 0]
        return (1.0 - weight) * distance + weight * self.config.rotation_weight * angle * angle + overshoot

    @torch.no_grad()
    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        in_cup, in_bowl = self._regions(state)
        poured = self._grams(in_bowl)
        in_cup_grams = self._grams(in_cup)
        outside = ~(in_cup | in_bowl)
        spilled = outside & self._landed_outside(state)
        target = state.variation["target_grams"].to(self.dtype)
        return {"grams_poured": poured, "grams_spilled": self._grams(spilled),
                "grams_in_flight": self._grams(outside & ~spilled), "grams_in_cup": in_cup_grams,
                "target_grams": target, "pour_error_grams": (poured - target).abs(),
                "fraction_lost": self.fraction_lost(state)}

    def _landed_outside(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: lost, or lower than one spacing above the bowl's rim plane (bowl frame) — liquid there
        that is not in the bowl's cavity can no longer fall into it (the test of ``grams_spilled``)."""
        local = world_to_local(state.positions.detach(), state.translation[:, 1:2], state.rotation[:, 1:2])[:, 0]
        low = local[..., 1] < self._bowl_top + self.config.particle_spacing
        return low | self.lost(state)

    @torch.no_grad()
    def scripted_control(self, state: SceneState) -> Tensor:
        cfg = self.config
        in_cup, _ = self._regions(state)
        left = self._grams(~in_cup)
        angle = state.controlled[:, 0]
        limit = self.control_limits[0]
        tilt = torch.full_like(angle, min(cfg.scripted_rate, limit))
        back = (-2.0 * angle).clamp(-limit, limit)
        pouring = left < state.variation["target_grams"] - cfg.scripted_lead_grams
        return torch.where(pouring, tilt, back)[:, None]

    @torch.no_grad()
    def terminated(self, state: SceneState) -> Tensor:
        cfg = self.config
        in_cup, _ = self._regions(state)
        outside = ~in_cup
        speed = state.velocities.norm(dim=-1)
        settled = torch.where(outside, speed, torch.zeros_like(speed)).amax(dim=1) < cfg.settle_speed
        upright = torch.cos(state.controlled[:, 0]) > math.cos(cfg.upright_angle)
        empty = ~in_cup.any(dim=1)
        return outside.any(dim=1) & settled & (upright | empty)

