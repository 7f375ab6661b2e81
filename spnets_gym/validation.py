"""Accuracy and physical-validation metrics for particle liquids (no simulation here).

* :func:`position_error` — mean and max particle position error against a reference run (same N).
* :func:`particle_set_iou` — the paper's Appendix C set metric: a particle is in the intersection when
  the other set has a particle within ε (default 2.5 cm); works across resolutions (N ≠ M).
* :func:`compression_error` — average and maximum compression ``(ρ − ρ₀)/ρ₀`` over compressed particles.
* :func:`kinetic_energy` — ``½ m Σ |v|²`` per batch element.
* :func:`surge_front` and :func:`martin_moyce_error` — the dam-break surge front against Martin & Moyce
  (1952), in their dimensionless variables ``T = t·√(2g/a)`` and ``Z = front/a``.
* :func:`stability_check` — the stiff/extreme-case pass criterion: finite state, finite gradients
  through a few steps, no particle through a wall, speed bounded.

Shapes: positions ``(B, N, D)`` [m] (a ``(N, D)`` tensor is treated as ``B = 1``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "IOU_EPSILON",
    "MARTIN_MOYCE_1952",
    "FrontComparison",
    "StabilityReport",
    "compression_error",
    "kinetic_energy",
    "martin_moyce_error",
    "particle_set_iou",
    "position_error",
    "stability_check",
    "surge_front",
]

#: The paper's Appendix C distance [m] under which a particle counts as matched by the other set.
IOU_EPSILON = 0.025

#: Martin & Moyce (1952), surge front of a collapsing column (height 2a, width a): ``(T, Z)`` with
#: ``T = t √(2g/a)`` and ``Z = front / a`` (front measured from the wall behind the column).
MARTIN_MOYCE_1952: tuple[tuple[float, float], ...] = (
    (0.41, 1.11), (0.84, 1.22), (1.19, 1.44), (1.43, 1.67), (1.63, 1.89), (1.83, 2.11), (1.98, 2.33),
    (2.20, 2.56), (2.32, 2.78), (2.51, 3.00), (2.65, 3.22), (2.83, 3.44), (2.98, 3.67), (3.11, 3.89),
    (3.33, 4.11),
)


def _batched(positions: Tensor) -> Tensor:
    if positions.dim() == 2:
        return positions.unsqueeze(0)
    if positions.dim() != 3:
        raise ValueError(f"positions must have shape (B, N, D) or (N, D), got {tuple(positions.shape)}")
    return positions


def position_error(positions: Tensor, reference: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and max particle distance [m] to the reference, per batch element.

    Args:
        positions: ``(B, N, D)`` [m].
        reference: ``(B, N, D)`` [m], particle i matching particle i.

    Returns:
        ``(mean, max)``, each ``(B,)`` [m].
    """
    positions, reference = _batched(positions), _batched(reference)
    if positions.shape != reference.shape:
        raise ValueError(f"position error needs equal shapes, got {tuple(positions.shape)} and {tuple(reference.shape)}")
    distance = (positions - reference).norm(dim=-1)
    if distance.shape[1] == 0:
        zero = distance.new_zeros(distance.shape[0])
        return zero, zero
    return distance.mean(dim=1), distance.amax(dim=1)


def _nearest_distance(points: Tensor, others: Tensor, chunk: int = 2048) -> Tensor:
    """Distance ``(N,)`` from each of ``points (N, D)`` to the nearest of ``others (M, D)`` (inf if M = 0)."""
    if others.shape[0] == 0:
        return torch.full((points.shape[0],), math.inf, dtype=points.dtype, device=points.device)
    parts = [torch.cdist(points[k:k + chunk], others).amin(dim=1) for k in range(0, points.shape[0], chunk)]
    return torch.cat(parts) if parts else points.new_zeros(0)


@torch.no_grad()
def particle_set_iou(positions: Tensor, reference: Tensor, epsilon: float = IOU_EPSILON) -> Tensor:
    """Intersection over union of two particle sets (paper App. C), per batch element ``(B,)``.

    As in the paper: the intersection is the set of particles *from each set* that have a particle of
    the other set within ``epsilon``, the union is both sets, so ``IOU = |matched| / (N + M)``.
    Identical sets give 1, sets farther apart than ``epsilon`` give 0, two empty sets give 1.

    Args:
        positions: ``(B, N, D)`` [m].
        reference: ``(B, M, D)`` [m]; ``M`` may differ from ``N`` (another resolution).
        epsilon: matching distance [m].
    """
    positions, reference = _batched(positions), _batched(reference)
    if positions.shape[0] != reference.shape[0] or positions.shape[2] != reference.shape[2]:
        raise ValueError(f"IOU needs equal B and D, got {tuple(positions.shape)} and {tuple(reference.shape)}")
    if not epsilon > 0:
        raise ValueError(f"epsilon must be > 0, got {epsilon}")
    values = []
    for a, b in zip(positions, reference):
        n, m = a.shape[0], b.shape[0]
        if n + m == 0:
            values.append(1.0)
            continue
        matched = float((_nearest_distance(a, b) <= epsilon).sum() + (_nearest_distance(b, a) <= epsilon).sum())
        values.append(matched / (n + m))
    return torch.tensor(values, dtype=positions.dtype, device=positions.device)


