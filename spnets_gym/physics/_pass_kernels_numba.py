"""Compiled (Numba) kernels behind :mod:`spnets_gym.physics.fused_pass`: one PBF solver pass's position
correction (pressure with the walls' boundary density and push, cohesion, surface tension, relaxation,
correction cap) and its exact adjoint. CPU only, no autograd here; the equations are :meth:`SPNet._position_correction`'s
(see :mod:`spnets_gym.physics.pbf`) and so are autograd's conventions at the kinks, mirrored below:

* ``max(1 − d/h, 0)`` and ``clamp(s/h, 0, 1)`` pass the gradient at their bounds (``torch.clamp``);
* ``relu`` passes none at 0; the smooth onset's clamp passes it on ``[0, δ]``;
* the distance floor passes none at or below the floor, and ``1/d`` is 0 there with a zero gradient;
* the hard cap's ``clamp_min(|c|², L²)`` passes it at equality; the hard neighbour count has none.

``constants`` (float64, see :data:`CONSTANTS`) carries the scalars, ``flags`` (int64) the switches. Points are
3-D (:data:`DIM`, a compile-time constant, so every loop over the axes is unrolled, which an axis count read
from the arrays would prevent); the caller pads 2-D points with z = 0, which gives the same sums.

**Threads: the pairs in chunks, scattered in two phases.** The pair list is cut into contiguous chunks such
that every particle's pairs lie in at most two consecutive chunks (``bounds``: :attr:`~spnets_gym.physics.\
neighbors.NeighborList.scatter_chunks`; the compiled neighbour search lists pairs grouped by a sorted slot with
the other particle's slot a bounded distance ahead, so such chunks exist). Then the even chunks scatter their
pairs at once, on different threads, followed by the odd chunks: no two threads ever add to the same particle.
Per-particle loops run over all particles, shared between the threads. Each pair is computed once, as
serially. With one chunk (``*_serial``, the kernels compiled without threads, for small systems) the sums run
in pair order; with more, a particle's two chunks add in phase order: the results depend on the chunks, never
on the thread count.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from spnets_gym.physics._compiled import compiled_twin
from spnets_gym.physics._cell_list_numba import _bisect
from spnets_gym.physics._pair_kernels_numba import pair_distance, pair_offset, run_time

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
#: Float64 values a pair and a particle of what a pass keeps for its backward (:func:`_carve`).
PAIR_KEPT = 6
PARTICLE_KEPT = 14
#: Float64 values a pair and a particle of what the viscosity keeps for its backward (:func:`_carve_viscosity`).
VISCOSITY_PAIR_KEPT = 1
VISCOSITY_PARTICLE_KEPT = 5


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
def _scaled(r, h):
    """``r/h`` as ``r · (1/h)``: the reciprocal is hoisted out of the pair loops, which saves a division a pair and
    kernel. It can differ from the reference's ``r/h`` in the last bit."""
    return r * (1.0 / h)


@numba.njit(cache=True, inline="always")
def _falloff(r, h):
    """``(max(1 − r/h, 0), its slope)``: the spiky kernels' factor; the slope passes at the bound (``clamp``).
    ``r/h`` is computed as ``r · (1/h)`` (see :func:`_scaled`)."""
    q = 1.0 - _scaled(r, h)
    if q < 0.0:
        return 0.0, 0.0
    return q, -1.0 / h


@numba.njit(cache=True, inline="always")
def _cohesion(r, h, a, b):
    """``(W_c(r), dW_c/dr)`` of ``kernels.cohesion`` (``a``, ``b`` its cubic's coefficients); 0 from ``h`` on."""
    x = _scaled(r, h)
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
def _sigma(wall_distance, i, h):
    """``σ = clamp(s/h, 0, 1)`` of particle ``i``'s wall distance ``s``."""
    s = wall_distance[i] / h
    return 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)


@numba.njit(cache=True, inline="always")
def _phase(bounds, phase, c):
    """The pair range of chunk ``2c + phase``: the chunks of one phase share no particle. Unsigned: an index
    that may be negative is checked for wraparound at every access, a cost in every pair loop."""
    k = 2 * c + phase
    return np.uint64(bounds[k]), np.uint64(bounds[k + 1])


@numba.njit(cache=True, inline="always")
def _in_phase(bounds, phase):
    """How many chunks phase 0 (the even ones) or phase 1 (the odd ones) has."""
    return (bounds.shape[0] - phase) // 2


@numba.njit(cache=True, inline="always")
def _inverse(r, floor):
    """``1/d`` of a floored pair distance: 0 at or below the floor (no direction there)."""
    return 1.0 / r if r > floor else 0.0


@numba.njit(cache=True, inline="always")
def _scatter(out, points, a, b, weight):
    """``out[a] += w·δ``, ``out[b] −= w·δ`` with the pair's offset ``δ = x_a − x_b`` (recomputed from the points:
    cheaper than a stored ``(P, 3)`` array, and the same values)."""
    for k in range(DIM):
        v = weight * (points[a, k] - points[b, k])
        out[a, k] += v
        out[b, k] -= v


@numba.njit(cache=True, inline="always")
def _pair_scale(pair_omega, r, inverse, h, dspiky_c, cohesion_c, a_coh, b_coh, pressure, cohesion):
    """The pair's pressure and cohesion scale ``s`` (the correction adds ``s·δ`` to ``a``, ``−s·δ`` to ``b``);
    ``pair_omega = ω_a + ω_b``, ``cohesion_c = λ_c τ``."""
    s = 0.0
    if pressure:
        s += pair_omega * (dspiky_c * _falloff(r, h)[0]) * inverse
    if cohesion:
        s -= cohesion_c * (_cohesion(r, h, a_coh, b_coh)[0] * inverse)
    return s


