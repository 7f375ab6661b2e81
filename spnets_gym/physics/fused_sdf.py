"""The scene SDF of every object, at a particle and its probes, in one compiled kernel with an exact adjoint.

The reference is :func:`spnets_gym.physics.convsdf.scene_sdf` (one batched PyTorch call per object):
about 200 ATen operations per evaluation, and a step of a paper scene evaluates it 15–30 times, so
the step is per-operation overhead. :class:`FusedSceneSDF` computes the same values in one Numba
kernel — for every particle ``x_n`` and probe offset ``o_s``, ``min_m sdf_m(R_mᵀ (x_n + o_s − t_m))``, the
nearest object and the analytic gradient — and differentiates them with a hand-written adjoint (the
gradient w.r.t. the particles, the translations ``t_m`` and the rotation matrices ``R_m``), tested equal
to autograd through the reference in float64.

Built on it: :meth:`FusedSceneSDF.surface` (distance, unit normal and nearest object, the walls' query) and
:meth:`FusedSceneSDF.collide` (the collision push-out), each one kernel call with its adjoint, and
:meth:`FusedSceneSDF.sweep` (every sub-step of the collision sweep in one kernel call, or one autograd node).
:meth:`FusedSceneSDF.may_touch` and :meth:`FusedSceneSDF.may_touch_after` bound which particles can reach an
object at all (the SDFs are 1-Lipschitz), so that the push skips the others exactly. Calls that need no
gradient skip autograd and the gradient arrays.

Supported objects: :class:`~spnets_gym.physics.sdf.BoxSDF` (3-D), :class:`~spnets_gym.physics.sdf.BoxShellSDF`,
:class:`~spnets_gym.physics.sdf.RevolvedSDF` and :class:`~spnets_gym.physics.sdf.BowlRingSDF` (and, through
:func:`~spnets_gym.physics.convsdf.kernel_parts`, unions of them); :meth:`FusedSceneSDF.supports` says whether a scene's
objects all are. CPU tensors only (float32 or float64); the caller keeps the PyTorch path for the rest.
The gradient is first order (no double backward).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from spnets_gym.physics._compiled import compiled_kernels
from spnets_gym.physics._host import host_array, host_buffer, host_tensor, needs_grad

from spnets_gym.physics.sdf import SDF, BowlRingSDF, BoxShellSDF, BoxSDF, RevolvedSDF

__all__ = ["FusedSceneSDF", "fused_kernels_available"]


def _kernels():
    return compiled_kernels("_sdf_kernels_numba")


def fused_kernels_available() -> bool:
    """Whether the compiled kernels can be used (Numba importable)."""
    return bool(_kernels())


class _Program:
    """The objects as flat arrays for the kernel: kinds ``(M,)``, params ``(M, 4)``, profile edges ``(E, 3)``
    (the edge vector and its inverse squared length), bowl-ring centres ``ring (K, 2)``."""

    def __init__(self, sdfs: Sequence[SDF], dtype: torch.dtype) -> None:
        from spnets_gym.physics import _sdf_kernels_numba as k

        kinds, params, spheres, starts, edges, surface, ring = [], [], [], [], [], [], []

        def add_profile(revolved: RevolvedSDF) -> tuple[float, float]:
            first = sum(len(e) for e in edges)
            # The reference casts the buffers to the points' dtype: the same rounding here.
            starts.append(revolved.starts.to(dtype).double().numpy())
            edge = revolved.edges.to(dtype).double().numpy()
            edges.append(np.concatenate([edge, 1.0 / (edge * edge).sum(axis=1, keepdims=True)], axis=1))
            surface.append(revolved.surface.numpy())
            return float(first), float(revolved.starts.shape[0])

        def profile_sphere(revolved: RevolvedSDF, ring: float = 0.0) -> list[float]:
            """A sphere on the axis holding the revolved profile, its centre swept around a ring of radius ``ring``."""
            r, y = revolved.starts.double().unbind(-1)
            middle = 0.5 * float(y.min() + y.max())
            radius = float(torch.sqrt(r**2 + (y - middle) ** 2).max())
            return [0.0, middle, 0.0, radius * (1 + 1e-9) + 1e-12, ring]  # outward rounding: never cull the nearest

        for sdf in sdfs:
            if isinstance(sdf, BoxSDF):
                half = sdf.half_extents.to(dtype).double().tolist()
                kinds.append(k.BOX)
                params.append([*half, -1.0 if sdf.inside_out else 1.0])
                # An inside-out box is solid all around: no bounding sphere.
                spheres.append([0.0, 0.0, 0.0, math.inf if sdf.inside_out else math.hypot(*half) * (1 + 1e-9), 0.0])
            elif isinstance(sdf, BoxShellSDF):
                kinds.append(k.BOX_SHELL)
                boxes = [sdf.outer_center, sdf.outer_half, sdf.cavity_center, sdf.cavity_half]
                slabs = [t for centre, half in zip(sdf.slab_center, sdf.slab_half) for t in (centre, half)]
                params.append([1.0 if sdf.open_top else 0.0,
                               *(v for t in boxes + slabs for v in t.to(dtype).double().tolist())])
                centre = sdf.outer_center.to(dtype).double().tolist()
                spheres.append([*centre, float(sdf.outer_half.double().norm()) * (1 + 1e-9) + 1e-12, 0.0])
            elif isinstance(sdf, RevolvedSDF):
                kinds.append(k.REVOLVED)
                params.append([*add_profile(sdf), 0.0, 0.0])
                spheres.append(profile_sphere(sdf))
            elif isinstance(sdf, BowlRingSDF):
                kinds.append(k.BOWL_RING)
                radius = float(sdf.centres[0].double().norm())  # bowl 0 sits at (R, 0, 0)
                params.append([*add_profile(sdf.bowl), float(sdf.count), float(sum(len(r) for r in ring))])
                ring.append(sdf.centres[:, [0, 2]].to(dtype).double().numpy())  # the reference's rounding
                spheres.append(profile_sphere(sdf.bowl, radius))
            else:  # pragma: no cover - guarded by FusedSceneSDF.supports
                raise TypeError(f"no fused kernel for {type(sdf).__name__}")
        self.kinds = np.asarray(kinds, dtype=np.int64)
        self.params = np.zeros((len(params), k.PARAMS))
        for m, row in enumerate(params):
            self.params[m, :len(row)] = row
        self.spheres = np.asarray(spheres, dtype=np.float64).reshape(-1, 5)
        self.starts = np.concatenate(starts) if starts else np.zeros((1, 2))
        self.edges = np.concatenate(edges) if edges else np.ones((1, 3))
        self.surface = np.concatenate(surface) if surface else np.zeros(1, dtype=bool)
        self.ring = np.concatenate(ring) if ring else np.zeros((1, 2))
        #: One box or box shell: forward-only surface calls take ``lone_surface_values``.
        self.lone = kinds in ([k.BOX], [k.BOX_SHELL])

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """The program as the kernel's ``evaluate`` takes it: kinds, params, spheres, starts, edges, surface, ring."""
        return self.kinds, self.params, self.spheres, self.starts, self.edges, self.surface, self.ring


