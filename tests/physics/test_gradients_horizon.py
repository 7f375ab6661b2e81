"""Gradients through 10-step rollouts: finite-difference agreement and checkpointed == plain (float64)."""

from __future__ import annotations

import torch

from spnets_gym.physics.pbf import FluidParams, SPNet, SPNetConfig

DTYPE = torch.float64
STEPS = 10


def blob():
    """64 jittered particles with random velocities in free space (smooth: no walls)."""
    gen = torch.Generator().manual_seed(0)
    axes = torch.arange(4, dtype=DTYPE) * 0.05
    p = torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(1, -1, 3)
    p = p + 0.005 * torch.rand(p.shape, generator=gen, dtype=DTYPE)
    v = 0.3 * torch.randn(p.shape, generator=gen, dtype=DTYPE)
    w = torch.randn(p.shape, generator=gen, dtype=DTYPE)
    return p, v, w, gen


def test_directional_derivative_matches_central_difference_over_10_steps() -> None:
    """∇L·u w.r.t. (λ_ω, λ_c, λ_v, v₀) agrees with a central difference to 1e-2 relative after 10 steps."""
    net = SPNet(SPNetConfig(), FluidParams(pressure=4.0, cohesion=0.1, viscosity=60.0, dtype=DTYPE))
    p, v, w, gen = blob()
    params = [net.params.pressure, net.params.cohesion, net.params.viscosity]
    base = [q.detach().clone() for q in params]
    u_lam = torch.randn(3, generator=gen, dtype=DTYPE) * torch.stack(base) * 0.1
    u_vel = 0.1 * torch.randn(v.shape, generator=gen, dtype=DTYPE)

    def loss(vel):
        traj_p, traj_v = net.rollout(p, vel, STEPS)
        return (w * traj_p[-1]).sum() + (w * traj_v[-1]).sum()

    v0 = v.clone().requires_grad_(True)
    grads = torch.autograd.grad(loss(v0), params + [v0])
    analytic = float(sum(g * d for g, d in zip(grads[:3], u_lam)) + (grads[3] * u_vel).sum())
    eps = 1e-6
    values = []
    with torch.no_grad():
        for sign in (1.0, -1.0):
            for q, b, d in zip(params, base, u_lam):
                q.copy_(b + sign * eps * d)
            values.append(float(loss(v + sign * eps * u_vel)))
        for q, b in zip(params, base):
            q.copy_(b)
    numeric = (values[0] - values[1]) / (2 * eps)
    assert abs(analytic) > 1e-3
    assert abs(analytic - numeric) <= 1e-2 * abs(numeric)


def test_checkpointed_equals_plain_over_10_steps_in_a_box() -> None:
    """Per-step checkpointing reproduces the plain gradient to 1e-12 through 10 steps with wall contacts."""
    from spnets_gym.physics.sdf import BoxSDF

    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE), sdfs=[BoxSDF([0.2, 0.3, 0.2], inside_out=True)])
    translation = torch.tensor([[[0.2, 0.3, 0.2]]], dtype=DTYPE)
    rotation = torch.tensor([1.0, 0, 0, 0], dtype=DTYPE).reshape(1, 1, 4)
    p, v, w, _ = blob()
    p = p + 0.02

    def gradient(checkpoint: bool) -> torch.Tensor:
        p0 = p.clone().requires_grad_(True)
        traj_p, traj_v = net.rollout(p0, v, STEPS, poses=lambda t: (translation, rotation), checkpoint=checkpoint)
        value = (w * traj_p[-1]).sum() + traj_v[-1].square().sum()
        grads = torch.autograd.grad(value, [p0, net.params.pressure, net.params.viscosity, net.params.cohesion])
        return torch.cat([g.reshape(-1) for g in grads])

    plain, checkpointed = gradient(False), gradient(True)
    assert torch.isfinite(plain).all()
    torch.testing.assert_close(checkpointed, plain, rtol=1e-12, atol=1e-12)
