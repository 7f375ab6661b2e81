"""ConvSDF layer and SDF collision resolution (SPNets §4.2, Fig. 6d).

``ConvSDF(X) = { Σ_k w_k min_m SDF_m(p_i + k·d) | i ∈ X }``: a small convolution kernel is
placed around every particle, the scene SDF (the minimum over the rigid objects, each
evaluated in its own frame) is sampled at the kernel cells and the samples are combined
with the kernel weights. :class:`SDFCollision` uses it to push penetrating particles out
of the objects: ``R = ReLU(margin − ConvSDF_R(P))``, ``n = normalize(ConvSDF_X, ConvSDF_Y,
ConvSDF_Z)``, ``P' = P + R·n``.

Friction (not in the paper; Macklin et al. 2014, "Unified Particle Physics for Real-Time
Applications", §6.1): with per-object Coulomb coefficients ``(μ_s, μ_k)`` and the particles'
positions ``x₀`` at the start of the step, the particle's displacement relative to the object it
touches is ``Δx = P' − A(x₀)``, where ``A(x₀) = T_now(T_prev⁻¹(x₀))`` is where that object carries
the start position (``A(x₀) = x₀`` for a static object). Its tangential part
``Δx_⊥ = Δx − (Δx·n)n`` is removed entirely while ``|Δx_⊥| < μ_s d`` (static friction) and shortened by
``μ_k d`` otherwise (kinetic): ``P'' = P' − Δx_⊥ · min(μ_k d / |Δx_⊥|, 1)``. ``d`` [m] is the normal
displacement the contact gave: the penetration ``R`` (plus a ``push`` the caller passes, e.g. SPNet's
boundary pressure), so ``μd`` is the Coulomb bound ``μ·|normal impulse|·Δt/m`` in position units, and
``n`` is its direction. The object of a particle is the one that sets the scene SDF minimum (the argmin
is piecewise constant and not differentiated).

Shapes: particles ``locs (B, N, D)`` [m]; object poses ``translation (B, M, D)`` [m] and
``rotation (B, M, 4)`` quaternions ``(w, x, y, z)`` (D = 3) or ``(B, M, 1)`` angles [rad]
(D = 2), mapping object-frame points to the world (see :mod:`spnets_gym.physics.transforms`), or
their rotation matrices ``(B, M, D, D)`` (a caller with many passes at one pose converts it once).
Every gradient (w.r.t. particles, poses and learnable weights) is analytic: via autograd, or for
:class:`SDFCollision` on CPU through :class:`~spnets_gym.physics.fused_sdf.FusedSceneSDF`, one compiled
kernel for the whole scene SDF with an exact adjoint (``fused=False`` keeps the PyTorch reference).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

from spnets_gym.physics.fused_sdf import FusedSceneSDF
from spnets_gym.physics.sdf import SDF, CulledSDF, UnionSDF
from spnets_gym.physics.transforms import quaternion_to_matrix, rotation_matrix, world_to_local

__all__ = ["ConvSDF", "SDFCollision", "scene_sdf", "kernel_offsets", "normalize_guarded", "check_friction"]

#: Rotation parameters per object: quaternion in 3-D, angle in 2-D.
_ROTATION_WIDTH = {3: 4, 2: 1}
#: Below this length [SDF gradient units, ~1 for a true SDF] a normal is treated as zero.
_NORMAL_EPS = 1e-6
#: Length guard [m] of the friction's contact and tangential displacements (finite values and gradients at 0).
_TANGENT_EPS = 1e-12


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


def scene_sdf(points: Tensor, translation: Tensor, rotation: Tensor, sdfs: Sequence[SDF], *,
              with_index: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """Scene SDF ``min_m SDF_m(R_mᵀ (x − t_m))`` of world points: one batched call per object.

    Args:
        points: ``(B, P, D)`` [m] world positions.
        translation: ``(B, M, D)`` [m] object positions, ``M == len(sdfs)``.
        rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).
        sdfs: the M object SDFs.
        with_index: also return the index of the nearest object.

    Returns:
        ``(B, P)`` [m] signed distance to the nearest object surface; with ``with_index`` also the
        ``(B, P)`` long index ``m`` of that object (piecewise constant, no gradient; the distance's
        gradient is the same as without it).
    """
    local = world_to_local(points, translation, rotation)  # (B, M, P, D)
    per_object = torch.stack([sdf(local[:, m]) for m, sdf in enumerate(sdfs)], dim=1)  # (B, M, P)
    if with_index:
        return per_object.amin(dim=1), per_object.detach().argmin(dim=1)
    return per_object.amin(dim=1)


def check_friction(friction: Sequence[Sequence[float]] | None, count: int) -> tuple[tuple[float, float], ...] | None:
    """Validate per-object friction coefficients: ``None``, or ``count`` pairs ``(static, kinetic)``, finite ≥ 0.

    Returns the pairs as a tuple of float pairs (``None`` stays ``None``). Raises ``ValueError`` naming
    the problem (wrong length, not a pair, negative, NaN or inf).
    """
    if friction is None:
        return None
    if isinstance(friction, (str, bytes)) or not isinstance(friction, Sequence):
        raise ValueError(f"friction must be None or a sequence of (static, kinetic) pairs, got {friction!r}")
    if len(friction) != count:
        raise ValueError(f"friction needs one (static, kinetic) pair per object: {count} objects, "
                         f"got {len(friction)} pairs")
    pairs = []
    for m, pair in enumerate(friction):
        if isinstance(pair, (str, bytes)) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ValueError(f"friction[{m}] must be a (static, kinetic) pair, got {pair!r}")
        values = []
        for name, value in zip(("static", "kinetic"), pair):
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"friction[{m}] {name} coefficient must be a number, got {value!r}")
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"friction[{m}] {name} coefficient must be finite and >= 0, got {value}")
            values.append(float(value))
        pairs.append((values[0], values[1]))
    return tuple(pairs)


def kernel_parts(sdfs: Sequence[SDF]) -> tuple[list[SDF], list[int], Tensor, Tensor]:
    """The primitives the compiled scene SDF evaluates for objects ``sdfs`` (3-D): every :class:`UnionSDF`'s parts
    (nested unions too) as objects of their own, and a :class:`CulledSDF` as its exact inner SDF (the cull only
    lowers values beyond its distance, which exceeds the kernel radius and the margin, so the physics is the same).

    Returns:
        ``(parts, owner, translation, matrix)``: the P primitive SDFs, the object each belongs to, and each one's
        pose in its object's frame, ``(P, 3)`` [m] and ``(P, 3, 3)`` (float64).
    """
    parts: list[SDF] = []
    owner: list[int] = []
    translations: list[Tensor] = []
    matrices: list[Tensor] = []

    def add(sdf: SDF, m: int, translation: Tensor, matrix: Tensor) -> None:
        if isinstance(sdf, CulledSDF):
            add(sdf.inner, m, translation, matrix)
        elif isinstance(sdf, UnionSDF):  # x_object = R (R_k x_part + t_k) + t
            for k, part in enumerate(sdf.parts):
                part_matrix = quaternion_to_matrix(sdf.rotations[k].double())
                add(part, m, translation + matrix @ sdf.translations[k].double(), matrix @ part_matrix)
        else:
            parts.append(sdf)
            owner.append(m)
            translations.append(translation)
            matrices.append(matrix)

    for m, sdf in enumerate(sdfs):
        add(sdf, m, torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64))
    return parts, owner, torch.stack(translations), torch.stack(matrices)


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
        if name == "rotation" and tuple(tensor.shape) == (batch, num_objects, dim, dim):
            continue  # rotation matrices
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

    With ``friction`` and a ``start`` passed to :meth:`forward`, the pushed-out particles also get
    Coulomb friction against the object they touch (see the module docstring): the tangential
    displacement since ``start``, relative to that object's motion, is removed while it is shorter
    than ``μ_s d`` and shortened by ``μ_k d`` otherwise (``d`` = the penetration ``R``, plus ``push``). Without ``start`` (or with ``friction=None``)
    the response is frictionless, the same computation as before friction existed.

    Args:
        sdfs: the M object SDFs (dimension ``dim``).
        dim: spatial dimension D (2 or 3).
        normal_step: [m] central-difference step for the normal, > 0.
        margin: [m] particles are pushed out to at least this distance from surfaces.
        friction: ``None`` (frictionless) or M pairs ``(static, kinetic)`` of dimensionless Coulomb
            coefficients, finite and ≥ 0, in the order of ``sdfs``.
        fused: evaluate the scene SDF with :class:`~spnets_gym.physics.fused_sdf.FusedSceneSDF` where it
            can (3-D, supported objects, CPU float tensors): same values and gradients to round-off, a
            dozen operations per query instead of ~200. Unions of supported parts are evaluated part by part
            (:func:`kernel_parts`). ``False`` = always the PyTorch reference.
    """

    def __init__(self, sdfs: Sequence[SDF], *, dim: int = 3, normal_step: float = 1e-3,
                 margin: float = 0.0, friction: Sequence[Sequence[float]] | None = None,
                 fused: bool = True) -> None:
        super().__init__()
        self.sdfs = _check_sdfs(sdfs, dim)
        self.fused = None
        self._composed = False  # whether the kernel's objects are parts of the layer's (unions)
        if fused and dim == 3:
            parts, owner, part_translation, part_matrix = kernel_parts(self.sdfs)
            if FusedSceneSDF.supports(parts):
                self.fused = FusedSceneSDF(parts)
                self._composed = owner != list(range(len(self.sdfs)))
                if self._composed:  # each part's pose in its object's frame, and its object
                    self.register_buffer("part_translation", part_translation, persistent=False)
                    self.register_buffer("part_matrix", part_matrix, persistent=False)
                    self.register_buffer("part_owner", torch.tensor(owner), persistent=False)
        self.friction = check_friction(friction, len(self.sdfs))
        if self.friction is not None:
            # (M, 2) buffer: follows the module's dtype and device; row m = (μ_s, μ_k) of object m.
            self.register_buffer("friction_coefficients", torch.tensor(self.friction, dtype=torch.float64),
                                 persistent=False)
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
        """Scene SDF ``(B, N, 1 + 2D)`` [m] at each particle and its ± steps along each axis (PyTorch path)."""
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        batch, num_particles, _ = locs.shape
        offsets = self.sample_offsets.to(dtype=locs.dtype, device=locs.device) * self.normal_step
        points = (locs[:, :, None, :] + offsets).reshape(batch, -1, self.dim)
        return scene_sdf(points, translation, rotation, self.sdfs).reshape(batch, num_particles, -1)

    def _fusable(self, locs: Tensor) -> bool:
        return self.fused is not None and FusedSceneSDF.accepts(locs)

    def _kernel_poses(self, translation: Tensor, matrix: Tensor) -> tuple[Tensor, Tensor]:
        """The kernel objects' poses from the layer objects' ``(..., M, 3)`` [m] and ``(..., M, 3, 3)``: each union
        part's composed with its object's (differentiable), ``(..., P, 3)`` and ``(..., P, 3, 3)``."""
        if not self._composed:
            return translation, matrix
        owner = self.part_owner
        rotation = matrix[..., owner, :, :]
        offset = (rotation @ self.part_translation.to(matrix.dtype)[..., None])[..., 0]
        return translation[..., owner, :] + offset, rotation @ self.part_matrix.to(matrix.dtype)

    def _fused_contact(self, locs: Tensor, translation: Tensor, rotation: Tensor,
                       within: float | None) -> tuple[Tensor, Tensor, Tensor]:
        """Fused scene SDF ``(B, N, 1)``, unit normals ``(B, N, D)`` and nearest object ``(B, N)``.

        Particles whose SDF is ``>= within`` have their probes repeat their own value: a zero difference,
        so a zero normal (value and gradient), as the reference's masked normals.
        """
        distance, normal, nearest = self.fused.surface(
            locs, *self._kernel_poses(translation, rotation_matrix(rotation, self.dim)), self.normal_step, _NORMAL_EPS,
            within)
        return distance, normal, (self.part_owner[nearest] if self._composed else nearest)

    def _penetration_from(self, distance: Tensor) -> Tensor:
        return torch.relu(self.margin - distance)

    def penetration(self, locs: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
        """``R = ReLU(margin − SDF(P))``, ``(B, N, 1)`` [m]; arguments as in :meth:`forward`."""
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        if self._fusable(locs):
            values = self.fused(locs, *self._kernel_poses(translation, rotation_matrix(rotation, self.dim)))[0]
            return self._penetration_from(values)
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
        if self._fusable(locs):
            return self._fused_contact(locs, translation, rotation, within)[:2]
        if within is None:
            samples = self._samples(locs, translation, rotation)
            return samples[..., :1], normalize_guarded(self._gradient_from(samples[..., 1:]))
        distance = scene_sdf(locs, translation, rotation, self.sdfs)  # (B, N)
        return distance.unsqueeze(-1), self._near_normals(locs, translation, rotation, distance, within)

    def _near_normals(self, locs: Tensor, translation: Tensor, rotation: Tensor, distance: Tensor,
                      within: float) -> Tensor:
        """Unit normals ``(B, N, D)`` of the particles whose SDF ``distance (B, N)`` is below ``within``; 0 elsewhere."""
        batch, count, dim = locs.shape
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
        return normal

    def _gradient_from(self, probes: Tensor) -> Tensor:
        """Central-difference SDF gradient ``(..., D)`` from the ``(..., 2D)`` probe values (−/+ per axis)."""
        return (probes[..., 1::2] - probes[..., 0::2]) / (2.0 * self.normal_step)

    def may_touch(self, start: Tensor, end: Tensor, translation0: Tensor, rotation0: Tensor, translation1: Tensor,
                  rotation1: Tensor, threshold: float) -> Tensor | None:
        """``(B, N)`` bool: the particles that may come within ``threshold`` [m] of an object on their way from
        ``start`` to ``end`` ``(B, N, D)`` [m] while the objects move from pose 0 to pose 1 (see
        :meth:`FusedSceneSDF.may_touch`), for :meth:`forward`'s ``near``; ``None`` off the fused path."""
        if not self._fusable(start):
            return None
        return self.fused.may_touch(start, end, *self._kernel_poses(translation0, rotation_matrix(rotation0, self.dim)),
                                    *self._kernel_poses(translation1, rotation_matrix(rotation1, self.dim)), threshold)

    def may_touch_after(self, distance: Tensor, displacement: Tensor, threshold: float) -> Tensor | None:
        """``(P,)`` bool: the particles at scene-SDF value ``distance (P,)`` [m] that may come within ``threshold``
        [m] of an object when they move by ``displacement (P, D)`` [m] with the objects at rest (see
        :meth:`FusedSceneSDF.may_touch_after`); ``None`` off the fused path."""
        if not self._fusable(displacement):
            return None
        return FusedSceneSDF.may_touch_after(distance, displacement, threshold)

    def sweep(self, locs: Tensor, step: Tensor, translations: Tensor, matrices: Tensor, *,
              near: Tensor | None = None, skip_beyond: float | None = None) -> Tensor | None:
        """``S`` frictionless sub-steps ``x ← forward(x + step, pose k)`` at once (:meth:`FusedSceneSDF.sweep`: one
        kernel call, or one autograd node where a gradient is wanted): the positions ``(B, N, D)`` [m], or ``None``
        where the fused path does not apply (the caller then calls :meth:`forward` per sub-step).
        ``translations (S, B, M, D)`` [m] and rotation ``matrices (S, B, M, D, D)`` are the poses of the sub-steps;
        ``near`` as in :meth:`forward`; ``skip_beyond`` [m] as in :meth:`FusedSceneSDF.sweep`."""
        if not self._fusable(locs):
            return None
        return self.fused.sweep(locs, step, *self._kernel_poses(translations, matrices), self.normal_step, _NORMAL_EPS,
                                self.margin, near, skip_beyond=skip_beyond)

    def forward(self, locs: Tensor, translation: Tensor, rotation: Tensor, *, start: Tensor | None = None,
                previous_translation: Tensor | None = None, previous_rotation: Tensor | None = None,
                push: Tensor | None = None, near: Tensor | None = None) -> Tensor:
        """Resolve particle-object penetrations (with friction when the layer has it and ``start`` is given).

        Args:
            locs: ``(B, N, D)`` [m] particle positions.
            translation: ``(B, M, D)`` [m] object positions.
            rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).
            start: ``(B, N, D)`` [m] the particles' positions at the start of the step, from which
                friction measures their tangential displacement; ``None`` = frictionless.
            previous_translation: ``(B, M, D)`` [m] object positions at the start of the step.
            previous_rotation: ``(B, M, 4)`` or ``(B, M, 1)``: their orientations then. Without
                previous poses the objects count as static over the step.
            push: ``(B, N, D)`` [m] displacement that the walls gave the particles by other means since
                the last collision pass (SPNet's boundary pressure); friction adds it to ``R·n`` as
                the contact's normal displacement (its length bounds the friction, its direction is
                the contact normal). ``None`` = only the penetration ``R``.
            near: ``(B, N)`` bool, optional: ``False`` marks particles the caller has proven to stay at least
                ``margin`` from every object (e.g. with :meth:`may_touch`); the fused frictionless path passes
                them through without evaluating them — what the push gives them anyway. Ignored elsewhere.

        Returns:
            ``(B, N, D)`` [m] corrected positions ``P + R·n`` (minus the friction correction).
        """
        if start is None or self.friction is None:
            if self._fusable(locs):
                _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
                poses = self._kernel_poses(translation, rotation_matrix(rotation, self.dim))
                return self.fused.collide(locs, *poses, self.normal_step, _NORMAL_EPS, self.margin, near)
            distance, normal = self.distance_and_normal(locs, translation, rotation, within=self.margin)
            return locs + self._penetration_from(distance) * normal
        _check_inputs(locs, translation, rotation, self.dim, len(self.sdfs))
        if start.shape != locs.shape:
            raise ValueError(f"start must have the shape of locs {tuple(locs.shape)}; got {tuple(start.shape)}")
        if (previous_translation is None) != (previous_rotation is None):
            raise ValueError("pass both previous_translation and previous_rotation, or neither")
        if previous_translation is not None:
            _check_inputs(locs, previous_translation, previous_rotation, self.dim, len(self.sdfs))
        if self._fusable(locs):
            distance, normal, index = self._fused_contact(locs, translation, rotation, self.margin)
            distance = distance[..., 0]
        else:
            distance, index = scene_sdf(locs, translation, rotation, self.sdfs, with_index=True)  # (B, N) each
            normal = self._near_normals(locs, translation, rotation, distance, self.margin)
        depth = self._penetration_from(distance).unsqueeze(-1)  # (B, N, 1)
        pushed = locs + depth * normal
        anchor = self.carried(start, index, translation, rotation, previous_translation, previous_rotation)
        contact = depth * normal if push is None else depth * normal + push
        return pushed - self._friction_correction(pushed - anchor, contact, index)

    def carried(self, start: Tensor, index: Tensor, translation: Tensor, rotation: Tensor,
                previous_translation: Tensor | None = None, previous_rotation: Tensor | None = None) -> Tensor:
        """Where object ``index`` carries each start position over the step: ``T_now(T_prev⁻¹(x₀))``.

        Args:
            start: ``(B, N, D)`` [m] positions at the start of the step.
            index: ``(B, N)`` long, the object of each particle.
            translation, rotation: the objects' current poses ``(B, M, D)``, ``(B, M, 4 | 1)``.
            previous_translation, previous_rotation: their poses at the start; ``None`` = static.

        Returns:
            ``(B, N, D)`` [m]; ``start`` itself (the same tensor) when there are no previous poses.
        """
        if previous_translation is None:
            return start
        # The relative motion x ↦ A x + b of every object (A = R_now R_prevᵀ, b = t_now − A t_prev), then
        # gathered per particle: M small matrices instead of N.
        current = rotation_matrix(rotation, self.dim)  # (B, M, D, D)
        previous = rotation_matrix(previous_rotation, self.dim)
        motion = current @ previous.transpose(-1, -2)
        offset = translation - (motion @ previous_translation.unsqueeze(-1)).squeeze(-1)  # (B, M, D)
        batch = torch.arange(start.shape[0], device=start.device).unsqueeze(-1)  # (B, 1)
        return (motion[batch, index] @ start.unsqueeze(-1)).squeeze(-1) + offset[batch, index]

    def _friction_correction(self, displacement: Tensor, contact: Tensor, index: Tensor) -> Tensor:
        """The friction correction ``(B, N, D)`` [m] to subtract from the pushed-out positions.

        Args:
            displacement: ``(B, N, D)`` [m] ``Δx``, the displacement relative to the touched object.
            contact: ``(B, N, D)`` [m] the normal displacement the contact just gave (``R·n``, plus any
                wall push): its length ``d`` bounds the friction, its direction is the normal. Zero off
                contact: no friction there.
            index: ``(B, N)`` the touched object (selects its coefficients).
        """
        coefficients = self.friction_coefficients.to(dtype=displacement.dtype)[index]  # (B, N, 2)
        square = (contact * contact).sum(-1, keepdim=True)
        guarded = square.clamp_min(_TANGENT_EPS**2).sqrt()
        depth = square / guarded  # |contact|, continuous down to 0 (|contact|²/eps below eps) with a finite gradient
        normal = contact / guarded
        tangential = displacement - (displacement * normal).sum(-1, keepdim=True) * normal
        length = (tangential * tangential).sum(-1, keepdim=True).clamp_min(_TANGENT_EPS**2).sqrt()
        static = length < coefficients[..., :1] * depth  # the branch taken is not differentiated
        kinetic = (coefficients[..., 1:] * depth / length).clamp_max(1.0)
        return torch.where(static, torch.ones_like(kinetic), kinetic) * tangential

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, objects={len(self.sdfs)}, normal_step={self.normal_step}, "
                f"margin={self.margin}, friction={self.friction}")


def normalize_guarded(vectors: Tensor, eps: float = _NORMAL_EPS) -> Tensor:
    """``v / max(|v|, eps)`` along the last axis: finite value and gradient at ``v = 0``."""
    length = (vectors * vectors).sum(-1, keepdim=True).clamp_min(eps * eps).sqrt()
    return vectors / length