#: ``active`` of a kernel call that evaluates every particle.
_EVERY_PARTICLE = np.zeros((0, 0), dtype=np.bool_)


def _evaluate(centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float,
              program: _Program, gradients: bool = True, active: Tensor | None = None,
              surface: tuple | None = None) -> tuple[list[Tensor], Tensor, Tensor, Tensor, Tensor]:
    """Run the kernel: the contiguous inputs, then values and nearest object ``(B, N, S)``, world and local
    gradients ``(B, N, S, 3)`` (empty without ``gradients``: a forward-only call neither writes nor keeps them).
    Particles where ``active (B, N)`` is false are not evaluated (value ``+inf``). With ``surface`` (the surface
    kernel's ``step, eps, margin, collide, distance, normal, positions``) the same call also writes those
    (:func:`~spnets_gym.physics._sdf_kernels_numba.evaluate_surface`)."""
    batch, count, _ = centres.shape
    samples = offsets.shape[0]
    dtype = centres.dtype
    values, values_array = host_buffer((batch, count, samples), dtype)
    index, index_array = host_buffer((batch, count, samples), torch.int64)
    shape = (batch, count, samples, 3) if gradients else (0, 0, 0, 3)
    grad_world, grad_world_array = host_buffer(shape, dtype)
    grad_local, grad_local_array = host_buffer(shape, dtype)
    arrays = [host_array(t) for t in (centres, offsets, translation, matrix)]
    _call_kernel(*arrays, within, program, (values_array, index_array, grad_world_array, grad_local_array), gradients,
                 active, surface)
    return [torch.from_numpy(a) for a in arrays], values, index, grad_world, grad_local


