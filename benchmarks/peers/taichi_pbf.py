"""Peer Position Based Fluids solver in Taichi (CPU backend) for timing comparisons.

A standard, non-differentiable Macklin & Müller (2013) PBF step written the way
Taichi's own ``pbf2d.py`` example is (uniform-grid neighbour search rebuilt once
per step at the predicted positions, fixed max neighbours, Jacobi density
constraint with λ/ε relaxation, optional s_corr and XSPH, box clamp), in 3-D.

Scene: a cube-ish block of ``round(N ** (1/3)) ** 3`` particles on a cubic
lattice of spacing ``h / 2`` resting on the floor of a box twice as wide (x, z)
and twice as tall (y) as the block; Δt = 1/60 s, gravity −9.8 m/s² on y.
Unit particle mass; the spiky kernel is used for the density and its
gradient; rest density is that kernel summed over the rest lattice, so an
interior rest particle has ρ/ρ0 = 1. By default the density constraint is
unilateral (C = max(ρ/ρ0 − 1, 0)); clamped wall coordinates get a tiny random
offset as in Taichi's example, so runs are not bit-reproducible across thread
counts.

Usage::

    python benchmarks/peers/taichi_pbf.py --sizes 1000 9000 --iterations 3

Taichi is an optional dependency (``pip install -e '.[bench]'``); it is
imported lazily by :func:`time_taichi_pbf`.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Any

import numpy as np

_INSTALL_HINT = (
    "taichi is required for the taichi PBF peer benchmark; "
    "install the bench extra: pip install -e '.[bench]'"
)

_TI_THREADS: int | None = None  # thread count ti.init was last called with


def _import_taichi():
    try:
        import taichi as ti  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - depends on environment
        raise ImportError(_INSTALL_HINT) from exc
    return ti


def _ensure_init(ti, threads: int) -> None:
    """ti.init once per process; re-init (after ti.reset) only if threads change."""
    global _TI_THREADS
    if _TI_THREADS == threads:
        return
    if _TI_THREADS is not None:
        ti.reset()
    ti.init(arch=ti.cpu, cpu_max_num_threads=int(threads), default_fp=ti.f32,
            log_level=ti.WARN, random_seed=0)
    _TI_THREADS = threads


def _solver_module():
    if __package__:
        from . import _taichi_pbf_solver as mod  # noqa: PLC0415
    else:  # run as a script: this directory is on sys.path
        import _taichi_pbf_solver as mod  # noqa: PLC0415
    return mod


def _spiky(r: np.ndarray, h: float) -> np.ndarray:
    return np.where(r < h, 15.0 / (math.pi * h**6) * np.clip(h - r, 0.0, None) ** 3, 0.0)


def rest_lattice_constants(h: float) -> tuple[float, float]:
    """(ρ0, Σ|∇C|²) of an interior particle of the spacing-h/2 cubic lattice."""
    s = 0.5 * h
    k = np.arange(-2, 3)
    d = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) * s
    r = np.linalg.norm(d, axis=1)
    rho0 = float(_spiky(r, h).sum())  # includes self term W(0)
    m = (r > 1e-12) & (r < h)
    gmag = 45.0 / (math.pi * h**6) * (h - r[m]) ** 2 / rho0
    return rho0, float((gmag**2).sum())  # |Σ_j ∇_i C|² = 0 by symmetry


def make_block_scene(particle_count: int, h: float) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Lattice block (spacing h/2) resting on the floor, centred in x/z, and the box size."""
    n_side = max(2, int(round(particle_count ** (1.0 / 3.0))))
    s = 0.5 * h
    length = n_side * s
    box = (2.0 * length, 2.0 * length, 2.0 * length)
    idx = np.stack(np.meshgrid(*(np.arange(n_side),) * 3, indexing="ij"), -1).reshape(-1, 3)
    x0 = (idx + 0.5) * s + np.array([0.5 * length, 0.0, 0.5 * length])
    return x0.astype(np.float64), box


