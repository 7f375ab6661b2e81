"""Compiled (Numba) kernels behind :mod:`spnets_gym.physics.fused_sdf` (CPU only, no autograd here).

``evaluate`` takes particles ``(B, N, 3)``, probe offsets ``(S, 3)`` (offset 0 is the particle itself) and
the objects' frames, and writes, for every probe, the scene SDF ``min_m sdf_m(R_mᵀ (x − t_m))``, the
index of the nearest object, and the SDF's gradient in the world and in that object's frame. The
objects are a small "program": per object a kind, and its parameters in flat arrays.

Kinds (each mirrors the PyTorch module of the same name in :mod:`spnets_gym.physics.sdf`, including
what autograd returns at the kinks: zero gradients of a norm at 0, of ``|x|`` at 0, and the first
index at a tie — where autograd splits a tie's gradient evenly, this takes the first; ties are
measure-zero):

* ``BOX``: ``params = (hx, hy, hz, sign)``, ``sign = −1`` for ``inside_out``.
* ``REVOLVED``: ``params = (first_edge, edge_count)`` into ``starts/edges (E, 2)``, ``surface (E,)``.
* ``BOWL_RING``: ``params = (first_edge, edge_count, bowl_count, ring_radius)``.

Every object also has a bounding sphere ``spheres[m] = (cx, cy, cz, radius)`` in its frame (radius
``inf`` = none): outside it the SDF is at least the distance to the sphere, so the objects of a point are
evaluated nearest sphere first and the rest are skipped once their sphere is farther than the best value
so far — the same minimum, object and gradient as evaluating all of them.

``backward`` is the exact adjoint: gradients w.r.t. the particles, translations and rotation matrices.
"""

from __future__ import annotations

import math

import numba
import numpy as np

BOX = 0
REVOLVED = 1
BOWL_RING = 2
TWO_PI = 2.0 * math.pi


@numba.njit(cache=True, inline="always")
def _revolved(px, py, pz, first, count, starts, edges, surface):
    """``(value, gx, gy, gz)``: the revolved profile's SDF at an object-frame point and its gradient."""
    squared_radial = px * px + pz * pz
    radial = math.sqrt(squared_radial) if squared_radial > 0.0 else 0.0
    best = np.inf
    best_gr = 0.0
    best_gy = 0.0
    best_along_r = 0.0
    best_along_y = 0.0
    best_free = False
    best_er = 0.0
    best_ey = 0.0
    crossings = 0
    for k in range(first, first + count):
        sr = starts[k, 0]
        sy = starts[k, 1]
        er = edges[k, 0]
        ey = edges[k, 1]
        o_r = radial - sr
        o_y = py - sy
        length2 = er * er + ey * ey
        raw = (o_r * er + o_y * ey) / length2
        along = min(max(raw, 0.0), 1.0)
        gr = o_r - along * er
        gy = o_y - along * ey
        gap2 = gr * gr + gy * gy
        if surface[k] and gap2 < best:
            best = gap2
            best_gr = gr
            best_gy = gy
            # d along / dq where the clamp passes the gradient (torch.clamp: inclusive bounds)
            best_free = 0.0 <= raw <= 1.0
            best_along_r = er / length2
            best_along_y = ey / length2
            best_er = er
            best_ey = ey
        y1 = sy + ey
        if (py >= sy) != (py >= y1):
            t = (py - sy) / (ey if ey != 0.0 else 1.0)
            if sr + t * er > radial:
                crossings += 1
    distance = math.sqrt(best) if best > 0.0 else 0.0
    if distance > 0.0:
        ur = best_gr / distance
        uy = best_gy / distance
        if best_free:  # gap = offset − along·edge: the chain rule through `along`
            proj = ur * best_er + uy * best_ey
            ur -= proj * best_along_r
            uy -= proj * best_along_y
    else:
        ur = 0.0
        uy = 0.0
    sign = -1.0 if crossings % 2 == 1 else 1.0
    if radial > 0.0:
        gx = sign * ur * px / radial
        gz = sign * ur * pz / radial
    else:
        gx = 0.0
        gz = 0.0
    return sign * distance, gx, sign * uy, gz