def _forward_kernel(kernels, name: str, jobs: int):
    """The forward-only kernel ``name`` of the module ``kernels`` for a call of ``jobs`` jobs (batch elements ×
    chunks): its serial twin for one, which compiles without the parallel loop's machinery (a shorter cold start)
    and skips the thread pool."""
    return getattr(kernels, f"{name}_serial" if jobs == 1 else name)


def _call_kernel(points: np.ndarray, offsets: np.ndarray, translation: np.ndarray, matrix: np.ndarray, within: float,
                 program: _Program, outputs: tuple[np.ndarray, ...], gradients: bool, active: Tensor | None,
                 surface: tuple | None) -> None:
    """The kernel call of :func:`_evaluate` and :func:`_surface_forward`: ``outputs`` are the values, nearest
    objects, world and local gradients to write; with ``surface`` (as in :func:`_evaluate`)
    :func:`~spnets_gym.physics._sdf_kernels_numba.evaluate_surface`, else ``evaluate``; without ``gradients``
    ``surface_values`` (``lone_surface_values`` for one box or box shell) or ``evaluate_values``, which compile only
    the forward-only code."""
    kernels = _kernels()
    active_array = _EVERY_PARTICLE if active is None else host_array(active)
    chunks = kernels.chunks_for(points.shape[0], points.shape[1])
    common = (points, offsets, within, translation, matrix, *program.arrays, *outputs, gradients, active_array, chunks)
    jobs = points.shape[0] * chunks
    if surface is None:
        (kernels.evaluate if gradients else _forward_kernel(kernels, "evaluate_values", jobs))(*common)
    elif gradients:
        kernels.evaluate_surface(*common, *surface)
    elif program.lone:
        _forward_kernel(kernels, "lone_surface_values", jobs)(points, offsets, within, translation, matrix,
                                                              program.kinds, program.params, *outputs[:2],
                                                              active_array, chunks, *surface)
    else:
        _forward_kernel(kernels, "surface_values", jobs)(*common, *surface)


def _surface(centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float, program: _Program,
             step: float, eps: float, margin: float, collide: bool, active: Tensor | None = None):
    """:func:`_evaluate` (with gradients, for a backward) with the surface computed in the same kernel call: the
    evaluation's results, then distance ``(B, N, 1)``, normal ``(B, N, 3)`` and (with ``collide``; else the normal
    again) the pushed-out positions ``(B, N, 3)``. Forward-only calls take :func:`_surface_forward`."""
    batch, count, _ = centres.shape
    dtype = centres.dtype
    distance, distance_array = host_buffer((batch, count, 1), dtype)
    normal, normal_array = host_buffer((batch, count, 3), dtype)
    positions, positions_array = host_buffer((batch, count, 3), dtype) if collide else (normal, normal_array)
    evaluation = _evaluate(centres, translation, matrix, offsets, within, program, True, active,
                           (step, eps, margin, collide, distance_array, normal_array, positions_array))
    return evaluation, distance, normal, positions


#: Empty gradient arrays of a forward-only kernel call, by dtype (never written).
_NO_GRADIENTS = {np.dtype(np.float32): np.empty((0, 0, 0, 3), dtype=np.float32),
                 np.dtype(np.float64): np.empty((0, 0, 0, 3), dtype=np.float64)}