def make_taichi_block(
    particle_count: int,
    *,
    iterations: int = 3,
    h: float = 0.1,
    threads: int = 2,
    relaxation: float = 0.1,
    scorr_k: float = 0.0,
    xsph_c: float = 0.0,
    unilateral: bool = True,
    max_neighbors: int = 64,
):
    """Taichi's PBF solver on the block scene of ``~particle_count`` particles; ``(solver, rest density, ti)``.

    ``relaxation`` sets ε = relaxation · Σ|∇C|² of a rest interior particle. ``unilateral`` clamps
    C_i = max(ρ_i/ρ0 − 1, 0) (as SPlisHSPlasH's PBF does); with the paper's bilateral constraint and no s_corr
    the free surface clusters badly at 3 iterations. Call ``solver.destroy()`` when done.
    """
    ti = _import_taichi()
    _ensure_init(ti, threads)
    mod = _solver_module()
    x0, box = make_block_scene(particle_count, h)
    rho0, grad_sq = rest_lattice_constants(h)
    solver = mod.TaichiPBF(
        x0, box, h=h, rest_density=rho0, epsilon=relaxation * grad_sq,
        dt=1.0 / 60.0, gravity=-9.8, iterations=iterations, margin=0.25 * h,
        scorr_k=scorr_k, xsph_c=xsph_c, unilateral=unilateral,
        max_neighbors=max_neighbors,
    )
    return solver, rho0, ti


def timed_step(solver, ti) -> float:
    """One synchronised forward step of ``solver``; its wall time [s]."""
    t0 = time.perf_counter()
    solver.step()
    ti.sync()
    return time.perf_counter() - t0


def time_taichi_pbf(
    particle_count: int,
    *,
    iterations: int = 3,
    steps: int = 20,
    warmup: int = 5,
    **options: Any,
) -> dict[str, Any]:
    """Median wall time of one Taichi PBF forward step (ms) for ~``particle_count`` particles.

    ``warmup`` steps (which include Taichi's JIT compilation) are run untimed,
    then ``steps`` steps are timed one by one with ``ti.sync()`` before each
    clock read. ``options`` go to :func:`make_taichi_block`. ``max_density_ratio`` is max ρ/ρ0 at the final
    positions (grid rebuilt there, outside the timed region); NaN if the state is not finite.
    """
    solver, rho0, ti = make_taichi_block(particle_count, iterations=iterations, **options)
    try:
        for _ in range(warmup):
            solver.step()
        ti.sync()
        times = [timed_step(solver, ti) for _ in range(steps)]
        pos = solver.positions()
        if np.isfinite(pos).all():
            ratio = float(solver.densities().max() / rho0)
        else:
            ratio = float("nan")
        count = int(pos.shape[0])
    finally:
        solver.destroy()
    return {
        "peer": "taichi",
        "particles": count,
        "iterations": int(iterations),
        "forward_ms": 1e3 * statistics.median(times) if times else float("nan"),
        "max_density_ratio": ratio,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 9000])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--h", type=float, default=0.1)
    ap.add_argument("--scorr-k", type=float, default=0.0)
    ap.add_argument("--xsph-c", type=float, default=0.0)
    args = ap.parse_args(argv)

    _import_taichi()  # taichi prints its banner on import; keep it above the table
    print(f"{'peer':<8}{'particles':>10}{'iters':>7}{'forward_ms':>12}{'max_rho/rho0':>14}")
    for n in args.sizes:
        r = time_taichi_pbf(n, iterations=args.iterations, h=args.h, steps=args.steps,
                            warmup=args.warmup, threads=args.threads,
                            scorr_k=args.scorr_k, xsph_c=args.xsph_c)
        print(f"{r['peer']:<8}{r['particles']:>10d}{r['iterations']:>7d}"
              f"{r['forward_ms']:>12.3f}{r['max_density_ratio']:>14.4f}", flush=True)


if __name__ == "__main__":
    main()
