"""Compiled (Numba) kernels behind :mod:`spnets_gym.physics.fused_pass`: one PBF solver pass's position
correction (pressure with the walls' boundary density and push, cohesion, surface tension, relaxation,
correction cap) and its exact adjoint. CPU only, no autograd here; the equations are :meth:`SPNet._position_correction`'s
(see :mod:`spnets_gym.physics.pbf`) and so are autograd's conventions at the kinks, mirrored below:

* ``max(1 − d/h, 0)`` and ``clamp(s/h, 0, 1)`` pass the gradient at their bounds (``torch.clamp``);
* ``relu`` passes none at 0; the smooth onset's clamp passes it on ``[0, δ]``;
* the distance floor passes none at or below the floor, and ``1/d`` is 0 there with a zero gradient;
* the hard cap's ``clamp_min(|c|², L²)`` passes it at equality; the hard neighbour count has none.

``constants`` (float64, see :data:`CONSTANTS`) carries the scalars, ``flags`` (int64) the switches. Points are
3-D (:data:`DIM`, a compile-time constant, so every loop over the axes is unrolled: 1.15–1.6× faster kernels
than with the axis count read from the arrays); the caller pads 2-D points with z = 0, which gives the same
sums.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from spnets_gym.physics._pair_kernels_numba import pair_offset

#: Indices into ``constants``.
(H, FLOOR, REST, STIFFNESS, TENSION, PRESSURE_LAMBDA, COHESION_LAMBDA, SURFACE_LAMBDA, SELF, COUNT_SCALE, RELAX,
 LIMIT, A_COH, B_COH) = range(14)
CONSTANTS = 14
#: Indices into ``flags``.
PRESSURE, COHESION, WALL, RELAXED, LIMITED, SMOOTH, SURFACE = range(7)
FLAGS = 7

#: The points' dimension.
DIM = 3

#: Onset width of the smooth pressure as a fraction of ρ₀ (as ``SPNet``'s ``_smooth_relu`` call).
ONSET = 0.01
#: Width of the smooth ``max(x, 1)`` (as ``pbf._smooth_max_one``).
MAX_ONE_WIDTH = 0.25


@numba.njit(cache=True, inline="always")
def _count(points):
    """The number of ``points (count, DIM)``; an error for any other dimension."""
    if points.shape[1] != DIM:
        raise ValueError("the pass kernels take 3-D points (pad 2-D ones with z = 0)")
    return points.shape[0]


@numba.njit(cache=True, inline="always")
def _scalars(constants):
    """``h``, the distance floor, ``ρ₀`` and the spiky kernels' normalisations ``15/(π h³)``, ``30/(π h⁴)``."""
    h = constants[H]
    return h, constants[FLOOR], constants[REST], 15.0 / (math.pi * h**3), 30.0 / (math.pi * h**4)


@numba.njit(cache=True, inline="always")
def _switches(flags):
    """The terms that are on: pressure, cohesion, walls, relaxation, smooth variants, surface tension."""
    return (flags[PRESSURE] != 0, flags[COHESION] != 0, flags[WALL] != 0, flags[RELAXED] != 0, flags[SMOOTH] != 0,
            flags[SURFACE] != 0)


@numba.njit(cache=True, inline="always")
def _falloff(r, h):
    """``(max(1 − r/h, 0), its slope)``: the spiky kernels' factor; the slope passes at the bound (``clamp``)."""
    q = 1.0 - r / h
    if q < 0.0:
        return 0.0, 0.0
    return q, -1.0 / h


@numba.njit(cache=True, inline="always")
def _cohesion(r, h, a, b):
    """``(W_c(r), dW_c/dr)`` of ``kernels.cohesion`` (``a``, ``b`` its cubic's coefficients); 0 from ``h`` on."""
    x = r / h
    if x >= 1.0:
        return 0.0, 0.0
    return (a * x + b) * x * x - 1.0, (3.0 * a * x + 2.0 * b) * x / h