def _surface_forward(centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float,
                     program: _Program, step: float, eps: float, margin: float, collide: bool,
                     active: Tensor | None) -> tuple[Tensor, ...]:
    """:func:`_surface` without a gradient: the same kernel call, its samples and nearest objects in NumPy scratch (no
    tensors made for them or for the inputs, about half the Python of a walls' query or collision pass). Returns
    ``(positions, nearest)`` with ``collide``, else ``(distance, normal, nearest)``; ``nearest (B, N)``."""
    points = host_array(centres)
    batch, count, _ = points.shape
    dtype = points.dtype
    samples = offsets.shape[0]
    values = np.empty((batch, count, samples), dtype=dtype)
    index = np.empty((batch, count, samples), dtype=np.int64)
    distance = np.empty((batch, count, 1), dtype=dtype)
    normal = np.empty((batch, count, 3), dtype=dtype)
    positions = np.empty((batch, count, 3), dtype=dtype) if collide else normal
    _call_kernel(points, offsets.numpy(), host_array(translation), host_array(matrix), within, program,
                 (values, index, _NO_GRADIENTS[dtype], _NO_GRADIENTS[dtype]), False, active,
                 (step, eps, margin, collide, distance, normal, positions))
    nearest = torch.from_numpy(index[..., 0])
    if collide:
        return torch.from_numpy(positions), nearest
    return torch.from_numpy(distance), torch.from_numpy(normal), nearest


def _adjoint_buffers(centres: Tensor, objects: int) -> tuple[tuple[Tensor, np.ndarray], ...]:
    """Zeroed :func:`host_buffer` s for an adjoint kernel to accumulate into: the gradients w.r.t. the centres
    ``(B, N, 3)``, the ``objects`` translations ``(B, M, 3)`` and rotation matrices ``(B, M, 3, 3)``."""
    batch = centres.shape[0]
    return (host_buffer(tuple(centres.shape), centres.dtype, zero=True),
            host_buffer((batch, objects, 3), centres.dtype, zero=True),
            host_buffer((batch, objects, 3, 3), centres.dtype, zero=True))


def _adjoint(grad_values: Tensor, saved: Sequence[Tensor], within: float,
             objects: int) -> tuple[Tensor, Tensor, Tensor]:
    """Adjoint of :func:`_evaluate`: gradients w.r.t. centres, translations and rotation matrices from
    ``grad_values (B, N, S)``. ``saved`` are the tensors :func:`_evaluate` returned (centres, offsets,
    translation, values, index, world and local gradients)."""
    centres, offsets, translation, values, index, grad_world, grad_local = saved
    grad_centres, grad_translation, grad_matrix = _adjoint_buffers(centres, objects)
    _kernels().backward(host_array(grad_values), centres.numpy(), offsets.numpy(), within, values.numpy(),
                        translation.numpy(), index.numpy(), grad_world.numpy(), grad_local.numpy(), grad_centres[1],
                        grad_translation[1], grad_matrix[1])
    return grad_centres[0], grad_translation[0], grad_matrix[0]


class _Evaluate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float,
                program: _Program) -> tuple[Tensor, Tensor]:
        arrays, values, index, grad_world, grad_local = _evaluate(centres, translation, matrix, offsets, within, program)
        ctx.save_for_backward(arrays[0], arrays[1], arrays[2], values, index, grad_world, grad_local)
        ctx.within = within
        ctx.objects = translation.shape[1]
        ctx.mark_non_differentiable(index)
        return values, index

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_values: Tensor, _grad_index: Tensor):
        return (*_adjoint(grad_values, ctx.saved_tensors, ctx.within, ctx.objects), None, None, None)


