"""The fused solver pass equals the PyTorch reference of SPNet's position correction (values and exact gradients)."""

from __future__ import annotations

import gc
import itertools

import numpy as np
import pytest
import torch

from spnets_gym.physics import fused_pass
from spnets_gym.physics.fused_pass import FusedSolverPass, fused_viscosity
from spnets_gym.physics.kernels import spiky
from spnets_gym.physics.neighbors import find_neighbors
from spnets_gym.physics.pair_ops import pair_geometry, pair_scatter
from spnets_gym.physics.pbf import FluidParams, PhysicsTerms, SPNet, SPNetConfig
from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.scenes import load_scene_config, make_scene

DTYPE = torch.float64
SPACING = 0.05
BOX = BoxSDF([0.3, 0.3, 0.3], inside_out=True)


def _nets(**overrides) -> tuple[SPNet, SPNet]:
    """The same network with the fused pass and with the reference (identical parameters; surface tension
    0.002, the block benchmark's)."""
    terms = overrides.pop("terms", PhysicsTerms())
    params = dict(pressure=4.0, cohesion=0.15, surface_tension=0.002, viscosity=0.0)
    nets = []
    for fused in (True, False):
        config = SPNetConfig(smoothing_radius=2 * SPACING, particle_spacing=SPACING, terms=terms,
                             fused_solver=fused, **overrides)
        nets.append(SPNet(config, FluidParams(**params, dtype=DTYPE), sdfs=[BOX]).double())
    assert nets[0]._fused_pass is not None and nets[1]._fused_pass is None
    return nets[0], nets[1]


def _compressed_block(generator: torch.Generator, batch: int = 2) -> torch.Tensor:
    """A jittered block packed tighter than rest against the box's floor: densities above and below ρ₀."""
    axis = torch.arange(5, dtype=DTYPE) * 0.8 * SPACING
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(1, -1, 3)
    grid = grid - torch.tensor([0.1, 0.29, 0.1], dtype=DTYPE)  # near the floor at y = −0.3
    return grid + 0.01 * torch.randn(batch, grid.shape[1], 3, generator=generator, dtype=DTYPE)


def _correction(net: SPNet, points: torch.Tensor, with_wall: bool):
    """The pass's correction, its inputs (flat points, wall distance and normal) and the network's λ."""
    batch, count, dim = points.shape
    flat = points.reshape(-1, dim).clone().requires_grad_()
    neighbors = find_neighbors(points, net.config.smoothing_radius)
    wall = None
    if with_wall:
        translation = torch.zeros(batch, 1, 3, dtype=DTYPE)
        rotation = torch.tensor([1.0, 0, 0, 0], dtype=DTYPE).expand(batch, 1, 4)
        distance, normal = net.collision.distance_and_normal(points, translation, rotation,
                                                             within=net.config.smoothing_radius)
        wall = (distance.reshape(-1).detach().requires_grad_(), normal.reshape(-1, dim).detach().requires_grad_())
    return net._position_correction(flat, neighbors, wall), flat, wall


CASES = [dict(smooth=s, relaxation=r, correction_limit=c)
         for s, r, c in itertools.product([False, True], [1.0, None], [0.1, 0.02, None])]


@pytest.mark.parametrize("overrides", CASES, ids=lambda o: "-".join(f"{k}={v}" for k, v in o.items()))
@pytest.mark.parametrize("with_wall", [True, False])
def test_correction_and_gradients_equal_the_reference(overrides: dict, with_wall: bool) -> None:
    fused, reference = _nets(**overrides)
    points = _compressed_block(torch.Generator().manual_seed(0))
    results = []
    for net in (fused, reference):
        correction, flat, wall = _correction(net, points, with_wall)
        weight = torch.randn(correction.shape, generator=torch.Generator().manual_seed(1), dtype=DTYPE)
        inputs = [flat, net.params.pressure, net.params.cohesion, net.params.surface_tension]
        inputs += [] if wall is None else list(wall)
        grads = torch.autograd.grad((correction * weight).sum(), inputs)
        results.append((correction.detach(), grads))
    (a, grads_a), (b, grads_b) = results
    assert b.abs().max() > 1e-4  # the pass moves particles
    torch.testing.assert_close(a, b, rtol=0, atol=1e-14)
    names = ["points", "pressure", "cohesion", "surface tension", "wall distance", "wall normal"]
    for name, ga, gb in zip(names, grads_a, grads_b):
        assert gb.abs().max() > 0, name
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-11, msg=lambda m: f"{name}: {m}")