@numba.njit(cache=True, inline="always")
def _scatter_adjoint(grad, delta, a, b, p, weight, grad_delta):
    """Adjoint of :func:`_scatter` (``δ = delta[p]``): adds ``w (g_a − g_b)`` to ``grad_delta[p]`` and returns
    ``∂L/∂w = (g_a − g_b)·δ``."""
    grad_weight = 0.0
    for c in range(DIM):
        g = grad[a, c] - grad[b, c]
        grad_weight += g * delta[p, c]
        grad_delta[p, c] += weight * g
    return grad_weight


@numba.njit(cache=True, inline="always")
def _kept_sizes(keep):
    """Float64 values a pair and a particle that :func:`intermediates` stores: with ``keep`` every intermediate
    :func:`backward` reads (48 and 112 bytes), without only what the correction itself needs (a pair's distance;
    a particle's density sum, ω, normal and raw correction)."""
    return (PAIR_KEPT, PARTICLE_KEPT) if keep else (1, 8)


@numba.njit(cache=True, inline="always")
def _carve(pair_buffer, particle_buffer, count, pairs, keep):
    """:func:`intermediates`' arrays as views of two flat buffers (sized by :func:`_kept_sizes`), in the order
    :func:`backward` takes them. Pairs: distances | offsets | ``1/d`` | scales; particles: density sums | ω |
    normals | raw corrections | onsets | onset slopes | σ | surface counts | divisors | cap factors (the last six,
    and the pairs' last three, empty without ``keep``)."""
    kp = pairs if keep else 0
    kc = count if keep else 0
    distance = pair_buffer[0:pairs]
    delta = pair_buffer[pairs:pairs + 3 * kp].reshape((kp, DIM))
    inverse = pair_buffer[pairs + 3 * kp:pairs + 4 * kp]
    scale = pair_buffer[pairs + 4 * kp:pairs + 5 * kp]
    density_pairs = particle_buffer[0:count]
    omega = particle_buffer[count:2 * count]
    normals = particle_buffer[2 * count:5 * count].reshape((count, DIM))
    raw = particle_buffer[5 * count:8 * count].reshape((count, DIM))
    o = 8 * count
    onset = particle_buffer[o:o + kc]
    onset_slope = particle_buffer[o + kc:o + 2 * kc]
    sigma = particle_buffer[o + 2 * kc:o + 3 * kc]
    surface_count = particle_buffer[o + 3 * kc:o + 4 * kc]
    divisor = particle_buffer[o + 4 * kc:o + 5 * kc]
    factor = particle_buffer[o + 5 * kc:o + 6 * kc]
    return (delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count,
            raw, divisor, factor)