def compression_error(density: Tensor, rest_density: float) -> tuple[Tensor, Tensor]:
    """Average and maximum compression ``(ρ − ρ₀)/ρ₀`` over the compressed particles (``ρ > ρ₀``).

    Args:
        density: ``(B, N)`` kernel density (the units of ``rest_density``).
        rest_density: ``ρ₀``.

    Returns:
        ``(average, maximum)``, each ``(B,)`` (dimensionless); 0 where no particle is compressed.
    """
    if density.dim() == 1:
        density = density.unsqueeze(0)
    excess = (density / rest_density - 1.0).clamp_min(0.0)
    compressed = excess > 0
    count = compressed.sum(dim=1)
    average = torch.where(count > 0, excess.sum(dim=1) / count.clamp_min(1), excess.new_zeros(()))
    maximum = excess.amax(dim=1) if excess.shape[1] > 0 else excess.new_zeros(excess.shape[0])
    return average, maximum


def kinetic_energy(velocities: Tensor, particle_mass: float) -> Tensor:
    """``½ m Σ_i |v_i|²`` [J] per batch element ``(B,)``; ``velocities (B, N, D)`` [m/s], mass [kg]."""
    return 0.5 * particle_mass * _batched(velocities).square().sum(dim=(1, 2))


def surge_front(positions: Tensor, *, wall: float = 0.0, axis: int = 0, spacing: float = 0.0,
                quantile: float = 1.0) -> Tensor:
    """Distance ``(B,)`` [m] of the leading edge of the liquid from the wall behind the column.

    The edge is the ``quantile`` of the particle coordinates along ``axis`` (1 = the foremost particle;
    slightly less ignores lone droplets ahead of the surge) plus half a particle ``spacing``, so that a
    lattice column of width ``a`` starts at exactly ``a``.
    """
    coordinate = _batched(positions)[..., axis] - wall
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must lie in (0, 1], got {quantile}")
    edge = coordinate.amax(dim=1) if quantile == 1.0 else torch.quantile(coordinate, quantile, dim=1)
    return edge + 0.5 * spacing


@dataclass(frozen=True)
class FrontComparison:
    """A simulated surge front against Martin & Moyce (1952).

    Attributes:
        mean_relative_error: mean of ``|Z_sim − Z_ref| / Z_ref`` over the reference points in the window.
        max_relative_error: the largest of those.
        points: ``(T, Z_ref, Z_sim)`` per reference point in the window.
    """

    mean_relative_error: float
    max_relative_error: float
    points: tuple[tuple[float, float, float], ...]


def martin_moyce_error(times: Sequence[float], fronts: Sequence[float], *, column_width: float, gravity: float = 9.8,
                       window: tuple[float, float] = (0.8, 3.0),
                       reference: Sequence[tuple[float, float]] = MARTIN_MOYCE_1952) -> FrontComparison:
    """Compare a simulated front ``fronts(times)`` [m, s] with Martin & Moyce in ``T ∈ window``.

    The simulation is interpolated linearly at each reference ``T``; reference points outside the
    simulated time span are skipped.

    Args:
        times: increasing sample times [s].
        fronts: front distance from the back wall at those times [m].
        column_width: the column's width ``a`` [m] (its height is ``2a``).
        gravity: ``g`` [m/s²].
        window: range of ``T`` that is scored.
        reference: ``(T, Z)`` points.
    """
    t = torch.as_tensor(list(times), dtype=torch.float64) * math.sqrt(2.0 * gravity / column_width)
    z = torch.as_tensor(list(fronts), dtype=torch.float64) / column_width
    if t.numel() != z.numel() or t.numel() < 2:
        raise ValueError("need at least two (time, front) samples of equal count")
    points = []
    for big_t, z_ref in reference:
        if not (window[0] <= big_t <= window[1]) or big_t < float(t[0]) or big_t > float(t[-1]):
            continue
        k = int(torch.searchsorted(t, torch.tensor(big_t, dtype=torch.float64)).clamp(1, t.numel() - 1))
        w = (big_t - float(t[k - 1])) / (float(t[k]) - float(t[k - 1]))
        points.append((big_t, z_ref, float(z[k - 1]) * (1 - w) + float(z[k]) * w))
    if not points:
        raise ValueError(f"no reference point in the window {window} within the simulated span")
    errors = [abs(sim - ref) / ref for _, ref, sim in points]
    return FrontComparison(sum(errors) / len(errors), max(errors), tuple(points))


#: ``poses(t)`` → object ``(translation, rotation)`` at the end of step t (0-based), or ``(None, None)``.
PoseFn = Callable[[int], tuple[Tensor | None, Tensor | None]]