def test_the_cases_straddle_the_correction_cap() -> None:
    """With ``correction_limit = 0.1`` some particles are capped and some are not (both branches are checked)."""
    fused, _ = _nets(correction_limit=0.1)
    correction, _, _ = _correction(fused, _compressed_block(torch.Generator().manual_seed(0)), with_wall=True)
    length = correction.detach().norm(dim=-1)
    limit = 0.1 * fused.config.smoothing_radius
    assert (length > limit * (1 - 1e-9)).any() and (length < 0.99 * limit).any()


@pytest.mark.parametrize("terms", [PhysicsTerms(cohesion=False, surface_tension=False),
                                   PhysicsTerms(pressure=False, surface_tension=False),
                                   PhysicsTerms(surface_tension=False),
                                   PhysicsTerms(pressure=False, cohesion=False)],
                         ids=["no-cohesion", "no-pressure", "no-surface-tension", "surface-tension-only"])
def test_single_terms_equal_the_reference(terms: PhysicsTerms) -> None:
    fused, reference = _nets(terms=terms)
    points = _compressed_block(torch.Generator().manual_seed(2))
    outputs = [_correction(net, points, with_wall=False) for net in (fused, reference)]
    torch.testing.assert_close(outputs[0][0], outputs[1][0], rtol=0, atol=1e-14)
    grads = [torch.autograd.grad(out[0].square().sum(), out[1])[0] for out in outputs]
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-11)


def test_gradcheck_of_the_pass() -> None:
    fused, _ = _nets(smooth=True)
    points = _compressed_block(torch.Generator().manual_seed(3), batch=1)[:, :40]
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    flat = points.reshape(-1, 3).clone().requires_grad_()
    generator = torch.Generator().manual_seed(4)
    distance = (0.05 * torch.rand(flat.shape[0], generator=generator, dtype=DTYPE)).requires_grad_()
    normal = torch.nn.functional.normalize(torch.randn(flat.shape, generator=generator, dtype=DTYPE), dim=-1)
    normal.requires_grad_()
    lambdas = [getattr(fused.params, name).detach().clone().requires_grad_()
               for name in ("pressure", "cohesion", "surface_tension")]

    def correction(p, d, n, lp, lc, ls):
        return fused._fused_pass(p, neighbors, (d, n), lp, lc, ls)

    assert torch.autograd.gradcheck(correction, (flat, distance, normal, *lambdas), eps=1e-7, atol=1e-6)


def test_the_switch_and_the_dtypes_of_the_fused_path() -> None:
    assert SPNet(SPNetConfig(), FluidParams(surface_tension=0.001))._fused_pass is not None
    assert SPNet(SPNetConfig(fused_solver=False))._fused_pass is None
    assert not FusedSolverPass.accepts(torch.zeros(2, 3, dtype=torch.int64))
    # the compiled pass is specialised for the active terms and follows them when they are set
    from spnets_gym.physics import _pass_kernels_numba as k

    net = SPNet(SPNetConfig(), FluidParams(surface_tension=0.0))
    assert net._fused_pass._flags[False][k.SURFACE] == 0
    net.active_terms = net.active_terms | {"surface_tension"}
    assert net._fused_pass._flags[False][k.SURFACE] == 1 and "surface_tension" in net.active_terms