@numba.njit(cache=True, inline="always")
def _moment(s):
    """``G(σ)``, ``G'(σ)`` and ``G''(σ)`` of the walls' boundary density (``pbf._boundary_moment``)."""
    s2 = s * s
    return (s * (1.0 / 12.0 + s2 * (-1.0 / 6.0 + s * (1.0 / 6.0 - s / 20.0))),
            1.0 / 12.0 + s2 * (-0.5 + s * (2.0 / 3.0 - s / 4.0)),
            -s + 2.0 * s2 - s2 * s)


@numba.njit(cache=True, inline="always")
def _onset(excess, width, smooth):
    """``(max(x, 0), slope)`` or, with ``smooth``, ``pbf._smooth_relu``'s C¹ version of width ``width``."""
    if not smooth:
        return (excess, 1.0) if excess > 0.0 else (0.0, 0.0)
    if excess > width:
        return excess - 0.5 * width, 1.0
    inside = 0.0 if excess < 0.0 else excess
    return inside * inside / (2.0 * width), inside / width


@numba.njit(cache=True, inline="always")
def _scatter_adjoint(grad, delta, a, b, p, weight, grad_delta):
    """Adjoint of ``out[a] += w·δ_p``, ``out[b] −= w·δ_p``: adds ``w (g_a − g_b)`` to ``grad_delta[p]`` and returns
    ``∂L/∂w = (g_a − g_b)·δ_p``."""
    grad_weight = 0.0
    for c in range(DIM):
        g = grad[a, c] - grad[b, c]
        grad_weight += g * delta[p, c]
        grad_delta[p, c] += weight * g
    return grad_weight


