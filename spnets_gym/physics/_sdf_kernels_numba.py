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
* ``REVOLVED``: ``params = (first_edge, edge_count)`` into ``starts (E, 2)``, ``edges (E, 3)`` (edge vector,
  inverse squared length), ``surface (E,)``.
* ``BOX_SHELL``: ``params`` (:data:`PARAMS` wide) ``= (open, outer centre, outer half, cavity centre, cavity half,
  5 × slab centre, 5 × slab half)``, the buffers of :class:`~spnets_gym.physics.sdf.BoxShellSDF` (the slabs are read
  only where ``open`` is 1).
* ``BOWL_RING``: ``params = (first_edge, edge_count, bowl_count, first_bowl)``; the bowls' centres ``(x, z)`` are
  rows ``first_bowl …`` of ``ring (K, 2)``.

Every object also has a bounding sphere ``spheres[m] = (cx, cy, cz, radius, ring)`` in its frame (radius
``inf`` = none; ``ring > 0``: every sphere of that radius whose centre lies on the horizontal circle of
radius ``ring`` around ``c``, which holds each bowl of a ring, a far tighter bound than one sphere around
them all): outside it the SDF is at least the distance to the sphere, so the objects of a point are
evaluated nearest sphere first and the rest are skipped once their sphere is farther than the best value
so far — the same minimum, object and gradient as evaluating all of them. A probe near its particle skips an
object by a tighter bound where the object's SDF is exact (boxes, revolved profiles: 1-Lipschitz): its value at
the particle less the probe's offset (:data:`LIPSCHITZ`, :data:`SLACK`). In the paper scenes' walls query that
skips most objects at every probe.

``backward`` is the exact adjoint: gradients w.r.t. the particles, translations and rotation matrices.
"""

from __future__ import annotations

import math

import numba
import numba.extending
import numpy as np

from spnets_gym.physics._compiled import compiled_twin
# ``run_time`` makes a flag a run-time bool: a literal True or False passed to _evaluate_one compiles it apart, each
# version a large share of the kernels' cold compile. Two are kept: ``gradients`` and ``copy_probes`` both run-time
# bools (evaluate, evaluate_surface, sweep_recorded: the differentiable calls), and both the literal False
# (evaluate_values, surface_values and sweep: the forward-only hot paths, which the compiler then specialises: they
# are slower with run-time flags). A kernel calls one version only, so that a forward-only step never compiles the
# other.
from spnets_gym.physics._pair_kernels_numba import run_time

BOX = 0
REVOLVED = 1
BOWL_RING = 2
BOX_SHELL = 3
#: Columns of ``params``: the widest kind's (a box shell: its open flag, 2 boxes and 5 slabs of 6 numbers each).
PARAMS = 43
#: The fewest particles of one element that :func:`evaluate` gives a thread of their own.
CHUNK_PARTICLES = 2048
TWO_PI = 2.0 * math.pi
#: A probe at ``o`` from its particle sees an object's SDF at least ``v − |o|·LIPSCHITZ − SLACK`` if ``v`` is the SDF
#: at the particle, or the distance to the object's bounding sphere (exact SDFs are 1-Lipschitz; the slack covers
#: a float32 rotation matrix's norm, up to ~1 + 1e-7, and float64 round-off).
LIPSCHITZ = 1.0 + 1e-6
SLACK = 1e-9


def _revolved_code(px, py, pz, first, count, starts, edges, surface, gradients):
    """``(value, gx, gy, gz)``: the revolved profile's SDF at an object-frame point and its gradient. Compiled as
    :func:`_revolved` and :func:`_revolved_called`."""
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
        inverse = edges[k, 2]  # 1 / |edge|²
        o_r = radial - sr
        o_y = py - sy
        raw = (o_r * er + o_y * ey) * inverse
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
            best_along_r = er * inverse
            best_along_y = ey * inverse
            best_er = er
            best_ey = ey
        if (py >= sy) != (py >= sy + ey):  # the edge spans the point's height (so ey ≠ 0)
            # the ray r > radial at height py crosses it where D = sr + t·er − radial > 0, t = (py − sy)/ey;
            # ey·D = (sr − radial)·ey + o_y·er, so ey²·D > 0 tests it without a division
            if ((sr - radial) * ey + o_y * er) * ey > 0.0:
                crossings += 1
    distance = math.sqrt(best) if best > 0.0 else 0.0
    sign = -1.0 if crossings % 2 == 1 else 1.0
    if not gradients:  # a value-only call skips the gradient's divisions
        return sign * distance, 0.0, 0.0, 0.0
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
    if radial > 0.0:
        gx = sign * ur * px / radial
        gz = sign * ur * pz / radial
    else:
        gx = 0.0
        gz = 0.0
    return sign * distance, gx, sign * uy, gz


#: :func:`_revolved_code` inlined by Numba where a revolved object is visited (:func:`_revolved_object`). Called, it
#: took and released a reference to each of its arrays at every visit (Numba's reference counts, atomic operations
#: on counters that both threads share): a single pouring env's SDF calls ran 2.9× as long, B = 16 1.3–1.5×.
#: ~2 s more of a cold first step (the inlined copies are typed apart).
_revolved = numba.njit(inline="always")(_revolved_code)
#: The same, called, without reference counting (``_nrt=False``: it only reads its arrays): the bowl ring visits two
#: bowls, and two inlined copies a version would double its compile.
_revolved_called = numba.njit(cache=True, _nrt=False)(_revolved_code)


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
def _box_at(px, py, pz, params, m, first):
    """:func:`_box` (solid) of the box whose centre and half extents are ``params[m, first:first + 6]``."""
    return _box(px - params[m, first], py - params[m, first + 1], pz - params[m, first + 2], params[m, first + 3],
                params[m, first + 4], params[m, first + 5], 1.0)


@numba.njit(cache=True, _nrt=False)
def _shell(px, py, pz, params, m):
    """``(value, gx, gy, gz)`` of :class:`~spnets_gym.physics.sdf.BoxShellSDF`: ``max(outer, −cavity)``, and with an
    open top, the slabs' union where it is positive (outside the solid). A tie takes the first branch. Not inlined:
    its seven boxes inlined into every kernel's loops made the kernels' cold compile far longer; without reference
    counting (``_nrt=False``: it only reads ``params``), so that a call costs no atomic operations."""
    outer, ox, oy, oz = _box_at(px, py, pz, params, m, 1)
    cavity, cx, cy, cz = _box_at(px, py, pz, params, m, 7)
    if outer >= -cavity:
        value, gx, gy, gz = outer, ox, oy, oz
    else:
        value, gx, gy, gz = -cavity, -cx, -cy, -cz
    if params[m, 0] == 0.0:
        return value, gx, gy, gz
    slabs = np.inf
    sx = 0.0
    sy = 0.0
    sz = 0.0
    for k in range(5):
        v, hx, hy, hz = _box_at(px, py, pz, params, m, 13 + 6 * k)
        if v < slabs:
            slabs, sx, sy, sz = v, hx, hy, hz
    if slabs > 0.0:
        return slabs, sx, sy, sz
    return value, gx, gy, gz


def _object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    """``(value, gx, gy, gz)`` of object ``m`` (row ``m`` of ``params``; indexed, not sliced: a view per
    visit costs reference counting) at an object-frame point. Compiled only (:func:`_object_of_kind`), called with
    a literal ``kind`` (from :func:`_sweep`): each kind compiles the code of its own kind alone, inlined by Numba
    into :func:`_sweep`'s visit (a called implementation took and released a reference to each of its five arrays
    at every visit)."""
    raise TypeError("_object is compiled only: call it from a Numba kernel, with a literal kind")


@numba.extending.overload(_object, prefer_literal=True, inline="always")
def _object_of_kind(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    """:func:`_object`'s implementation for the literal ``kind``. A plain function branching on a literal kind
    compiles every kind's branch (Numba prunes branches only on ``None`` and omitted arguments), so each kind's
    version held the others' code: 0.5 s a kind of a cold first step."""
    if not isinstance(kind, numba.types.IntegerLiteral):
        raise numba.errors.TypingError(f"_object needs a literal kind, got {kind}")
    return _OBJECT_OF_KIND[kind.literal_value]