@pytest.mark.parametrize("name", ["plate", "pouring", "catching"])
def test_scene_rollout_and_its_gradient_equal_the_reference(name: str, compare_paths) -> None:
    """Three steps of a paper scene and d(loss)/d(controls), the fused pass against the reference."""
    scene = make_scene(name, load_scene_config(name), dtype=DTYPE)
    kernel = scene.spnet._fused_pass
    assert kernel is not None

    def switch(fused: bool) -> None:
        scene.spnet._fused_pass = kernel if fused else None

    compare_paths(scene, switch)


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("limit", [None, 1.0, 2.0])
def test_viscosity_and_its_gradients_equal_the_reference(smooth: bool, limit: float | None) -> None:
    """The fused viscosity (weights, velocity convolution, per-particle cap) against ``SPNet._viscosity``."""
    fused, reference = _nets(smooth=smooth, viscosity_limit=limit)
    generator = torch.Generator().manual_seed(7)
    points = _compressed_block(generator)
    velocities = torch.randn(points.shape, generator=generator, dtype=DTYPE)
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    results = []
    for net in (fused, reference):
        net.params.viscosity.data.fill_(120.0)  # the paper's largest λ_v: the cap binds for dense particles
        flat = points.reshape(-1, 3).clone().requires_grad_()
        v = velocities.reshape(-1, 3).clone().requires_grad_()
        out = net._viscosity(flat, v, neighbors)
        weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(8), dtype=DTYPE)
        grads = torch.autograd.grad((out * weight).sum(), (flat, v, net.params.viscosity))
        results.append((out.detach(), grads))
    (a, grads_a), (b, grads_b) = results
    torch.testing.assert_close(a, b, rtol=0, atol=1e-13)
    for name, ga, gb in zip(["points", "velocities", "viscosity"], grads_a, grads_b):
        assert gb.abs().max() > 0, name
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-11, msg=lambda m: f"{name}: {m}")


def test_viscosity_cap_binds_for_some_particles_only() -> None:
    """With λ_v = 120 and limits 1 and 2 the cap binds somewhere and not everywhere (both branches are checked)."""
    fused, _ = _nets()
    points = _compressed_block(torch.Generator().manual_seed(7))
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    _, distance = pair_geometry(points.reshape(-1, 3), neighbors, 1e-9)
    weight_sum = pair_scatter(spiky(distance, fused.config.smoothing_radius), neighbors, 1.0)
    alpha = fused.config.timestep * 120.0 / fused.rest_density * weight_sum
    for limit in (1.0, 2.0):
        assert (alpha > limit).any() and (alpha < limit).any()


def test_viscosity_gradcheck() -> None:
    fused, _ = _nets(smooth=True, viscosity_limit=2.0)
    generator = torch.Generator().manual_seed(9)
    points = _compressed_block(generator, batch=1)[:, :40]
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    flat = points.reshape(-1, 3).clone().requires_grad_()
    velocities = torch.randn(flat.shape, generator=generator, dtype=DTYPE).requires_grad_()
    viscosity = torch.tensor(120.0, dtype=DTYPE, requires_grad=True)
    h = fused.config.smoothing_radius

    def step(p, v, lam):
        return fused_viscosity(p, v, neighbors, lam, smoothing_radius=h, distance_floor=1e-7 * h,
                               timestep=fused.config.timestep, rest_density=fused.rest_density, viscosity_limit=2.0,
                               smooth=True)

    assert torch.autograd.gradcheck(step, (flat, velocities, viscosity), eps=1e-7, atol=1e-6)


