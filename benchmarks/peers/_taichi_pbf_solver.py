"""Taichi kernels for the peer PBF solver (imported lazily by ``taichi_pbf``).

This module imports ``taichi`` at top level on purpose: Taichi compiles
kernels from source and needs ``ti`` among the module globals. Do not import
it directly; use :func:`benchmarks.peers.taichi_pbf.time_taichi_pbf`.
"""

from __future__ import annotations

import math

import numpy as np
import taichi as ti


@ti.data_oriented
class TaichiPBF:
    """Standard Macklin & Müller (2013) Position Based Fluids, 3-D, Taichi.

    Structure follows Taichi's own ``pbf2d.py`` example: a uniform grid
    (cell size ``h``) is rebuilt once per step at the predicted positions,
    each particle stores a fixed-size neighbour list, and the density
    constraint is solved with Jacobi iterations (λ with ε relaxation, optional
    tensile-instability term s_corr), clamping to the box after each
    iteration. Optional XSPH viscosity. Unit particle mass; the spiky kernel
    is used both for the density estimate and its gradient. ``unilateral``
    clamps the constraint to C = max(ρ/ρ0 − 1, 0).
    """

    def __init__(
        self,
        x0: np.ndarray,
        box: tuple[float, float, float],
        *,
        h: float,
        rest_density: float,
        epsilon: float,
        dt: float = 1.0 / 60.0,
        gravity: float = -9.8,
        iterations: int = 3,
        margin: float = 0.0,
        scorr_k: float = 0.0,
        scorr_dq: float = 0.3,
        scorr_n: int = 4,
        xsph_c: float = 0.0,
        unilateral: bool = True,
        max_neighbors: int = 64,
        max_per_cell: int = 64,
    ) -> None:
        n = int(x0.shape[0])
        self.n = n
        self.h = float(h)
        self.inv_h = 1.0 / float(h)
        self.dt = float(dt)
        self.gravity = float(gravity)
        self.iterations = int(iterations)
        self.rho0 = float(rest_density)
        self.inv_rho0 = 1.0 / float(rest_density)
        self.epsilon = float(epsilon)
        self.scorr_k = float(scorr_k)
        self.scorr_n = int(scorr_n)
        self.xsph_c = float(xsph_c)
        self.unilateral = bool(unilateral)
        self.max_nb = int(max_neighbors)
        self.max_pc = int(max_per_cell)
        # kernel constants (3-D spiky)
        self.spiky_w = 15.0 / (math.pi * h**6)
        self.spiky_g = -45.0 / (math.pi * h**6)
        self.w_zero = self.spiky_w * h**3
        self.w_dq = self.spiky_w * (h - scorr_dq * h) ** 3
        self.lo = (float(margin),) * 3
        self.hi = tuple(float(b) - float(margin) for b in box)
        self.jitter = 1e-3 * float(h)
        g = [max(1, int(math.ceil(b / h))) for b in box]
        self.grid = tuple(g)

        fb = ti.FieldsBuilder()
        self.x = ti.Vector.field(3, ti.f32)
        self.p = ti.Vector.field(3, ti.f32)
        self.v = ti.Vector.field(3, ti.f32)
        self.dp = ti.Vector.field(3, ti.f32)
        self.lam = ti.field(ti.f32)
        self.rho = ti.field(ti.f32)
        self.nb_count = ti.field(ti.i32)
        self.nb = ti.field(ti.i32)
        self.cell_count = ti.field(ti.i32)
        self.cell_particles = ti.field(ti.i32)
        fb.dense(ti.i, n).place(self.x, self.p, self.v, self.dp, self.lam, self.rho, self.nb_count)
        fb.dense(ti.i, n).dense(ti.j, self.max_nb).place(self.nb)
        fb.dense(ti.ijk, self.grid).place(self.cell_count)
        fb.dense(ti.ijk, self.grid).dense(ti.l, self.max_pc).place(self.cell_particles)
        self._tree = fb.finalize()

        self.x.from_numpy(x0.astype(np.float32))
        self.p.from_numpy(x0.astype(np.float32))
        self.v.fill(0.0)

    def destroy(self) -> None:
        if self._tree is not None:
            self._tree.destroy()
            self._tree = None

    # ---------------------------------------------------------------- kernels
    @ti.func
    def w_spiky(self, r):
        out = 0.0
        if r < self.h:
            d = self.h - r
            out = self.spiky_w * d * d * d
        return out

    @ti.func
    def grad_spiky(self, rij):
        out = ti.Vector([0.0, 0.0, 0.0])
        r = rij.norm()
        if r > 1e-9 and r < self.h:
            d = self.h - r
            out = (self.spiky_g * d * d / r) * rij
        return out

    @ti.func
    def cell_of(self, pos):
        c = ti.cast(ti.floor(pos * self.inv_h), ti.i32)
        return ti.max(ti.min(c, ti.Vector(self.grid) - 1), 0)

    @ti.func
    def clamp_box(self, pos):
        # As in Taichi's pbf2d example: a clamped coordinate gets a tiny random
        # offset so particles pushed into the same wall/corner never coincide
        # exactly (the spiky gradient vanishes at r = 0 and they would stick).
        out = pos
        for d in ti.static(range(3)):
            if pos[d] < self.lo[d]:
                out[d] = self.lo[d] + self.jitter * ti.random()
            elif pos[d] > self.hi[d]:
                out[d] = self.hi[d] - self.jitter * ti.random()
        return out

    @ti.kernel
    def predict(self):
        for i in self.p:
            v = self.v[i]
            v[1] += self.gravity * self.dt
            self.v[i] = v
            self.p[i] = self.clamp_box(self.x[i] + v * self.dt)

    @ti.kernel
    def build_grid(self):
        for c in ti.grouped(self.cell_count):
            self.cell_count[c] = 0
        for i in self.p:
            c = self.cell_of(self.p[i])
            slot = ti.atomic_add(self.cell_count[c], 1)
            if slot < self.max_pc:
                self.cell_particles[c, slot] = i

    @ti.kernel
    def find_neighbors(self):
        for i in self.p:
            pi = self.p[i]
            ci = self.cell_of(pi)
            k = 0
            for off in ti.static(ti.grouped(ti.ndrange((-1, 2), (-1, 2), (-1, 2)))):
                c = ci + off
                if (c[0] >= 0 and c[0] < self.grid[0] and c[1] >= 0 and c[1] < self.grid[1]
                        and c[2] >= 0 and c[2] < self.grid[2]):
                    cnt = ti.min(self.cell_count[c], self.max_pc)
                    for s in range(cnt):
                        j = self.cell_particles[c, s]
                        if j != i and k < self.max_nb and (pi - self.p[j]).norm_sqr() < self.h * self.h:
                            self.nb[i, k] = j
                            k += 1
            self.nb_count[i] = k

    @ti.kernel
    def compute_lambda(self):
        for i in self.p:
            pi = self.p[i]
            rho = self.w_zero
            grad_i = ti.Vector([0.0, 0.0, 0.0])
            sum_sq = 0.0
            for k in range(self.nb_count[i]):
                j = self.nb[i, k]
                rij = pi - self.p[j]
                rho += self.w_spiky(rij.norm())
                g = self.grad_spiky(rij) * self.inv_rho0
                grad_i += g
                sum_sq += g.dot(g)
            sum_sq += grad_i.dot(grad_i)
            self.rho[i] = rho
            c = rho * self.inv_rho0 - 1.0
            if ti.static(self.unilateral):
                c = ti.max(c, 0.0)
            self.lam[i] = -c / (sum_sq + self.epsilon)

    @ti.kernel
    def compute_delta(self):
        for i in self.p:
            pi = self.p[i]
            li = self.lam[i]
            d = ti.Vector([0.0, 0.0, 0.0])
            for k in range(self.nb_count[i]):
                j = self.nb[i, k]
                rij = pi - self.p[j]
                s = 0.0
                if ti.static(self.scorr_k > 0.0):
                    s = -self.scorr_k * (self.w_spiky(rij.norm()) / self.w_dq) ** self.scorr_n
                d += (li + self.lam[j] + s) * self.grad_spiky(rij)
            self.dp[i] = d * self.inv_rho0

    @ti.kernel
    def apply_delta(self):
        for i in self.p:
            self.p[i] = self.clamp_box(self.p[i] + self.dp[i])

    @ti.kernel
    def update_velocity(self):
        for i in self.p:
            self.v[i] = (self.p[i] - self.x[i]) / self.dt

    @ti.kernel
    def xsph(self):
        # v_i += c * sum_j (m_j / rho0) (v_j - v_i) W_ij ; result staged in dp
        for i in self.p:
            pi = self.p[i]
            vi = self.v[i]
            acc = ti.Vector([0.0, 0.0, 0.0])
            for k in range(self.nb_count[i]):
                j = self.nb[i, k]
                acc += (self.v[j] - vi) * self.w_spiky((pi - self.p[j]).norm())
            self.dp[i] = vi + self.xsph_c * self.inv_rho0 * acc
        for i in self.p:
            self.v[i] = self.dp[i]

    @ti.kernel
    def commit(self):
        for i in self.p:
            self.x[i] = self.p[i]

    @ti.kernel
    def density_only(self):
        for i in self.p:
            pi = self.p[i]
            rho = self.w_zero
            for k in range(self.nb_count[i]):
                rho += self.w_spiky((pi - self.p[self.nb[i, k]]).norm())
            self.rho[i] = rho

    # ---------------------------------------------------------------- driver
    def step(self) -> None:
        self.predict()
        self.build_grid()
        self.find_neighbors()
        for _ in range(self.iterations):
            self.compute_lambda()
            self.compute_delta()
            self.apply_delta()
        self.update_velocity()
        if self.xsph_c > 0.0:
            self.xsph()
        self.commit()

    def densities(self) -> np.ndarray:
        """ρ at the current positions (grid rebuilt there; not part of a step)."""
        self.p.copy_from(self.x)
        self.build_grid()
        self.find_neighbors()
        self.density_only()
        return self.rho.to_numpy()

    def positions(self) -> np.ndarray:
        return self.x.to_numpy()

    def max_neighbor_count(self) -> int:
        return int(self.nb_count.to_numpy().max())

    def max_cell_count(self) -> int:
        return int(self.cell_count.to_numpy().max())