def _box_object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    return _box(px, py, pz, params[m, 0], params[m, 1], params[m, 2], params[m, 3])


def _shell_object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    return _shell(px, py, pz, params, m)


def _revolved_object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    return _revolved(px, py, pz, int(params[m, 0]), int(params[m, 1]), starts, edges, surface, gradients)


def _ring_object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients):
    first = int(params[m, 0])
    count = int(params[m, 1])
    bowls = int(params[m, 2])
    row = int(params[m, 3])
    # The two bowls whose angles bracket the azimuth (those of BowlRingSDF's atan2 sector): the one
    # angularly nearest (largest dot product with its centre) and its neighbour on the point's side.
    # Dot products, not atan2/%: a libm call anywhere in the kernel's loop slows every object's visit.
    nearest = 0
    best_dot = -np.inf
    for k in range(bowls):
        dot = ring[row + k, 0] * px + ring[row + k, 1] * pz
        if dot > best_dot:
            best_dot = dot
            nearest = k
    before = nearest - 1 if nearest > 0 else bowls - 1
    after = nearest + 1 if nearest < bowls - 1 else 0
    dot_before = ring[row + before, 0] * px + ring[row + before, 1] * pz
    dot_after = ring[row + after, 0] * px + ring[row + after, 1] * pz
    other = after if dot_after >= dot_before else before
    best_value = np.inf
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for j in range(2):
        k = row + (nearest if j == 0 else other)
        v, hx, hy, hz = _revolved_called(px - ring[k, 0], py, pz - ring[k, 1], first, count, starts, edges,
                                         surface, gradients)
        if v < best_value:
            best_value = v
            gx = hx
            gy = hy
            gz = hz
    return best_value, gx, gy, gz


_OBJECT_OF_KIND = {BOX: _box_object, BOX_SHELL: _shell_object, REVOLVED: _revolved_object, BOWL_RING: _ring_object}


@numba.njit(cache=True, inline="always")
def _visit(kind, b, m, x, y, z, translation, matrix, params, starts, edges, surface, ring, gradients):
    """``(value, gx, gy, gz)`` of object ``m`` (of kind ``kind``) of batch element ``b`` at world point
    ``(x, y, z)``, with the gradient in the object's frame."""
    px, py, pz = _local(b, m, x, y, z, translation, matrix)
    return _object(kind, params, m, px, py, pz, starts, edges, surface, ring, gradients)


@numba.njit(cache=True, inline="always")
def _local(b, m, x, y, z, translation, matrix):
    """World point ``(x, y, z)`` in the frame of object ``m`` of batch element ``b``: ``Rᵀ (x − t)``."""
    rx = x - translation[b, m, 0]
    ry = y - translation[b, m, 1]
    rz = z - translation[b, m, 2]
    # local_j = Σ_i rel_i R_ij
    return (rx * matrix[b, m, 0, 0] + ry * matrix[b, m, 1, 0] + rz * matrix[b, m, 2, 0],
            rx * matrix[b, m, 0, 1] + ry * matrix[b, m, 1, 1] + rz * matrix[b, m, 2, 1],
            rx * matrix[b, m, 0, 2] + ry * matrix[b, m, 1, 2] + rz * matrix[b, m, 2, 2])