@dataclass(frozen=True)
class StabilityReport:
    """Outcome of :func:`stability_check`.

    Attributes:
        passed: all of ``finite``, ``finite_gradients``, ``contained`` and ``speed_bounded``.
        finite: every position and velocity of the forward rollout is finite.
        finite_gradients: the gradient of the gradient loss (w.r.t. the initial positions and every
            fluid parameter) through ``gradient_steps`` steps is finite.
        contained: ``inside(positions, t)`` held after every step.
        speed_bounded: the largest speed stayed below ``speed_bound``.
        max_speed: the largest particle speed of the rollout [m/s] (inf when not finite).
        final_mean_speed: the mean speed after the last step [m/s].
        max_density_ratio: the largest ρ/ρ₀ after the last step (walls' share included).
        gradient_norm: the norm of that gradient (inf when not finite).
        error: the text of an exception raised by the step, if any (then nothing passed).
    """

    passed: bool
    finite: bool
    finite_gradients: bool
    contained: bool
    speed_bounded: bool
    max_speed: float
    final_mean_speed: float
    max_density_ratio: float
    gradient_norm: float
    error: str | None = None


def stability_check(net: torch.nn.Module, positions: Tensor, velocities: Tensor, *, steps: int,
                    poses: PoseFn | None = None, gradient_steps: int = 10, speed_bound: float = 10.0,
                    inside: Callable[[Tensor, int], bool] | None = None) -> StabilityReport:
    """Roll ``net`` (an :class:`~spnets_gym.physics.pbf.SPNet`) out and apply the stability criterion.

    The forward rollout (``steps`` steps, no gradients) checks finiteness, containment and speed; then
    ``gradient_steps`` steps from the initial state are differentiated: the loss
    ``Σ|p_T|² + Σ|v_T|²`` w.r.t. the initial positions and the fluid parameters must be finite.

    Args:
        net: the SPNet.
        positions: ``(B, N, D)`` [m] initial positions.
        velocities: ``(B, N, D)`` [m/s] initial velocities.
        steps: forward steps.
        poses: ``poses(t)`` → the objects' ``(translation, rotation)`` after step ``t``; ``poses(-1)`` is the
            initial pose. The previous step's pose is passed as the collision sweep's start.
        gradient_steps: steps differentiated through (0 skips the gradient check).
        speed_bound: largest admissible speed [m/s].
        inside: ``inside(positions (B, N, D), t)`` → no particle has left its container after step t.
    """
    def rollout(p: Tensor, v: Tensor, count: int, check: bool):
        previous: tuple[Tensor | None, Tensor | None] = poses(-1) if poses is not None else (None, None)
        top, finite, contained = 0.0, True, True
        for t in range(count):
            translation, rotation = poses(t) if poses is not None else (None, None)
            p, v = net(p, v, translation, rotation, previous_translation=previous[0],
                       previous_rotation=previous[1])
            previous = (translation, rotation)
            if check:
                finite = finite and bool(torch.isfinite(p).all() and torch.isfinite(v).all())
                if not finite:
                    break
                if v.shape[1]:
                    top = max(top, float(v.norm(dim=-1).max()))
                if inside is not None and not inside(p, t):
                    contained = False
        return p, v, top, finite, contained, previous

    try:
        with torch.no_grad():
            p, v, top, finite, contained, last = rollout(positions, velocities, steps, True)
        mean_speed = float(v.norm(dim=-1).mean()) if v.shape[1] and finite else (0.0 if finite else math.inf)
        rho = math.nan
        if finite and p.shape[1]:
            with torch.no_grad():
                rho = float((net.density(p, *last) if last[0] is not None else net.density(p)).max()
                            / net.rest_density)
        grad_norm, finite_grad = 0.0, True
        if gradient_steps > 0:
            p0 = positions.detach().clone().requires_grad_(True)
            pT, vT, *_ = rollout(p0, velocities, gradient_steps, False)
            leaves = [p0] + [q for q in net.params.parameters() if q.requires_grad]
            loss = pT.square().sum() + vT.square().sum()
            grads = torch.autograd.grad(loss, leaves, allow_unused=True)
            flat = torch.cat([g.reshape(-1) for g in grads if g is not None] or [loss.new_zeros(1)])
            finite_grad = bool(torch.isfinite(flat).all())
            grad_norm = float(flat.norm()) if finite_grad else math.inf
    except (RuntimeError, ValueError) as exc:  # a step that raises is a failure, reported with its reason
        return StabilityReport(False, False, False, False, False, math.inf, math.inf, math.nan, math.inf,
                               error=f"{type(exc).__name__}: {exc}")
    top = top if finite else math.inf
    bounded = finite and top < speed_bound
    passed = finite and finite_grad and contained and bounded
    return StabilityReport(passed, finite, finite_grad, contained, bounded, top, mean_speed, rho, grad_norm)
