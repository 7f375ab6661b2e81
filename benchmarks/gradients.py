#!/usr/bin/env python
"""Gradients over horizons: norm, finite-difference agreement, checkpointed == plain (float64).

For T ∈ ``--horizons`` steps, loss ``L = Σ w·p_T + Σ u·v_T`` (fixed random weights) of:

* ``free_blob`` (smooth): 125 particles (5³ lattice, spacing 5 cm, jittered, random 0.3 m/s velocities)
  in free space with gravity, all of pressure, cohesion and viscosity on, no objects;
* ``jittered_block`` (wall contacts): the 512-particle block of ``benchmarks/cases.py`` with its lattice
  jittered by ±5 % of the spacing, so that no pair sits exactly at the kernel radius;
* ``settling_block`` (degenerate): the same block on its exact lattice — pairs at exactly ``h = 2 × spacing``
  make the neighbour counts (the relaxation divides by them) jump under any ε-perturbation.

Parameters θ = (λ_ω, λ_c, λ_v) and the initial velocities. Reported per T: ``|∂L/∂θ|`` (the λ part and
the velocity part), the directional derivative ``∇L·u`` along a random unit direction u (λ's scaled by
their values) against the central difference ``(L(θ+εu) − L(θ−εu)) / 2ε`` (ε = ``--eps``), their relative
difference, and the largest relative difference between checkpointed and plain gradients.

Writes ``results/gradients.json`` and ``results/gradients.md``.

    python benchmarks/gradients.py                       # T = 1 2 5 10 20 50 (~3 min)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, markdown_table, set_threads, write_results  # noqa: E402


def make_case(name: str):
    """``(net, positions, velocities, poses)`` in float64."""
    import torch

    from benchmarks.cases import block_lattice, make_world
    from spnets_gym.physics import FluidParams, SPNet, SPNetConfig

    dtype = torch.float64
    if name == "free_blob":
        gen = torch.Generator().manual_seed(0)
        net = SPNet(SPNetConfig(), FluidParams(pressure=4.0, cohesion=0.1, viscosity=60.0, dtype=dtype))
        p = block_lattice((5, 5, 5), 0.05, (0.0, 0.0, 0.0), dtype=dtype)
        p = p + 0.005 * torch.rand(p.shape, generator=gen, dtype=dtype)
        v = 0.3 * torch.randn(p.shape, generator=gen, dtype=dtype)
        return net, p, v, None
    world = make_world("settling_block" if name == "jittered_block" else name, dtype=dtype)
    pose = world.poses_of(world.state)
    p, v = world.state
    if name == "jittered_block":
        gen = torch.Generator().manual_seed(0)
        p = p + 0.05 * world.spacing * (2.0 * torch.rand(p.shape, generator=gen, dtype=dtype) - 1.0)
    return world.net, p, v, (lambda t: pose)


def loss_fn(net, p0, v0, steps, poses, weights, checkpoint=False):
    import torch

    traj_p, traj_v = net.rollout(p0, v0, steps, poses=poses, checkpoint=checkpoint)
    return (weights[0] * traj_p[-1]).sum() + (weights[1] * traj_v[-1]).sum() + 0.0 * torch.zeros(())


def measure(name: str, steps: int, eps: float) -> dict:
    import torch

    net, p0, v0, poses = make_case(name)
    gen = torch.Generator().manual_seed(1)
    weights = (torch.randn(p0.shape, generator=gen, dtype=p0.dtype), torch.randn(p0.shape, generator=gen, dtype=p0.dtype))
    params = [net.params.pressure, net.params.cohesion, net.params.viscosity]
    base = torch.stack([q.detach().clone() for q in params])
    u_lam = torch.randn(3, generator=gen, dtype=p0.dtype) * base
    u_vel = torch.randn(v0.shape, generator=gen, dtype=p0.dtype)
    norm = torch.sqrt(u_lam.square().sum() + u_vel.square().sum())
    u_lam, u_vel = u_lam / norm, u_vel / norm

    def gradient(checkpoint: bool):
        vel = v0.clone().requires_grad_(True)
        started = time.perf_counter()
        loss = loss_fn(net, p0, vel, steps, poses, weights, checkpoint)
        grads = torch.autograd.grad(loss, params + [vel])
        return torch.stack(grads[:3]), grads[3], time.perf_counter() - started

    g_lam, g_vel, plain_s = gradient(False)
    c_lam, c_vel, ckpt_s = gradient(True)
    plain = torch.cat([g_lam, g_vel.reshape(-1)])
    ckpt = torch.cat([c_lam, c_vel.reshape(-1)])
    ckpt_diff = float((plain - ckpt).abs().max() / plain.abs().max().clamp_min(1e-300))

    def value(sign: float) -> float:
        with torch.no_grad():
            for q, b, d in zip(params, base, u_lam):
                q.copy_(b + sign * eps * d)
            out = float(loss_fn(net, p0, v0 + sign * eps * u_vel, steps, poses, weights))
            for q, b in zip(params, base):
                q.copy_(b)
        return out

    fd = (value(1.0) - value(-1.0)) / (2 * eps)
    analytic = float((g_lam * u_lam).sum() + (g_vel * u_vel).sum())
    return {"case": name, "T": steps, "grad_norm_lambda": float(g_lam.norm()), "grad_norm_velocity": float(g_vel.norm()),
            "directional": analytic, "finite_difference": fd,
            "fd_rel_diff": abs(analytic - fd) / max(abs(fd), abs(analytic), 1e-300),
            "checkpoint_rel_diff": ckpt_diff, "plain_s": plain_s, "checkpoint_s": ckpt_s,
            "finite": bool(torch.isfinite(plain).all())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizons", nargs="+", type=int, default=[1, 2, 5, 10, 20, 50])
    parser.add_argument("--cases", nargs="+", default=["free_blob", "jittered_block", "settling_block"])
    parser.add_argument("--eps", type=float, default=1e-6)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()

    from tqdm.auto import tqdm

    set_threads(1)
    grid = [(c, t) for c in args.cases for t in args.horizons]
    records = [measure(c, t, args.eps) for c, t in tqdm(grid, desc="horizons", unit="run")]
    header = ["case", "T", "‖∂L/∂λ‖", "‖∂L/∂v₀‖", "∇L·u", "central FD", "rel. diff", "checkpoint vs plain",
              "s (plain / ckpt)"]
    table = markdown_table(header, [
        [r["case"], r["T"], f"{r['grad_norm_lambda']:.3g}", f"{r['grad_norm_velocity']:.3g}", f"{r['directional']:.6g}",
         f"{r['finite_difference']:.6g}", f"{r['fd_rel_diff']:.2e}", f"{r['checkpoint_rel_diff']:.1e}",
         f"{r['plain_s']:.1f} / {r['checkpoint_s']:.1f}"] for r in records])
    write_results(args.out / "gradients.json", {"args": {"horizons": args.horizons, "eps": args.eps}, "runs": records},
                  markdown=table + "\n", indent=1)
    print(table)
    print(f"wrote {args.out / 'gradients.json'}, gradients.md")


if __name__ == "__main__":
    main()
