"""ConvSDF layer and SDF collision resolution (SPNets §4.2, Fig. 6d).

``ConvSDF(X) = { Σ_k w_k min_m SDF_m(p_i + k·d) | i ∈ X }``: a small convolution kernel is
placed around every particle, the scene SDF (the minimum over the rigid objects, each
evaluated in its own frame) is sampled at the kernel cells and the samples are combined
with the kernel weights. :class:`SDFCollision` uses it to push penetrating particles out
of the objects: ``R = ReLU(margin − ConvSDF_R(P))``, ``n = normalize(ConvSDF_X, ConvSDF_Y,
ConvSDF_Z)``, ``P' = P + R·n``.

Shapes: particles ``locs (B, N, D)`` [m]; object poses ``translation (B, M, D)`` [m] and
``rotation (B, M, 4)`` quaternions ``(w, x, y, z)`` (D = 3) or ``(B, M, 1)`` angles [rad]
(D = 2), mapping object-frame points to the world (see :mod:`spnets_gym.physics.transforms`).
Every gradient (w.r.t. particles, poses and learnable weights) is analytic, via autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from spnets_gym.physics.sdf import SDF
from spnets_gym.physics.transforms import world_to_local

__all__ = ["ConvSDF", "SDFCollision", "scene_sdf", "kernel_offsets", "normalize_guarded"]

#: Rotation parameters per object: quaternion in 3-D, angle in 2-D.
_ROTATION_WIDTH = {3: 4, 2: 1}
#: Below this length [SDF gradient units, ~1 for a true SDF] a normal is treated as zero.
_NORMAL_EPS = 1e-6


def kernel_offsets(kernel_size: Sequence[int], *, dtype: torch.dtype | None = None) -> Tensor:
    """Integer kernel-cell offsets ``(K, D)`` for an odd-sized kernel, in C order.

    Along an axis of size ``s`` the offsets are ``-(s-1)/2, …, (s-1)/2``; cells are
    flattened with the first axis varying slowest (``K = Π s``).

    Args:
        kernel_size: ``(D,)`` odd positive sizes.
        dtype: dtype of the result (default: ``torch.get_default_dtype()``).
    """
    for size in kernel_size:
        if size < 1 or size % 2 == 0:
            raise ValueError(f"kernel sizes must be odd and positive; got {tuple(kernel_size)}")
    dtype = dtype or torch.get_default_dtype()
    axes = [torch.arange(size, dtype=dtype) - (size - 1) // 2 for size in kernel_size]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(kernel_size))


def scene_sdf(points: Tensor, translation: Tensor, rotation: Tensor, sdfs: Sequence[SDF]) -> Tensor:
    """Scene SDF ``min_m SDF_m(R_mᵀ (x − t_m))`` of world points: one batched call per object.

    Args:
        points: ``(B, P, D)`` [m] world positions.
        translation: ``(B, M, D)`` [m] object positions, ``M == len(sdfs)``.
        rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).
        sdfs: the M object SDFs.

    Returns:
        ``(B, P)`` [m] signed distance to the nearest object surface.
    """
    local = world_to_local(points, translation, rotation)  # (B, M, P, D)
    per_object = torch.stack([sdf(local[:, m]) for m, sdf in enumerate(sdfs)], dim=1)  # (B, M, P)
    return per_object.amin(dim=1)


def _check_sdfs(sdfs: Sequence[SDF], dim: int) -> torch.nn.ModuleList:
    if dim not in _ROTATION_WIDTH:
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    sdfs = list(sdfs)
    if not sdfs:
        raise ValueError("sdfs must contain at least one SDF")
    for m, sdf in enumerate(sdfs):
        if not isinstance(sdf, SDF):
            raise TypeError(f"sdfs[{m}] must be an SDF module, got {type(sdf).__name__}")
        if sdf.dim != dim:
            raise ValueError(f"sdfs[{m}] is {sdf.dim}-D but the layer is {dim}-D")
    return torch.nn.ModuleList(sdfs)


def _check_inputs(locs: Tensor, translation: Tensor, rotation: Tensor, dim: int, num_objects: int) -> None:
    """Raise a ValueError naming the argument whose shape is wrong."""
    if locs.dim() != 3 or locs.shape[-1] != dim:
        raise ValueError(f"locs must have shape (B, N, {dim}); got {tuple(locs.shape)}")
    batch = locs.shape[0]
    expected = {
        "translation": (translation, (batch, num_objects, dim)),
        "rotation": (rotation, (batch, num_objects, _ROTATION_WIDTH[dim])),
    }
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(
                f"{name} must have shape (B, M, {shape[-1]}) = {shape} for B={batch} particle batches "
                f"and M={num_objects} objects; got {tuple(tensor.shape)}"
            )


class ConvSDF(torch.nn.Module):
    """``ConvSDF(X) = { Σ_k w_k min_m SDF_m(p_i + k·d) }`` (SPNets §4.2).

    Args:
        sdfs: the M object SDFs (each in its object's frame, all of dimension ``dim``).
        kernel_size: odd kernel size, one per axis or a single int for all axes.
        dilation: [m] spacing ``d`` between kernel cells.
        weight: ``(K,)`` kernel weights, ``K = Π kernel_size``, cells in C order (first
            axis slowest); default all ones. A float tensor keeps its dtype.
        dim: spatial dimension D (2 or 3).
        learnable: make ``weight`` an ``nn.Parameter`` (else a buffer; taps whose fixed
            weight is exactly 0 are then skipped).
    """

    def __init__(
        self,
        sdfs: Sequence[SDF],
        kernel_size: int | Sequence[int] = 1,
        dilation: float = 0.0,
        weight: Tensor | Sequence[float] | None = None,
        *,
        dim: int = 3,
        learnable: bool = False,
    ) -> None:
        super().__init__()
        self.sdfs = _check_sdfs(sdfs, dim)
        self.dim = dim
        sizes = (kernel_size,) * dim if isinstance(kernel_size, int) else tuple(int(s) for s in kernel_size)
        if len(sizes) != dim:
            raise ValueError(f"kernel_size must have {dim} entries for a {dim}-D layer; got {sizes}")
        self.kernel_size = sizes
        self.dilation = float(dilation)
        self.learnable = learnable
        offsets = kernel_offsets(sizes)
        weight_t = self._make_weight(weight, offsets.shape[0])
        if learnable:
            self.weight = torch.nn.Parameter(weight_t)
            active = torch.arange(offsets.shape[0])
        else:
            self.register_buffer("weight", weight_t)
            active = torch.nonzero(weight_t != 0).reshape(-1)
        self.register_buffer("offsets", offsets)
        self.register_buffer("active_taps", active)

    @staticmethod
    def _make_weight(weight: Tensor | Sequence[float] | None, num_taps: int) -> Tensor:
        if weight is None:
            return torch.ones(num_taps)
        if isinstance(weight, Tensor) and weight.is_floating_point():
            weight_t = weight.detach().clone()
        else:
            weight_t = torch.as_tensor(weight, dtype=torch.get_default_dtype())
        if tuple(weight_t.shape) != (num_taps,):
            raise ValueError(f"weight must have shape ({num_taps},) for this kernel; got {tuple(weight_t.shape)}")
        return weight_t

    def forward(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """Apply the layer.

        Args:
            locs: ``(B, N, D)`` [m] particle positions.
            translation: ``(B, M, D)`` [m] object positions.
            rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).

        Returns:
            ``(B, N, 1)``: ``Σ_k w_k min_m SDF_m(p + k·d)`` (units of weight × metres).
        """
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        batch, num_particles, _ = locs.shape
        taps = self.active_taps
        offsets = self.offsets.to(dtype=locs.dtype, device=locs.device)[taps] * self.dilation  # (K', D)
        weight = self.weight.to(dtype=locs.dtype, device=locs.device)[taps]  # (K',)
        samples = (locs[:, :, None, :] + offsets).reshape(batch, -1, self.dim)  # (B, N·K', D)
        values = scene_sdf(samples, translation, rotation, self.sdfs)
        values = values.reshape(batch, num_particles, -1)  # (B, N, K')
        return (values @ weight)[..., None]

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, kernel_size={self.kernel_size}, dilation={self.dilation}, "
                f"objects={len(self.sdfs)}, learnable={self.learnable}")


class SDFCollision(torch.nn.Module):
    """Push particles out of rigid objects: SPNets' SOLVEOBJECTCOLLISIONS (Fig. 6d).

    ``R = ReLU(margin − ConvSDF_R(P))`` is the penetration, ``n`` the normalised central
    difference ``(ConvSDF_X, ConvSDF_Y[, ConvSDF_Z])`` (3-cell kernels with weights
    ``(−1, 0, +1) / (2·normal_step)`` at dilation ``normal_step``) and ``P' = P + R·n``.
    All ``1 + 2D`` samples per particle are taken in one batched scene-SDF evaluation;
    the result equals the four-ConvSDF formulation.

    Args:
        sdfs: the M object SDFs (dimension ``dim``).
        dim: spatial dimension D (2 or 3).
        normal_step: [m] central-difference step for the normal, > 0.
        margin: [m] particles are pushed out to at least this distance from surfaces.
    """

    def __init__(self, sdfs: Sequence[SDF], *, dim: int = 3, normal_step: float = 1e-3,
                 margin: float = 0.0) -> None:
        super().__init__()
        self.sdfs = _check_sdfs(sdfs, dim)
        self.dim = dim
        if not normal_step > 0:
            raise ValueError(f"normal_step must be > 0, got {normal_step}")
        if not math.isfinite(margin):
            raise ValueError(f"margin must be finite, got {margin}")
        self.normal_step = float(normal_step)
        self.margin = float(margin)
        # Row 0: the particle itself; rows 1 + 2a, 2 + 2a: −/+ one step along axis a.
        eye = torch.eye(dim)
        steps = torch.stack([-eye, eye], dim=1).reshape(2 * dim, dim)
        self.register_buffer("sample_offsets", torch.cat([torch.zeros(1, dim), steps]))

    def _samples(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """Scene SDF ``(B, N, 1 + 2D)`` [m] at each particle and its ± steps along each axis."""
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        batch, num_particles, _ = locs.shape
        offsets = self.sample_offsets.to(dtype=locs.dtype, device=locs.device) * self.normal_step
        points = (locs[:, :, None, :] + offsets).reshape(batch, -1, self.dim)
        return scene_sdf(points, translation, rotation, self.sdfs).reshape(batch, num_particles, -1)

    def _penetration_from(self, distance: Tensor) -> Tensor:
        return torch.relu(self.margin - distance)

    def penetration(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """``R = ReLU(margin − SDF(P))``, ``(B, N, 1)`` [m]; arguments as in :meth:`forward`."""
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        return self._penetration_from(scene_sdf(locs, translation, rotation, self.sdfs))[..., None]

    def normals(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """Unit outward SDF normals ``(B, N, D)`` (zero where the difference vanishes)."""
        return self.distance_and_normal(locs, translation, rotation)[1]

    def distance_and_normal(self, locs: Tensor, translation: Tensor, rotation: Tensor, *,
                            within: float | None = None) -> tuple[Tensor, Tensor]:
        """Scene SDF ``(B, N, 1)`` [m] and unit outward normals ``(B, N, D)``.

        With ``within`` the normal's ``2D`` extra samples are taken only for particles whose SDF is
        below ``within`` [m]; the others get a zero normal. Callers that use the normal only near
        surfaces (collisions, boundary density) get identical values and gradients at a fraction of
        the cost.
        """
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        if within is None:
            samples = self._samples(locs, translation, rotation)
            return samples[..., :1], normalize_guarded(self._gradient_from(samples[..., 1:]))
        batch, count, dim = locs.shape
        distance = scene_sdf(locs, translation, rotation, self.sdfs)  # (B, N)
        near = distance < within
        slots = int(near.sum(dim=1).max()) if count and batch else 0
        normal = torch.zeros_like(locs)
        if slots:
            # The first `slots` particles of each batch element in near-first order: every near particle
            # plus (in batch elements with fewer) some far ones, whose normals are masked to zero.
            index = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :slots]  # (B, K)
            valid = torch.gather(near, 1, index).unsqueeze(-1)
            index3 = index.unsqueeze(-1).expand(-1, -1, dim)
            points = torch.gather(locs, 1, index3)  # (B, K, D)
            steps = self.sample_offsets[1:].to(dtype=locs.dtype, device=locs.device) * self.normal_step
            probes = (points[:, :, None, :] + steps).reshape(batch, -1, dim)  # (B, K·2D, D)
            values = scene_sdf(probes, translation, rotation, self.sdfs).reshape(batch, slots, 2 * dim)
            gradient = self._gradient_from(values)
            normal = normal.scatter(1, index3, normalize_guarded(gradient) * valid)
        return distance.unsqueeze(-1), normal

    def _gradient_from(self, probes: Tensor) -> Tensor:
        """Central-difference SDF gradient ``(..., D)`` from the ``(..., 2D)`` probe values (−/+ per axis)."""
        return (probes[..., 1::2] - probes[..., 0::2]) / (2.0 * self.normal_step)

    def forward(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """Resolve particle-object penetrations.

        Args:
            locs: ``(B, N, D)`` [m] particle positions.
            translation: ``(B, M, D)`` [m] object positions.
            rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).

        Returns:
            ``(B, N, D)`` [m] corrected positions ``P + R·n``.
        """
        distance, normal = self.distance_and_normal(locs, translation, rotation, within=self.margin)
        return locs + self._penetration_from(distance) * normal

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, objects={len(self.sdfs)}, normal_step={self.normal_step}, "
                f"margin={self.margin}")


def normalize_guarded(vectors: Tensor, eps: float = _NORMAL_EPS) -> Tensor:
    """``v / max(|v|, eps)`` along the last axis: finite value and gradient at ``v = 0``."""
    length = (vectors * vectors).sum(-1, keepdim=True).clamp_min(eps * eps).sqrt()
    return vectors / length
