"""One PBF solver pass's position correction, and the step's viscosity, each in one compiled kernel with an
exact hand-written adjoint.

:meth:`SPNet._position_correction <spnets_gym.physics.pbf.SPNet>` is the reference: pair geometry, the
density (with the walls' boundary share), the pressure ω, the pair scale of pressure and cohesion, the
antisymmetric scatter, the surface tension's normals and their smoothing, the walls' mirrored push, the
neighbour-count relaxation and the correction cap —
about 100 ATen operations a pass, which at the paper scenes' sizes (100–2,000 particles) cost more than
the arithmetic. :class:`FusedSolverPass` computes the same correction in one Numba call and its
gradients (w.r.t. the positions, the walls' distance and normal, λ_ω, λ_c and λ_s) in another, tested equal to
autograd through the reference in float64 (:mod:`tests.physics.test_fused_pass`).

:func:`fused_viscosity` does the same for ``SPNet._viscosity`` (its pair weights, the convolution of the
velocities and the per-particle cap; gradients w.r.t. positions, velocities and λ_v).

Covered: pressure, cohesion, surface tension, boundary density and push, relaxation, correction limit,
viscosity with or without its cap, the smooth variants, 3-D and 2-D points (padded with z = 0 for the
kernels, which are written for three axes). Not covered (the caller keeps the
reference path): the friction's separate wall-push output, non-CPU or non-float tensors, and double backward.

Threads (:class:`_Plan`): two or more batch elements run in parallel, each serially; one large element has its
pairs cut into chunks that the threads scatter in two phases (see :mod:`spnets_gym.physics._pass_kernels_numba`);
small systems run the serial twins.

Memory for speed (:data:`KEEP_MAX_BYTES`): with autograd on, a pass's forward writes every intermediate its
adjoint reads into two saved buffers, so that the backward does not recompute the pass. The buffers that live
graphs hold are counted (:func:`kept_bytes`); a pass that would take the count past the limit saves only its
inputs, and its backward recomputes the rest: a short rollout keeps everything, a long one its first steps.
Bit for bit the same gradients either way. Checkpointing drops the buffers with the other saved tensors.
"""

from __future__ import annotations

import math
import threading
import weakref

import numpy as np
import torch
from torch import Tensor

from spnets_gym.physics._compiled import compiled_kernels
from spnets_gym.physics._host import host_array, host_buffer, needs_grad
from spnets_gym.physics.neighbors import NeighborList

__all__ = ["FusedSolverPass", "fused_viscosity", "KEEP_MAX_BYTES", "kept_bytes"]

#: The most bytes that the passes and viscosities of all live autograd graphs keep for their adjoints together: the
#: intermediates a backward reads (48 bytes a pair and 112 a particle for a pass, 8 and 40 for the viscosity),
#: written by the forward so that the backward does not recompute them (the 9k block's pass backward 4.3 → 2.5 ms).
#: Beyond it a pass saves only its inputs, and its backward recomputes the rest. The main job's rollout (catching,
#: B = 8, T = 10) keeps ~80 MB; one step of the 9k block ~23 MB, so a 50-step rollout without checkpointing keeps
#: its first ~11 steps. 0 = always recompute.
KEEP_MAX_BYTES = 256 * 2**20

_kept_lock = threading.Lock()
_kept_bytes = 0  # held now by live graphs' kept buffers (released when a buffer is freed)


def _kernels():
    return compiled_kernels("_pass_kernels_numba")


def _padded(tensor: Tensor) -> Tensor:
    """``(P, D)`` as ``(P, 3)``: the kernels take 3-D points; a 2-D one gets z = 0, which changes no sum."""
    dim = tensor.shape[-1]
    return tensor if dim == 3 else torch.nn.functional.pad(tensor, (0, 3 - dim))


#: The kept-intermediate buffers of a forward-only pass or viscosity: none (the kernels keep into non-empty ones).
_NOT_KEPT = (np.empty(0), np.empty(0))