@numba.njit(cache=True, parallel=True)
def intermediates(points, first, second, bounds, wall_distance, wall_normal, constants, flags, keep, out, pair_buffer,
                  particle_buffer):
    """The pass's correction ``(B·N, 3)`` [m] into ``out``; returns every intermediate (a tuple of arrays) for
    :func:`backward`. ``bounds``: the pair chunks (see the module docs).

    Of the pairs only the distances are stored, and with ``keep`` (for :func:`backward`, which reads each of them
    2–3 times) their offsets, ``1/d`` and pressure-cohesion scales. Without ``keep`` the loops recompute a pair's
    offset from the points (the same values): a forward-only pass writes 8 bytes a pair, not 48, and the
    recomputation costs less than the memory traffic it saves. The surface normals are summed in the density's
    loop and smoothed in the pressure's: two pair loops.

    The intermediates are views of ``pair_buffer`` and ``particle_buffer`` (float64, :func:`_kept_sizes` doubles a
    pair and a particle; :func:`_carve`), or of the call's own buffers where those are empty."""
    count = _count(points)
    pairs = first.shape[0]
    h, floor, rest, spiky_c, dspiky_c = _scalars(constants)
    pressure, cohesion, wall, relaxed, smooth, surface = _switches(flags)
    a_coh = constants[A_COH]
    b_coh = constants[B_COH]
    cohesion_c = constants[COHESION_LAMBDA] * constants[TENSION]
    if particle_buffer.shape[0] == 0:  # no buffers given: the call's own
        pair_doubles, particle_doubles = _kept_sizes(keep)
        pair_buffer = np.empty(pairs * pair_doubles)
        particle_buffer = np.empty(count * particle_doubles)
    # density_pairs: Σ_j W_ρ(d_ij); onset … factor, delta, inverse and scale: only the backward reads them
    (delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count, raw,
     divisor, factor) = _carve(pair_buffer, particle_buffer, count, pairs, keep)
    hard_count = np.empty(count)  # Σ_j I(d_ij < h)
    # Surface tension: outward normals n_k = Σ_j W_c(d)/d (p_k − p_j), then λ_s h τ (Σ_j I_kj n_j − c_k n_k) with
    # c the neighbour count (the smooth one where the relaxation computed it with the density, else the hard one).
    # The normals need only the geometry: they are summed with the density, and their smoothing with the pressure's
    # scatter (two pair loops, not four; each sum in the same order).
    smoothing = np.empty((count if surface else 0, DIM))
    # Every sum zeroed in one parallel loop, not an np.zeros each: that would cost a parallel region and a pass over
    # memory apiece (the same reason the last two per-particle loops are merged).
    for i in numba.prange(count):
        density_pairs[i] = 0.0
        hard_count[i] = 0.0
        omega[i] = 0.0
        for k in range(DIM):
            normals[i, k] = 0.0
            raw[i, k] = 0.0
            if surface:
                smoothing[i, k] = 0.0
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            for p in range(lo, hi):
                a = first[p]
                b = second[p]
                if keep:
                    r = pair_offset(points, a, b, floor * floor, delta, p, DIM)
                    inverse[p] = _inverse(r, floor)
                else:
                    r = pair_distance(points, a, b, floor * floor, DIM)
                distance[p] = r
                q = _falloff(r, h)[0]
                w = spiky_c * q * q
                density_pairs[a] += w
                density_pairs[b] += w
                if r < h:
                    hard_count[a] += 1.0
                    hard_count[b] += 1.0
                if surface:
                    _scatter(normals, points, a, b, _cohesion(r, h, a_coh, b_coh)[0] * _inverse(r, floor))
    if pressure:
        for i in numba.prange(count):
            rho = density_pairs[i] + constants[SELF]
            if wall:
                s = _sigma(wall_distance, i, h)
                if keep:
                    sigma[i] = s
                rho += rest * 0.5 * (1.0 - 30.0 * _moment(s)[0])
            excess, slope = _onset(rho - rest, ONSET * rest, smooth)
            if keep:
                onset[i] = excess
                onset_slope[i] = slope
            omega[i] = (constants[PRESSURE_LAMBDA] * constants[STIFFNESS]) * excess
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            for p in range(lo, hi):
                a = first[p]
                b = second[p]
                r = distance[p]
                s = _pair_scale(omega[a] + omega[b], r, inverse[p] if keep else _inverse(r, floor), h, dspiky_c,
                                cohesion_c, a_coh, b_coh, pressure, cohesion)
                if keep:
                    scale[p] = s
                    for k in range(DIM):
                        v = s * delta[p, k]
                        raw[a, k] += v
                        raw[b, k] -= v
                else:
                    _scatter(raw, points, a, b, s)
                if surface and r < h:
                    for k in range(DIM):
                        smoothing[a, k] += normals[b, k]
                        smoothing[b, k] += normals[a, k]
    smooth_count = smooth and relaxed and pressure  # the surface's count c is the smooth one
    coefficient = constants[SURFACE_LAMBDA] * constants[TENSION]
    limit = constants[LIMIT]
    push_c = 15.0 * rest / h
    for i in numba.prange(count):
        c = density_pairs[i] * constants[COUNT_SCALE] if smooth_count else hard_count[i]
        if surface:
            for k in range(DIM):
                raw[i, k] += coefficient * (smoothing[i, k] - c * normals[i, k])
        if pressure and wall:
            push = 2.0 * omega[i] * push_c * _moment(_sigma(wall_distance, i, h))[1]
            for k in range(DIM):
                raw[i, k] += push * wall_normal[i, k]
        d = 1.0
        if relaxed:
            n = density_pairs[i] * constants[COUNT_SCALE] if smooth else hard_count[i]
            x = n / (1.0 + constants[RELAX])
            if smooth:
                d = 0.5 * (x + 1.0 + math.sqrt((x - 1.0) ** 2 + MAX_ONE_WIDTH * MAX_ONE_WIDTH))
            else:
                d = x if x > 1.0 else 1.0
        square = 0.0
        for k in range(DIM):
            v = raw[i, k] / d
            out[i, k] = v
            square += v * v
        f = 1.0
        if flags[LIMITED] != 0:
            if smooth:
                ratio = square / (limit * limit)
                f = (1.0 + ratio**4) ** -0.125
            else:
                f = limit / math.sqrt(square if square > limit * limit else limit * limit)
            for k in range(DIM):
                out[i, k] *= f
        if keep:
            surface_count[i] = c
            divisor[i] = d
            factor[i] = f
    return (delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count,
            raw, divisor, factor)


