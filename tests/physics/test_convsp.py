"""ConvSP against a brute-force O(N²) reference, gradients, and the paper's 4-ConvSP pressure identity."""

from __future__ import annotations

import pytest
import torch

from spnets_gym.physics.convsp import ConvSP
from spnets_gym.physics.kernels import get_kernel
from spnets_gym.physics.pbf import FluidParams, SPNet, SPNetConfig, PhysicsTerms

H = 0.1
DTYPE = torch.float64


def brute_force_convsp(locs, data, kernel: str, include_self: bool, divide: bool) -> torch.Tensor:
    """Σ_j data_j W(d_ij) by explicit double loop over particles (reference)."""
    w = get_kernel(kernel)
    batch, count, _ = locs.shape
    out = torch.zeros_like(data)
    for b in range(batch):
        for i in range(count):
            for j in range(count):
                if i == j and not include_self:
                    continue
                delta = locs[b, i] - locs[b, j]
                if float((delta * delta).sum()) >= H * H:
                    continue
                d = delta.norm()
                weight = w(d, H) / d if divide else w(d, H)
                out[b, i] += data[b, j] * weight
    return out


def random_cloud(batch: int, count: int, dim: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(batch, count, dim, generator=gen, dtype=DTYPE) * 0.25


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kernel", ["spiky", "dspiky", "cohesion", "constant"])
@pytest.mark.parametrize("include_self", [True, False])
def test_matches_brute_force(dim: int, kernel: str, include_self: bool) -> None:
    """Batched random particles: relative error ≤ 1e-10 against the O(N²) double loop."""
    locs = random_cloud(2, 40, dim, seed=dim)
    data = torch.randn(2, 40, 3, generator=torch.Generator().manual_seed(1), dtype=DTYPE)
    got = ConvSP(H, kernel, include_self=include_self)(locs, data)
    want = brute_force_convsp(locs, data, kernel, include_self, divide=False)
    assert torch.linalg.norm(got - want) <= 1e-10 * torch.linalg.norm(want)


@pytest.mark.parametrize("dim", [2, 3])
def test_divide_by_distance_on_cell_boundaries(dim: int) -> None:
    """W̄ = W/d on a lattice whose particles sit exactly on cell faces matches the reference."""
    axis = torch.arange(5, dtype=DTYPE) * (H / 2)
    locs = torch.stack(torch.meshgrid(*([axis] * dim), indexing="ij"), -1).reshape(1, -1, dim)
    locs = torch.cat([locs, locs + 0.013], 0)
    data = torch.randn(*locs.shape[:2], 2, generator=torch.Generator().manual_seed(2), dtype=DTYPE)
    got = ConvSP(H, "dspiky", include_self=False, divide_by_distance=True)(locs, data)
    want = brute_force_convsp(locs, data, "dspiky", include_self=False, divide=True)
    assert torch.linalg.norm(got - want) <= 1e-10 * torch.linalg.norm(want)


@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_locs_and_data(dim: int) -> None:
    """Analytic gradients w.r.t. locations and features agree with finite differences (float64)."""
    locs = random_cloud(2, 12, dim, seed=5).mul(0.5).requires_grad_(True)
    data = torch.randn(2, 12, 2, dtype=DTYPE, generator=torch.Generator().manual_seed(3)).requires_grad_(True)
    for kernel, divide in [("spiky", False), ("cohesion", False), ("dspiky", True)]:
        layer = ConvSP(H, kernel, include_self=not divide, divide_by_distance=divide)
        # Scaled by h³ (h⁴ for W̄) so outputs are O(1) and finite-difference round-off stays below atol.
        scale = H**4 if divide else H**3
        assert torch.autograd.gradcheck(lambda x, y: scale * layer(x, y), (locs, data), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_coincident_particles_finite_values_and_gradients() -> None:
    """Two particles at the same point: finite outputs and finite gradients for every kernel."""
    locs = torch.tensor([[[0.1, 0.1, 0.1], [0.1, 0.1, 0.1], [0.13, 0.1, 0.1]]], dtype=DTYPE, requires_grad=True)
    data = torch.ones(1, 3, 1, dtype=DTYPE)
    for kernel, divide in [("spiky", False), ("dspiky", True), ("cohesion", True)]:
        out = ConvSP(H, kernel, include_self=not divide, divide_by_distance=divide)(locs, data)
        (grad,) = torch.autograd.grad(out.sum(), locs)
        assert torch.isfinite(out).all() and torch.isfinite(grad).all()


def test_bad_arguments_are_rejected() -> None:
    """Self-division, mismatched data and unknown kernels raise ValueError."""
    with pytest.raises(ValueError, match="include_self"):
        ConvSP(H, "dspiky", include_self=True, divide_by_distance=True)
    with pytest.raises(ValueError, match="data must have shape"):
        ConvSP(H)(torch.zeros(1, 4, 3), torch.zeros(1, 5, 1))
    with pytest.raises(ValueError, match="unknown kernel"):
        ConvSP(H, "nope")


def test_pressure_pair_list_equals_four_convsp_form() -> None:
    """The pair-list pressure correction equals the paper's ΔP = PΩ·C(1) + P·C(Ω) − Ω·C(P) − C(PΩ) (§4.1)."""
    config = SPNetConfig(relaxation=None, correction_limit=None, terms=PhysicsTerms(cohesion=False, surface_tension=False))
    net = SPNet(config, FluidParams(pressure=2.0, dtype=DTYPE))
    gen = torch.Generator().manual_seed(7)
    locs = torch.rand(2, 60, 3, generator=gen, dtype=DTYPE) * 0.15  # compressed: ρ > ρ₀ for many particles
    got = net.position_correction(locs)
    conv = ConvSP(H, "dspiky", include_self=False, divide_by_distance=True)
    rho = ConvSP(H, "spiky")(locs, torch.ones(2, 60, 1, dtype=DTYPE))
    omega = 2.0 * net.stiffness * torch.relu(rho - net.rest_density)
    ones = torch.ones_like(omega)
    want = locs * omega * conv(locs, ones) + locs * conv(locs, omega) - omega * conv(locs, locs) - conv(locs, locs * omega)
    assert float(omega.max()) > 0
    assert torch.linalg.norm(got - want) <= 1e-10 * torch.linalg.norm(want)