#: Kernel settings that force each of the pass's plans (see ``fused_pass._Plan``).
PLANS = {"blocks": {"PARALLEL_MIN_PARTICLES": 1},
         "chunks": {"PARALLEL_MIN_PARTICLES": 10**9, "CHUNK_PAIRS": 64, "MIN_CHUNKS": 2},
         "serial": {"PARALLEL_MIN_PARTICLES": 10**9, "CHUNK_PAIRS": 10**9}}


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("batch", [1, 12])
def test_every_plan_gives_the_serial_kernels_results(smooth: bool, batch: int,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The pass and viscosity (and their adjoints) with the batch elements in parallel ("blocks", B ≥ 2), with the
    pairs in chunks scattered by the threads ("chunks"), and serially: the same correction, viscosity and gradients
    to round-off (the plans only regroup each particle's sums). The chunks put each particle's pairs in two
    consecutive chunks at most. Each plan's adjoints from the intermediates the forward kept and from recomputed
    ones (``KEEP_MAX_BYTES = 0``): bit for bit the same."""
    fused, _ = _nets(smooth=smooth, viscosity_limit=1.0)
    fused.params.viscosity.data.fill_(120.0)
    points = _compressed_block(torch.Generator().manual_seed(10), batch=batch)
    velocities = torch.randn(points.shape, generator=torch.Generator().manual_seed(11), dtype=DTYPE)
    kernels = fused_pass._kernels()
    results = {}
    keep_max_bytes = fused_pass.KEEP_MAX_BYTES
    for (plan, settings), keep in itertools.product(PLANS.items(), (True, False)):
        if plan == "blocks" and batch == 1:
            continue
        monkeypatch.setattr(fused_pass, "KEEP_MAX_BYTES", keep_max_bytes if keep else 0)
        defaults = {name: getattr(kernels, name) for name in settings}
        for name, value in settings.items():
            setattr(kernels, name, value)
        try:
            neighbors = find_neighbors(points, fused.config.smoothing_radius)
            assert fused_pass._Plan(neighbors).kind == plan
            chunks = neighbors.scatter_chunks
            touched = torch.stack([neighbors.first, neighbors.second])
            chunk_of = torch.bucketize(torch.arange(neighbors.pair_count), torch.from_numpy(chunks[1:]), right=True)
            for k in range(chunks.shape[0] - 1):  # no particle in chunks k and k + 2
                assert not torch.isin(touched[:, chunk_of == k].unique(), touched[:, chunk_of >= k + 2]).any()
            correction, flat, wall = _correction(fused, points, with_wall=True)
            v = velocities.reshape(-1, 3).clone().requires_grad_()
            viscous = fused._viscosity(flat, v, neighbors)
            weight = torch.randn(correction.shape, generator=torch.Generator().manual_seed(12), dtype=DTYPE)
            loss = (correction * weight).sum() + (viscous * weight).sum()
            inputs = [flat, v, *wall, fused.params.pressure, fused.params.cohesion, fused.params.surface_tension,
                      fused.params.viscosity]
            saved = [len(out.grad_fn.saved_tensors) for out in (correction, viscous)]
            assert saved == ([7, 6] if keep else [5, 4]), saved  # the kept buffers are saved tensors, or absent
            results[plan, keep] = [correction.detach(), viscous.detach(), *torch.autograd.grad(loss, inputs)]
        finally:
            for name, value in defaults.items():
                setattr(kernels, name, value)
    for (plan, keep), values in results.items():
        for a, b, c in zip(values, results["serial", True], results[plan, not keep]):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=lambda m: f"{plan}: {m}")
            assert torch.equal(a, c), f"{plan}: kept and recomputed intermediates differ"


def test_the_graph_keeps_the_pairs_only_as_saved_tensors() -> None:
    """Checkpointing drops what a node saved as tensors and recomputes it; whatever else its context holds lives as
    long as the graph. The pass and the viscosity keep their pair list as saved tensors only: a context that held
    the pair arrays kept every step's list through a checkpointed rollout (50 steps at 9k particles: +100 MB)."""
    fused, _ = _nets(viscosity_limit=1.0)
    points = _compressed_block(torch.Generator().manual_seed(13), batch=1)
    flat = points.reshape(-1, 3).clone().requires_grad_()
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    for out in (fused._position_correction(flat, neighbors, None), fused._viscosity(flat, flat * 0.1, neighbors)):
        node = out.grad_fn
        assert type(node).__name__ in ("_PassBackward", "_ViscosityBackward")
        kept = [value for value in vars(node).values()]
        kept += [value for item in kept if hasattr(item, "__dict__") for value in vars(item).values()]
        sizes = [value.size if isinstance(value, np.ndarray) else value.numel() for value in kept
                 if isinstance(value, (np.ndarray, torch.Tensor))]
        assert sum(sizes) < neighbors.pair_count / 10, sizes


def test_live_graphs_keep_intermediates_up_to_the_budget(monkeypatch: pytest.MonkeyPatch) -> None:
    """The passes keep their intermediates while the live graphs' kept bytes stay within ``KEEP_MAX_BYTES``; the
    pass beyond saves only its inputs (its backward recomputes them, with the same gradient); freeing a graph
    gives its bytes back."""
    fused, _ = _nets()
    points = _compressed_block(torch.Generator().manual_seed(14), batch=1)
    neighbors = find_neighbors(points, fused.config.smoothing_radius)
    kernels = fused_pass._kernels()
    one = 8 * (neighbors.pair_count * kernels.PAIR_KEPT + points.shape[1] * kernels.PARTICLE_KEPT)
    gc.collect()  # earlier tests' unreachable graphs give their bytes back now, not in the middle of this test
    start = fused_pass.kept_bytes()
    monkeypatch.setattr(fused_pass, "KEEP_MAX_BYTES", start + one)  # room for one pass
    flats = [points.reshape(-1, 3).clone().requires_grad_() for _ in range(2)]
    first, second = (fused._position_correction(flat, neighbors, None) for flat in flats)
    assert [len(out.grad_fn.saved_tensors) for out in (first, second)] == [7, 5]
    assert fused_pass.kept_bytes() == start + one
    gradients = [torch.autograd.grad(out.square().sum(), flat)[0] for out, flat in zip((first, second), flats)]
    assert torch.equal(gradients[0], gradients[1])
    del first, second
    assert fused_pass.kept_bytes() == start
    third = fused._position_correction(flats[0], neighbors, None)  # the budget is free again
    assert len(third.grad_fn.saved_tensors) == 7


def test_two_dimensional_points_equal_the_reference() -> None:
    """The kernels are written for three axes; 2-D points go through them padded with z = 0: the pass (with
    cohesion and surface tension) and the viscosity equal the 2-D reference, values and gradients."""
    nets = []
    for fused in (True, False):
        config = SPNetConfig(smoothing_radius=2 * SPACING, particle_spacing=SPACING, gravity=(0.0, -9.8),
                             fused_solver=fused)
        nets.append(SPNet(config, FluidParams(pressure=4.0, cohesion=0.15, surface_tension=0.002, viscosity=60.0,
                                              dtype=DTYPE)).double())
    assert nets[0]._fused_pass is not None and nets[1]._fused_pass is None
    generator = torch.Generator().manual_seed(9)
    axis = torch.arange(6, dtype=DTYPE) * 0.8 * SPACING
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), dim=-1).reshape(1, -1, 2)
    points = grid + 0.01 * torch.randn(2, grid.shape[1], 2, generator=generator, dtype=DTYPE)
    velocities = torch.randn(points.shape, generator=generator, dtype=DTYPE)
    neighbors = find_neighbors(points, nets[0].config.smoothing_radius)
    results = []
    for net in nets:
        flat = points.reshape(-1, 2).clone().requires_grad_()
        v = velocities.reshape(-1, 2).clone().requires_grad_()
        correction = net._position_correction(flat, neighbors)
        out = net._viscosity(flat, v, neighbors)
        assert correction.shape == out.shape == flat.shape
        weights = [torch.randn(t.shape, generator=torch.Generator().manual_seed(10), dtype=DTYPE)
                   for t in (correction, out)]
        loss = (correction * weights[0]).sum() + (out * weights[1]).sum()
        grads = torch.autograd.grad(loss, (flat, v, net.params.pressure, net.params.cohesion,
                                           net.params.surface_tension, net.params.viscosity))
        results.append((correction.detach(), out.detach(), grads))
    (pass_a, out_a, grads_a), (pass_b, out_b, grads_b) = results
    assert pass_b.abs().max() > 1e-4
    torch.testing.assert_close(pass_a, pass_b, rtol=0, atol=1e-14)
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=1e-13)
    for ga, gb in zip(grads_a, grads_b):
        assert gb.abs().max() > 0
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-11)