@numba.njit(cache=True, parallel=True)
def backward(grad_out, points, first, second, bounds, wall_distance, wall_normal, constants, flags,
             delta, distance, inverse, density_pairs, omega, onset, onset_slope, sigma, scale, normals, surface_count,
             raw, divisor, factor, grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """Adjoint of :func:`intermediates` (whose results, with ``keep``, it takes): writes ``grad_points (B·N, 3)``,
    ``grad_wall_distance (B·N,)``, ``grad_wall_normal (B·N, 3)`` and ``grad_parameters (3,)`` = ∂/∂(λ_ω, λ_c, λ_s)."""
    count = _count(points)
    pairs = first.shape[0]
    chunks = bounds.shape[0] - 1
    h, floor, rest, spiky_c, dspiky_c = _scalars(constants)
    limit = constants[LIMIT]
    pressure, cohesion, wall, relaxed, smooth, surface = _switches(flags)
    a_coh = constants[A_COH]
    b_coh = constants[B_COH]
    push_c = 15.0 * rest / h
    grad_raw = np.empty((count, DIM))  # ∂L/∂(the correction before relaxation)
    grad_density_pairs = np.zeros(count)  # ∂L/∂(Σ_j W_ρ) through the smooth count
    grad_omega = np.zeros(count)
    grad_sigma = np.zeros(count)
    for i in numba.prange(count):
        # the cap: out = c f(|c|²), c = raw / divisor
        dot = 0.0
        for k in range(DIM):
            dot += grad_out[i, k] * (raw[i, k] / divisor[i])
        slope = 0.0
        if flags[LIMITED] != 0:
            square = 0.0
            for k in range(DIM):
                v = raw[i, k] / divisor[i]
                square += v * v
            if smooth:
                ratio = square / (limit * limit)
                slope = -0.5 * ratio**3 * (1.0 + ratio**4) ** -1.125 / (limit * limit)
            elif square >= limit * limit:
                slope = -0.5 * factor[i] / square
        grad_divisor = 0.0
        for k in range(DIM):
            g = factor[i] * grad_out[i, k] + 2.0 * dot * slope * (raw[i, k] / divisor[i])
            grad_raw[i, k] = g / divisor[i]
            grad_divisor -= g * raw[i, k] / (divisor[i] * divisor[i])
        if relaxed and smooth:
            x = density_pairs[i] * constants[COUNT_SCALE] / (1.0 + constants[RELAX])
            smooth_slope = 0.5 * (1.0 + (x - 1.0) / math.sqrt((x - 1.0) ** 2 + MAX_ONE_WIDTH * MAX_ONE_WIDTH))
            grad_density_pairs[i] = grad_divisor * smooth_slope * constants[COUNT_SCALE] / (1.0 + constants[RELAX])
        for k in range(DIM):
            grad_wall_normal[i, k] = 0.0
        if pressure and wall:
            _, wall_slope, curvature = _moment(sigma[i])
            along = 0.0
            for k in range(DIM):
                along += wall_normal[i, k] * grad_raw[i, k]
                grad_wall_normal[i, k] = 2.0 * omega[i] * push_c * wall_slope * grad_raw[i, k]
            grad_omega[i] += 2.0 * push_c * wall_slope * along
            grad_sigma[i] += 2.0 * omega[i] * push_c * curvature * along
    grad_distance = np.zeros(pairs)
    grad_delta = np.zeros((pairs, DIM))
    grad_surface = 0.0
    if surface:
        # raw += k (Σ_j I_ij n_j − c_i n_i), k = λ_s h τ, n_i = Σ_j w_ij (p_i − p_j) with w = W_c(d)/d
        coefficient = constants[SURFACE_LAMBDA] * constants[TENSION]
        grad_normals = np.zeros((count, DIM))
        for i in numba.prange(count):
            along = 0.0
            for k in range(DIM):
                along += grad_raw[i, k] * normals[i, k]
                grad_normals[i, k] -= coefficient * surface_count[i] * grad_raw[i, k]
            if smooth and relaxed and pressure:  # the smooth count is c = Σ_j W_ρ · scale
                grad_density_pairs[i] -= coefficient * along * constants[COUNT_SCALE]
        smoothing_dot = np.zeros(chunks)  # Σ_i grad_raw_i · (Σ_j I_ij n_j − c_i n_i), for ∂/∂λ_s, by chunk
        for i in range(count):  # serial (3 products a particle): the first chunk's sum starts with it
            for k in range(DIM):
                smoothing_dot[0] -= grad_raw[i, k] * surface_count[i] * normals[i, k]
        for phase in range(2):
            for c in numba.prange(_in_phase(bounds, phase)):
                lo, hi = _phase(bounds, phase, c)
                dot = smoothing_dot[2 * c + phase]
                for p in range(lo, hi):
                    if distance[p] < h:
                        a = first[p]
                        b = second[p]
                        for k in range(DIM):
                            grad_normals[b, k] += coefficient * grad_raw[a, k]
                            grad_normals[a, k] += coefficient * grad_raw[b, k]
                            dot += grad_raw[a, k] * normals[b, k] + grad_raw[b, k] * normals[a, k]
                smoothing_dot[2 * c + phase] = dot
        for k in range(chunks):
            grad_surface += smoothing_dot[k]
        grad_surface *= constants[TENSION]
        for p in numba.prange(pairs):
            wc, wc_slope = _cohesion(distance[p], h, a_coh, b_coh)
            grad_weight = _scatter_adjoint(grad_normals, delta, first[p], second[p], p, wc * inverse[p], grad_delta)
            grad_distance[p] += grad_weight * (wc_slope * inverse[p] - wc * inverse[p] * inverse[p])
    cohesion_by_chunk = np.zeros(chunks)
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            grad_cohesion = 0.0
            for p in range(lo, hi):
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
                    grad_distance[p] += grad_scale * pair_omega * (dspiky_c * falloff_slope * inverse[p]
                                                                   + w * inverse_slope)
                if cohesion:
                    wc, wc_slope = _cohesion(r, h, a_coh, b_coh)
                    grad_cohesion -= grad_scale * constants[TENSION] * wc * inverse[p]
                    grad_distance[p] -= (grad_scale * constants[COHESION_LAMBDA] * constants[TENSION]
                                         * (wc_slope * inverse[p] + wc * inverse_slope))
            cohesion_by_chunk[2 * c + phase] = grad_cohesion
    pressure_share = np.zeros(count)
    for i in numba.prange(count):
        if pressure:
            pressure_share[i] = grad_omega[i] * constants[STIFFNESS] * onset[i]
            grad_rho = grad_omega[i] * (constants[PRESSURE_LAMBDA] * constants[STIFFNESS]) * onset_slope[i]
            grad_density_pairs[i] += grad_rho
            if wall:
                grad_sigma[i] -= grad_rho * 15.0 * rest * _moment(sigma[i])[1]
        grad_wall_distance[i] = 0.0
        if wall:
            s = wall_distance[i] / h
            if 0.0 <= s <= 1.0:
                grad_wall_distance[i] = grad_sigma[i] / h
        for k in range(DIM):
            grad_points[i, k] = 0.0
    for p in numba.prange(pairs):
        q, falloff_slope = _falloff(distance[p], h)
        density_slope = spiky_c * 2.0 * q * falloff_slope
        grad_distance[p] += (grad_density_pairs[first[p]] + grad_density_pairs[second[p]]) * density_slope
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            for p in range(lo, hi):
                a = first[p]
                b = second[p]
                r = distance[p]
                radial = grad_distance[p] / r if r > floor else 0.0
                for k in range(DIM):
                    g = grad_delta[p, k] + radial * delta[p, k]
                    grad_points[a, k] += g
                    grad_points[b, k] -= g
    grad_pressure = 0.0
    for i in range(count):
        grad_pressure += pressure_share[i]
    grad_cohesion = 0.0
    for k in range(chunks):
        grad_cohesion += cohesion_by_chunk[k]
    grad_parameters[0] = grad_pressure
    grad_parameters[1] = grad_cohesion
    grad_parameters[2] = grad_surface


@numba.njit(cache=True, inline="always")
def _carve_viscosity(pair_buffer, particle_buffer, count, pairs, keep):
    """:func:`viscosity_intermediates`' arrays as views of two flat buffers: the pairs' distances (with ``keep``:
    :data:`VISCOSITY_PAIR_KEPT` values a pair, else none); the particles' weight sums | changes | factors
    (:data:`VISCOSITY_PARTICLE_KEPT` values a particle)."""
    distance = pair_buffer[0:pairs if keep else 0]
    weight_sum = particle_buffer[0:count]
    change = particle_buffer[count:4 * count].reshape((count, DIM))
    factor = particle_buffer[4 * count:5 * count]
    return distance, weight_sum, change, factor


@numba.njit(cache=True, parallel=True)
def viscosity_intermediates(points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth, keep,
                            out, pair_buffer, particle_buffer):
    """XSPH-style viscosity ``v + s_i Σ_j (v_j − v_i) W_ρ(d_ij)`` into ``out`` (see ``SPNet._viscosity``); returns
    the pairs' distances (with ``keep``; else an empty array), the weights' per-particle sums ``S``,
    ``Σ_j W v_j − S v_i`` and each particle's factor, for :func:`viscosity_backward` (which recomputes the pairs'
    offsets and weights ``W_ρ(d)``): views of ``pair_buffer`` and ``particle_buffer`` (:func:`_carve_viscosity`),
    or of the call's own buffers where those are empty."""
    count = _count(points)
    pairs = first.shape[0]
    spiky_c = 15.0 / (math.pi * h**3)
    if particle_buffer.shape[0] == 0:  # no buffers given: the call's own
        pair_buffer = np.empty(pairs * VISCOSITY_PAIR_KEPT if keep else 0)
        particle_buffer = np.empty(count * VISCOSITY_PARTICLE_KEPT)
    distance, weight_sum, change, factor = _carve_viscosity(pair_buffer, particle_buffer, count, pairs, keep)
    for i in numba.prange(count):
        weight_sum[i] = 0.0
        for k in range(DIM):
            change[i, k] = 0.0
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            for p in range(lo, hi):
                a = first[p]
                b = second[p]
                r = pair_distance(points, a, b, floor * floor, DIM)
                if keep:
                    distance[p] = r
                q = _falloff(r, h)[0]
                w = spiky_c * q * q
                weight_sum[a] += w
                weight_sum[b] += w
                for k in range(DIM):
                    change[a, k] += w * velocities[b, k]
                    change[b, k] += w * velocities[a, k]
    for i in numba.prange(count):
        for k in range(DIM):
            change[i, k] -= weight_sum[i] * velocities[i, k]
        if not limited:
            factor[i] = scale
        else:
            cap = limit / (weight_sum[i] if weight_sum[i] > 1e-30 else 1e-30)
            if smooth:
                ratio = scale / (cap if cap > 1e-30 else 1e-30)
                factor[i] = scale * (1.0 + (ratio * ratio) ** 4) ** -0.125
            else:
                factor[i] = scale if scale < cap else cap
        for k in range(DIM):
            out[i, k] = velocities[i, k] + factor[i] * change[i, k]
    return distance, weight_sum, change, factor


@numba.njit(cache=True, parallel=True)
def viscosity_backward(grad_out, points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth,
                       distance, weight_sum, change, factor, grad_points, grad_velocities, grad_scale):
    """Adjoint of :func:`viscosity_intermediates` (whose results it takes): writes ``grad_points``,
    ``grad_velocities`` and ``grad_scale (1,)`` (∂/∂s with ``s = Δt λ_v / ρ₀``). ``min(s, cap)`` splits the
    gradient evenly at a tie, as ``torch.minimum``."""
    count = _count(points)
    spiky_c = 15.0 / (math.pi * h**3)
    scaled = np.empty((count, DIM))  # s_i G_i
    grad_sum = np.zeros(count)  # ∂L/∂S_i
    scale_share = np.zeros(count)
    for i in numba.prange(count):
        grad_factor = 0.0
        for k in range(DIM):
            grad_velocities[i, k] = grad_out[i, k] - weight_sum[i] * factor[i] * grad_out[i, k]
            scaled[i, k] = factor[i] * grad_out[i, k]
            grad_factor += grad_out[i, k] * change[i, k]
            grad_sum[i] -= scaled[i, k] * velocities[i, k]
            grad_points[i, k] = 0.0
        if not limited:
            scale_share[i] = grad_factor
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
            scale_share[i] = grad_factor * (soft + scale * soft_slope * 2.0 * ratio / guarded)
            grad_sum[i] += grad_factor * scale * soft_slope * 2.0 * ratio * ratio_cap * cap_slope
        elif scale < cap:
            scale_share[i] = grad_factor
        elif scale > cap:
            grad_sum[i] += grad_factor * cap_slope
        else:
            scale_share[i] = 0.5 * grad_factor
            grad_sum[i] += 0.5 * grad_factor * cap_slope
    for phase in range(2):
        for c in numba.prange(_in_phase(bounds, phase)):
            lo, hi = _phase(bounds, phase, c)
            for p in range(lo, hi):
                a = first[p]
                b = second[p]
                r = distance[p]
                q, falloff_slope = _falloff(r, h)
                w = spiky_c * q * q
                grad_weight = grad_sum[a] + grad_sum[b]
                for k in range(DIM):
                    grad_velocities[b, k] += w * scaled[a, k]
                    grad_velocities[a, k] += w * scaled[b, k]
                    grad_weight += scaled[a, k] * velocities[b, k] + scaled[b, k] * velocities[a, k]
                if r <= floor:
                    continue
                radial = grad_weight * spiky_c * 2.0 * q * falloff_slope / r
                for k in range(DIM):
                    g = radial * (points[a, k] - points[b, k])
                    grad_points[a, k] += g
                    grad_points[b, k] -= g
    total = 0.0
    for i in range(count):
        total += scale_share[i]
    grad_scale[0] = total


@numba.njit(cache=True, inline="always")
def _largest_chunk_count(target, fewest):
    """The first chunk count to try: the largest power of two ``≤ target`` (0 below ``fewest``). The counts tried
    are powers of two, so that each phase has an even number of chunks: on 2 threads a phase of 3 or 5 chunks
    leaves one thread idle for a chunk."""
    chunks = 1
    while chunks * 2 <= target:
        chunks *= 2
    return chunks if chunks >= fewest else 0


@numba.njit(cache=True)
def scatter_chunks(first, second, count, target, fewest):
    """Pair offsets ``(K + 1,)`` of ``K`` equal contiguous chunks of the pairs such that every particle's pairs lie
    in at most two consecutive chunks (so that the even chunks, and then the odd ones, can scatter at once): the
    most chunks that allow it, a power of two from ``target`` down to ``fewest`` (:func:`_largest_chunk_count`),
    else one chunk. The choice never depends on the thread count, so neither do the results."""
    pairs = first.shape[0]
    one = np.array([0, pairs], dtype=np.int64)
    if target < fewest:
        return one
    lowest = np.full(count, pairs, dtype=np.int64)  # each particle's first and last pair
    highest = np.full(count, -1, dtype=np.int64)
    for p in range(pairs):  # p increases: a particle's first pair is where it is first seen, its last the latest
        a = first[p]
        b = second[p]
        if highest[a] < 0:
            lowest[a] = p
        if highest[b] < 0:
            lowest[b] = p
        highest[a] = p
        highest[b] = p
    chunks = _largest_chunk_count(target, fewest)
    while chunks >= fewest and chunks > 0:
        fits = True
        for i in range(count):  # pair p is in chunk ⌊p·K / P⌋
            if highest[i] >= 0 and (highest[i] * chunks) // pairs - (lowest[i] * chunks) // pairs > 1:
                fits = False
                break
        if fits:
            bounds = np.empty(chunks + 1, dtype=np.int64)
            for k in range(chunks + 1):
                bounds[k] = -((-pairs * k) // chunks)  # ⌈P·k / K⌉: the first pair p with ⌊p·K / P⌋ = k
            return bounds
        chunks //= 2
    return one


@numba.njit(cache=True)
def slot_chunks(slot_offsets, reach, target, fewest):
    """:func:`scatter_chunks` for pairs grouped by the sorted slot of one particle with the other's slot at most
    ``reach`` ahead (the compiled search's layout: slot ``s``'s pairs are ``slot_offsets[s]:slot_offsets[s + 1]``),
    without a pass over the pairs. A particle's pairs lie in its own slot's group and in those of the ``reach``
    slots before it; so chunks made of whole slot groups, each but the last spanning at least ``reach`` slots, hold
    them in two consecutive chunks at most. The chunks start at the slot groups nearest ``P·k / K``: the most
    chunks that are that wide and not empty, a power of two from ``target`` down to ``fewest`` (as
    :func:`scatter_chunks`), else one chunk."""
    slots = slot_offsets.shape[0] - 1
    pairs = slot_offsets[slots]
    one = np.array([0, pairs], dtype=np.int64)
    if target < fewest:
        return one
    chunks = _largest_chunk_count(target, fewest)
    while chunks >= fewest and chunks > 0:
        starts = np.empty(chunks + 1, dtype=np.int64)
        starts[0] = 0
        starts[chunks] = slots
        fits = True
        for k in range(1, chunks):
            starts[k] = _bisect(slot_offsets, -((-pairs * k) // chunks), False)  # the first group from ⌈P·k / K⌉ on
            if starts[k] - starts[k - 1] < max(reach, 1) or slot_offsets[starts[k]] == slot_offsets[starts[k - 1]]:
                fits = False
                break
        if fits and slot_offsets[slots] > slot_offsets[starts[chunks - 1]]:
            bounds = np.empty(chunks + 1, dtype=np.int64)
            for k in range(chunks + 1):
                bounds[k] = slot_offsets[starts[k]]
            return bounds
        chunks //= 2
    return one


@numba.njit(cache=True)
def correction(points, first, second, bounds, wall_distance, wall_normal, constants, flags, out, pair_buffer,
               particle_buffer):
    """:func:`intermediates`' correction into ``out``. With a ``particle_buffer`` (not empty), every intermediate
    :func:`backward` reads goes into the two buffers too (:func:`_kept_sizes` with ``keep``: 48 bytes a pair, 112 a
    particle), for :func:`backward_kept`; with two empty buffers they are dropped inside (returning each array to
    Python has a fixed cost, a sizeable share of a small system's pass). One kernel for both, ``keep`` a run-time
    bool: compiled once, not once per literal."""
    intermediates(points, first, second, bounds, wall_distance, wall_normal, constants, flags,
                  particle_buffer.shape[0] > 0, out, pair_buffer, particle_buffer)


@numba.njit(cache=True)
def backward_kept(grad_out, points, first, second, bounds, wall_distance, wall_normal, constants, flags, pair_buffer,
                  particle_buffer, grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """:func:`backward` on the intermediates :func:`correction` kept in the two buffers."""
    backward(grad_out, points, first, second, bounds, wall_distance, wall_normal, constants, flags,
             *_carve(pair_buffer, particle_buffer, _count(points), first.shape[0], True),
             grad_points, grad_wall_distance, grad_wall_normal, grad_parameters)


@numba.njit(cache=True)
def correction_adjoint(grad_out, points, first, second, bounds, wall_distance, wall_normal, constants, flags,
                       grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """:func:`backward` on recomputed intermediates (for a pass whose kept intermediates would take too much of a
    rollout's graph: see ``fused_pass.KEEP_MAX_BYTES``)."""
    # a run-time True: the version of intermediates that correction compiles with its run-time keep
    saved = intermediates(points, first, second, bounds, wall_distance, wall_normal, constants, flags,
                          run_time(True, points), np.empty_like(points), np.empty(0), np.empty(0))
    backward(grad_out, points, first, second, bounds, wall_distance, wall_normal, constants, flags, *saved,
             grad_points, grad_wall_distance, grad_wall_normal, grad_parameters)


@numba.njit(cache=True)
def viscosity(points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth, out, pair_buffer,
              particle_buffer):
    """:func:`viscosity_intermediates`' velocities into ``out``; with a ``particle_buffer`` (not empty) its
    intermediates go into the two buffers too (:data:`VISCOSITY_PAIR_KEPT` and :data:`VISCOSITY_PARTICLE_KEPT`
    values), for :func:`viscosity_backward_kept` (``keep`` a run-time bool, as in :func:`correction`)."""
    viscosity_intermediates(points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth,
                            particle_buffer.shape[0] > 0, out, pair_buffer, particle_buffer)


@numba.njit(cache=True)
def viscosity_backward_kept(grad_out, points, velocities, first, second, bounds, h, floor, scale, limit, limited,
                            smooth, pair_buffer, particle_buffer, grad_points, grad_velocities, grad_scale):
    """:func:`viscosity_backward` on the intermediates :func:`viscosity` kept in the two buffers."""
    viscosity_backward(grad_out, points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth,
                       *_carve_viscosity(pair_buffer, particle_buffer, _count(points), first.shape[0], True),
                       grad_points, grad_velocities, grad_scale)


@numba.njit(cache=True)
def viscosity_adjoint(grad_out, points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth,
                      grad_points, grad_velocities, grad_scale):
    """:func:`viscosity_backward` on recomputed intermediates."""
    # a run-time True, as in correction_adjoint
    saved = viscosity_intermediates(points, velocities, first, second, bounds, h, floor, scale, limit, limited,
                                    smooth, run_time(True, points), np.empty_like(velocities), np.empty(0),
                                    np.empty(0))
    viscosity_backward(grad_out, points, velocities, first, second, bounds, h, floor, scale, limit, limited, smooth,
                       *saved, grad_points, grad_velocities, grad_scale)


# Serial twins: below a few thousand particles a parallel region costs more than the work.
intermediates_serial = compiled_twin(intermediates, "_serial")
backward_serial = compiled_twin(backward, "_serial")
viscosity_intermediates_serial = compiled_twin(viscosity_intermediates, "_serial")
viscosity_backward_serial = compiled_twin(viscosity_backward, "_serial")
_serial_calls = {"intermediates": intermediates_serial, "backward": backward_serial,
                 "viscosity_intermediates": viscosity_intermediates_serial,
                 "viscosity_backward": viscosity_backward_serial}
correction_serial = compiled_twin(correction, "_serial", calls=_serial_calls)
backward_kept_serial = compiled_twin(backward_kept, "_serial", calls=_serial_calls)
correction_adjoint_serial = compiled_twin(correction_adjoint, "_serial", calls=_serial_calls)
viscosity_serial = compiled_twin(viscosity, "_serial", calls=_serial_calls)
viscosity_backward_kept_serial = compiled_twin(viscosity_backward_kept, "_serial", calls=_serial_calls)
viscosity_adjoint_serial = compiled_twin(viscosity_adjoint, "_serial", calls=_serial_calls)

# ---------------------------------------------------------------- batch elements in parallel
# Pairs never join two batch elements, so the elements' passes are independent: the kernels below run the
# serial ones on each element's particles and pairs, the elements shared between Numba's threads. For a batch of
# many small elements this beats chunking the pairs (no phases, each element's arrays stay in one core's cache).

@numba.njit(cache=True, inline="always")
def _element(first, second, offsets, k, per_batch):
    """Particle range, element-local pair indices and the one chunk of batch element ``k``'s pairs."""
    lo = k * per_batch
    f = first[offsets[k]:offsets[k + 1]] - lo
    one = np.zeros(2, dtype=np.int64)
    one[1] = f.shape[0]
    return lo, lo + per_batch, f, second[offsets[k]:offsets[k + 1]] - lo, one


@numba.njit(cache=True, inline="always")
def _wall_rows(array, lo, hi, wall):
    """The wall array's rows of an element, or its placeholder row when the pass has no walls."""
    return array[lo:hi] if wall else array[0:1]


@numba.njit(cache=True, parallel=True)
def backward_blocks(grad_out, points, first, second, wall_distance, wall_normal, constants, flags, per_batch, offsets,
                    grad_points, grad_wall_distance, grad_wall_normal, grad_parameters):
    """:func:`correction_adjoint` element by element; ``grad_parameters (B, 3)`` gets each element's share."""
    wall = flags[WALL] != 0
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        correction_adjoint_serial(grad_out[lo:hi], points[lo:hi], f, s, one, _wall_rows(wall_distance, lo, hi, wall),
                                  _wall_rows(wall_normal, lo, hi, wall), constants, flags, grad_points[lo:hi],
                                  grad_wall_distance[lo:hi], grad_wall_normal[lo:hi], grad_parameters[k])


@numba.njit(cache=True, parallel=True)
def viscosity_backward_blocks(grad_out, points, velocities, first, second, h, floor, scale, limit, limited, smooth,
                              per_batch, offsets, grad_points, grad_velocities, grad_scale):
    """:func:`viscosity_adjoint` element by element; ``grad_scale (B, 1)`` gets each element's share."""
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        viscosity_adjoint_serial(grad_out[lo:hi], points[lo:hi], velocities[lo:hi], f, s, one, h, floor, scale, limit,
                                 limited, smooth, grad_points[lo:hi], grad_velocities[lo:hi], grad_scale[k])


@numba.njit(cache=True, inline="always")
def _element_buffers(pair_buffer, particle_buffer, offsets, k, lo, hi, pair_values, particle_values):
    """Batch element ``k``'s parts of a kept pass's (or viscosity's) two buffers: its pairs' and its particles'."""
    return (pair_buffer[pair_values * offsets[k]:pair_values * offsets[k + 1]],
            particle_buffer[particle_values * lo:particle_values * hi])


@numba.njit(cache=True, parallel=True)
def correction_blocks(points, first, second, wall_distance, wall_normal, constants, flags, per_batch, offsets, out,
                      pair_buffer, particle_buffer):
    """:func:`correction` element by element (``offsets``: each element's pair offsets), the elements in parallel;
    each element keeps its intermediates in its parts of the two buffers (:func:`_element_buffers`), or none where
    they are empty."""
    wall = flags[WALL] != 0
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        pairs_kept, particles_kept = _element_buffers(pair_buffer, particle_buffer, offsets, k, lo, hi, PAIR_KEPT,
                                                      PARTICLE_KEPT)
        correction_serial(points[lo:hi], f, s, one, _wall_rows(wall_distance, lo, hi, wall),
                          _wall_rows(wall_normal, lo, hi, wall), constants, flags, out[lo:hi], pairs_kept,
                          particles_kept)


@numba.njit(cache=True, parallel=True)
def backward_kept_blocks(grad_out, points, first, second, wall_distance, wall_normal, constants, flags, per_batch,
                         offsets, pair_buffer, particle_buffer, grad_points, grad_wall_distance, grad_wall_normal,
                         grad_parameters):
    """:func:`backward_kept` element by element; ``grad_parameters (B, 3)`` gets each element's share."""
    wall = flags[WALL] != 0
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        pairs_kept, particles_kept = _element_buffers(pair_buffer, particle_buffer, offsets, k, lo, hi, PAIR_KEPT,
                                                      PARTICLE_KEPT)
        backward_kept_serial(grad_out[lo:hi], points[lo:hi], f, s, one, _wall_rows(wall_distance, lo, hi, wall),
                             _wall_rows(wall_normal, lo, hi, wall), constants, flags, pairs_kept, particles_kept,
                             grad_points[lo:hi], grad_wall_distance[lo:hi], grad_wall_normal[lo:hi],
                             grad_parameters[k])


@numba.njit(cache=True, parallel=True)
def viscosity_blocks(points, velocities, first, second, h, floor, scale, limit, limited, smooth, per_batch, offsets,
                     out, pair_buffer, particle_buffer):
    """:func:`viscosity` element by element, the elements in parallel (keeping as :func:`correction_blocks`)."""
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        pairs_kept, particles_kept = _element_buffers(pair_buffer, particle_buffer, offsets, k, lo, hi,
                                                      VISCOSITY_PAIR_KEPT, VISCOSITY_PARTICLE_KEPT)
        viscosity_serial(points[lo:hi], velocities[lo:hi], f, s, one, h, floor, scale, limit, limited, smooth,
                         out[lo:hi], pairs_kept, particles_kept)


@numba.njit(cache=True, parallel=True)
def viscosity_backward_kept_blocks(grad_out, points, velocities, first, second, h, floor, scale, limit, limited,
                                   smooth, per_batch, offsets, pair_buffer, particle_buffer, grad_points,
                                   grad_velocities, grad_scale):
    """:func:`viscosity_backward_kept` element by element; ``grad_scale (B, 1)`` gets each element's share."""
    for k in numba.prange(offsets.shape[0] - 1):
        lo, hi, f, s, one = _element(first, second, offsets, k, per_batch)
        pairs_kept, particles_kept = _element_buffers(pair_buffer, particle_buffer, offsets, k, lo, hi,
                                                      VISCOSITY_PAIR_KEPT, VISCOSITY_PARTICLE_KEPT)
        viscosity_backward_kept_serial(grad_out[lo:hi], points[lo:hi], velocities[lo:hi], f, s, one, h, floor,
                                       scale, limit, limited, smooth, pairs_kept, particles_kept, grad_points[lo:hi],
                                       grad_velocities[lo:hi], grad_scale[k])


#: Particles (batch × count) from which a batch of two or more runs its elements in parallel.
PARALLEL_MIN_PARTICLES = 1024
#: Pairs per chunk that the threaded kernels aim at (enough pairs that a chunk's work outweighs starting a parallel
#: region).
CHUNK_PAIRS = 2048
#: Most chunks a list is cut into (more than the threads, so that uneven chunks still balance).
MAX_CHUNKS = 16
#: Fewest chunks worth threads (two a phase); a list that allows fewer runs serially, as one chunk.
MIN_CHUNKS = 4
