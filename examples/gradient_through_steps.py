"""Backpropagate through T differentiable SPNet steps and check the gradient against finite differences.

    python examples/gradient_through_steps.py [--out runs/examples/gradient_through_steps] [--steps 5]

A 4 × 4 × 4 block of liquid falls in a closed box for ``--steps`` PBF steps (the core :class:`SPNet`, no
scene, no Gymnasium). The loss is a scalar of the final state; autograd gives its derivative with respect to
the viscosity λ_v, the cohesion λ_c and the initial velocities (along one random direction u), and each is
compared with a central finite difference. Everything runs in float64, where the two agree to many digits.
Prints a table and writes it to ``gradients.json`` in ``--out``.

The same works on a scene: ``states = scene.rollout(state, controls)`` with ``controls`` ``(T, B, C)``
``requires_grad=True`` and ``make_scene(..., dtype=torch.float64)`` (README, "Scenes").
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from spnets_gym.physics import BoxSDF, FluidParams, SPNet, SPNetConfig


def final_loss(net: SPNet, start: torch.Tensor, velocity: torch.Tensor, steps: int) -> torch.Tensor:
    """Roll ``steps`` steps from ``start`` (B, N, 3) [m] with velocities (B, N, 3) [m/s]; a scalar of the end state."""
    translation = torch.tensor([[[0.25, 0.25, 0.25]]], dtype=torch.float64)  # (B, M, 3) [m]: the box's centre
    rotation = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=torch.float64)   # (B, M, 4) quaternion (w, x, y, z)
    positions, velocities = start, velocity
    for _ in range(steps):
        positions, velocities = net(positions, velocities, translation, rotation)
    # Mean height plus the horizontal spread of the liquid [m]: smooth in every input.
    return positions[..., 1].mean() + positions[..., 0].std() + positions[..., 2].std()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/examples/gradient_through_steps"))
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--eps", type=float, default=1e-6, help="finite-difference step (relative)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # A closed 0.5 m box (inside_out: the liquid lives inside) and the default kernel radius h = 0.1 m with
    # particles 0.05 m apart. Everything in float64 for the check (float32 is the default elsewhere).
    box = BoxSDF([0.25, 0.25, 0.25], inside_out=True)
    net = SPNet(SPNetConfig(iterations=3), FluidParams(cohesion=0.1, viscosity=30.0), sdfs=[box]).double()
    axis = 0.15 + 0.05 * torch.arange(4, dtype=torch.float64)
    start = torch.stack(torch.meshgrid(axis, axis - 0.05, axis, indexing="ij"), dim=-1).reshape(1, -1, 3)  # (1, 64, 3)
    start = start + 0.002 * torch.rand(start.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    velocity = torch.zeros_like(start)
    direction = torch.randn(start.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

    # Autograd: one backward pass through all steps gives every derivative at once.
    velocity.requires_grad_(True)
    loss = final_loss(net, start, velocity, args.steps)
    loss.backward()
    analytic = {"viscosity": float(net.params.viscosity.grad), "cohesion": float(net.params.cohesion.grad),
                "velocity.u": float((velocity.grad * direction).sum())}

    # Central finite differences of the same loss, one input at a time (no gradient needed here).
    def perturbed(name: str, delta: float) -> float:
        with torch.no_grad():
            if name == "velocity.u":
                return float(final_loss(net, start, velocity.detach() + delta * direction, args.steps))
            parameter = getattr(net.params, name)
            parameter += delta
            value = float(final_loss(net, start, velocity.detach(), args.steps))
            parameter -= delta
            return value

    rows = []
    loss = float(loss.detach())
    print(f"loss after {args.steps} steps of {start.shape[1]} particles: {loss:.6f} m")
    print(f"{'input':>12} {'autograd':>16} {'finite diff.':>16} {'rel. error':>10}")
    for name, grad in analytic.items():
        # The step is relative to the input's size (λ_v = 30 needs a larger one than a unit direction).
        size = 1.0 if name == "velocity.u" else max(1.0, abs(net.params.as_dict()[name]))
        delta = args.eps * size
        numeric = (perturbed(name, delta) - perturbed(name, -delta)) / (2.0 * delta)
        error = abs(grad - numeric) / max(abs(grad), abs(numeric), 1e-12)
        rows.append({"input": name, "autograd": grad, "finite_difference": numeric, "relative_error": error})
        print(f"{name:>12} {grad:16.9e} {numeric:16.9e} {error:10.2e}")
    assert all(math.isfinite(r["autograd"]) and math.isfinite(r["finite_difference"]) for r in rows)
    (args.out / "gradients.json").write_text(json.dumps({"steps": args.steps, "loss": loss, "rows": rows},
                                                        indent=2))
    print(f"max relative error {max(r['relative_error'] for r in rows):.2e}; wrote {args.out / 'gradients.json'}")


if __name__ == "__main__":
    main()