@numba.njit(cache=True)
def _forward(points, first, second, wall_distance, wall_normal, constants, flags):
    """Every intermediate of the pass; see the module docs. Returns a tuple of arrays."""
    count = _count(points)
    dim = DIM
    pairs = first.shape[0]
    h, floor, rest, spiky_c, dspiky_c = _scalars(constants)
    pressure, cohesion, wall, relaxed, smooth, surface = _switches(flags)
    delta = np.empty((pairs, dim))
    distance = np.empty(pairs)
    inverse = np.empty(pairs)
    density_pairs = np.zeros(count)  # Σ_j W_ρ(d_ij)
    hard_count = np.zeros(count)  # Σ_j I(d_ij < h)
    for p in range(pairs):
        a = first[p]
        b = second[p]
        r = pair_offset(points, a, b, floor * floor, delta, p, DIM)
        distance[p] = r
        inverse[p] = 1.0 / r if r > floor else 0.0
        q = _falloff(r, h)[0]
        w = spiky_c * q * q
        density_pairs[a] += w
        density_pairs[b] += w
        if r < h:
            hard_count[a] += 1.0
            hard_count[b] += 1.0
    omega = np.zeros(count)
    onset = np.zeros(count)
    onset_slope = np.zeros(count)
    sigma = np.zeros(count)
    if pressure:
        for i in range(count):
            rho = density_pairs[i] + constants[SELF]
            if wall:
                s = wall_distance[i] / h
                s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
                sigma[i] = s
                rho += rest * 0.5 * (1.0 - 30.0 * _moment(s)[0])
            onset[i], onset_slope[i] = _onset(rho - rest, ONSET * rest, smooth)
            omega[i] = (constants[PRESSURE_LAMBDA] * constants[STIFFNESS]) * onset[i]
    scale = np.zeros(pairs)
    raw = np.zeros((count, dim))
    for p in range(pairs):
        a = first[p]
        b = second[p]
        r = distance[p]
        s = 0.0
        if pressure:
            s += (omega[a] + omega[b]) * (dspiky_c * _falloff(r, h)[0]) * inverse[p]
        if cohesion:
            wc = _cohesion(r, h, constants[A_COH], constants[B_COH])[0]
            s -= (constants[COHESION_LAMBDA] * constants[TENSION]) * (wc * inverse[p])
        scale[p] = s
        for c in range(dim):
            v = s * delta[p, c]
            raw[a, c] += v
            raw[b, c] -= v
    # Surface tension: outward normals n_k = Σ_j W_c(d)/d (p_k − p_j), then λ_s h τ (Σ_j I_kj n_j − c_k n_k) with
    # c the neighbour count (the smooth one where the relaxation computed it with the density, else the hard one).
    normals = np.zeros((count, dim))
    surface_count = density_pairs * constants[COUNT_SCALE] if (smooth and relaxed and pressure) else hard_count
    if surface:
        for p in range(pairs):
            wc = _cohesion(distance[p], h, constants[A_COH], constants[B_COH])[0] * inverse[p]
            for c in range(dim):
                v = wc * delta[p, c]
                normals[first[p], c] += v
                normals[second[p], c] -= v
        smoothing = np.zeros((count, dim))
        for p in range(pairs):
            if distance[p] < h:
                a = first[p]
                b = second[p]
                for c in range(dim):
                    smoothing[a, c] += normals[b, c]
                    smoothing[b, c] += normals[a, c]
        coefficient = constants[SURFACE_LAMBDA] * constants[TENSION]
        for i in range(count):
            for c in range(dim):
                raw[i, c] += coefficient * (smoothing[i, c] - surface_count[i] * normals[i, c])
    if pressure and wall:
        push_c = 15.0 * rest / h
        for i in range(count):
            k = 2.0 * omega[i] * push_c * _moment(sigma[i])[1]
            for c in range(dim):
                raw[i, c] += k * wall_normal[i, c]
    divisor = np.ones(count)
    if relaxed:
        for i in range(count):
            n = density_pairs[i] * constants[COUNT_SCALE] if smooth else hard_count[i]
            x = n / (1.0 + constants[RELAX])
            if smooth:
                divisor[i] = 0.5 * (x + 1.0 + math.sqrt((x - 1.0) ** 2 + MAX_ONE_WIDTH * MAX_ONE_WIDTH))
            else:
                divisor[i] = x if x > 1.0 else 1.0
    factor = np.ones(count)
    out = np.empty((count, dim))
    limit = constants[LIMIT]
    for i in range(count):
        square = 0.0
        for c in range(dim):
            v = raw[i, c] / divisor[i]
            out[i, c] = v
            square += v * v
        if flags[LIMITED] != 0:
            if smooth:
                ratio = square / (limit * limit)
                factor[i] = (1.0 + ratio**4) ** -0.125
            else:
                factor[i] = limit / math.sqrt(square if square > limit * limit else limit * limit)
            for c in range(dim):
                out[i, c] *= factor[i]
    return (delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count,
            raw, divisor, factor, out)


@numba.njit(cache=True)
def forward(points, first, second, wall_distance, wall_normal, constants, flags, out):
    """The pass's correction ``(B·N, D)`` [m] into ``out``."""
    out[:, :] = _forward(points, first, second, wall_distance, wall_normal, constants, flags)[-1]


