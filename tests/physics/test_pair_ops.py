"""Pair primitives: compiled (Numba) and PyTorch paths agree, and gradients are exact."""

from __future__ import annotations

import pytest
import torch

from spnets_gym.physics import pair_ops
from spnets_gym.physics.neighbors import find_neighbors

DTYPE = torch.float64


@pytest.fixture(params=["compiled", "torch"])
def path(request, monkeypatch):
    """Run each test through the Numba kernels and through the PyTorch fallback."""
    if request.param == "torch":
        monkeypatch.setattr(pair_ops, "_compiled", lambda tensor: False)
    return request.param


def cloud(count: int = 40, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(2, count, 3, generator=gen, dtype=DTYPE) * 0.2
    return points, find_neighbors(points, 0.1)


def test_scatter_and_gather_match_index_ops(path) -> None:
    """pair_scatter / pair_gather equal explicit index_add / indexing for both signs."""
    points, nl = cloud()
    flat = points.reshape(-1, 3)
    values = torch.randn(nl.pair_count, 3, dtype=DTYPE)
    for sign in (1.0, -1.0):
        want = torch.zeros_like(flat).index_add(0, nl.first, values).index_add(0, nl.second, sign * values)
        torch.testing.assert_close(pair_ops.pair_scatter(values, nl, sign), want, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(pair_ops.pair_gather(flat, nl, sign), flat[nl.first] + sign * flat[nl.second])


def test_fused_ops_match_definitions(path) -> None:
    """pair_geometry, pair_scatter_scaled and pair_convolve equal their unfused definitions."""
    points, nl = cloud(seed=1)
    flat = points.reshape(-1, 3)
    delta, distance = pair_ops.pair_geometry(flat, nl, 1e-9)
    torch.testing.assert_close(delta, flat[nl.first] - flat[nl.second])
    torch.testing.assert_close(distance, delta.norm(dim=-1))
    scale = torch.randn(nl.pair_count, dtype=DTYPE)
    want = pair_ops.pair_scatter(delta * scale[:, None], nl, -1.0)
    torch.testing.assert_close(pair_ops.pair_scatter_scaled(delta, scale, nl), want, rtol=1e-13, atol=1e-13)
    values = torch.randn(flat.shape[0], 2, dtype=DTYPE)
    w = scale.unsqueeze(-1)
    want = torch.zeros_like(values).index_add(0, nl.first, values[nl.second] * w).index_add(0, nl.second, values[nl.first] * w)
    torch.testing.assert_close(pair_ops.pair_convolve(values, scale, nl), want, rtol=1e-13, atol=1e-13)


def test_gradcheck_all_primitives(path) -> None:
    """Every primitive's backward agrees with finite differences in float64."""
    points, nl = cloud(count=16, seed=2)
    flat = points.reshape(-1, 3).clone().requires_grad_(True)
    values = torch.randn(nl.pair_count, 3, dtype=DTYPE, requires_grad=True)
    scale = torch.randn(nl.pair_count, dtype=DTYPE, requires_grad=True)
    features = torch.randn(flat.shape[0], 2, dtype=DTYPE, requires_grad=True)
    assert nl.pair_count > 5
    checks = [
        (lambda v: pair_ops.pair_scatter(v, nl, -1.0), (values,)),
        (lambda x: pair_ops.pair_gather(x, nl, 1.0), (flat,)),
        (lambda x: pair_ops.pair_geometry(x, nl, 1e-9), (flat,)),
        (lambda v, s: pair_ops.pair_scatter_scaled(v, s, nl), (values, scale)),
        (lambda x, s: pair_ops.pair_convolve(x, s, nl), (features, scale)),
    ]
    for fn, inputs in checks:
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-8, rtol=1e-6)


def test_scatter_gather_twice_differentiable(path) -> None:
    """Scatter and gather are each other's adjoints, so second derivatives are exact too."""
    points, nl = cloud(count=12, seed=3)
    flat = points.reshape(-1, 3).clone().requires_grad_(True)
    assert torch.autograd.gradgradcheck(lambda x: pair_ops.pair_gather(x, nl, -1.0).pow(2), (flat,))
    assert torch.autograd.gradgradcheck(lambda x: pair_ops.pair_geometry(x, nl, 1e-9)[1].pow(3), (flat,))


def test_coincident_pair_is_finite() -> None:
    """Two particles at one point: distance is the floor, gradients are finite (zero on the floored branch)."""
    points = torch.zeros(1, 2, 3, dtype=DTYPE)
    nl = find_neighbors(points, 0.1)
    flat = points.reshape(-1, 3).clone().requires_grad_(True)
    _, distance = pair_ops.pair_geometry(flat, nl, 1e-8)
    (grad,) = torch.autograd.grad(distance.sum(), flat)
    assert float(distance.detach()) == pytest.approx(1e-8)
    assert torch.equal(grad, torch.zeros_like(grad))


def test_parallel_and_serial_kernels_agree() -> None:
    """Above the size thresholds the parallel Numba kernels run; they equal the serial twins and PyTorch."""
    from spnets_gym.physics import _pair_kernels_numba as kernels

    gen = torch.Generator().manual_seed(4)
    points = torch.rand(1, 4000, 3, generator=gen, dtype=DTYPE) * 0.45
    nl = find_neighbors(points, 0.1)
    assert nl.pair_count >= kernels.PARALLEL_MIN_PAIRS
    reference = find_neighbors(points, 0.1, backend="torch")
    as_set = lambda n: set(zip(torch.minimum(n.first, n.second).tolist(), torch.maximum(n.first, n.second).tolist()))  # noqa: E731
    assert as_set(nl) == as_set(reference)
    flat = points.reshape(-1, 3)
    delta, distance = pair_ops.pair_geometry(flat, nl, 1e-9)
    torch.testing.assert_close(distance, (flat[nl.first] - flat[nl.second]).norm(dim=-1))
    torch.testing.assert_close(pair_ops.pair_gather(flat, nl, 1.0), flat[nl.first] + flat[nl.second])
