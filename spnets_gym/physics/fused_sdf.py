"""The scene SDF of every object, at a particle and its probes, in one compiled kernel with an exact adjoint.

The reference is :func:`spnets_gym.physics.convsdf.scene_sdf` (one batched PyTorch call per object):
about 200 ATen operations per evaluation, and a step of a paper scene evaluates it 15–30 times, so
the step is per-operation overhead. :class:`FusedSceneSDF` computes the same values in one Numba
kernel — for every particle ``x_n`` and probe offset ``o_s``, ``min_m sdf_m(R_mᵀ (x_n + o_s − t_m))``, the
nearest object and the analytic gradient — and differentiates them with a hand-written adjoint (the
gradient w.r.t. the particles, the translations ``t_m`` and the rotation matrices ``R_m``), tested equal
to autograd through the reference in float64.

Supported objects: :class:`~spnets_gym.physics.sdf.BoxSDF` (3-D), :class:`~spnets_gym.physics.sdf.RevolvedSDF`
and :class:`~spnets_gym.physics.sdf.BowlRingSDF`; :meth:`FusedSceneSDF.supports` says whether a scene's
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

from spnets_gym.physics.sdf import SDF, BowlRingSDF, BoxSDF, RevolvedSDF

__all__ = ["FusedSceneSDF", "fused_kernels_available"]


def _kernels():
    return compiled_kernels("_sdf_kernels_numba")


def fused_kernels_available() -> bool:
    """Whether the compiled kernels can be used (Numba importable)."""
    return bool(_kernels())


class _Program:
    """The objects as flat arrays for the kernel: kinds ``(M,)``, params ``(M, 4)``, profile edges ``(E, 2)``."""

    def __init__(self, sdfs: Sequence[SDF], dtype: torch.dtype) -> None:
        from spnets_gym.physics import _sdf_kernels_numba as k

        kinds, params, spheres, starts, edges, surface = [], [], [], [], [], []

        def add_profile(revolved: RevolvedSDF) -> tuple[float, float]:
            first = sum(len(e) for e in edges)
            # The reference casts the buffers to the points' dtype: the same rounding here.
            starts.append(revolved.starts.to(dtype).double().numpy())
            edges.append(revolved.edges.to(dtype).double().numpy())
            surface.append(revolved.surface.numpy())
            return float(first), float(revolved.starts.shape[0])

        def profile_sphere(revolved: RevolvedSDF, ring: float = 0.0) -> list[float]:
            """A sphere on the axis holding the revolved profile (swept around a ring of radius ``ring``)."""
            r, y = revolved.starts.double().unbind(-1)
            middle = 0.5 * float(y.min() + y.max())
            radius = float(torch.sqrt((r + ring) ** 2 + (y - middle) ** 2).max())
            return [0.0, middle, 0.0, radius * (1 + 1e-9) + 1e-12]  # outward rounding: never cull the nearest

        for sdf in sdfs:
            if isinstance(sdf, BoxSDF):
                half = sdf.half_extents.to(dtype).double().tolist()
                kinds.append(k.BOX)
                params.append([*half, -1.0 if sdf.inside_out else 1.0])
                # An inside-out box is solid all around: no bounding sphere.
                spheres.append([0.0, 0.0, 0.0, math.inf if sdf.inside_out else math.hypot(*half) * (1 + 1e-9)])
            elif isinstance(sdf, RevolvedSDF):
                kinds.append(k.REVOLVED)
                params.append([*add_profile(sdf), 0.0, 0.0])
                spheres.append(profile_sphere(sdf))
            elif isinstance(sdf, BowlRingSDF):
                kinds.append(k.BOWL_RING)
                ring = float(sdf.centres[0].double().norm())  # bowl 0 sits at (R, 0, 0)
                params.append([*add_profile(sdf.bowl), float(sdf.count), ring])
                spheres.append(profile_sphere(sdf.bowl, ring))
            else:  # pragma: no cover - guarded by FusedSceneSDF.supports
                raise TypeError(f"no fused kernel for {type(sdf).__name__}")
        self.kinds = np.asarray(kinds, dtype=np.int64)
        self.params = np.asarray(params, dtype=np.float64).reshape(-1, 4)
        self.spheres = np.asarray(spheres, dtype=np.float64).reshape(-1, 4)
        self.starts = np.concatenate(starts) if starts else np.zeros((1, 2))
        self.edges = np.concatenate(edges) if edges else np.ones((1, 2))
        self.surface = np.concatenate(surface) if surface else np.zeros(1, dtype=bool)


class _Evaluate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, centres: Tensor, translation: Tensor, matrix: Tensor, offsets: Tensor, within: float,
                program: _Program) -> tuple[Tensor, Tensor]:
        batch, count, _ = centres.shape
        samples = offsets.shape[0]
        dtype = centres.dtype
        values = torch.empty(batch, count, samples, dtype=dtype)
        index = torch.empty(batch, count, samples, dtype=torch.long)
        grad_world = torch.empty(batch, count, samples, 3, dtype=dtype)
        grad_local = torch.empty(batch, count, samples, 3, dtype=dtype)
        arrays = [t.detach().contiguous() for t in (centres, offsets, translation, matrix)]
        _kernels().evaluate(arrays[0].numpy(), arrays[1].numpy(), within, arrays[2].numpy(), arrays[3].numpy(),
                            program.kinds, program.params, program.spheres, program.starts, program.edges, program.surface,
                            values.numpy(), index.numpy(), grad_world.numpy(), grad_local.numpy())
        ctx.save_for_backward(arrays[0], arrays[1], arrays[2], values, index, grad_world, grad_local)
        ctx.within = within
        ctx.objects = translation.shape[1]
        ctx.mark_non_differentiable(index)
        return values, index

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_values: Tensor, _grad_index: Tensor):
        centres, offsets, translation, values, index, grad_world, grad_local = ctx.saved_tensors
        batch, count, _ = centres.shape
        grad_centres = torch.zeros_like(centres)
        grad_translation = torch.zeros(batch, ctx.objects, 3, dtype=centres.dtype)
        grad_matrix = torch.zeros(batch, ctx.objects, 3, 3, dtype=centres.dtype)
        _kernels().backward(grad_values.contiguous().numpy(), centres.numpy(), offsets.numpy(), ctx.within,
                            values.numpy(), translation.numpy(), index.numpy(), grad_world.numpy(),
                            grad_local.numpy(), grad_centres.numpy(), grad_translation.numpy(), grad_matrix.numpy())
        return grad_centres, grad_translation, grad_matrix, None, None, None


class FusedSceneSDF:
    """``min_m sdf_m`` of supported objects at particles and probe offsets, in one kernel (see module docs).

    Args:
        sdfs: the scene's M object SDFs, all of a supported kind (:meth:`supports`).
    """

    def __init__(self, sdfs: Sequence[SDF]) -> None:
        if not self.supports(sdfs):
            kinds = sorted({type(s).__name__ for s in sdfs})
            raise TypeError(f"FusedSceneSDF supports BoxSDF (3-D), RevolvedSDF and BowlRingSDF; got {kinds}")
        self.sdfs = list(sdfs)
        self._programs: dict[torch.dtype, _Program] = {}

    @staticmethod
    def supports(sdfs: Sequence[SDF]) -> bool:
        """Whether every object has a fused kernel (and Numba is there to compile it)."""
        return fused_kernels_available() and len(sdfs) > 0 and all(
            isinstance(s, (RevolvedSDF, BowlRingSDF)) or (isinstance(s, BoxSDF) and s.dim == 3) for s in sdfs)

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
        program = self._programs.get(dtype)
        if program is None:
            program = self._programs[dtype] = _Program(self.sdfs, dtype)
        if offsets is None:
            offsets = torch.zeros(1, 3, dtype=dtype)
        cutoff = math.inf if within is None else float(within)
        return _Evaluate.apply(centres, translation.to(dtype), matrix.to(dtype), offsets.to(dtype), cutoff, program)