@numba.njit(cache=True)
def backward(grad_out, points, first, second, wall_distance, wall_normal, constants, flags,
             grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """Adjoint of :func:`forward`: writes ``grad_points (B·N, D)``, ``grad_wall_distance (B·N,)``,
    ``grad_wall_normal (B·N, D)`` and ``grad_parameters (3,)`` = ∂/∂(λ_ω, λ_c, λ_s)."""
    (delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count, raw,
     divisor, factor, out) = _forward(points, first, second, wall_distance, wall_normal, constants, flags)
    count = _count(points)
    dim = DIM
    pairs = first.shape[0]
    h, floor, rest, spiky_c, dspiky_c = _scalars(constants)
    limit = constants[LIMIT]
    pressure, cohesion, wall, relaxed, smooth, surface = _switches(flags)
    grad_raw = np.empty((count, dim))  # ∂L/∂(the correction before relaxation)
    grad_density_pairs = np.zeros(count)  # ∂L/∂(Σ_j W_ρ) through the smooth count
    for i in range(count):
        # the cap: out = c f(|c|²), c = raw / divisor
        dot = 0.0
        for c in range(dim):
            dot += grad_out[i, c] * (raw[i, c] / divisor[i])
        slope = 0.0
        if flags[LIMITED] != 0:
            square = 0.0
            for c in range(dim):
                v = raw[i, c] / divisor[i]
                square += v * v
            if smooth:
                ratio = square / (limit * limit)
                slope = -0.5 * ratio**3 * (1.0 + ratio**4) ** -1.125 / (limit * limit)
            elif square >= limit * limit:
                slope = -0.5 * factor[i] / square
        grad_divisor = 0.0
        for c in range(dim):
            g = factor[i] * grad_out[i, c] + 2.0 * dot * slope * (raw[i, c] / divisor[i])
            grad_raw[i, c] = g / divisor[i]
            grad_divisor -= g * raw[i, c] / (divisor[i] * divisor[i])
        if relaxed and smooth:
            x = density_pairs[i] * constants[COUNT_SCALE] / (1.0 + constants[RELAX])
            smooth_slope = 0.5 * (1.0 + (x - 1.0) / math.sqrt((x - 1.0) ** 2 + MAX_ONE_WIDTH * MAX_ONE_WIDTH))
            grad_density_pairs[i] = grad_divisor * smooth_slope * constants[COUNT_SCALE] / (1.0 + constants[RELAX])
    grad_omega = np.zeros(count)
    grad_sigma = np.zeros(count)
    for i in range(count):
        grad_wall_normal[i, :] = 0.0
    if pressure and wall:
        push_c = 15.0 * rest / h
        for i in range(count):
            _, slope, curvature = _moment(sigma[i])
            along = 0.0
            for c in range(dim):
                along += wall_normal[i, c] * grad_raw[i, c]
                grad_wall_normal[i, c] = 2.0 * omega[i] * push_c * slope * grad_raw[i, c]
            grad_omega[i] += 2.0 * push_c * slope * along
            grad_sigma[i] += 2.0 * omega[i] * push_c * curvature * along
    grad_distance = np.zeros(pairs)
    grad_delta = np.zeros((pairs, dim))
    grad_cohesion = 0.0
    grad_surface = 0.0
    if surface:
        # raw += k (Σ_j I_ij n_j − c_i n_i), k = λ_s h τ, n_i = Σ_j w_ij (p_i − p_j) with w = W_c(d)/d
        coefficient = constants[SURFACE_LAMBDA] * constants[TENSION]
        grad_normals = np.zeros((count, dim))
        for i in range(count):
            along = 0.0
            for c in range(dim):
                along += grad_raw[i, c] * normals[i, c]
                grad_normals[i, c] -= coefficient * surface_count[i] * grad_raw[i, c]
            if smooth and relaxed and pressure:  # the smooth count is c = Σ_j W_ρ · scale
                grad_density_pairs[i] -= coefficient * along * constants[COUNT_SCALE]
        for p in range(pairs):
            if distance[p] < h:
                a = first[p]
                b = second[p]
                for c in range(dim):
                    grad_normals[b, c] += coefficient * grad_raw[a, c]
                    grad_normals[a, c] += coefficient * grad_raw[b, c]
        smoothing_dot = 0.0  # Σ_i grad_raw_i · (Σ_j I_ij n_j − c_i n_i), for ∂/∂λ_s
        for i in range(count):
            for c in range(dim):
                smoothing_dot -= grad_raw[i, c] * surface_count[i] * normals[i, c]
        for p in range(pairs):
            if distance[p] < h:
                a = first[p]
                b = second[p]
                for c in range(dim):
                    smoothing_dot += grad_raw[a, c] * normals[b, c] + grad_raw[b, c] * normals[a, c]
        grad_surface = smoothing_dot * constants[TENSION]
        for p in range(pairs):
            a = first[p]
            b = second[p]
            wc, wc_slope = _cohesion(distance[p], h, constants[A_COH], constants[B_COH])
            grad_weight = _scatter_adjoint(grad_normals, delta, a, b, p, wc * inverse[p], grad_delta)
            grad_distance[p] += grad_weight * (wc_slope * inverse[p] - wc * inverse[p] * inverse[p])
    for p in range(pairs):
        a = first[p]
        b = second[p]
        r = distance[p]
        grad_scale = _scatter_adjoint(grad_raw, delta, a, b, p, scale[p], grad_delta)
        inverse_slope = -inverse[p] * inverse[p]  # d(1/d)/dd (0 at the floor)
        if pressure:
            q, falloff_slope = _falloff(r, h)
            w = dspiky_c * q
            grad_omega[a] += grad_scale * w * inverse[p]
            grad_omega[b] += grad_scale * w * inverse[p]
            pair_omega = omega[a] + omega[b]
            grad_distance[p] += grad_scale * pair_omega * (dspiky_c * falloff_slope * inverse[p] + w * inverse_slope)
        if cohesion:
            wc, wc_slope = _cohesion(r, h, constants[A_COH], constants[B_COH])
            grad_cohesion -= grad_scale * constants[TENSION] * wc * inverse[p]
            grad_distance[p] -= (grad_scale * constants[COHESION_LAMBDA] * constants[TENSION]
                                 * (wc_slope * inverse[p] + wc * inverse_slope))
    grad_pressure = 0.0
    if pressure:
        for i in range(count):
            grad_pressure += grad_omega[i] * constants[STIFFNESS] * onset[i]
            grad_rho = grad_omega[i] * (constants[PRESSURE_LAMBDA] * constants[STIFFNESS]) * onset_slope[i]
            grad_density_pairs[i] += grad_rho
            if wall:
                grad_sigma[i] -= grad_rho * 15.0 * rest * _moment(sigma[i])[1]
    for i in range(count):
        grad_wall_distance[i] = 0.0
        if wall:
            s = wall_distance[i] / h
            if 0.0 <= s <= 1.0:
                grad_wall_distance[i] = grad_sigma[i] / h
    for p in range(pairs):
        q, falloff_slope = _falloff(distance[p], h)
        density_slope = spiky_c * 2.0 * q * falloff_slope
        grad_distance[p] += (grad_density_pairs[first[p]] + grad_density_pairs[second[p]]) * density_slope
    for i in range(count):
        for c in range(dim):
            grad_points[i, c] = 0.0
    for p in range(pairs):
        a = first[p]
        b = second[p]
        r = distance[p]
        radial = grad_distance[p] / r if r > floor else 0.0
        for c in range(dim):
            g = grad_delta[p, c] + radial * delta[p, c]
            grad_points[a, c] += g
            grad_points[b, c] -= g
    grad_parameters[0] = grad_pressure
    grad_parameters[1] = grad_cohesion
    grad_parameters[2] = grad_surface


@numba.njit(cache=True)
def _viscosity_forward(points, velocities, first, second, h, floor, scale, limit, limited, smooth):
    """Pair offsets and weights ``W_ρ(d)``, their per-particle sums ``S``, ``Σ_j W v_j − S v_i`` and each
    particle's factor."""
    count = _count(points)
    dim = DIM
    pairs = first.shape[0]
    spiky_c = 15.0 / (math.pi * h**3)
    weight = np.empty(pairs)
    delta = np.empty((pairs, dim))
    distance = np.empty(pairs)
    weight_sum = np.zeros(count)
    change = np.zeros((count, dim))
    for p in range(pairs):
        a = first[p]
        b = second[p]
        r = pair_offset(points, a, b, floor * floor, delta, p, DIM)
        distance[p] = r
        q = _falloff(r, h)[0]
        w = spiky_c * q * q
        weight[p] = w
        weight_sum[a] += w
        weight_sum[b] += w
        for c in range(dim):
            change[a, c] += w * velocities[b, c]
            change[b, c] += w * velocities[a, c]
    factor = np.empty(count)
    for i in range(count):
        for c in range(dim):
            change[i, c] -= weight_sum[i] * velocities[i, c]
        if not limited:
            factor[i] = scale
            continue
        cap = limit / (weight_sum[i] if weight_sum[i] > 1e-30 else 1e-30)
        if smooth:
            ratio = scale / (cap if cap > 1e-30 else 1e-30)
            factor[i] = scale * (1.0 + (ratio * ratio) ** 4) ** -0.125
        else:
            factor[i] = scale if scale < cap else cap
    return delta, distance, weight, weight_sum, change, factor


@numba.njit(cache=True)
def viscosity_forward(points, velocities, first, second, h, floor, scale, limit, limited, smooth, out):
    """XSPH-style viscosity ``v + s_i Σ_j (v_j − v_i) W_ρ(d_ij)`` into ``out`` (see ``SPNet._viscosity``)."""
    count = _count(points)
    dim = DIM
    intermediates = _viscosity_forward(points, velocities, first, second, h, floor, scale, limit, limited, smooth)
    change, factor = intermediates[4], intermediates[5]
    for i in range(count):
        for c in range(dim):
            out[i, c] = velocities[i, c] + factor[i] * change[i, c]


@numba.njit(cache=True)
def viscosity_backward(grad_out, points, velocities, first, second, h, floor, scale, limit, limited, smooth,
                       grad_points, grad_velocities, grad_scale):
    """Adjoint of :func:`viscosity_forward`: writes ``grad_points``, ``grad_velocities`` and ``grad_scale (1,)``
    (∂/∂s with ``s = Δt λ_v / ρ₀``). ``min(s, cap)`` splits the gradient evenly at a tie, as ``torch.minimum``."""
    count = _count(points)
    dim = DIM
    pairs = first.shape[0]
    delta, distance, weight, weight_sum, change, factor = _viscosity_forward(points, velocities, first, second, h,
                                                                             floor, scale, limit, limited, smooth)
    spiky_c = 15.0 / (math.pi * h**3)
    scaled = np.empty((count, dim))  # s_i G_i
    grad_sum = np.zeros(count)  # ∂L/∂S_i
    total_scale = 0.0
    for i in range(count):
        grad_factor = 0.0
        for c in range(dim):
            grad_velocities[i, c] = grad_out[i, c] - weight_sum[i] * factor[i] * grad_out[i, c]
            scaled[i, c] = factor[i] * grad_out[i, c]
            grad_factor += grad_out[i, c] * change[i, c]
            grad_sum[i] -= scaled[i, c] * velocities[i, c]
        if not limited:
            total_scale += grad_factor
            continue
        clamped = weight_sum[i] if weight_sum[i] > 1e-30 else 1e-30
        cap = limit / clamped
        cap_slope = -limit / (clamped * clamped) if weight_sum[i] >= 1e-30 else 0.0  # ∂cap/∂S
        if smooth:
            guarded = cap if cap > 1e-30 else 1e-30
            ratio = scale / guarded
            x = ratio * ratio
            soft = (1.0 + x**4) ** -0.125
            soft_slope = -0.5 * x**3 * (1.0 + x**4) ** -1.125  # d soft / d x
            ratio_cap = -scale / (guarded * guarded) if cap >= 1e-30 else 0.0  # ∂ratio/∂cap
            total_scale += grad_factor * (soft + scale * soft_slope * 2.0 * ratio / guarded)
            grad_sum[i] += grad_factor * scale * soft_slope * 2.0 * ratio * ratio_cap * cap_slope
        elif scale < cap:
            total_scale += grad_factor
        elif scale > cap:
            grad_sum[i] += grad_factor * cap_slope
        else:
            total_scale += 0.5 * grad_factor
            grad_sum[i] += 0.5 * grad_factor * cap_slope
    grad_scale[0] = total_scale
    for i in range(count):
        for c in range(dim):
            grad_points[i, c] = 0.0
    for p in range(pairs):
        a = first[p]
        b = second[p]
        w = weight[p]
        grad_weight = grad_sum[a] + grad_sum[b]
        for c in range(dim):
            grad_velocities[b, c] += w * scaled[a, c]
            grad_velocities[a, c] += w * scaled[b, c]
            grad_weight += scaled[a, c] * velocities[b, c] + scaled[b, c] * velocities[a, c]
        r = distance[p]
        q, falloff_slope = _falloff(r, h)
        if r <= floor:
            continue
        radial = grad_weight * spiky_c * 2.0 * q * falloff_slope / r
        for c in range(dim):
            g = radial * delta[p, c]
            grad_points[a, c] += g
            grad_points[b, c] -= g


# ---------------------------------------------------------------- batch elements in parallel
# Pairs never join two batch elements, so the elements' passes are independent: the kernels below run the
# serial ones on each element's particles and pairs, the elements shared between Numba's threads.

@numba.njit(cache=True, inline="always")
def _element(first, second, bounds, k, per_batch):
    """Particle range and element-local pair indices of batch element ``k``."""
    lo = k * per_batch
    return lo, lo + per_batch, first[bounds[k]:bounds[k + 1]] - lo, second[bounds[k]:bounds[k + 1]] - lo


@numba.njit(cache=True, inline="always")
def _wall_rows(array, lo, hi, wall):
    """The wall array's rows of an element, or its placeholder row when the pass has no walls."""
    return array[lo:hi] if wall else array[0:1]


@numba.njit(cache=True, parallel=True)
def forward_blocks(points, first, second, wall_distance, wall_normal, constants, flags, per_batch, bounds, out):
    """:func:`forward` element by element (``bounds``: the pair offsets of each element), the elements in parallel."""
    wall = flags[WALL] != 0
    for k in numba.prange(bounds.shape[0] - 1):
        lo, hi, f, s = _element(first, second, bounds, k, per_batch)
        out[lo:hi] = _forward(points[lo:hi], f, s, _wall_rows(wall_distance, lo, hi, wall),
                              _wall_rows(wall_normal, lo, hi, wall), constants, flags)[-1]


@numba.njit(cache=True, parallel=True)
def backward_blocks(grad_out, points, first, second, wall_distance, wall_normal, constants, flags, per_batch, bounds,
                    grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """:func:`backward` element by element; ``grad_parameters (B, 3)`` gets each element's share."""
    wall = flags[WALL] != 0
    for k in numba.prange(bounds.shape[0] - 1):
        lo, hi, f, s = _element(first, second, bounds, k, per_batch)
        backward(grad_out[lo:hi], points[lo:hi], f, s, _wall_rows(wall_distance, lo, hi, wall),
                 _wall_rows(wall_normal, lo, hi, wall), constants, flags, grad_points[lo:hi],
                 grad_wall_distance[lo:hi], grad_wall_normal[lo:hi], grad_parameters[k])


@numba.njit(cache=True, parallel=True)
def viscosity_forward_blocks(points, velocities, first, second, h, floor, scale, limit, limited, smooth, per_batch,
                             bounds, out):
    """:func:`viscosity_forward` element by element, the elements in parallel."""
    for k in numba.prange(bounds.shape[0] - 1):
        lo, hi, f, s = _element(first, second, bounds, k, per_batch)
        viscosity_forward(points[lo:hi], velocities[lo:hi], f, s, h, floor, scale, limit, limited, smooth, out[lo:hi])


@numba.njit(cache=True, parallel=True)
def viscosity_backward_blocks(grad_out, points, velocities, first, second, h, floor, scale, limit, limited, smooth,
                              per_batch, bounds, grad_points, grad_velocities, grad_scale):
    """:func:`viscosity_backward` element by element; ``grad_scale (B, 1)`` gets each element's share."""
    for k in numba.prange(bounds.shape[0] - 1):
        lo, hi, f, s = _element(first, second, bounds, k, per_batch)
        viscosity_backward(grad_out[lo:hi], points[lo:hi], velocities[lo:hi], f, s, h, floor, scale, limit, limited,
                           smooth, grad_points[lo:hi], grad_velocities[lo:hi], grad_scale[k])


#: Particles (batch × count) from which a batch of two or more runs its elements in parallel.
PARALLEL_MIN_PARTICLES = 1024