@numba.njit(cache=True)
def _sweep(kind, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface, ring,
           bound, reach, values, index, grad_local, gradients, members, count, lo):
    """Visit object ``m`` at every sample of particles ``members[:count]`` of batch element ``b`` that it may be
    nearest to, keeping the minimum (``bound`` holds rows ``n − lo`` of particles ``n``).

    ``probes = 0``: the particles themselves (``s = 0``; ``members`` those evaluated), skipped where the object's
    sphere is farther than the best value so far. ``probes = 1``: the probes ``s ≥ 1`` of the particles below
    ``within`` (``members`` those) whose own nearest object is ``m`` (it initialises their minimum).
    ``probes = 2``: the same probes for the other objects, skipped where ``bound − |o_s|`` (a lower bound at the
    probe) exceeds the best so far; ``bound`` is the object's sphere distance, or its value at the particle once
    ``probes = 0`` visited it (not for a bowl ring, whose two-bowl choice by azimuth is not proven 1-Lipschitz).
    Called with a literal ``kind`` (:func:`_sweep_kind`), so each kind compiles a loop of its own that holds only
    that kind's code (the compiler keeps a small loop's values in registers, which one loop over every kind
    defeats). Called, not inlined into :func:`_evaluate_one`: Numba's IR-level inlining of its four copies took
    12 s of a cold first step's 56 (catching, one profile); called, each kind's version compiles once and runs as
    fast (recorded scene calls, A/B in one process).
    """
    samples = offsets.shape[0]
    for i in range(count):
        n = members[i]
        if probes == 0:
            start = 0
            stop = 1
        else:
            if (index[b, n, 0] == m) != (probes == 1):
                continue
            start = 1
            stop = samples
        for s in range(start, stop):
            if probes != 1 and bound[n - lo, m] - reach[s] * LIPSCHITZ - SLACK > values[b, n, s]:
                continue
            v, gx, gy, gz = _visit(kind, b, m, centres[b, n, 0] + offsets[s, 0], centres[b, n, 1] + offsets[s, 1],
                                   centres[b, n, 2] + offsets[s, 2], translation, matrix, params, starts, edges,
                                   surface, ring, gradients)
            if probes == 0 and kind != BOWL_RING:
                bound[n - lo, m] = v  # the object's own value: a far tighter bound at the probes than its sphere
            best = values[b, n, s]
            if probes == 1 or v < best or (v == best and m < index[b, n, s]):  # a tie goes to the first object
                values[b, n, s] = v
                index[b, n, s] = m
                if gradients:
                    grad_local[b, n, s, 0] = gx
                    grad_local[b, n, s, 1] = gy
                    grad_local[b, n, s, 2] = gz


@numba.njit(cache=True, inline="always")
def _sweep_kind(kind, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface,
                ring, bound, reach, values, index, grad_local, gradients, members, count, lo):
    """:func:`_sweep` with ``kind`` made a literal (one specialised loop per kind)."""
    if kind == BOX:
        _sweep(BOX, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface, ring,
               bound, reach, values, index, grad_local, gradients, members, count, lo)
    elif kind == REVOLVED:
        _sweep(REVOLVED, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface,
               ring, bound, reach, values, index, grad_local, gradients, members, count, lo)
    elif kind == BOX_SHELL:
        _sweep(BOX_SHELL, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface,
               ring, bound, reach, values, index, grad_local, gradients, members, count, lo)
    else:
        _sweep(BOWL_RING, b, m, probes, centres, offsets, within, translation, matrix, params, starts, edges, surface,
               ring, bound, reach, values, index, grad_local, gradients, members, count, lo)


@numba.njit(cache=True)
def _evaluate_one(b, lo, hi, centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges,
                  surface, ring, reach, values, index, grad_world, grad_local, gradients, active, copy_probes):
    """:func:`evaluate` for particles ``lo … hi − 1`` of batch element ``b`` (compiled once, called by
    :func:`evaluate`, :func:`evaluate_surface` and :func:`sweep`: inlined into each, it would be compiled once per
    kernel). Without ``copy_probes`` the probes ``s ≥ 1`` of a particle at or beyond ``within`` are left unwritten
    (values, nearest objects and gradients): for callers that read only ``v₀`` there (:func:`_surface_rows`, and
    :func:`surface_adjoint`, which gives those probes a zero gradient)."""
    samples = offsets.shape[0]
    objects = kinds.shape[0]
    # The phases visit lists of particles, not the whole range: first those evaluated (``active``), then those below
    # ``within``. A collision pass evaluates and probes a minority of the particles, and so does each sweep
    # sub-step: scanning the whole range in every phase and object would cost more than the work (the same results).
    members = np.empty(np.int64(hi - lo), dtype=np.int64)
    # np.int64, not a literal 0: typing the calls below with ``count`` a literal first compiled each _sweep twice
    count = np.int64(0)
    for n in range(lo, hi):
        if active.shape[0] == 0 or active[b, n]:
            members[count] = n
            count += 1
    bound = np.empty((np.int64(hi - lo), objects))
    if objects == 1:  # never skipped (the best value so far is +inf): no sphere distances needed
        bound[:, 0] = np.inf
    for m in range(objects if objects > 1 else 0):
        # every particle's distance to the object's bounding sphere (or sphere ring), in the object's frame
        for i in range(count):
            n = members[i]
            rx = centres[b, n, 0] - translation[b, m, 0]
            ry = centres[b, n, 1] - translation[b, m, 1]
            rz = centres[b, n, 2] - translation[b, m, 2]
            qx = rx * matrix[b, m, 0, 0] + ry * matrix[b, m, 1, 0] + rz * matrix[b, m, 2, 0] - spheres[m, 0]
            qy = rx * matrix[b, m, 0, 1] + ry * matrix[b, m, 1, 1] + rz * matrix[b, m, 2, 1] - spheres[m, 1]
            qz = rx * matrix[b, m, 0, 2] + ry * matrix[b, m, 1, 2] + rz * matrix[b, m, 2, 2] - spheres[m, 2]
            across = math.sqrt(qx * qx + qz * qz) - spheres[m, 4]
            bound[n - lo, m] = math.sqrt(across * across + qy * qy) - spheres[m, 3]
    for n in range(lo, hi):  # the probes s ≥ 1 are written by their first visit (probes = 1) or copied below
        values[b, n, 0] = np.inf
        index[b, n, 0] = 0
        if gradients:
            for c in range(3):
                grad_local[b, n, 0, c] = 0.0
    evaluated = count
    for probes in range(3 if samples > 1 else 1):
        if probes == 1:  # from here on the particles below within, whose probes are evaluated
            count = np.int64(0)
            for i in range(evaluated):
                n = members[i]
                if values[b, n, 0] < within:
                    members[count] = n
                    count += 1
        for m in range(objects):
            _sweep_kind(kinds[m], b, m, probes, centres, offsets, within, translation, matrix, params, starts,
                        edges, surface, ring, bound, reach, values, index, grad_local, gradients, members, count, lo)
    for n in range(lo, hi):
        if not gradients and active.shape[0] > 0 and not active[b, n]:
            continue  # a value-only call leaves a skipped particle's probes unwritten (nobody reads them)
        copied = values[b, n, 0] >= within
        if copied and not gradients and not copy_probes:
            continue
        # without copy_probes a copied particle's probes s ≥ 1 stay unwritten: nobody reads them (with gradients
        # too: the surface's adjoint gives them zero, and the evaluation's adjoint skips a zero)
        for s in range(samples if copy_probes or not copied else 1):
            if s > 0 and copied:
                values[b, n, s] = values[b, n, 0]
                index[b, n, s] = index[b, n, 0]
                if gradients:
                    for c in range(3):
                        grad_local[b, n, s, c] = grad_local[b, n, 0, c]
            if not gradients:
                continue
            m = index[b, n, s]
            lx = grad_local[b, n, s, 0]
            ly = grad_local[b, n, s, 1]
            lz = grad_local[b, n, s, 2]
            for i in range(3):  # world gradient R · local gradient
                grad_world[b, n, s, i] = (matrix[b, m, i, 0] * lx + matrix[b, m, i, 1] * ly
                                          + matrix[b, m, i, 2] * lz)