def _zeros_if_none(grad: Tensor | None, like_shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    return host_tensor(like_shape, dtype, zero=True) if grad is None else grad.contiguous()


def _surface_adjoint(saved: Sequence[Tensor], within: float, objects: int, step: float, eps: float, margin: float,
                     collide: bool, grad_distance: Tensor, grad_normal: Tensor,
                     grad_positions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Adjoint of :func:`_surface`: gradients w.r.t. centres, translations and rotation matrices from those of the
    distance and normal, or with ``collide`` of the pushed-out positions (the others are then unread), in one
    kernel call (:func:`~spnets_gym.physics._sdf_kernels_numba.surface_adjoint`). ``saved`` as for
    :func:`_adjoint`."""
    centres, offsets, translation, values, index, grad_world, grad_local = saved
    grad_centres, grad_translation, grad_matrix = _adjoint_buffers(centres, objects)
    values = values.numpy()
    _kernels().surface_adjoint(values, step, eps, within, margin, collide, grad_distance.numpy(), grad_normal.numpy(),
                               grad_positions.numpy(), np.empty_like(values), centres.numpy(), offsets.numpy(),
                               translation.numpy(), index.numpy(), grad_world.numpy(), grad_local.numpy(),
                               grad_centres[1], grad_translation[1], grad_matrix[1])
    return grad_centres[0], grad_translation[0], grad_matrix[0]


class _Surface(torch.autograd.Function):
    """Distance and unit normal from the particle and its 6 axis probes; or, with ``collide``, the push-out."""

    @staticmethod
    def forward(ctx, centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float,
                program: _Program, step: float, eps: float, margin: float, collide: bool, active: Tensor | None):
        evaluation, distance, normal, positions = _surface(centres, translation, matrix, offsets, within, program, step,
                                                           eps, margin, collide, active)
        arrays, values, index, grad_world, grad_local = evaluation
        ctx.save_for_backward(arrays[0], arrays[1], arrays[2], values, index, grad_world, grad_local)
        ctx.constants = (within, translation.shape[1], step, eps, margin, collide)
        nearest = index[..., 0]
        ctx.mark_non_differentiable(nearest)
        if collide:
            return positions, nearest
        return distance, normal, nearest

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads: Tensor | None):
        within, objects, step, eps, margin, collide = ctx.constants
        saved = ctx.saved_tensors
        batch, count, _ = saved[3].shape
        dtype = saved[3].dtype
        if collide:
            grad_distance = grad_normal = host_tensor((1, 1, 3), dtype)  # unused
            grad_positions = _zeros_if_none(grads[0], (batch, count, 3), dtype)
        else:
            grad_distance = _zeros_if_none(grads[0], (batch, count, 1), dtype)
            grad_normal = _zeros_if_none(grads[1], (batch, count, 3), dtype)
            grad_positions = grad_normal  # unused
        return (*_surface_adjoint(saved, within, objects, step, eps, margin, collide, grad_distance, grad_normal,
                                  grad_positions), *([None] * 8))


class _Sweep(torch.autograd.Function):
    """``S`` collision sub-steps ``x ← collide(x + step, pose k)`` as one autograd node: the forward one kernel call
    (:func:`~spnets_gym.physics._sdf_kernels_numba.sweep_recorded`, which keeps every sub-step's samples and
    gradients), the backward one kernel call too (:func:`~spnets_gym.physics._sdf_kernels_numba.sweep_adjoint`:
    the sub-steps' adjoints in reverse order) — the values and gradients of ``S`` :meth:`FusedSceneSDF.collide`
    calls, bit for bit, without their ``S`` nodes' and calls' overhead."""

    @staticmethod
    def forward(ctx, positions: Tensor, step: Tensor, translations: Tensor, matrices: Tensor, offsets: Tensor,
                program: _Program, normal_step: float, eps: float, margin: float, near: Tensor | None) -> Tensor:
        substeps, batch, _, _ = translations.shape
        count = positions.shape[1]
        dtype = positions.dtype
        samples = offsets.shape[0]
        current, current_array = host_buffer((batch, count, 3), dtype)
        current_array[...] = host_array(positions)
        centres, centres_array = host_buffer((substeps, batch, count, 3), dtype)
        values, values_array = host_buffer((substeps, batch, count, samples), dtype)
        index, index_array = host_buffer((substeps, batch, count, samples), torch.int64)
        grad_world, grad_world_array = host_buffer((substeps, batch, count, samples, 3), dtype)
        grad_local, grad_local_array = host_buffer((substeps, batch, count, samples, 3), dtype)
        translations_array = host_array(translations)
        kernels = _kernels()
        kernels.sweep_recorded(current_array, host_array(step), offsets.numpy(), float(margin), translations_array,
                               host_array(matrices), *program.arrays, float(normal_step), float(eps),
                               _EVERY_PARTICLE if near is None else host_array(near),
                               kernels.chunks_for(batch, count), centres_array, values_array, index_array,
                               grad_world_array, grad_local_array)
        ctx.save_for_backward(centres, offsets, torch.from_numpy(translations_array), values, index, grad_world,
                              grad_local)
        ctx.constants = (normal_step, eps, margin, translations.shape[2])
        return current

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor | None):
        normal_step, eps, margin, objects = ctx.constants
        centres, offsets, translations, values, index, grad_world, grad_local = ctx.saved_tensors
        substeps, batch, count, _ = centres.shape
        dtype = centres.dtype
        grad, grad_array = host_buffer((batch, count, 3), dtype, zero=grad_out is None)
        if grad_out is not None:
            grad_array[...] = host_array(grad_out)  # the kernel overwrites it: never autograd's own tensor
        grad_step, grad_step_array = host_buffer((batch, count, 3), dtype)
        grad_translations, grad_translations_array = host_buffer((substeps, batch, objects, 3), dtype, zero=True)
        grad_matrices, grad_matrices_array = host_buffer((substeps, batch, objects, 3, 3), dtype, zero=True)
        _kernels().sweep_adjoint(grad_array, centres.numpy(), offsets.numpy(), translations.numpy(), values.numpy(),
                                 index.numpy(), grad_world.numpy(), grad_local.numpy(), normal_step, eps, margin,
                                 np.empty_like(grad_array), np.empty(tuple(values.shape[1:]), dtype=grad_array.dtype),
                                 grad_step_array, grad_translations_array, grad_matrices_array)
        return grad, grad_step, grad_translations, grad_matrices, *([None] * 6)


class FusedSceneSDF:
    """``min_m sdf_m`` of supported objects at particles and probe offsets, in one kernel (see module docs).

    Args:
        sdfs: the scene's M object SDFs, all of a supported kind (:meth:`supports`).
    """

    def __init__(self, sdfs: Sequence[SDF]) -> None:
        if not self.supports(sdfs):
            kinds = sorted({type(s).__name__ for s in sdfs})
            raise TypeError(f"FusedSceneSDF supports BoxSDF (3-D), BoxShellSDF, RevolvedSDF and BowlRingSDF; got {kinds}")
        self.sdfs = list(sdfs)
        self._programs: dict[torch.dtype, _Program] = {}
        self._axis_probes: dict[tuple[torch.dtype, float], Tensor] = {}
        #: Particle sub-steps the last :meth:`sweep` evaluated (per kernel job; for tests and benchmarks).
        self.last_sweep_evaluations: np.ndarray | None = None

    @staticmethod
    def supports(sdfs: Sequence[SDF]) -> bool:
        """Whether every object has a fused kernel (and Numba is there to compile it)."""
        return fused_kernels_available() and len(sdfs) > 0 and all(
            isinstance(s, (RevolvedSDF, BowlRingSDF, BoxShellSDF)) or (isinstance(s, BoxSDF) and s.dim == 3)
            for s in sdfs)

    @staticmethod
    def accepts(points: Tensor) -> bool:
        """Whether ``points`` can go through the kernel: CPU, float32 or float64."""
        return points.device.type == "cpu" and points.dtype in (torch.float32, torch.float64)

    def __call__(self, centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor | None = None,
                 within: float | None = None) -> tuple[Tensor, Tensor]:
        """Scene SDF at every particle and probe.

        Args:
            centres: ``(B, N, 3)`` [m] world positions.
            translation: ``(B, M, 3)`` [m] object origins.
            matrix: ``(B, M, 3, 3)`` rotation matrices (object frame → world).
            offsets: ``(S, 3)`` [m] probe offsets, row 0 zero (the particle itself); ``None`` = ``S = 1``.
            within: [m] probes ``s > 0`` are evaluated only where the particle's own value is below it
                (elsewhere they repeat the particle's value, so a difference over them is exactly 0);
                ``None`` = everywhere.

        Returns:
            values ``(B, N, S)`` [m] and the nearest object's index ``(B, N, S)`` (long, no gradient).
        """
        dtype = centres.dtype
        if offsets is None:
            offsets = torch.zeros(1, 3, dtype=dtype)
        cutoff = math.inf if within is None else float(within)
        translation, matrix, offsets = translation.to(dtype), matrix.to(dtype), offsets.to(dtype)
        if needs_grad(centres, translation, matrix):
            return _Evaluate.apply(centres, translation, matrix, offsets, cutoff, self._program(dtype))
        values, index = _evaluate(centres, translation, matrix, offsets, cutoff, self._program(dtype), False)[1:3]
        return values, index

    def surface(self, centres: Tensor, translation: Tensor, matrix: Tensor, step: float, eps: float,
                within: float | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Scene SDF, unit outward normal and nearest object of every particle, in one kernel call.

        The normal is the normalised central difference over ``±step`` [m] along each axis,
        ``g / sqrt(max(|g|², eps²))``; with ``within`` [m] it is taken only where the SDF is below it (zero
        elsewhere, value and gradient). Other arguments as in :meth:`__call__`.

        Returns:
            distance ``(B, N, 1)`` [m], normal ``(B, N, 3)``, nearest object ``(B, N)`` (long, no gradient).
        """
        cutoff = math.inf if within is None else float(within)
        return self._surface_call(centres, translation, matrix, step, eps, cutoff, 0.0, False, None)

    def collide(self, centres: Tensor, translation: Tensor, matrix: Tensor, step: float, eps: float,
                margin: float, near: Tensor | None = None) -> Tensor:
        """Particles pushed out of the objects, ``x + max(margin − sdf(x), 0) · n(x)`` ``(B, N, 3)`` [m].

        ``n`` is :meth:`surface`'s normal (probes only where ``sdf < margin``). The same values and
        gradients as composing the push from :meth:`surface`, in one kernel call. ``near (B, N)`` bool
        (optional) may mark particles known to be at least ``margin`` from every object (e.g. by
        :meth:`may_touch`) as false: they are not evaluated and pass through unchanged, which is exactly
        what the push gives them (value and gradient).
        """
        return self._surface_call(centres, translation, matrix, step, eps, float(margin), float(margin), True,
                                  near)[0]

    def may_touch(self, start: Tensor, end: Tensor, translation0: Tensor, matrix0: Tensor, translation1: Tensor,
                     matrix1: Tensor, threshold: float) -> Tensor:
        """Which particles may come within ``threshold`` [m] of an object on their way from ``start`` to ``end``.

        Args:
            start, end: ``(B, N, 3)`` [m] the particles' positions before and after the move.
            translation0, matrix0: the objects' poses when the move starts, ``(B, M, 3)`` [m], ``(B, M, 3, 3)``.
            translation1, matrix1: their poses at its end (in between: translation linear, rotation along the
                geodesic, as :func:`~spnets_gym.physics.transforms.interpolate_rotation`).
            threshold: [m].

        Returns:
            ``(B, N)`` bool, false only where a proven bound (``_sdf_kernels_numba.may_touch``: every SDF
            here is 1-Lipschitz) keeps the particle beyond ``threshold`` all the way; no gradient.
        """
        dtype = start.dtype
        with torch.no_grad():
            values = self(start, translation0, matrix0)[0]
        active = host_tensor(tuple(start.shape[:2]), torch.bool)
        _kernels().may_touch(host_array(values), host_array(start), host_array(end), host_array(translation0.to(dtype)),
                             host_array(matrix0.to(dtype)), host_array(translation1.to(dtype)),
                             host_array(matrix1.to(dtype)), float(threshold), active.numpy())
        return active

    def sweep(self, positions: Tensor, step: Tensor, translations: Tensor, matrices: Tensor, normal_step: float,
              eps: float, margin: float, near: Tensor | None = None, skip_beyond: float | None = None) -> Tensor:
        """``S`` sub-steps of ``x ← collide(x + step)`` at once, ``(B, N, 3)`` [m].

        Args:
            positions: ``(B, N, 3)`` [m] the start of the sweep.
            step: ``(B, N, 3)`` [m] each sub-step's move.
            translations, matrices: the objects' poses at the ``S`` sub-steps, ``(S, B, M, 3)`` [m] and
                ``(S, B, M, 3, 3)``.
            normal_step, eps, margin, near: as :meth:`collide`.
            skip_beyond: [m] a particle is evaluated at a sub-step only where a proven lower bound of its scene SDF
                there (its value when last evaluated, less its moves and the objects' motion since) is at most this
                (at least ``margin``, plus a slack for the positions' round-off); ``None`` evaluates every particle
                at every sub-step.

        Without a gradient: one kernel call (:func:`~spnets_gym.physics._sdf_kernels_numba.sweep`). Where autograd
        wants one: one node (:class:`_Sweep`), its forward one kernel call too
        (:func:`~spnets_gym.physics._sdf_kernels_numba.sweep_recorded`), evaluating the ``near`` particles at every
        sub-step (``skip_beyond`` is not used), its backward one kernel call
        (:func:`~spnets_gym.physics._sdf_kernels_numba.sweep_adjoint`). Either is bit for bit
        the values (and gradients) of ``S`` :meth:`collide` calls, at a fraction of their cost (tested).
        """
        dtype = positions.dtype
        program = self._program(dtype)
        if needs_grad(positions, step, translations, matrices):
            return _Sweep.apply(positions, step, translations.to(dtype), matrices.to(dtype),
                                self._probes(dtype, normal_step), program, float(normal_step), float(eps),
                                float(margin), near)
        kernels = _kernels()
        current = host_array(positions).copy()
        translations, matrices = host_array(translations.to(dtype)), host_array(matrices.to(dtype))
        offsets = self._probes(dtype, normal_step).numpy()
        batch, count, _ = current.shape
        chunks = kernels.chunks_for(batch, count)
        values = np.empty((batch, count, offsets.shape[0]), dtype=current.dtype)
        self.last_sweep_evaluations = np.zeros(batch * chunks, dtype=np.int64)
        _forward_kernel(kernels, "sweep", batch * chunks)(
            current, host_array(step.to(dtype)), offsets, float(margin), translations, matrices, *program.arrays,
            float(normal_step), float(eps), _EVERY_PARTICLE if near is None else host_array(near),
            math.inf if skip_beyond is None else float(skip_beyond), chunks, values,
            np.empty(values.shape, dtype=np.int64), np.empty_like(current), np.empty((batch, count), dtype=np.bool_),
            self.last_sweep_evaluations)
        return torch.from_numpy(current)

    @staticmethod
    def may_touch_after(distance: Tensor, displacement: Tensor, threshold: float) -> Tensor:
        """``(P,)`` bool: whether particles at scene-SDF value ``distance (P,)`` [m] may come within ``threshold``
        [m] of an object when they move by ``displacement (P, D)`` [m] with the objects at rest (the SDF is
        1-Lipschitz); for :meth:`collide`'s ``near``. No gradient."""
        active = host_tensor((distance.shape[0],), torch.bool)
        _kernels().may_touch_after(host_array(distance), host_array(displacement), float(threshold), active.numpy())
        return active

    def _surface_call(self, centres: Tensor, translation: Tensor, matrix: Tensor, step: float, eps: float,
                      within: float, margin: float, collide: bool, active: Tensor | None) -> tuple[Tensor, ...]:
        """:class:`_Surface` through autograd where a gradient is wanted, else straight (no graph, no gradient
        arrays): ``(positions, nearest)`` with ``collide``, else ``(distance, normal, nearest)``."""
        dtype = centres.dtype
        translation, matrix = translation.to(dtype), matrix.to(dtype)
        arguments = (self._probes(dtype, step), within, self._program(dtype), float(step), float(eps), margin, collide)
        if needs_grad(centres, translation, matrix):
            return _Surface.apply(centres, translation, matrix, *arguments, active)
        return _surface_forward(centres, translation, matrix, *arguments, active)

    def _program(self, dtype: torch.dtype) -> _Program:
        program = self._programs.get(dtype)
        if program is None:
            program = self._programs[dtype] = _Program(self.sdfs, dtype)
        return program

    def _probes(self, dtype: torch.dtype, step: float) -> Tensor:
        """The particle and its −/+ ``step`` probes along x, y, z: offsets ``(7, 3)`` [m]."""
        probes = self._axis_probes.get((dtype, step))
        if probes is None:
            eye = torch.eye(3, dtype=dtype)
            steps = torch.stack([-eye, eye], dim=1).reshape(6, 3) * step
            probes = self._axis_probes[(dtype, step)] = torch.cat([torch.zeros(1, 3, dtype=dtype), steps])
        return probes