class _Plan:
    """How the kernels share a call's work between the threads, and the calls that do it (the pairs are passed to
    each: a plan is kept by autograd's context, where the pair arrays, saved as tensors, can be dropped and
    recomputed by checkpointing).

    ``"blocks"``: two or more batch elements, each element's pass serial, the elements in parallel;
    ``"chunks"``: the pairs in chunks, the even chunks and then the odd ones scattered at once
    (:attr:`NeighborList.scatter_chunks`; one element, or elements the search did not group);
    ``"serial"``: one thread (too few particles or pairs to pay for a parallel region).
    """

    def __init__(self, neighbors: NeighborList) -> None:
        kernels = _kernels()
        batch, count = neighbors.batch_size, neighbors.particle_count
        offsets = neighbors.batch_offsets if batch >= 2 and batch * count >= kernels.PARALLEL_MIN_PARTICLES else None
        if offsets is not None:
            self.kind, self.per_batch, self.bounds = "blocks", count, offsets.numpy()
        else:
            self.bounds = neighbors.scatter_chunks
            self.kind, self.per_batch = ("chunks" if self.bounds.shape[0] > 2 else "serial"), count

    def _kernel(self, name: str):
        """The chunked kernel ``name`` or its serial twin."""
        return getattr(_kernels(), name if self.kind == "chunks" else name + "_serial")

    def correction(self, pairs: tuple[np.ndarray, np.ndarray], points: np.ndarray, wall_distance: np.ndarray,
                   wall_normal: np.ndarray, constants: np.ndarray, flags: np.ndarray, out: np.ndarray,
                   kept: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """The pass's correction into ``out``; ``pairs`` are the list's ``first`` and ``second``. With ``kept``
        (:func:`kept_buffers`) every intermediate the adjoint reads is written there too."""
        settings = (wall_distance, wall_normal, constants, flags)  # the walls' arrays, the pass's constants
        buffers = _NOT_KEPT if kept is None else kept
        if self.kind == "blocks":
            _kernels().correction_blocks(points, *pairs, *settings, self.per_batch, self.bounds, out, *buffers)
        else:
            self._kernel("correction")(points, *pairs, self.bounds, *settings, out, *buffers)

    def correction_adjoint(self, pairs: tuple[np.ndarray, np.ndarray], grad_out: np.ndarray, points: np.ndarray,
                           wall_distance: np.ndarray, wall_normal: np.ndarray, constants: np.ndarray,
                           flags: np.ndarray, outputs: tuple[np.ndarray, np.ndarray, np.ndarray],
                           kept: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The pass's gradients into ``outputs`` (points, wall distance, wall normal); returns ∂/∂(λ_ω, λ_c, λ_s).
        From the forward's ``kept`` intermediates, or (``None``) recomputing them."""
        settings = (wall_distance, wall_normal, constants, flags)  # the walls' arrays, the pass's constants
        if self.kind == "blocks":
            shares = np.zeros((self.bounds.shape[0] - 1, 3))
            if kept is None:
                _kernels().backward_blocks(grad_out, points, *pairs, *settings, self.per_batch, self.bounds, *outputs,
                                           shares)
            else:
                _kernels().backward_kept_blocks(grad_out, points, *pairs, *settings, self.per_batch, self.bounds, *kept,
                                                *outputs, shares)
            return shares.sum(axis=0)
        grad_parameters = np.zeros(3)
        if kept is None:
            self._kernel("correction_adjoint")(grad_out, points, *pairs, self.bounds, *settings, *outputs,
                                               grad_parameters)
        else:
            self._kernel("backward_kept")(grad_out, points, *pairs, self.bounds, *settings, *kept, *outputs,
                                          grad_parameters)
        return grad_parameters

    def viscosity(self, pairs: tuple[np.ndarray, np.ndarray], points: np.ndarray, velocities: np.ndarray,
                  constants: tuple, out: np.ndarray, kept: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """The viscosity's new velocities into ``out`` (and, with ``kept``, what its adjoint reads there)."""
        buffers = _NOT_KEPT if kept is None else kept
        if self.kind == "blocks":
            _kernels().viscosity_blocks(points, velocities, *pairs, *constants, self.per_batch, self.bounds, out,
                                        *buffers)
        else:
            self._kernel("viscosity")(points, velocities, *pairs, self.bounds, *constants, out, *buffers)

    def viscosity_adjoint(self, pairs: tuple[np.ndarray, np.ndarray], grad_out: np.ndarray, points: np.ndarray,
                          velocities: np.ndarray, constants: tuple, outputs: tuple[np.ndarray, np.ndarray],
                          kept: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        """The viscosity's gradients into ``outputs`` (points, velocities); returns ∂/∂s (``s = Δt λ_v / ρ₀``).
        From the forward's ``kept`` intermediates, or (``None``) recomputing them."""
        if self.kind == "blocks":
            shares = np.zeros((self.bounds.shape[0] - 1, 1))
            if kept is None:
                _kernels().viscosity_backward_blocks(grad_out, points, velocities, *pairs, *constants, self.per_batch,
                                                     self.bounds, *outputs, shares)
            else:
                _kernels().viscosity_backward_kept_blocks(grad_out, points, velocities, *pairs, *constants,
                                                          self.per_batch, self.bounds, *kept, *outputs, shares)
            return float(shares.sum())
        grad_scale = np.zeros(1)
        if kept is None:
            self._kernel("viscosity_adjoint")(grad_out, points, velocities, *pairs, self.bounds, *constants, *outputs,
                                              grad_scale)
        else:
            self._kernel("viscosity_backward_kept")(grad_out, points, velocities, *pairs, self.bounds, *constants,
                                                    *kept, *outputs, grad_scale)
        return float(grad_scale[0])


def kept_bytes() -> int:
    """Bytes that live autograd graphs' passes and viscosities keep for their adjoints now (:data:`KEEP_MAX_BYTES`)."""
    return _kept_bytes


def _release(size: int) -> None:
    global _kept_bytes
    with _kept_lock:
        _kept_bytes -= size


def kept_buffers(pairs: int, count: int, pair_values: int,
                 particle_values: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Float64 buffers for what a pass (or the viscosity) keeps for its adjoint (``pair_values`` values a pair,
    ``particle_values`` a particle), counted in :func:`kept_bytes` until they are freed; or ``None`` where they
    would take the count past :data:`KEEP_MAX_BYTES` (the adjoint then recomputes them)."""
    global _kept_bytes
    size = 8 * (pairs * pair_values + count * particle_values)
    with _kept_lock:
        if _kept_bytes + size > KEEP_MAX_BYTES:
            return None
        _kept_bytes += size
    pair_buffer, particle_buffer = np.empty(pairs * pair_values), np.empty(count * particle_values)
    weakref.finalize(particle_buffer, _release, size)  # saved with the pair buffer, freed with it
    return pair_buffer, particle_buffer


def _correction(points: Tensor, wall_distance: Tensor, wall_normal: Tensor, first: Tensor, second: Tensor, plan: _Plan,
                constants: np.ndarray, flags: np.ndarray, kept: tuple[np.ndarray, np.ndarray] | None = None,
                ) -> tuple[Tensor, list[np.ndarray]]:
    """The pass's kernel call: the correction, and the arrays it read (points, wall distance and normal); with
    ``kept``, what the adjoint reads is written there."""
    arrays = [host_array(t) for t in (points, wall_distance, wall_normal)]
    out, out_array = host_buffer(tuple(points.shape), points.dtype)
    plan.correction((first.numpy(), second.numpy()), *arrays, constants, flags, out_array, kept)
    return out, arrays


class _Pass(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points: Tensor, wall_distance: Tensor, wall_normal: Tensor, pressure: Tensor, cohesion: Tensor,
                surface_tension: Tensor, first: Tensor, second: Tensor, plan: _Plan, constants: np.ndarray,
                flags: np.ndarray) -> Tensor:
        k = _kernels()
        kept = kept_buffers(first.shape[0], points.shape[0], k.PAIR_KEPT, k.PARTICLE_KEPT)
        out, arrays = _correction(points, wall_distance, wall_normal, first, second, plan, constants, flags, kept)
        # Saved tensors, all of them (a checkpointed step drops them and recomputes the pass)
        ctx.save_for_backward(*(torch.from_numpy(a) for a in (*arrays, *(kept or ()))), first, second)
        ctx.plan = plan
        ctx.constants = constants
        ctx.flags = flags
        ctx.parameter_dtypes = (pressure.dtype, cohesion.dtype, surface_tension.dtype)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        points, wall_distance, wall_normal, *kept, first, second = ctx.saved_tensors
        grad_points, grad_points_array = host_buffer(tuple(points.shape), points.dtype)
        grad_wall_distance, grad_wall_distance_array = host_buffer((points.shape[0],), points.dtype)
        grad_wall_normal, grad_wall_normal_array = host_buffer(tuple(points.shape), points.dtype)
        grad_parameters = ctx.plan.correction_adjoint(
            (first.numpy(), second.numpy()), host_array(grad_out), points.numpy(), wall_distance.numpy(),
            wall_normal.numpy(), ctx.constants, ctx.flags,
            (grad_points_array, grad_wall_distance_array, grad_wall_normal_array),
            tuple(t.numpy() for t in kept) or None)
        has_wall = bool(ctx.flags[_kernels().WALL])
        parameters = [torch.tensor(value, dtype=dtype) for value, dtype in zip(grad_parameters, ctx.parameter_dtypes)]
        return (grad_points,
                grad_wall_distance.reshape(wall_distance.shape) if has_wall else None,
                grad_wall_normal if has_wall else None,
                *parameters, None, None, None, None, None)


class FusedSolverPass:
    """The position correction of one solver pass (see the module docs) for one network's constants.

    Args:
        smoothing_radius: ``h`` [m].
        distance_floor: [m] distances are floored here (the reference's ``DISTANCE_FLOOR · h``).
        rest_density: ``ρ₀`` (kernel-weighted particle number, self included).
        stiffness: ``κ⁻¹``; ω = λ_ω κ⁻¹ max(ρ − ρ₀, 0).
        tension: ``h · (Δt/Δt₀)² · K₀/K``, the factor of λ_c and λ_s in their corrections [m].
        count_per_density: the smooth neighbour count per unit of ``Σ_j W_ρ``.
        rest_fraction: cohesion rest distance ``d₀`` as a fraction of ``h``.
        relaxation: ``r`` of the neighbour-count relaxation, or ``None`` (off).
        correction_limit: [m] cap of a pass's correction of a particle, or ``None`` (off).
        pressure, cohesion, surface_tension: whether each term is computed.
        smooth: the C¹ variants of the switches.
    """

    def __init__(self, *, smoothing_radius: float, distance_floor: float, rest_density: float, stiffness: float,
                 tension: float, count_per_density: float, rest_fraction: float, relaxation: float | None,
                 correction_limit: float | None, pressure: bool, cohesion: bool, surface_tension: bool,
                 smooth: bool) -> None:
        k = _kernels()
        h = float(smoothing_radius)
        d0 = float(rest_fraction)
        constants = np.zeros(k.CONSTANTS)
        constants[k.H] = h
        constants[k.FLOOR] = distance_floor
        constants[k.REST] = rest_density
        constants[k.STIFFNESS] = stiffness
        constants[k.TENSION] = tension
        constants[k.SELF] = 15.0 / (math.pi * h**3)
        constants[k.COUNT_SCALE] = count_per_density
        constants[k.RELAX] = 0.0 if relaxation is None else relaxation
        constants[k.LIMIT] = 1.0 if correction_limit is None else correction_limit
        constants[k.A_COH] = -(1.0 + d0) / d0**2  # as kernels.cohesion
        constants[k.B_COH] = (d0**2 + d0 + 1.0) / d0**2
        self._constants = constants
        flags = np.zeros(k.FLAGS, dtype=np.int64)
        flags[k.PRESSURE] = pressure
        flags[k.COHESION] = cohesion
        flags[k.RELAXED] = relaxation is not None
        flags[k.LIMITED] = correction_limit is not None
        flags[k.SMOOTH] = smooth
        flags[k.SURFACE] = surface_tension
        self._flags = {False: flags, True: flags.copy()}
        self._flags[True][k.WALL] = 1
        self._no_wall = {}

    @staticmethod
    def available() -> bool:
        """Whether the compiled kernels can be used (Numba importable)."""
        return bool(_kernels())

    @staticmethod
    def accepts(points: Tensor) -> bool:
        """Whether ``points`` can go through the kernel: CPU, float32 or float64."""
        return points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64)

    def __call__(self, points: Tensor, neighbors: NeighborList, wall: tuple[Tensor, Tensor] | None,
                 pressure: Tensor, cohesion: Tensor, surface_tension: Tensor) -> Tensor:
        """The relaxed, limited correction ``(B·N, D)`` [m] of ``points (B·N, D)`` [m].

        Args:
            points: flat particle positions.
            neighbors: their pair list (radius ≥ h).
            wall: the distance ``(B·N,)`` [m] to the nearest object and its outward normal ``(B·N, D)``, or
                ``None`` (no boundary density); used only with pressure.
            pressure, cohesion, surface_tension: λ_ω, λ_c and λ_s (0-d tensors, differentiable).
        """
        k = _kernels()
        constants = self._constants.copy()
        constants[k.PRESSURE_LAMBDA] = float(pressure.detach())
        constants[k.COHESION_LAMBDA] = float(cohesion.detach())
        constants[k.SURFACE_LAMBDA] = float(surface_tension.detach())
        if wall is None:
            wall_distance, wall_normal = self._placeholders(points.dtype)
        else:
            wall_distance, wall_normal = wall[0], _padded(wall[1])
        arguments = (_padded(points), wall_distance, wall_normal, pressure, cohesion, surface_tension, neighbors.first,
                     neighbors.second, _Plan(neighbors), constants, self._flags[wall is not None])
        if needs_grad(*arguments[:6]):
            correction = _Pass.apply(*arguments)
        else:  # no autograd node (and nothing saved for one): less Python a pass
            correction = _correction(*arguments[:3], *arguments[6:])[0]
        return correction if points.shape[-1] == 3 else correction[:, :points.shape[-1]]

    def _placeholders(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Unread wall arrays for a pass without walls."""
        if dtype not in self._no_wall:
            self._no_wall[dtype] = (torch.zeros(1, dtype=dtype), torch.zeros(1, 3, dtype=dtype))
        return self._no_wall[dtype]


def _viscosity(points: Tensor, velocities: Tensor, first: Tensor, second: Tensor, plan: _Plan,
               constants: tuple[float, float, float, float, bool, bool],
               kept: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[Tensor, list[np.ndarray]]:
    """The viscosity's kernel call: the new velocities, and the arrays it read (points, velocities); with
    ``kept``, what the adjoint reads is written there."""
    arrays = [host_array(t) for t in (points, velocities)]
    out, out_array = host_buffer(tuple(velocities.shape), velocities.dtype)
    plan.viscosity((first.numpy(), second.numpy()), *arrays, constants, out_array, kept)
    return out, arrays


class _Viscosity(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points: Tensor, velocities: Tensor, viscosity: Tensor, first: Tensor, second: Tensor, plan: _Plan,
                constants: tuple[float, float, float, float, bool, bool], per_viscosity: float) -> Tensor:
        k = _kernels()
        kept = kept_buffers(first.shape[0], points.shape[0], k.VISCOSITY_PAIR_KEPT, k.VISCOSITY_PARTICLE_KEPT)
        out, arrays = _viscosity(points, velocities, first, second, plan, constants, kept)
        ctx.save_for_backward(*(torch.from_numpy(a) for a in (*arrays, *(kept or ()))), first, second)
        ctx.plan = plan
        ctx.constants = constants
        ctx.per_viscosity = per_viscosity
        ctx.viscosity_dtype = viscosity.dtype
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        points, velocities, *kept, first, second = ctx.saved_tensors
        grad_points, grad_points_array = host_buffer(tuple(points.shape), points.dtype)
        grad_velocities, grad_velocities_array = host_buffer(tuple(velocities.shape), velocities.dtype)
        grad_scale = ctx.plan.viscosity_adjoint((first.numpy(), second.numpy()), host_array(grad_out),
                                                points.numpy(), velocities.numpy(), ctx.constants,
                                                (grad_points_array, grad_velocities_array),
                                                tuple(t.numpy() for t in kept) or None)
        grad_viscosity = torch.tensor(grad_scale * ctx.per_viscosity, dtype=ctx.viscosity_dtype)
        return grad_points, grad_velocities, grad_viscosity, None, None, None, None, None


def fused_viscosity(points: Tensor, velocities: Tensor, neighbors: NeighborList, viscosity: Tensor, *,
                    smoothing_radius: float, distance_floor: float, timestep: float, rest_density: float,
                    viscosity_limit: float | None, smooth: bool) -> Tensor:
    """``SPNet._viscosity`` in one kernel call: ``v_i + s_i Σ_j (v_j − v_i) W_ρ(d_ij)`` ``(B·N, D)`` [m/s].

    ``s_i = Δt λ_v / ρ₀``, capped at ``viscosity_limit / Σ_j W_ρ(d_ij)`` (softly with ``smooth``) when a limit
    is given. ``points (B·N, D)`` [m], ``velocities (B·N, D)`` [m/s], ``viscosity`` λ_v (0-d, differentiable).
    """
    scale = timestep * float(viscosity.detach()) / rest_density  # as the reference: (Δt λ_v) / ρ₀
    limit = 0.0 if viscosity_limit is None else float(viscosity_limit)
    constants = (float(smoothing_radius), float(distance_floor), scale, limit, viscosity_limit is not None, bool(smooth))
    points, velocities_3d, plan = _padded(points), _padded(velocities), _Plan(neighbors)
    if needs_grad(points, velocities_3d, viscosity):
        out = _Viscosity.apply(points, velocities_3d, viscosity, neighbors.first, neighbors.second, plan, constants,
                               timestep / rest_density)
    else:
        out = _viscosity(points, velocities_3d, neighbors.first, neighbors.second, plan, constants)[0]
    return out if velocities.shape[-1] == 3 else out[:, :velocities.shape[-1]]