@numba.njit(cache=True)
def _reach(offsets):
    """``|o_s|`` of every probe offset."""
    reach = np.empty(offsets.shape[0])
    for s in range(offsets.shape[0]):
        reach[s] = math.sqrt(offsets[s, 0] ** 2 + offsets[s, 1] ** 2 + offsets[s, 2] ** 2)
    return reach


@numba.njit(cache=True, parallel=True)
def evaluate(centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges, surface, ring,
             values, index, grad_world, grad_local, gradients, active, chunks):
    """Scene SDF at ``centres[b, n] + offsets[s]`` (see module docs); probes ``s > 0`` of a particle whose
    own value is ``>= within`` are not evaluated: they get the particle's value and gradients (so a
    finite difference over them is exactly 0, value and gradient).

    Object by object (see :func:`_sweep`): first every particle, skipping objects whose bounding sphere is
    farther than the best value so far; then the probes, starting from the particle's nearest object and
    skipping every other object whose sphere (or, for an exact SDF, whose value at the particle) is above
    ``best + |o_s|`` (a lower bound of its SDF at the probe) — the same minimum and object as visiting all of
    them.

    ``active (B, N)`` bool (or empty: all) marks the particles to evaluate; the others get ``+inf`` (nearest
    object 0, zero gradients), which every caller reads as "far from everything". With ``gradients`` false,
    ``grad_world`` and ``grad_local`` are not written (no backward will need them;
    they may be empty), nor are the probes ``s ≥ 1`` of the particles not evaluated (only ``v₀`` is read there).

    The batch elements are shared between Numba's threads (``numba.set_num_threads``); each element's particles
    are split into ``chunks`` parts, which share them too where there are fewer elements than threads
    (:func:`chunks_for`; every particle's result is its own: the same values). One compiled kernel, not a serial
    twin: its compile is long, and a serial twin would double it.
    """
    reach = _reach(offsets)
    batch, count = centres.shape[0], centres.shape[1]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        # unsigned particle ranges: a possibly negative index is checked for wraparound at every access
        _evaluate_one(b, np.uint64(count * part // chunks), np.uint64(count * (part + 1) // chunks), centres, offsets,
                      within, translation, matrix, kinds, params, spheres, starts, edges, surface, ring, reach, values,
                      index, grad_world, grad_local, gradients, active, run_time(True, offsets))


@numba.njit(cache=True, parallel=True)
def evaluate_values(centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges, surface,
                    ring, values, index, grad_world, grad_local, gradients, active, chunks):
    """:func:`evaluate` without gradients (``gradients`` is ignored; the gradient arrays may be empty), on the
    forward-only version of :func:`_evaluate_one` that :func:`sweep` and the forward-only calls of
    :func:`evaluate_surface` compile too: a forward-only step compiles one version (the run-time-flag version
    is a third of a scene's cold first step). The probes of an evaluated particle at or beyond ``within`` get its
    own value and object afterwards, as :func:`evaluate` writes them."""
    reach = _reach(offsets)
    batch, count = centres.shape[0], centres.shape[1]
    samples = offsets.shape[0]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        _evaluate_one(b, lo, hi, centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges,
                      surface, ring, reach, values, index, grad_world, grad_local, False, active, False)
        for n in range(lo, hi):
            if active.shape[0] > 0 and not active[b, n]:
                continue
            if values[b, n, 0] >= within:
                for s in range(1, samples):
                    values[b, n, s] = values[b, n, 0]
                    index[b, n, s] = index[b, n, 0]


def chunks_for(batch: int, count: int) -> int:
    """The parts to split each of ``batch`` elements of ``count`` particles into for :func:`evaluate`: enough to
    give every Numba thread work, none under :data:`CHUNK_PARTICLES` particles (plain Python: a thread count read
    inside the kernel would keep it out of Numba's cache)."""
    return min(max(numba.get_num_threads() // max(batch, 1), 1), max(count // CHUNK_PARTICLES, 1))


@numba.njit(cache=True)
def _backward_one(b, grad_values, centres, offsets, within, values, translation, index, grad_world, grad_local,
                  grad_centres, grad_translation, grad_matrix):
    """:func:`backward` for batch element ``b`` (it writes only that element's rows: elements can run in parallel)."""
    count = centres.shape[1]
    samples = offsets.shape[0]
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


@numba.njit(cache=True)
def backward(grad_values, centres, offsets, within, values, translation, index, grad_world, grad_local,
             grad_centres, grad_translation, grad_matrix):
    """Adjoint of :func:`evaluate`: accumulates into ``grad_centres (B, N, 3)``, ``grad_translation (B, M, 3)``
    and ``grad_matrix (B, M, 3, 3)`` (all zero on entry)."""
    for b in range(centres.shape[0]):
        _backward_one(b, grad_values, centres, offsets, within, values, translation, index, grad_world, grad_local,
                      grad_centres, grad_translation, grad_matrix)


@numba.njit(cache=True, inline="always")
def _central_difference(values, b, n, width, within):
    """``(v₊ − v₋)/width`` along x, y, z from the probes of particle ``n``; 0 where they were not evaluated."""
    if values[b, n, 0] >= within:
        return 0.0, 0.0, 0.0
    return ((values[b, n, 2] - values[b, n, 1]) / width, (values[b, n, 4] - values[b, n, 3]) / width,
            (values[b, n, 6] - values[b, n, 5]) / width)


@numba.njit(cache=True, inline="always")
def _normalized(gx, gy, gz, eps):
    """``(nx, ny, nz, length, clamped)``: ``g`` over ``length = sqrt(max(|g|², eps²))`` (``normalize_guarded``), and
    whether the clamp acted (``|g|² <= eps²``: no gradient through it)."""
    square = gx * gx + gy * gy + gz * gz
    length = math.sqrt(square if square > eps * eps else eps * eps)
    return gx / length, gy / length, gz / length, length, square <= eps * eps


@numba.njit(cache=True, inline="always")
def _unit_normal(values, b, n, width, within, eps):
    """:func:`_normalized` of particle ``n``'s central difference (:func:`_central_difference`)."""
    gx, gy, gz = _central_difference(values, b, n, width, within)
    return _normalized(gx, gy, gz, eps)


@numba.njit(cache=True, inline="always")
def _push_to(positions, centres, b, n, value, nx, ny, nz, margin):
    """``positions[b, n] = x + max(margin − value, 0)·n``; returns whether it moved."""
    depth = margin - value
    if depth < 0.0:
        depth = 0.0
    positions[b, n, 0] = depth * nx + centres[b, n, 0]
    positions[b, n, 1] = depth * ny + centres[b, n, 1]
    positions[b, n, 2] = depth * nz + centres[b, n, 2]
    return depth > 0.0


@numba.njit(cache=True, inline="always")
def _push(values, centres, b, n, width, eps, within, margin, positions):
    """:func:`_push_to` from particle ``n``'s samples (``v₀`` and the unit normal)."""
    nx, ny, nz, _, _ = _unit_normal(values, b, n, width, within, eps)
    return _push_to(positions, centres, b, n, values[b, n, 0], nx, ny, nz, margin)


@numba.njit(cache=True, inline="always")
def _write_row(value, gx, gy, gz, centres, b, n, eps, margin, collide, distance, normal, positions):
    """Particle ``n``'s row from its value ``v₀`` and central difference ``g``: with ``collide`` its pushed-out
    position (:func:`_push_to`), else its distance and unit normal."""
    nx, ny, nz, _, _ = _normalized(gx, gy, gz, eps)
    if collide:
        _push_to(positions, centres, b, n, value, nx, ny, nz, margin)
        return
    distance[b, n, 0] = value
    normal[b, n, 0] = nx
    normal[b, n, 1] = ny
    normal[b, n, 2] = nz


@numba.njit(cache=True, inline="always")
def _surface_rows(values, centres, b, lo, hi, step, eps, within, margin, collide, distance, normal, positions):
    """Distance and unit normal of particles ``lo … hi − 1`` of element ``b`` from their ``1 + 6`` samples (the
    particle, then −/+ ``step`` along x, y, z), as :meth:`SDFCollision.distance_and_normal`:
    ``g_a = (v₊ − v₋)/(2·step)``, ``n = g / sqrt(max(|g|², eps²))``. With ``collide`` it writes the pushed-out
    positions ``x + max(margin − v₀, 0)·n`` instead (``distance`` and ``normal`` are then scratch). Where
    ``v₀ >= within`` only ``v₀`` is read (the normal is 0), also for a particle not evaluated (``v₀ = +inf``)."""
    width = 2.0 * step
    for n in range(lo, hi):
        gx, gy, gz = _central_difference(values, b, n, width, within)
        _write_row(values[b, n, 0], gx, gy, gz, centres, b, n, eps, margin, collide, distance, normal, positions)


@numba.njit(cache=True)
def _lone_sample(kind, b, x, y, z, offsets, s, translation, matrix, params, rounding):
    """The value of the lone object (a box or a box shell: ``kind``) at sample ``s`` of the point ``(x, y, z)``, as
    :func:`_visit` gives it, rounded to the samples' dtype (that of the array ``rounding``) as :func:`_evaluate_one`
    stores it. Its own kinds only, and called, not inlined: inlining it (or :func:`_visit`) at the seven samples
    multiplied the kernel's compile time and ran no faster. ``s`` is a run-time integer (``np.int64(k)`` at the
    call): a literal compiled one version per sample and kind, 14 in all."""
    px, py, pz = _local(b, 0, x + offsets[s, 0], y + offsets[s, 1], z + offsets[s, 2], translation, matrix)
    if kind == BOX:
        value = _box(px, py, pz, params[0, 0], params[0, 1], params[0, 2], params[0, 3])[0]
    else:
        value = _shell(px, py, pz, params, np.int64(0))[0]  # a literal 0 would compile _shell apart
    return rounding.dtype.type(value)


@numba.njit(cache=True, inline="always")
def _lone_rows(kind, b, lo, hi, centres, offsets, within, translation, matrix, params, values, index, active, step, eps,
               margin, collide, distance, normal, positions):
    """A value-only :func:`evaluate_surface` job of a scene whose one object is of kind ``kind`` (a compile-time
    constant): particle by particle, its value, its six probes where that is below ``within``, and its row, all in
    registers. Bit for bit :func:`_evaluate_one` and :func:`_surface_rows` (samples rounded to their dtype as those
    store them), which visit the objects one after the other and keep every sample in ``values`` for that: pure cost
    for one object. Of ``values`` and ``index`` it writes only what a value-only call's callers read: the nearest
    object (0)."""
    width = 2.0 * step
    for n in range(lo, hi):
        index[b, n, 0] = 0
        x = centres[b, n, 0]
        y = centres[b, n, 1]
        z = centres[b, n, 2]
        value = np.inf  # a particle not evaluated, or a NaN value (which _sweep's comparison leaves at +inf)
        if active.shape[0] == 0 or active[b, n]:
            v = _lone_sample(kind, b, x, y, z, offsets, np.int64(0), translation, matrix, params, values)
            if v < np.inf:
                value = v
        gx = 0.0
        gy = 0.0
        gz = 0.0
        if value < within:
            gx = (_lone_sample(kind, b, x, y, z, offsets, np.int64(2), translation, matrix, params, values)
                  - _lone_sample(kind, b, x, y, z, offsets, np.int64(1), translation, matrix, params, values)) / width
            gy = (_lone_sample(kind, b, x, y, z, offsets, np.int64(4), translation, matrix, params, values)
                  - _lone_sample(kind, b, x, y, z, offsets, np.int64(3), translation, matrix, params, values)) / width
            gz = (_lone_sample(kind, b, x, y, z, offsets, np.int64(6), translation, matrix, params, values)
                  - _lone_sample(kind, b, x, y, z, offsets, np.int64(5), translation, matrix, params, values)) / width
        _write_row(value, gx, gy, gz, centres, b, n, eps, margin, collide, distance, normal, positions)


@numba.njit(cache=True, parallel=True)
def evaluate_surface(centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges, surface,
                     ring, values, index, grad_world, grad_local, gradients, active, chunks, step, eps, margin, collide,
                     distance, normal, positions):
    """:func:`evaluate` at the particles and their ``±step`` axis probes, then each job's particles' distance and
    normal, or their push-out with ``collide`` (:func:`_surface_rows`), in the same thread while its samples are in
    cache: one kernel call a walls' query or collision pass. With ``gradients`` every sample the adjoint
    (:func:`surface_adjoint`) reads is written (not the probes of a particle at or beyond ``within``); forward-only
    calls take :func:`surface_values`."""
    reach = _reach(offsets)
    batch, count = centres.shape[0], centres.shape[1]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        _evaluate_one(b, lo, hi, centres, offsets, within, translation, matrix, kinds, params, spheres, starts,
                      edges, surface, ring, reach, values, index, grad_world, grad_local, gradients, active,
                      run_time(False, offsets))
        _surface_rows(values, centres, b, lo, hi, step, eps, within, margin, collide, distance, normal, positions)


@numba.njit(cache=True, parallel=True)
def surface_values(centres, offsets, within, translation, matrix, kinds, params, spheres, starts, edges, surface,
                   ring, values, index, grad_world, grad_local, gradients, active, chunks, step, eps, margin, collide,
                   distance, normal, positions):
    """:func:`evaluate_surface` without gradients (``gradients`` is ignored; the gradient arrays may be empty), on
    the forward-only version of :func:`_evaluate_one` (see :func:`evaluate_values`). It leaves the probes of
    particles at or beyond ``within`` unwritten (only ``v₀`` is read there). A scene of one box or box shell takes
    :func:`lone_surface_values` instead."""
    reach = _reach(offsets)
    batch, count = centres.shape[0], centres.shape[1]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        _evaluate_one(b, lo, hi, centres, offsets, within, translation, matrix, kinds, params, spheres, starts,
                      edges, surface, ring, reach, values, index, grad_world, grad_local, False, active, False)
        _surface_rows(values, centres, b, lo, hi, step, eps, within, margin, collide, distance, normal, positions)


@numba.njit(cache=True, parallel=True)
def lone_surface_values(centres, offsets, within, translation, matrix, kinds, params, values, index, active, chunks,
                        step, eps, margin, collide, distance, normal, positions):
    """:func:`surface_values` of a scene whose one object is a box or a box shell (``kinds (1,)``), particle by
    particle in registers (:func:`_lone_rows`). A kernel of its own, which the caller picks: inside
    :func:`surface_values` its code would be compiled for every scene, for the paper scenes in vain."""
    batch, count = centres.shape[0], centres.shape[1]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        if kinds[0] == BOX:
            _lone_rows(BOX, b, lo, hi, centres, offsets, within, translation, matrix, params, values, index, active,
                       step, eps, margin, collide, distance, normal, positions)
        else:
            _lone_rows(BOX_SHELL, b, lo, hi, centres, offsets, within, translation, matrix, params, values, index,
                       active, step, eps, margin, collide, distance, normal, positions)


@numba.njit(cache=True)
def _surface_backward_one(b, values, step, eps, within, margin, collide, grad_distance, grad_normal, grad_positions,
                          grad_values, grad_centres):
    """Adjoint of :func:`evaluate_surface`'s surface part (:func:`_surface_rows`) for batch element ``b``: writes
    its rows of ``grad_values (B, N, 7)`` and, with ``collide``, adds the direct ``∂x'/∂x = I`` share to
    ``grad_centres``. Mirrors autograd's conventions at the kinks: no gradient through ``max(margin − v₀, 0)`` at
    0 or below, nor through the clamp of ``|g|²`` at or below ``eps²``. A particle whose probes were not evaluated
    (``v₀ >= within``) has a normal that is identically 0: its probes get exactly 0 (not ``±a/(eps·2·step)``,
    which would cancel in the evaluate adjoint only to round-off of a ~1e9 factor)."""
    width = 2.0 * step
    for n in range(values.shape[1]):
        nx, ny, nz, length, clamped = _unit_normal(values, b, n, width, within, eps)
        if collide:
            px = grad_positions[b, n, 0]
            py = grad_positions[b, n, 1]
            pz = grad_positions[b, n, 2]
            grad_centres[b, n, 0] += px
            grad_centres[b, n, 1] += py
            grad_centres[b, n, 2] += pz
            depth = margin - values[b, n, 0]
            if depth > 0.0:
                g0 = -(px * nx + py * ny + pz * nz)
                ax = depth * px
                ay = depth * py
                az = depth * pz
            else:
                g0 = 0.0
                ax = 0.0
                ay = 0.0
                az = 0.0
        else:
            g0 = grad_distance[b, n, 0]
            ax = grad_normal[b, n, 0]
            ay = grad_normal[b, n, 1]
            az = grad_normal[b, n, 2]
        if not clamped:  # d(g/|g|)/dg = (I − n nᵀ)/|g|
            along = ax * nx + ay * ny + az * nz
            ax -= along * nx
            ay -= along * ny
            az -= along * nz
        if values[b, n, 0] >= within:
            ax = 0.0
            ay = 0.0
            az = 0.0
        ax /= length * width
        ay /= length * width
        az /= length * width
        grad_values[b, n, 0] = g0
        grad_values[b, n, 1] = -ax
        grad_values[b, n, 2] = ax
        grad_values[b, n, 3] = -ay
        grad_values[b, n, 4] = ay
        grad_values[b, n, 5] = -az
        grad_values[b, n, 6] = az


@numba.njit(cache=True, parallel=True)
def surface_adjoint(values, step, eps, within, margin, collide, grad_distance, grad_normal, grad_positions,
                    grad_values, centres, offsets, translation, index, grad_world, grad_local, grad_centres,
                    grad_translation, grad_matrix):
    """Adjoint of :func:`evaluate_surface`: from the gradients of the distance ``(B, N, 1)`` and normal ``(B, N, 3)``,
    or with ``collide`` of the pushed-out positions ``(B, N, 3)`` (the others are then unread), accumulates into
    ``grad_centres (B, N, 3)``, ``grad_translation (B, M, 3)`` and ``grad_matrix (B, M, 3, 3)`` (zero on entry);
    ``grad_values (B, N, 7)`` is scratch. The surface part (:func:`_surface_backward_one`), then the evaluation's
    (:func:`_backward_one`), each batch element on a thread of its own (every element writes its own rows: the
    same sums as one thread)."""
    for b in numba.prange(values.shape[0]):
        _surface_backward_one(b, values, step, eps, within, margin, collide, grad_distance, grad_normal,
                              grad_positions, grad_values, grad_centres)
        _backward_one(b, grad_values, centres, offsets, within, values, translation, index, grad_world, grad_local,
                      grad_centres, grad_translation, grad_matrix)


@numba.njit(cache=True, inline="always")
def _rotation_angle(matrix0, matrix1, b, m):
    """The angle [rad] of ``R₁ R₀ᵀ`` (object ``m`` of element ``b``), rounded outward: a bound, never below."""
    trace = 0.0
    for i in range(3):
        for j in range(3):
            trace += matrix1[b, m, i, j] * matrix0[b, m, i, j]  # trace(R₁ R₀ᵀ)
    cosine = min(max(0.5 * (trace - 1.0), -1.0), 1.0)
    return math.acos(cosine) * (1.0 + 1e-6) + 1e-9


@numba.njit(cache=True, inline="always")
def _motion(points, translation, b, n, shift, angle):
    """The most any object's frame moves at point ``n`` of element ``b``: ``max_m shift_m + θ_m·|x − t_m|`` [m]
    (translation by ``shift``, rotation by ``angle`` about ``t``)."""
    motion = 0.0
    for m in range(shift.shape[0]):
        rx = points[b, n, 0] - translation[b, m, 0]
        ry = points[b, n, 1] - translation[b, m, 1]
        rz = points[b, n, 2] - translation[b, m, 2]
        move = shift[m] + angle[m] * math.sqrt(rx * rx + ry * ry + rz * rz)
        if move > motion:
            motion = move
    return motion


@numba.njit(cache=True)
def may_touch(values, start, end, translation0, matrix0, translation1, matrix1, threshold, active):
    """Which particles the sweep from ``start`` to ``end (B, N, 3)`` [m] may bring within ``threshold`` [m] of an
    object, into ``active (B, N)``.

    ``values (B, N, 1)`` is the scene SDF at ``start`` with the objects at their start poses. Every object's
    SDF is 1-Lipschitz in its own frame, and a point on the segment, seen from an object interpolated between
    its poses (translation linear, rotation along the geodesic from ``matrix0`` to ``matrix1``, of angle θ),
    moves in that frame by at most ``|end − start| + |t₁ − t₀| + θ·|start − t₀|``; so a particle whose start
    value minus the largest such move exceeds ``threshold`` stays beyond it at every sub-step.
    """
    batch, count, _ = start.shape
    objects = translation0.shape[1]
    angle = np.empty(objects)
    shift = np.empty(objects)
    for b in range(batch):
        for m in range(objects):
            angle[m] = _rotation_angle(matrix0, matrix1, b, m)
            dx = translation1[b, m, 0] - translation0[b, m, 0]
            dy = translation1[b, m, 1] - translation0[b, m, 1]
            dz = translation1[b, m, 2] - translation0[b, m, 2]
            shift[m] = math.sqrt(dx * dx + dy * dy + dz * dz)
        for n in range(count):
            tx = end[b, n, 0] - start[b, n, 0]
            ty = end[b, n, 1] - start[b, n, 1]
            tz = end[b, n, 2] - start[b, n, 2]
            travel = math.sqrt(tx * tx + ty * ty + tz * tz)
            motion = _motion(start, translation0, b, n, shift, angle)
            active[b, n] = values[b, n, 0] - travel - motion <= threshold


@numba.njit(cache=True, parallel=True)
def may_touch_after(distance, displacement, threshold, active):
    """``active[i] = distance[i] − |displacement[i]| <= threshold``: whether a particle at scene-SDF value
    ``distance (P,)`` [m] may come within ``threshold`` [m] of an object when it moves by ``displacement
    (P, D)`` [m] (the SDF is 1-Lipschitz). The particles are shared between the threads."""
    for i in numba.prange(distance.shape[0]):
        total = 0.0
        for c in range(displacement.shape[1]):
            total += displacement[i, c] * displacement[i, c]
        active[i] = distance[i] - math.sqrt(total) <= threshold


@numba.njit(cache=True, parallel=True)
def sweep(current, move, offsets, margin, translations, matrices, kinds, params, spheres, starts, edges, surface,
          ring, step, eps, active, skip_beyond, chunks, values, index, pushed, visited, evaluations):
    """``S`` sub-steps ``x ← push(x + move)`` of the collision sweep in one call, forward only: ``current (B, N, 3)``
    [m] is moved in place; ``translations (S, B, M, 3)`` and ``matrices (S, B, M, 3, 3)`` are the objects' poses at
    the sub-steps. Bit for bit ``S`` calls of :func:`evaluate_surface` in push mode (``within =
    margin``) — and faster: every element's particles stay in one thread's cache for all sub-steps, and a particle
    is evaluated only where it may be within ``skip_beyond`` [m] of an object.

    That bound is kept per particle: its scene SDF when last evaluated (unless pushed), less, at every sub-step
    since, its move and the objects' motion at it (``|Δt| + θ·|x − t|``, θ the rotation's angle; every SDF here is
    1-Lipschitz, as :func:`may_touch` uses). A particle beyond the bound is not pushed, which the push gives it
    anyway. ``skip_beyond = +inf`` evaluates every ``active`` particle at every sub-step. ``active (B, N)`` bool
    (or empty: all) as in :func:`evaluate`; ``values``, ``index`` ``(B, N, 7)``, ``pushed (B, N, 3)`` and
    ``visited (B, N)`` are scratch; ``evaluations (B · chunks,)`` gets how many particle sub-steps each job
    evaluated.
    """
    reach = _reach(offsets)
    substeps = translations.shape[0]
    batch, count = current.shape[0], current.shape[1]
    objects = kinds.shape[0]
    width = 2.0 * step
    unused = np.empty((0, 0, 0, 3), dtype=current.dtype)
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        # a lower bound of each particle's scene SDF at its position and pose
        bound = np.full(np.int64(hi - lo), -np.inf)
        travel = np.empty(np.int64(hi - lo))
        for n in range(lo, hi):
            travel[n - lo] = math.sqrt(move[b, n, 0] ** 2 + move[b, n, 1] ** 2 + move[b, n, 2] ** 2)
        shift = np.empty(objects)
        angle = np.empty(objects)
        done = 0
        for k in range(substeps):
            previous = translations[k - 1 if k > 0 else 0]  # the poses the bound was last moved to (a view, once)
            if k > 0:
                for m in range(objects):
                    dx = translations[k, b, m, 0] - translations[k - 1, b, m, 0]
                    dy = translations[k, b, m, 1] - translations[k - 1, b, m, 1]
                    dz = translations[k, b, m, 2] - translations[k - 1, b, m, 2]
                    shift[m] = math.sqrt(dx * dx + dy * dy + dz * dz) * (1.0 + 1e-6)
                    angle[m] = _rotation_angle(matrices[k - 1], matrices[k], b, m)
            for n in range(lo, hi):
                if active.shape[0] > 0 and not active[b, n]:
                    visited[b, n] = False
                elif bound[n - lo] > -np.inf:
                    bound[n - lo] -= travel[n - lo] + _motion(current, previous, b, n, shift, angle)
                    visited[b, n] = bound[n - lo] <= skip_beyond
                else:
                    visited[b, n] = True
                for c in range(3):
                    current[b, n, c] += move[b, n, c]  # the dtype's rounding, as the per-sub-step path's add
            _evaluate_one(b, lo, hi, current, offsets, margin, translations[k], matrices[k], kinds, params, spheres,
                          starts, edges, surface, ring, reach, values, index, unused, unused, False, visited, False)
            for n in range(lo, hi):
                if not visited[b, n]:
                    continue
                done += 1
                touched = _push(values, current, b, n, width, eps, margin, margin, pushed)
                bound[n - lo] = -np.inf if touched else values[b, n, 0]
                for c in range(3):
                    current[b, n, c] = pushed[b, n, c]
        evaluations[job] = done


@numba.njit(cache=True, parallel=True)
def sweep_recorded(current, move, offsets, margin, translations, matrices, kinds, params, spheres, starts, edges,
                   surface, ring, step, eps, active, chunks, centres, values, index, grad_world, grad_local):
    """The differentiable sweep's forward in one call: ``S`` sub-steps ``x ← push(x + move)`` of ``current (B, N, 3)``
    [m] (moved in place), every ``active`` particle (as in :func:`evaluate`) evaluated at every sub-step with its
    gradients, and kept for the backward: each sub-step's input positions ``centres (S, B, N, 3)``, samples
    ``values`` and nearest objects ``index (S, B, N, 7)``, world and local gradients ``(S, B, N, 7, 3)`` (what
    :func:`evaluate_surface` writes of them). Bit for bit the arrays and positions of ``S`` :func:`evaluate_surface`
    calls in push mode (``within = margin``), one after the other; each element's particles stay in one thread for
    all sub-steps."""
    reach = _reach(offsets)
    substeps = translations.shape[0]
    batch, count = current.shape[0], current.shape[1]
    for job in numba.prange(batch * chunks):
        b = job // chunks
        part = job % chunks
        lo = np.uint64(count * part // chunks)  # unsigned, as in evaluate
        hi = np.uint64(count * (part + 1) // chunks)
        for k in range(substeps):
            for n in range(lo, hi):
                for c in range(3):
                    centres[k, b, n, c] = current[b, n, c] + move[b, n, c]  # the dtype's rounding, as the tensor add
            _evaluate_one(b, lo, hi, centres[k], offsets, margin, translations[k], matrices[k], kinds, params, spheres,
                          starts, edges, surface, ring, reach, values[k], index[k], grad_world[k], grad_local[k],
                          run_time(True, offsets), active, run_time(False, offsets))
            # push mode writes only the positions (distance and normal are scratch there: current stands in)
            _surface_rows(values[k], centres[k], b, lo, hi, step, eps, margin, margin, True, current, current, current)


@numba.njit(cache=True, parallel=True)
def sweep_adjoint(grad, centres, offsets, translations, values, index, grad_world, grad_local, step, eps, margin,
                  scratch, grad_values, grad_step, grad_translations, grad_matrices):
    """Adjoint of :func:`sweep_recorded` in one call, from the arrays it kept: the ``S`` sub-steps' adjoints (each
    :func:`surface_adjoint`'s in push mode, ``within = margin``) in reverse order.

    ``grad (B, N, 3)`` holds the gradient of the sweep's output on entry and that of its start on return;
    ``scratch (B, N, 3)`` and ``grad_values (B, N, 7)`` are scratch; ``grad_step (B, N, 3)`` gets the gradient of
    the move (the sum over the sub-steps of their inputs' gradients, the last sub-step first, as autograd adds
    them), ``grad_translations (S, B, M, 3)`` and ``grad_matrices (S, B, M, 3, 3)`` (zero on entry) those of the
    poses. Each batch element on a thread of its own: the sums of :func:`surface_adjoint` sub-step by sub-step,
    bit for bit."""
    substeps = centres.shape[0]
    count = centres.shape[2]
    collide = run_time(True, offsets)  # a run-time flag: surface_adjoint's version of _surface_backward_one
    for b in numba.prange(centres.shape[1]):
        for j in range(substeps):
            k = substeps - 1 - j
            source = grad if j % 2 == 0 else scratch
            target = scratch if j % 2 == 0 else grad
            for n in range(count):
                for c in range(3):
                    target[b, n, c] = 0.0
            _surface_backward_one(b, values[k], step, eps, margin, margin, collide, source, source, source,
                                  grad_values, target)
            _backward_one(b, grad_values, centres[k], offsets, margin, values[k], translations[k], index[k],
                          grad_world[k], grad_local[k], target, grad_translations[k], grad_matrices[k])
            for n in range(count):
                for c in range(3):
                    grad_step[b, n, c] = target[b, n, c] if j == 0 else grad_step[b, n, c] + target[b, n, c]
        if substeps % 2 == 1:  # the start's gradient is in scratch
            for n in range(count):
                for c in range(3):
                    grad[b, n, c] = scratch[b, n, c]


# Serial twins of the forward-only kernels, for a call of one job (one batch element in one chunk: an env's B = 1
# step). A parallel kernel's loop is compiled apart, with a thread-pool wrapper: ~3–5 s of a cold first step per
# kernel, which one job does not need.
evaluate_values_serial = compiled_twin(evaluate_values, "_serial")
surface_values_serial = compiled_twin(surface_values, "_serial")
lone_surface_values_serial = compiled_twin(lone_surface_values, "_serial")
sweep_serial = compiled_twin(sweep, "_serial")
