"""SPNet: one Position Based Fluids timestep as a differentiable network (paper Fig. 1, §4, App. A–B).

The step, for particle positions ``P`` and velocities ``V`` of shape ``(B, N, D)``::

    V' = V + Δt·g                                   (external forces; optional speed cap)
    P' = P + Δt·V'                                  (prediction — the paper prints V'/Δt, a typo)
    P' = SWEEP(P → P', object poses)                (optional collision sub-steps against tunnelling)
    pairs = neighbours(P', h)                       (once per step; reused by every iteration)
    repeat `iterations` times:
        ΔP = ΔP_pressure + ΔP_cohesion + ΔP_surface  (relaxed by the neighbour count)
             + ΔP_constraints                        (optional, e.g. SOLVEPERCEPTION; see below)
        P' = SOLVEOBJECTCOLLISIONS(P' + ΔP)          (ConvSDF, §4.2)
    V' = (P' − P)/Δt
    V' = V' + APPLYVISCOSITY(P', V')

Extra constraints (``forward(..., constraints=[c, ...])``; e.g. SOLVEPERCEPTION, paper appendix E): each is a
callable ``c(P' (B, N, D) [m], context: ConstraintContext) -> ΔP^c (B, N, D) [m]`` called in every solver pass
after the pressure/cohesion/surface-tension correction, whose result is added to the same sum (Figure 1,
line 8), so the velocity update (line 11) carries it. It is not relaxed or limited by the step (a constraint
caps itself). ``None`` or an empty list computes nothing extra: the step is bit for bit the plain one.

Terms (units: positions in metres; "density" is the kernel-weighted particle number ``Σ_j W_ρ``):

* pressure  ``δp_i = Σ_j n_ji (ω_i + ω_j) W_ω(d_ij)``, ``ω = λ_ω κ⁻¹ max(ρ − ρ₀, 0)``, where
  ``κ = Σ_j W_ω(|x_j|)²`` over the rest lattice. ``λ_ω`` is therefore dimensionless: ``λ_ω = 1`` is the
  Macklin–Müller Newton step of a fully surrounded particle (the paper's λ_ω equals ``λ_ω / κ``).
* cohesion  ``δp_i = λ_c h Σ_j n_ij W_c(d_ij)`` (``n_ij`` points from i to j; ×h makes λ_c dimensionless).
* surface tension ``δp_i = λ_s h Σ_j (n_j − n_i) I(d_ij < h)`` with *outward* normals
  ``n_k = Σ_j n_jk W_c(d_kj)``. The appendix's normal ``Σ_j n_kj W_c`` points inward, which makes the
  term push surface particles outward; with outward normals it contracts the surface. The appendix's ``λ_s/ρ₀`` is replaced by ``λ_s h`` so that λ_s is dimensionless like λ_c.
* timestep scaling of cohesion and surface tension (``tension_timestep = Δt₀``, default 1/60 s; not in
  the paper): both are position corrections with no rest state of their own, so in the paper's form
  their per-pass displacement is independent of Δt and acts like an acceleration ∝ 1/Δt². At Δt = 1/240
  a resting box of liquid then boils (mean speed ~1 m/s, volume +60 %) instead of converging. Their
  per-pass corrections are multiplied by ``(Δt/Δt₀)²``, which leaves the model unchanged at Δt = Δt₀ and
  makes it converge as Δt → 0; ``None`` gives the paper's form.
* iteration scaling of cohesion and surface tension (``tension_iterations = K₀``, default 3; not in the
  paper): for the same reason their displacement per *step* grows with the number of solver passes K
  (each pass adds its own), so a λ_c fitted at 3 passes is a different liquid at 6 (identification against
  a 6-pass truth found λ_c ≈ 1.7× the truth). Their per-pass corrections are multiplied by ``K₀/K``,
  which leaves the model unchanged at K = K₀ and makes λ_c and λ_s mean the same at every K; ``None``
  gives the paper's form.
* correction limit: one pass moves a particle at most ``correction_limit · h`` (direction kept).
* relaxation: the summed correction of particle i is divided by ``max(n_i / (1 + r), 1)``, with ``n_i``
  its neighbour count, as in the original SPNets implementation (``relaxation = r``; ``None`` = off).
* viscosity ``δv_i = Δt λ_v/ρ₀ Σ_j (v_j − v_i) W_ρ(d_ij)``. Explicit, it overshoots once the blend
  factor ``α_i = Δt λ_v Σ_j W_ρ(d_ij) / ρ₀`` exceeds 1 (the paper's λ_v = 120 at Δt = 1/60 gives α ≈ 1.4);
  with ``viscosity_limit = a`` the factor is clamped to ``min(α_i, a)`` per particle, which keeps the
  update a convex blend of a particle's and its neighbours' velocities (stable for ``a ≤ 1``). ``None``
  gives the paper's explicit update unchanged.

Smooth variants (``smooth = True``; not in the paper): the step is piecewise — the pressure's
``max(ρ − ρ₀, 0)``, the neighbour count ``Σ_j I(d_ij < h)`` and its ``max(·, 1)`` in the relaxation, the
speed, correction and viscosity caps — so autograd gives the gradient of the branch taken, and a finite
difference over a few mm of control can straddle many kinks. With ``smooth`` each switch becomes a C¹
function equal to the original away from the switch, for gradient-based control:

* ``max(x, 0)`` → ``x²/(2δ)`` on ``[0, δ]``, ``x − δ/2`` above (δ = 1 % of ρ₀; unchanged at and below rest);
* the neighbour count → ``Σ_j W_ρ(d_ij) · n₀ / (ρ₀ − W_ρ(0))`` (equal to the hard count on the rest
  lattice ``n₀``; ``W_ρ`` and its slope vanish at ``h``), and ``max(n, 1)`` → a smooth maximum;
* the caps ``x · L / max(|x|, L)`` → ``x / (1 + (|x|/L)⁸)^{1/8}`` (≤ 0.05 % below ``x`` for ``|x| ≤ L/2``,
  8 % below ``L`` at ``|x| = L``);
* the viscosity blend's ``min(α, a)`` → ``(α⁻⁸ + a⁻⁸)^{−1/8}``.

Solid boundaries (``boundary_density``, on by default; not in the paper): a particle at distance ``s``
from the nearest object surface lacks the neighbours the solid displaces, so without help PBF packs the
liquid next to walls until the kernel density reaches ρ₀ (a resting 1k-particle block loses ~40 % of
its volume). The solid is treated as a half-space of rest liquid: ``ρ_i += ρ₀ f(s/h)`` with the closed
form ``f(σ) = (1 − 30 G(σ))/2``, ``G(σ) = σ/12 − σ³/6 + σ⁴/6 − σ⁵/20`` (the share of ``∫W_ρ`` beyond a
plane at distance σh), and the wall pushes back with the mirrored pressure
``δp_i = 2 ω_i (−∂ρ_wall/∂s) ∇s``. Exact for planar walls thicker than h in 3-D; an approximation near
thin walls and corners; not applied in 2-D (the share there is another function).

Friction (``SPNet(..., friction=[(μ_s, μ_k), ...])``, one pair per object; not in the paper): Coulomb
friction in the position-based form of Macklin et al. 2014 ("Unified Particle Physics", §6.1), applied
in every collision pass of the step (each sweep sub-step and each solver pass). A pass measures the
particle's displacement relative to the object it touches from the start of the step,
``Δx = P' − T_now(T_prev⁻¹(P))`` (``T_prev`` = the pose at the step's start, or ``T_now`` for a static
object), takes its tangential part ``Δx_⊥`` and removes it entirely while ``|Δx_⊥| < μ_s d`` (static),
else shortens it by ``μ_k d`` (kinetic). ``d`` [m] is the normal displacement the contact gave in that
pass: the collision's penetration ``R`` plus, with ``boundary_density``, the walls' mirrored-pressure
push of the solver pass before it (in a liquid resting on a wall that push, not the penetration,
carries the weight, and the collision projection rarely acts). Measured from the step's start, the
passes add up: the step removes at most ``μ_k Σ d``, and a particle on a plane under gravity gets the
exact discrete Coulomb law, acceleration ``g (sin α − μ_k cos α)`` above the friction angle and none
below it. The coefficients are dimensionless and not learnable; the static/kinetic choice is a branch
(not differentiated) and the rest is differentiable w.r.t. positions, velocities and object poses.
``None`` (or all zeros) computes no friction at all, bit for bit the frictionless step.

A term that is switched off in :class:`PhysicsTerms`, or whose λ is 0 when the network is built, is not
computed at all (:attr:`SPNet.active_terms`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint as torch_checkpoint

from spnets_gym.physics.convsdf import SDFCollision, check_friction
from spnets_gym.physics.convsp import DISTANCE_FLOOR, pair_geometry
from spnets_gym.physics.fused_pass import FusedSolverPass, fused_viscosity
from spnets_gym.physics.kernels import cohesion as cohesion_kernel
from spnets_gym.physics.kernels import dspiky, spiky
from spnets_gym.physics.neighbors import NeighborList, find_neighbors
from spnets_gym.physics.pair_ops import (
    pair_convolve,
    pair_scatter,
    pair_scatter_scaled,
    pair_sum,
)
from spnets_gym.physics.sdf import SDF
from spnets_gym.physics.transforms import interpolate_rotation, rotation_matrix

__all__ = [
    "Constraint",
    "ConstraintContext",
    "FluidConfig",
    "FluidParams",
    "PhysicsTerms",
    "RestLattice",
    "SPNet",
    "SPNetConfig",
    "rest_lattice_constants",
    "water_particle_mass",
]

WATER_DENSITY = 1000.0  # [kg/m³]
#: [m] added to the collision margin when a bound decides that a particle cannot reach an object this step
#: (covers float32 round-off of the sub-step positions, ~1e-6 m; a bound that is this loose skips nothing wrong).
NEAR_SLACK = 1e-5


def _soft_cap(squared_length: Tensor, limit: float) -> Tensor:
    """The factor ``(1 + (|x|/L)⁸)^{−1/8}`` that softly caps a vector of squared length |x|² at ``limit`` L.

    Taking |x|² (not |x|) keeps the gradient finite at x = 0, where a norm's is not.
    """
    ratio = squared_length / (limit * limit)
    return (1.0 + ratio**4) ** -0.125


def _smooth_relu(x: Tensor, width: float) -> Tensor:
    """C¹ ``max(x, 0)``: 0 below 0, ``x²/(2δ)`` on ``[0, δ]``, ``x − δ/2`` above (δ = ``width``)."""
    inside = x.clamp(0.0, width)
    return torch.where(x > width, x - 0.5 * width, inside * inside / (2.0 * width))


def _smooth_max_one(x: Tensor, width: float = 0.25) -> Tensor:
    """C^∞ ``max(x, 1)`` (within ``width/2`` of it): ``(x + 1 + sqrt((x − 1)² + width²)) / 2``."""
    return 0.5 * (x + 1.0 + torch.sqrt((x - 1.0) ** 2 + width * width))


def water_particle_mass(spacing: float) -> float:
    """Mass [kg] of one particle of water at rest ``spacing`` [m] (``1000 kg/m³ × spacing³``)."""
    return WATER_DENSITY * spacing**3


@dataclass(frozen=True)
class ConstraintContext:
    """What an extra solver constraint (see the module docs) learns about the pass it is called in.

    Attributes:
        iteration: the solver pass, 0-based (``< SPNetConfig.iterations``).
        translation: object positions ``(B, M, D)`` [m] at the end of the step, or ``None``.
        rotation: object orientations at the end of the step as the collisions use them — rotation matrices
            ``(B, M, D, D)`` (converted once per step; :func:`~spnets_gym.physics.transforms.rotation_matrix`
            and everything built on it take them as they take quaternions) — or ``None``.
        active: ``(B, N)`` bool of the simulated particles, or ``None`` (all).
    """

    iteration: int
    translation: Tensor | None
    rotation: Tensor | None
    active: Tensor | None = None


#: An extra solver constraint: ``(positions (B, N, D) [m], context) -> correction (B, N, D) [m]``.
Constraint = Callable[[Tensor, ConstraintContext], Tensor]


@dataclass(frozen=True)
class PhysicsTerms:
    """Which terms of the step are computed at all."""

    pressure: bool = True
    cohesion: bool = True
    surface_tension: bool = True
    viscosity: bool = True
    collisions: bool = True


@dataclass(frozen=True)
class SPNetConfig:
    """Static configuration of an :class:`SPNet` (SI units).

    Attributes:
        smoothing_radius: kernel cutoff ``h`` [m].
        particle_spacing: rest spacing of the fluid lattice [m]; sets the rest density ``ρ₀``.
        timestep: ``Δt`` [s].
        iterations: constraint-solver passes per step.
        gravity: acceleration [m/s²]; its length sets the dimension D (2 or 3). y is up.
        terms: which physics terms are computed.
        rest_fraction: cohesion rest distance ``d₀`` as a fraction of ``h``.
        relaxation: neighbour-count relaxation ``r`` (see module docs); ``None`` disables it.
        viscosity_limit: per-particle cap of the viscosity blend factor; ``None`` = explicit update.
        viscosity_iterations: ``None`` (the paper's): the explicit blend above, capped by ``viscosity_limit``.
            ``n ≥ 1``: implicit viscosity (backward Euler, not in the paper): ``(1 + s Σ_j W_ij) v_i − s Σ_j W_ij
            v_j = v*_i`` with ``s = Δt λ_v / ρ₀``, solved by ``n`` Jacobi sweeps from ``v*``. Each sweep is a
            convex blend, so it is stable at any λ_v and needs no cap (``viscosity_limit`` does not apply), and
            ``n`` sweeps spread momentum ``n`` neighbourhoods a step where the capped blend stops at one. The
            PyTorch path (the pass kernels stay compiled).
        viscosity_solver: how the implicit viscosity's system is solved in ``viscosity_iterations`` iterations:
            ``"jacobi"`` (the sweeps above) or ``"cg"``, the conjugate gradient with the diagonal as
            preconditioner, one solve per batch element and axis (the system is symmetric positive definite).
            At a large λ_v Jacobi needs about ``(L / h)²`` sweeps to spread momentum over a body of size ``L``,
            so a few sweeps cap the viscosity they can express; CG needs about ``L / h`` iterations and is exact
            after as many iterations as particles. Both are differentiable (autograd through the iterations).
        max_speed: cap on the speed after external forces [m/s]; ``None`` = no cap.
        correction_limit: cap on one solver pass's correction of a particle, as a fraction of ``h``
            (the direction is kept). Impacts otherwise fling single particles at tens of m/s, since
            a velocity is the correction divided by Δt; ``None`` = no cap.
        collision_margin: particles are kept this far outside objects [m].
        collision_normal_step: finite-difference step of the SDF normal kernels [m].
        collision_substeps: before the solver, the move from ``P`` to the prediction (and the
            objects' move from their previous to their current pose, when given) is swept in this
            many sub-steps, resolving collisions after each, so that nothing tunnels through a wall
            thinner than one step's travel. Pick it so that a sub-step moves less than half the
            thinnest wall; 1 = the paper's single resolution per solver pass.
        boundary_density: solid objects contribute the density of the liquid they displace, and push
            back with the mirrored pressure (see module docs); needs pressure, collisions and D = 3.
        tension_timestep: ``Δt₀`` [s] at which λ_c and λ_s keep the paper's per-pass meaning; their
            corrections scale with ``(Δt/Δt₀)²`` so that they act as accelerations (see module docs).
            ``None`` = the paper's form, independent of Δt.
        tension_iterations: ``K₀`` passes at which λ_c and λ_s keep the paper's per-pass meaning; their
            corrections scale with ``K₀ / iterations`` so that a step's total does not grow with the
            number of passes (see module docs). ``None`` = the paper's form, per pass.
        smooth: C¹ versions of the step's switches (pressure onset, neighbour count, caps; see the module
            docs) for gradient-based control. ``False`` = the piecewise step.
        fused_collisions: evaluate the scene SDF of the collisions and walls in one compiled kernel where
            it can (:mod:`spnets_gym.physics.fused_sdf`: CPU, 3-D, boxes and solids of revolution): the
            same values and gradients to round-off at a fraction of the cost. ``False`` = the PyTorch
            reference path.
        fused_solver: compute each solver pass's correction (pressure with the walls' density and push,
            cohesion, surface tension, relaxation and cap), and the viscosity, each in one compiled kernel with
            an exact adjoint where it can (:mod:`spnets_gym.physics.fused_pass`: CPU float tensors; the pass
            not with the friction's wall-push output); the same values and gradients to round-off.
            ``False`` = the PyTorch reference path.
    """

    smoothing_radius: float = 0.1
    particle_spacing: float = 0.05
    timestep: float = 1.0 / 60.0
    iterations: int = 3
    gravity: tuple[float, ...] = (0.0, -9.8, 0.0)
    terms: PhysicsTerms = field(default_factory=PhysicsTerms)
    rest_fraction: float = 0.5
    relaxation: float | None = 1.0
    viscosity_limit: float | None = 1.0
    viscosity_iterations: int | None = None
    viscosity_solver: Literal["jacobi", "cg"] = "jacobi"
    max_speed: float | None = None
    correction_limit: float | None = 0.1
    collision_margin: float = 1e-3
    collision_normal_step: float = 1e-3
    collision_substeps: int = 1
    boundary_density: bool = True
    tension_timestep: float | None = 1.0 / 60.0
    tension_iterations: int | None = 3
    smooth: bool = False
    fused_collisions: bool = True
    fused_solver: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "gravity", tuple(float(g) for g in self.gravity))
        positive = {
            "smoothing_radius": self.smoothing_radius,
            "particle_spacing": self.particle_spacing,
            "timestep": self.timestep,
            "collision_normal_step": self.collision_normal_step,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SPNetConfig.{name} must be a finite number > 0, got {value}")
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"SPNetConfig.iterations must be an integer >= 0, got {self.iterations!r}")
        if self.viscosity_iterations is not None and (not isinstance(self.viscosity_iterations, int)
                                                      or isinstance(self.viscosity_iterations, bool)
                                                      or self.viscosity_iterations < 1):
            raise ValueError(f"SPNetConfig.viscosity_iterations must be None or an integer >= 1, "
                             f"got {self.viscosity_iterations!r}")
        if self.viscosity_solver not in ("jacobi", "cg"):
            raise ValueError(f"SPNetConfig.viscosity_solver must be 'jacobi' or 'cg', got {self.viscosity_solver!r}")
        if not isinstance(self.collision_substeps, int) or self.collision_substeps < 1:
            raise ValueError(f"SPNetConfig.collision_substeps must be an integer >= 1, got {self.collision_substeps!r}")
        if len(self.gravity) not in (2, 3) or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"SPNetConfig.gravity must be 2 or 3 finite numbers, got {self.gravity}")
        if not 0.0 < self.rest_fraction < 1.0:
            raise ValueError(f"SPNetConfig.rest_fraction must lie in (0, 1), got {self.rest_fraction}")
        for name in ("relaxation", "viscosity_limit"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"SPNetConfig.{name} must be None or a finite number >= 0, got {value}")
        for name in ("max_speed", "correction_limit", "tension_timestep"):  # 0 would divide by 0; None = off
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"SPNetConfig.{name} must be None or a finite number > 0, got {value}")
        if self.tension_iterations is not None and (not isinstance(self.tension_iterations, int)
                                                    or isinstance(self.tension_iterations, bool)
                                                    or self.tension_iterations < 1):
            raise ValueError(f"SPNetConfig.tension_iterations must be None or an integer >= 1, "
                             f"got {self.tension_iterations!r}")
        if not (math.isfinite(self.collision_margin) and self.collision_margin >= 0):
            raise ValueError(f"SPNetConfig.collision_margin must be finite and >= 0, got {self.collision_margin}")
        if self.particle_spacing >= self.smoothing_radius:
            raise ValueError(
                f"SPNetConfig.particle_spacing ({self.particle_spacing}) must be smaller than "
                f"smoothing_radius ({self.smoothing_radius}), or particles have no neighbours at rest"
            )

    @property
    def dim(self) -> int:
        """Spatial dimension D."""
        return len(self.gravity)


@dataclass(frozen=True)
class RestLattice:
    """Constants of the rest lattice: density ``ρ₀`` (self included) and pressure denominator ``κ``."""

    rest_density: float
    kappa: float
    neighbor_count: int


def rest_lattice_constants(smoothing_radius: float, spacing: float, dim: int = 3) -> RestLattice:
    """``ρ₀ = Σ_j W_ρ(|x_j|)`` (j = 0 included) and ``κ = Σ_{j≠0} W_ω(|x_j|)²`` over a cubic lattice.

    Args:
        smoothing_radius: ``h`` [m].
        spacing: lattice spacing [m].
        dim: 2 or 3.
    """
    reach = int(math.ceil(smoothing_radius / spacing))
    steps = torch.arange(-reach, reach + 1, dtype=torch.float64) * spacing
    grid = torch.stack(torch.meshgrid(*([steps] * dim), indexing="ij"), dim=-1).reshape(-1, dim)
    distance = grid.norm(dim=-1)
    inside = distance < smoothing_radius
    others = inside & (distance > 0)
    rest_density = float(spiky(distance[inside], smoothing_radius).sum())
    kappa = float((dspiky(distance[others], smoothing_radius) ** 2).sum())
    return RestLattice(rest_density, kappa, int(others.sum()))


@dataclass(frozen=True)
class FluidConfig:
    """Initial values of the fluid parameters (plain data, e.g. from YAML); see :class:`FluidParams`."""

    pressure: float = 4.0
    cohesion: float = 0.1
    surface_tension: float = 0.0
    viscosity: float = 60.0

    def __post_init__(self) -> None:
        for name in FluidParams.names:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"FluidParams.{name} must be a finite number >= 0, got {value}")


class FluidParams(nn.Module):
    """The fluid parameters λ as learnable 0-d tensors (``nn.Parameter``).

    Args:
        pressure: λ_ω, dimensionless (1 = Newton step on the rest lattice; see :mod:`.pbf`). The
            default 4 sits well inside the stable range (the settling block diverges above ~6).
        cohesion: λ_c, dimensionless (the paper uses 0.01–0.2).
        surface_tension: λ_s, dimensionless. Off by default, as in the original SPNets code: the
            appendix's normal-smoothing term is stiff (a resting block jitters above ~0.005).
        viscosity: λ_v [1/s] (the paper uses 0.001–120).
    """

    names = ("pressure", "cohesion", "surface_tension", "viscosity")

    def __init__(self, pressure: float = FluidConfig.pressure, cohesion: float = FluidConfig.cohesion,
                 surface_tension: float = FluidConfig.surface_tension, viscosity: float = FluidConfig.viscosity,
                 *, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> None:
        super().__init__()
        values = FluidConfig(float(pressure), float(cohesion), float(surface_tension), float(viscosity))
        for name in self.names:
            self.register_parameter(name, nn.Parameter(torch.tensor(getattr(values, name), dtype=dtype, device=device)))

    @classmethod
    def from_config(cls, config: FluidConfig, *, dtype: torch.dtype | None = None,
                    device: torch.device | str | None = None) -> FluidParams:
        """Learnable parameters initialised from a :class:`FluidConfig`."""
        return cls(**{name: getattr(config, name) for name in cls.names}, dtype=dtype, device=device)

    def as_dict(self) -> dict[str, float]:
        """Current values as Python floats."""
        return {name: float(getattr(self, name).detach()) for name in self.names}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v:.4g}" for k, v in self.as_dict().items())


def _boundary_moment(sigma: Tensor) -> Tensor:
    """``G(σ) = σ/12 − σ³/6 + σ⁴/6 − σ⁵/20``: ``f(σ) = (1 − 30 G(σ))/2`` is the share of ``∫W_ρ`` beyond σh."""
    s2 = sigma * sigma
    return sigma * (1.0 / 12.0 + s2 * (-1.0 / 6.0 + sigma * (1.0 / 6.0 - sigma / 20.0)))


def _boundary_moment_slope(sigma: Tensor) -> Tensor:
    """``G'(σ) = 1/12 − σ²/2 + 2σ³/3 − σ⁴/4`` (≥ 0 on [0, 1], zero at σ = 1)."""
    s2 = sigma * sigma
    return 1.0 / 12.0 + s2 * (-0.5 + sigma * (2.0 / 3.0 - sigma / 4.0))


class SPNet(nn.Module):
    """One differentiable PBF timestep; see the module docstring for the equations.

    Args:
        config: static configuration.
        params: fluid parameters (learnable); defaults to :class:`FluidParams` ``()``.
        sdfs: rigid objects as SDFs (object frame) for :class:`~spnets_gym.physics.convsdf.SDFCollision`.
            Their poses are passed to :meth:`forward` every step.
        friction: ``None`` (frictionless) or one ``(static, kinetic)`` pair of dimensionless Coulomb
            coefficients per SDF, finite and ≥ 0 (see the module docstring). All zeros is the same as
            ``None``; ``"friction"`` is in :attr:`active_terms` when it is computed. Moving objects
            carry particles only when :meth:`forward` gets their ``previous_*`` poses.

    ``forward(positions (B, N, D) [m], velocities (B, N, D) [m/s], translation (B, M, D) [m] | None,
    rotation (B, M, 4) quaternion | (B, M, 1) angle | None) -> (positions', velocities')``.
    """

    def __init__(self, config: SPNetConfig | None = None, params: FluidParams | None = None,
                 sdfs: Sequence[SDF] = (), *, friction: Sequence[Sequence[float]] | None = None) -> None:
        super().__init__()
        friction = check_friction(friction, len(sdfs))
        if friction is not None and not any(mu for pair in friction for mu in pair):
            friction = None  # all frictionless: not computed at all
        self.friction: tuple[tuple[float, float], ...] | None = friction
        self.config = config = config or SPNetConfig()
        self.params = params if params is not None else FluidParams()
        lattice = rest_lattice_constants(config.smoothing_radius, config.particle_spacing, config.dim)
        self.rest_density = lattice.rest_density
        self.stiffness = 1.0 / lattice.kappa  # the paper's λ_ω is params.pressure × stiffness
        # Smooth neighbour count: Σ_j W_ρ(d_ij) scaled to equal the hard count on the rest lattice.
        self_density = 15.0 / (math.pi * config.smoothing_radius**3)
        self.count_per_density = lattice.neighbor_count / (lattice.rest_density - self_density)
        reference = config.tension_timestep
        self.tension_scale = 1.0 if reference is None else (config.timestep / reference) ** 2
        if config.tension_iterations is not None and config.iterations > 0:
            self.tension_scale *= config.tension_iterations / config.iterations
        self.register_buffer("gravity", torch.tensor(config.gravity), persistent=False)
        self.collision: SDFCollision | None = None
        if config.terms.collisions and len(sdfs) > 0:
            self.collision = SDFCollision(list(sdfs), dim=config.dim, normal_step=config.collision_normal_step,
                                          margin=config.collision_margin, friction=friction,
                                          fused=config.fused_collisions)
        values = self.params.as_dict()
        terms = config.terms
        active = {name for name in FluidParams.names if getattr(terms, name) and values[name] != 0.0}
        if self.collision is not None:
            active.add("collisions")
            if self.collision.friction is not None:
                active.add("friction")
            if config.boundary_density and "pressure" in active and config.dim == 3:
                active.add("boundary_density")  # the closed-form half-space share is the 3-D one
        self.active_terms = frozenset(active)

    @property
    def active_terms(self) -> frozenset[str]:
        """The terms this network computes (the others are skipped, not computed with λ = 0)."""
        return self._active_terms

    @active_terms.setter
    def active_terms(self, terms: frozenset[str]) -> None:
        # The compiled solver pass is specialised for the terms: it follows them wherever they are set.
        self._active_terms = frozenset(terms)
        self._fused_pass = self._make_fused_pass()

    def _make_fused_pass(self) -> FusedSolverPass | None:
        """The compiled solver pass for :attr:`active_terms` (``None`` where the PyTorch path is used)."""
        config = self.config
        if not (config.fused_solver and FusedSolverPass.available()):
            return None
        h = config.smoothing_radius
        active = self.active_terms
        return FusedSolverPass(
            smoothing_radius=h, distance_floor=DISTANCE_FLOOR * h, rest_density=self.rest_density,
            stiffness=self.stiffness, tension=h * self.tension_scale, count_per_density=self.count_per_density,
            rest_fraction=config.rest_fraction, relaxation=config.relaxation,
            correction_limit=None if config.correction_limit is None else config.correction_limit * h,
            pressure="pressure" in active, cohesion="cohesion" in active,
            surface_tension="surface_tension" in active, smooth=config.smooth)

    # ------------------------------------------------------------------ public API
    def forward(self, positions: Tensor, velocities: Tensor, translation: Tensor | None = None,
                rotation: Tensor | None = None, *, previous_translation: Tensor | None = None,
                previous_rotation: Tensor | None = None, active: Tensor | None = None,
                checkpoint: bool = False, constraints: Sequence[Constraint] | None = None) -> tuple[Tensor, Tensor]:
        """Advance the fluid by one timestep.

        ``translation``/``rotation`` are the objects' poses at the end of the step; the optional
        ``previous_*`` poses (at its start) let the collision sweep follow moving objects. ``active``
        (``(B, N)`` bool, optional) marks the particles that are simulated: the others keep their position,
        get zero velocity and take part in no pair (a scene's lost liquid). With ``checkpoint`` the step's
        graph is recomputed in the backward pass. ``constraints`` are extra solver constraints (see the
        module docs), added to every pass's correction; inactive particles get none of theirs.
        """
        self._check_state(positions, velocities, translation, rotation, previous_translation, previous_rotation)
        if active is not None and (active.dtype != torch.bool or tuple(active.shape) != tuple(positions.shape[:2])):
            raise ValueError(f"active must be a {tuple(positions.shape[:2])} bool tensor, got "
                             f"{active.dtype} {tuple(active.shape)}")
        args = (positions, velocities, translation, rotation, previous_translation, previous_rotation, active,
                tuple(constraints) if constraints else ())
        if checkpoint and torch.is_grad_enabled():
            return torch_checkpoint(self._step, *args, use_reentrant=False)
        return self._step(*args)

    def rollout(self, positions: Tensor, velocities: Tensor, steps: int, *,
                poses: Callable[[int], tuple[Tensor | None, Tensor | None]] | None = None,
                checkpoint: bool = False) -> tuple[Tensor, Tensor]:
        """Run ``steps`` steps; returns trajectories ``(steps + 1, B, N, D)`` of positions and velocities.

        ``poses(t)`` gives the object ``(translation, rotation)`` at the end of step ``t`` (0-based);
        ``poses(t − 1)`` is passed as the previous pose of step ``t > 0``.
        """
        trajectory_p, trajectory_v = [positions], [velocities]
        previous: tuple[Tensor | None, Tensor | None] = (None, None)
        for t in range(steps):
            translation, rotation = poses(t) if poses is not None else (None, None)
            positions, velocities = self(positions, velocities, translation, rotation, previous_translation=previous[0],
                                         previous_rotation=previous[1], checkpoint=checkpoint)
            previous = (translation, rotation)
            trajectory_p.append(positions)
            trajectory_v.append(velocities)
        return torch.stack(trajectory_p), torch.stack(trajectory_v)

    def density(self, positions: Tensor, translation: Tensor | None = None, rotation: Tensor | None = None, *,
                neighbors: NeighborList | None = None) -> Tensor:
        """Kernel density ``ρ_i = Σ_j W_ρ(d_ij)`` (self included) of ``(B, N, D)`` positions; returns ``(B, N)``.

        With object poses (and ``boundary_density`` active) the solids' share is included: this is the
        density the pressure solver sees.
        """
        batch_size, count, dim = positions.shape
        if neighbors is None:
            neighbors = find_neighbors(positions, self.config.smoothing_radius)
        flat = positions.reshape(batch_size * count, dim)
        _, distance = pair_geometry(flat, neighbors, DISTANCE_FLOOR * self.config.smoothing_radius)
        rho, _ = self._density_and_count(distance, neighbors, with_count=False)
        if translation is not None and rotation is not None:
            wall = self._wall(flat, batch_size, translation, rotation)
            if wall is not None:
                rho = rho + self._boundary_density(wall[0])
        return rho.reshape(batch_size, count)

    def position_correction(self, positions: Tensor, neighbors: NeighborList | None = None) -> Tensor:
        """One solver pass's summed, relaxed correction ``ΔP`` ``(B, N, D)`` [m] at ``positions`` (no collisions)."""
        batch_size, count, dim = positions.shape
        if neighbors is None:
            neighbors = find_neighbors(positions, self.config.smoothing_radius)
        flat = positions.reshape(batch_size * count, dim)
        return self._position_correction(flat, neighbors).reshape(batch_size, count, dim)

    # ------------------------------------------------------------------ internals
    def _check_state(self, positions: Tensor, velocities: Tensor, translation: Tensor | None,
                     rotation: Tensor | None, previous_translation: Tensor | None = None,
                     previous_rotation: Tensor | None = None) -> None:
        dim = self.config.dim
        if positions.dim() != 3 or positions.shape[-1] != dim:
            raise ValueError(f"positions must have shape (B, N, {dim}); got {tuple(positions.shape)}")
        if positions.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"positions must be float32 or float64, got {positions.dtype}")
        for name, tensor in (("velocities", velocities), ("translation", translation), ("rotation", rotation)):
            if tensor is not None and tensor.dtype != positions.dtype:
                raise ValueError(f"{name} must have the dtype of positions ({positions.dtype}), got {tensor.dtype}")
        if velocities.shape != positions.shape:
            raise ValueError(f"velocities must have the shape of positions {tuple(positions.shape)}; "
                             f"got {tuple(velocities.shape)}")
        if self.collision is not None and (translation is None or rotation is None):
            raise ValueError("this SPNet has objects: pass their translation (B, M, D) and rotation every step")
        if (previous_translation is None) != (previous_rotation is None):
            raise ValueError("pass both previous_translation and previous_rotation, or neither")
        if previous_translation is not None and (translation is None or rotation is None):
            raise ValueError("previous poses need the current translation and rotation too")
        if previous_translation is not None and (previous_translation.shape != translation.shape
                                                 or previous_rotation.shape != rotation.shape):
            raise ValueError("previous poses must have the shapes of the current ones: "
                             f"{tuple(translation.shape)}, {tuple(rotation.shape)}")

    def _sweep(self, positions: Tensor, predicted: Tensor, translation: Tensor, rotation: Tensor,
               previous_translation: Tensor | None, previous_rotation: Tensor | None) -> Tensor:
        """Move from ``positions`` to ``predicted`` in sub-steps, resolving collisions after each."""
        substeps = self.config.collision_substeps
        friction = self._friction_arguments(positions, previous_translation, previous_rotation)
        if previous_translation is None:
            previous_translation, previous_rotation = translation, rotation
        step = (predicted - positions) / substeps
        # Every sub-step's pose at once: (S, B, M, ·) translations and rotation matrices.
        fraction = torch.arange(1, substeps + 1, dtype=translation.dtype, device=translation.device) / substeps
        fraction = fraction.reshape(substeps, 1, 1, 1)
        t = previous_translation + fraction * (translation - previous_translation)
        r = rotation_matrix(interpolate_rotation(previous_rotation, rotation, fraction), self.config.dim)
        near = {}
        if not friction:  # particles that stay beyond the margin all the way are passed through unevaluated
            reach = self.config.collision_margin + NEAR_SLACK
            mask = self.collision.may_touch(positions, predicted, previous_translation, previous_rotation, t[-1], r[-1],
                                            reach)
            near = {} if mask is None else {"near": mask}
            # one kernel call (one autograd node where a gradient is wanted); particles beyond reach are not evaluated
            swept = self.collision.sweep(positions, step, t, r, **near, skip_beyond=reach)
            if swept is not None:
                return swept
        current = positions
        for k in range(substeps):
            current = self.collision(current + step, t[k], r[k], **friction, **near)
        return current

    def _friction_arguments(self, positions: Tensor, previous_translation: Tensor | None,
                            previous_rotation: Tensor | None) -> dict[str, Tensor | None]:
        """Keyword arguments of every collision pass of a step: friction from the step's start, if active."""
        if "friction" not in self.active_terms:
            return {}
        if previous_rotation is not None:
            previous_rotation = rotation_matrix(previous_rotation, self.config.dim)  # once per step
        return {"start": positions, "previous_translation": previous_translation,
                "previous_rotation": previous_rotation}

    def _boundary_density(self, wall_distance: Tensor) -> Tensor:
        """Density ``ρ₀ f(s/h)`` that solids at distance ``s`` [m] contribute (see module docs)."""
        sigma = (wall_distance / self.config.smoothing_radius).clamp(0.0, 1.0)
        return self.rest_density * 0.5 * (1.0 - 30.0 * _boundary_moment(sigma))

    def _density_and_count(self, distance: Tensor, neighbors: NeighborList,
                           with_count: bool) -> tuple[Tensor, Tensor | None]:
        """Density ``(B·N,)`` (self included) and, optionally, the neighbour count, from one pair scatter."""
        h = self.config.smoothing_radius
        self_term = 15.0 / (math.pi * h**3)
        if with_count and self.config.smooth:  # the smooth count is the density's pair sum, rescaled
            pairs = pair_scatter(spiky(distance, h), neighbors, 1.0)
            return pairs + self_term, pairs * self.count_per_density
        columns = [spiky(distance, h)]
        if with_count:
            columns.append((distance < h).to(distance.dtype))
        sums = pair_scatter(torch.stack(columns, dim=-1), neighbors, 1.0)
        rho = sums[:, 0] + self_term
        return rho, (sums[:, 1] if with_count else None)

    def _step(self, positions: Tensor, velocities: Tensor, translation: Tensor | None, rotation: Tensor | None,
              previous_translation: Tensor | None, previous_rotation: Tensor | None,
              active: Tensor | None = None, constraints: tuple[Constraint, ...] = ()) -> tuple[Tensor, Tensor]:
        cfg = self.config
        batch_size, count, dim = positions.shape
        if active is not None and bool(active.all()):
            # Every particle simulated: the step without the mask is the same, bit for bit, and skips its three
            # selects (~50 µs each at B = 16) and the pair list's own check.
            active = None
        dt = cfg.timestep
        gravity = self.gravity.to(dtype=velocities.dtype, device=velocities.device)
        velocities = velocities + dt * gravity
        if cfg.max_speed is not None:
            if cfg.smooth:
                velocities = velocities * _soft_cap((velocities * velocities).sum(dim=-1, keepdim=True), cfg.max_speed)
            else:
                speed = velocities.norm(dim=-1, keepdim=True)
                velocities = velocities * (cfg.max_speed / speed.clamp_min(cfg.max_speed))
        predicted = positions + dt * velocities
        if count == 0 or batch_size == 0:
            return predicted, velocities
        if active is not None:
            predicted = torch.where(active.unsqueeze(-1), predicted, positions)
        if self.collision is not None and (cfg.collision_substeps > 1 or previous_translation is not None):
            predicted = self._sweep(positions, predicted, translation, rotation, previous_translation,
                                    previous_rotation)
        neighbors = find_neighbors(predicted, cfg.smoothing_radius)
        if active is not None:
            neighbors = neighbors.among(active.reshape(-1))
        flat = predicted.reshape(batch_size * count, dim)
        friction = self._friction_arguments(positions, previous_translation, previous_rotation)
        if rotation is not None and cfg.iterations:
            rotation = rotation_matrix(rotation, dim)  # once for every pass at this pose
        for iteration in range(cfg.iterations):
            wall = self._wall(flat, batch_size, translation, rotation)
            push = None
            if friction and wall is not None:
                # The walls' boundary-pressure push is a normal force too: friction counts it with the penetration.
                correction, push = self._position_correction(flat, neighbors, wall, with_wall_push=True)
                push = push.reshape(batch_size, count, dim)
            else:
                correction = self._position_correction(flat, neighbors, wall)
            if constraints:
                correction = correction + self._extra_correction(flat.reshape(batch_size, count, dim), constraints,
                                                                 ConstraintContext(iteration, translation, rotation,
                                                                                   active)).reshape(-1, dim)
            near = {}
            if wall is not None and not friction:
                # The walls' distance is exact at the pass's start: a particle whose correction is shorter than
                # its distance minus the margin cannot be pushed (the SDF is 1-Lipschitz).
                mask = self.collision.may_touch_after(wall[0], correction, cfg.collision_margin + NEAR_SLACK)
                near = {} if mask is None else {"near": mask.reshape(batch_size, count)}
            flat = flat + correction
            if self.collision is not None:
                flat = self.collision(flat.reshape(batch_size, count, dim), translation, rotation, **friction,
                                      **({} if push is None else {"push": push}), **near)
                flat = flat.reshape(batch_size * count, dim)
        new_positions = flat.reshape(batch_size, count, dim)
        new_velocities = (new_positions - positions) / dt
        if "viscosity" in self.active_terms:
            new_velocities = self._viscosity(flat, new_velocities.reshape(-1, dim), neighbors, batch_size)
            new_velocities = new_velocities.reshape(batch_size, count, dim)
        if active is not None:
            keep = active.unsqueeze(-1)
            new_positions = torch.where(keep, new_positions, positions)
            new_velocities = torch.where(keep, new_velocities, torch.zeros_like(new_velocities))
        return new_positions, new_velocities

    @staticmethod
    def _extra_correction(positions: Tensor, constraints: tuple[Constraint, ...], context: ConstraintContext) -> Tensor:
        """The summed corrections ``(B, N, D)`` [m] of the extra constraints (zero for inactive particles)."""
        total = None
        for constraint in constraints:
            delta = constraint(positions, context)
            if delta.shape != positions.shape:
                raise ValueError(f"a solver constraint returned shape {tuple(delta.shape)}, expected {tuple(positions.shape)}")
            total = delta if total is None else total + delta
        if context.active is not None:
            total = torch.where(context.active.unsqueeze(-1), total, torch.zeros_like(total))
        return total

    def _wall(self, flat: Tensor, batch_size: int, translation: Tensor | None,
              rotation: Tensor | None) -> tuple[Tensor, Tensor] | None:
        """Distance to the nearest object ``(B·N,)`` [m] and its outward normal ``(B·N, D)``, when needed."""
        if "boundary_density" not in self.active_terms:
            return None
        dim = flat.shape[-1]
        distance, normal = self.collision.distance_and_normal(flat.reshape(batch_size, -1, dim), translation,
                                                              rotation, within=self.config.smoothing_radius)
        return distance.reshape(-1), normal.reshape(-1, dim)

    def _position_correction(self, flat: Tensor, neighbors: NeighborList, wall: tuple[Tensor, Tensor] | None = None,
                             *, with_wall_push: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Summed, relaxed pressure + cohesion + surface-tension correction ``(B·N, D)`` [m].

        With ``with_wall_push`` also the share ``(B·N, D)`` [m] of it that the walls' boundary pressure
        contributes (relaxed and limited like the rest; zero without a wall term).
        """
        if self._fused_pass is not None and not with_wall_push and FusedSolverPass.accepts(flat):
            return self._fused_pass(flat, neighbors, wall, self.params.pressure, self.params.cohesion,
                                    self.params.surface_tension)
        cfg = self.config
        h = cfg.smoothing_radius
        active = self.active_terms
        floor = DISTANCE_FLOOR * h
        delta, distance = pair_geometry(flat, neighbors, floor)
        # Pairs closer than the floor have no direction: their n_ij is 0 with a zero gradient. (With
        # Δ/floor instead, every step multiplies the gradient through coincident particles, which stay
        # coincident, by ~1/floor: 1e180 after 10 steps in float64, inf in float32.)
        inverse_distance = torch.where(distance > floor, 1.0 / distance, torch.zeros_like(distance))
        # Every pair term is a scalar times the offset p_first − p_second: accumulate the scalar, then one
        # fused antisymmetric scatter (first gets +s·Δ, second gets −s·Δ).
        scale = torch.zeros_like(distance)
        relax = cfg.relaxation is not None
        neighbor_count = None
        if "pressure" in active:
            rho, neighbor_count = self._density_and_count(distance, neighbors, with_count=relax)
            if wall is not None:
                rho = rho + self._boundary_density(wall[0])
            excess = rho - self.rest_density
            onset = _smooth_relu(excess, 0.01 * self.rest_density) if cfg.smooth else torch.relu(excess)
            omega = (self.params.pressure * self.stiffness) * onset
            scale = scale + pair_sum(omega, neighbors) * dspiky(distance, h) * inverse_distance
        if "cohesion" in active or "surface_tension" in active:
            w_c = cohesion_kernel(distance, h, cfg.rest_fraction) * inverse_distance
            if "cohesion" in active:
                scale = scale - (self.params.cohesion * (h * self.tension_scale)) * w_c  # n_ij = −Δ/d: i to j
        correction = pair_scatter_scaled(delta, scale, neighbors)
        if "surface_tension" in active:
            # Outward normals n_k = Σ_j n_jk W_c(d_kj) = Σ_j W_c (p_k − p_j)/d, then
            # Σ_j (n_j − n_i) I(d_ij < h) = Σ_j I_ij n_j − (Σ_j I_ij) n_i: one convolution.
            normals = pair_scatter_scaled(delta, w_c, neighbors)
            inside = (distance < h).to(flat.dtype)
            count = neighbor_count if neighbor_count is not None else pair_scatter(inside, neighbors, 1.0)
            smoothing = pair_convolve(normals, inside, neighbors) - count.unsqueeze(-1) * normals
            correction = correction + (self.params.surface_tension * (h * self.tension_scale)) * smoothing
        wall_push = torch.zeros_like(flat) if with_wall_push else None
        if wall is not None and "pressure" in active:
            sigma = (wall[0] / h).clamp(0.0, 1.0)
            push = 2.0 * omega * (15.0 * self.rest_density / h) * _boundary_moment_slope(sigma)
            push = push.unsqueeze(-1) * wall[1]
            correction = correction + push
            if with_wall_push:
                wall_push = push
        if relax:
            if neighbor_count is None:
                if cfg.smooth:
                    neighbor_count = pair_scatter(spiky(distance, h), neighbors, 1.0) * self.count_per_density
                else:
                    neighbor_count = pair_scatter((distance < h).to(flat.dtype), neighbors, 1.0)
            relaxed = neighbor_count / (1.0 + cfg.relaxation)
            divisor = (_smooth_max_one(relaxed) if cfg.smooth else relaxed.clamp_min(1.0)).unsqueeze(-1)
            correction = correction / divisor
            if with_wall_push:
                wall_push = wall_push / divisor
        if cfg.correction_limit is not None:
            limit = cfg.correction_limit * h
            if cfg.smooth:
                factor = _soft_cap((correction * correction).sum(dim=-1, keepdim=True), limit)
            else:
                factor = limit / (correction * correction).sum(dim=-1, keepdim=True).clamp_min(limit * limit).sqrt()
            correction = correction * factor
            if with_wall_push:
                wall_push = wall_push * factor
        if with_wall_push:
            return correction, wall_push
        return correction

    def _viscosity(self, flat: Tensor, velocities: Tensor, neighbors: NeighborList, batch_size: int = 1) -> Tensor:
        cfg = self.config
        h = cfg.smoothing_radius
        if cfg.viscosity_iterations is not None:
            return self._implicit_viscosity(flat, velocities, neighbors, batch_size)
        if self._fused_pass is not None and FusedSolverPass.accepts(flat):  # the compiled path is on
            return fused_viscosity(flat, velocities, neighbors, self.params.viscosity, smoothing_radius=h,
                                   distance_floor=DISTANCE_FLOOR * h, timestep=cfg.timestep,
                                   rest_density=self.rest_density, viscosity_limit=cfg.viscosity_limit,
                                   smooth=cfg.smooth)
        weight, weight_sum, scale = self._viscosity_weights(flat, neighbors)
        # Σ_j (v_j − v_i) W_ij = Σ_j W_ij v_j − (Σ_j W_ij) v_i.
        dv = pair_convolve(velocities, weight, neighbors) - weight_sum.unsqueeze(-1) * velocities
        if cfg.viscosity_limit is not None:
            cap = cfg.viscosity_limit / weight_sum.clamp_min(1e-30)
            if cfg.smooth:
                ratio = scale.expand_as(weight_sum) / cap.clamp_min(1e-30)  # soft min(α, a) = α (1 + (α/a)⁸)^(−1/8)
                scale = scale * _soft_cap(ratio * ratio, 1.0)
            else:
                scale = torch.minimum(scale.expand_as(weight_sum), cap)
            scale = scale.unsqueeze(-1)
        return velocities + scale * dv

    def _viscosity_weights(self, flat: Tensor, neighbors: NeighborList) -> tuple[Tensor, Tensor, Tensor]:
        """The viscosity's pair weights ``W_ij`` ``(P,)``, their per-particle sums ``Σ_j W_ij`` ``(B·N,)`` and the
        blend scale ``s = Δt λ_v / ρ₀`` (reference path)."""
        cfg = self.config
        _, distance = pair_geometry(flat, neighbors, DISTANCE_FLOOR * cfg.smoothing_radius)
        weight = spiky(distance, cfg.smoothing_radius)
        return weight, pair_scatter(weight, neighbors, 1.0), cfg.timestep * self.params.viscosity / self.rest_density

    def _implicit_viscosity(self, flat: Tensor, velocities: Tensor, neighbors: NeighborList,
                            batch_size: int) -> Tensor:
        """``viscosity_iterations`` Jacobi sweeps or conjugate-gradient iterations of the backward-Euler system
        ``(1 + s Σ_j W_ij) v_i − s Σ_j W_ij v_j = v*_i`` (``velocities`` ``(B·N, D)`` are ``v*``)."""
        weight, weight_sum, scale = self._viscosity_weights(flat, neighbors)
        diagonal = (1.0 + scale * weight_sum).unsqueeze(-1)
        if self.config.viscosity_solver == "cg":
            return _conjugate_gradient(lambda x: diagonal * x - scale * pair_convolve(x, weight, neighbors),
                                       velocities, diagonal, batch_size, self.config.viscosity_iterations)
        solved = velocities
        for _ in range(self.config.viscosity_iterations):
            solved = (velocities + scale * pair_convolve(solved, weight, neighbors)) / diagonal
        return solved


def _conjugate_gradient(apply: Callable[[Tensor], Tensor], rhs: Tensor, diagonal: Tensor, batch_size: int,
                        iterations: int) -> Tensor:
    """``iterations`` steps of the Jacobi-preconditioned conjugate gradient for ``A x = rhs``, from ``rhs / diagonal``.

    ``apply(x)`` is ``A x`` for ``x`` ``(B·N, D)``, ``A`` symmetric positive definite and block-diagonal over the
    batch (no pair joins two batch elements); ``diagonal`` ``(B·N, 1)`` is its diagonal. Each batch element and
    axis is its own solve (its own step lengths), so a batch element's result does not depend on the others. A
    solve stops moving once its preconditioned residual ``r·M⁻¹r`` falls below ``eps²`` of its first (converged
    to the float type's precision, or a zero right-hand side): its ratios would otherwise be round-off over
    round-off, and their derivatives (``1/y²``) overflow. Differentiable through the iterations.
    """
    count = rhs.shape[0] // max(batch_size, 1)

    def dot(a: Tensor, b: Tensor) -> Tensor:  # per batch element and axis, broadcast back to (B·N, D)
        sums = (a * b).reshape(batch_size, count, -1).sum(1, keepdim=True)
        return sums.expand(batch_size, count, sums.shape[-1]).reshape(rhs.shape)

    def ratio(numerator: Tensor, denominator: Tensor, active: Tensor) -> Tensor:
        return torch.where(active, numerator / torch.where(active, denominator, 1.0), 0.0)

    solution = rhs / diagonal
    residual = rhs - apply(solution)
    preconditioned = residual / diagonal
    direction = preconditioned
    rz = dot(residual, preconditioned)
    converged = torch.finfo(rhs.dtype).eps ** 2 * rz.detach()
    for _ in range(iterations):
        active = rz.detach() > converged
        product = apply(direction)
        step = ratio(rz, dot(direction, product), active)  # d·A d ≥ |d|² > 0 where active (A = I + s L, L ⪰ 0)
        solution = solution + step * direction
        residual = residual - step * product
        preconditioned = residual / diagonal
        rz_next = dot(residual, preconditioned)
        direction = preconditioned + ratio(rz_next, rz, active) * direction
        rz = rz_next
    return solution