@numba.njit(cache=True, inline="always")
def _sgn(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@numba.njit(cache=True, inline="always")
def _box(px, py, pz, hx, hy, hz, sign):
    qx = abs(px) - hx
    qy = abs(py) - hy
    qz = abs(pz) - hz
    ox = max(qx, 0.0)
    oy = max(qy, 0.0)
    oz = max(qz, 0.0)
    outside2 = ox * ox + oy * oy + oz * oz
    gqx = 0.0
    gqy = 0.0
    gqz = 0.0
    value = 0.0
    if outside2 > 0.0:
        outside = math.sqrt(outside2)
        value = outside
        gqx = ox / outside
        gqy = oy / outside
        gqz = oz / outside
    largest = qx
    axis = 0
    if qy > largest:
        largest = qy
        axis = 1
    if qz > largest:
        largest = qz
        axis = 2
    if largest <= 0.0:
        value += largest
        if axis == 0:
            gqx += 1.0
        elif axis == 1:
            gqy += 1.0
        else:
            gqz += 1.0
    return sign * value, sign * gqx * _sgn(px), sign * gqy * _sgn(py), sign * gqz * _sgn(pz)


@numba.njit(cache=True, inline="always")
def _object(kind, params, px, py, pz, starts, edges, surface):
    if kind == BOX:
        return _box(px, py, pz, params[0], params[1], params[2], params[3])
    first = int(params[0])
    count = int(params[1])
    if kind == REVOLVED:
        return _revolved(px, py, pz, first, count, starts, edges, surface)
    bowls = int(params[2])
    ring = params[3]
    azimuth = math.atan2(pz, px) % TWO_PI
    a = int(math.floor(azimuth * (bowls / TWO_PI))) % bowls
    best_value = np.inf
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for k in (a, (a + 1) % bowls):
        angle = TWO_PI * k / bowls
        v, hx, hy, hz = _revolved(px - ring * math.cos(angle), py, pz - ring * math.sin(angle), first, count,
                                  starts, edges, surface)
        if v < best_value:
            best_value = v
            gx = hx
            gy = hy
            gz = hz
    return best_value, gx, gy, gz


@numba.njit(cache=True)
def evaluate(centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges, surface,
             values, index, grad_world, grad_local):
    """Scene SDF at ``centres[b, n] + offsets[s]`` (see module docs); probes ``s > 0`` of a particle whose
    own value is ``>= within`` are not evaluated: they get the particle's value and gradients (so a
    finite difference over them is exactly 0, value and gradient)."""
    batch, count, _ = centres.shape
    samples = offsets.shape[0]
    objects = kinds.shape[0]
    sphere_world = np.empty((objects, 3))
    bound = np.empty(objects)
    done = np.empty(objects, dtype=np.bool_)
    for b in range(batch):
        for m in range(objects):  # bounding-sphere centres in the world: t + R c
            for i in range(3):
                sphere_world[m, i] = translation[b, m, i] + (matrix[b, m, i, 0] * spheres[m, 0]
                                                             + matrix[b, m, i, 1] * spheres[m, 1]
                                                             + matrix[b, m, i, 2] * spheres[m, 2])
        for n in range(count):
            for s in range(samples):
                if s > 0 and values[b, n, 0] >= within:
                    values[b, n, s] = values[b, n, 0]
                    index[b, n, s] = index[b, n, 0]
                    for c in range(3):
                        grad_world[b, n, s, c] = grad_world[b, n, 0, c]
                        grad_local[b, n, s, c] = grad_local[b, n, 0, c]
                    continue
                x = centres[b, n, 0] + offsets[s, 0]
                y = centres[b, n, 1] + offsets[s, 1]
                z = centres[b, n, 2] + offsets[s, 2]
                best = np.inf
                best_m = 0
                lx = 0.0
                ly = 0.0
                lz = 0.0
                for m in range(objects):
                    dx = x - sphere_world[m, 0]
                    dy = y - sphere_world[m, 1]
                    dz = z - sphere_world[m, 2]
                    bound[m] = math.sqrt(dx * dx + dy * dy + dz * dz) - spheres[m, 3]
                    done[m] = False
                for _ in range(objects):  # nearest sphere first; stop once every other sphere is farther
                    m = -1
                    for j in range(objects):
                        if not done[j] and (m < 0 or bound[j] < bound[m]):
                            m = j
                    done[m] = True
                    if bound[m] > best:
                        break
                    rx = x - translation[b, m, 0]
                    ry = y - translation[b, m, 1]
                    rz = z - translation[b, m, 2]
                    # local = Rᵀ (x − t): local_j = Σ_i rel_i R_ij
                    px = rx * matrix[b, m, 0, 0] + ry * matrix[b, m, 1, 0] + rz * matrix[b, m, 2, 0]
                    py = rx * matrix[b, m, 0, 1] + ry * matrix[b, m, 1, 1] + rz * matrix[b, m, 2, 1]
                    pz = rx * matrix[b, m, 0, 2] + ry * matrix[b, m, 1, 2] + rz * matrix[b, m, 2, 2]
                    v, gx, gy, gz = _object(kinds[m], params[m], px, py, pz, starts, edges, surface)
                    if v < best or (v == best and m < best_m):  # a tie goes to the first object, as argmin
                        best = v
                        best_m = m
                        lx = gx
                        ly = gy
                        lz = gz
                values[b, n, s] = best
                index[b, n, s] = best_m
                grad_local[b, n, s, 0] = lx
                grad_local[b, n, s, 1] = ly
                grad_local[b, n, s, 2] = lz
                for i in range(3):  # world gradient R · local gradient
                    grad_world[b, n, s, i] = (matrix[b, best_m, i, 0] * lx + matrix[b, best_m, i, 1] * ly
                                              + matrix[b, best_m, i, 2] * lz)


@numba.njit(cache=True)
def backward(grad_values, centres, offsets, within, values, translation, index, grad_world, grad_local,
             grad_centres, grad_translation, grad_matrix):
    """Adjoint of :func:`evaluate`: accumulates into ``grad_centres (B, N, 3)``, ``grad_translation (B, M, 3)``
    and ``grad_matrix (B, M, 3, 3)`` (all zero on entry)."""
    batch, count, _ = centres.shape
    samples = offsets.shape[0]
    for b in range(batch):
        for n in range(count):
            copied = values[b, n, 0] >= within
            for s in range(samples):
                g = grad_values[b, n, s]
                if g == 0.0:
                    continue
                m = index[b, n, s]
                probe = 0 if (s > 0 and copied) else s  # a copied probe is a function of the particle itself
                for i in range(3):
                    w = g * grad_world[b, n, s, i]
                    grad_centres[b, n, i] += w
                    grad_translation[b, m, i] -= w
                    rel = centres[b, n, i] + offsets[probe, i] - translation[b, m, i]
                    for j in range(3):
                        grad_matrix[b, m, i, j] += g * rel * grad_local[b, n, s, j]
