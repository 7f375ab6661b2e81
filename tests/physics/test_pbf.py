"""SPNet: gradients of a full step, a settling block, stiff and degenerate inputs, term selection."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call

from spnets_gym.physics import pbf
from spnets_gym.physics.pbf import FluidParams, PhysicsTerms, SPNet, SPNetConfig, rest_lattice_constants
from spnets_gym.physics.sdf import BoxSDF

DTYPE = torch.float64
H = 0.1
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=DTYPE)


def lattice(shape: tuple[int, ...], spacing: float = 0.05, origin=None, dtype=DTYPE) -> torch.Tensor:
    """Particles on a cubic lattice, ``(1, prod(shape), D)``."""
    axes = [torch.arange(n, dtype=dtype) * spacing for n in shape]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(1, -1, len(shape))
    return grid + (torch.tensor(origin, dtype=dtype) if origin is not None else 0.0)


def container(size: tuple[float, ...], dtype=DTYPE):
    """An inside-out box with its lower corner at the origin: (sdf, translation (1,1,D), rotation)."""
    half = [s / 2 for s in size]
    translation = torch.tensor(half, dtype=dtype).reshape(1, 1, -1)
    rotation = (IDENTITY.to(dtype) if len(size) == 3 else torch.zeros(1, dtype=dtype)).reshape(1, 1, -1)
    return BoxSDF(half, inside_out=True), translation, rotation


def small_scene(seed: int = 0):
    """27 jittered particles falling onto the floor of a 0.4 m box (collisions active in the first step)."""
    gen = torch.Generator().manual_seed(seed)
    positions = lattice((3, 3, 3), origin=(0.12, 0.004, 0.13)) + 0.004 * torch.rand(1, 27, 3, generator=gen, dtype=DTYPE)
    velocities = 0.3 * torch.randn(1, 27, 3, generator=gen, dtype=DTYPE)
    velocities[..., 1] -= 0.6
    return positions, velocities


def test_rest_lattice_interior_particle_has_rest_density() -> None:
    """An interior particle of a large resting lattice has exactly ρ₀ and no pressure correction."""
    net = SPNet(SPNetConfig(terms=PhysicsTerms(cohesion=False, surface_tension=False)), FluidParams(dtype=DTYPE))
    block = lattice((9, 9, 9))
    centre = 4 * 81 + 4 * 9 + 4
    rho = net.density(block)
    assert float(rho[0, centre]) == pytest.approx(net.rest_density, rel=1e-12)
    assert float(net.position_correction(block)[0, centre].detach().abs().max()) < 1e-12
    assert rest_lattice_constants(H, 0.05).neighbor_count == 26


@pytest.mark.parametrize("substeps", [1, 3])
def test_gradcheck_full_step(substeps: int) -> None:
    """A 3-iteration step with all terms: gradients w.r.t. positions, λ_c, λ_v and the container pose.

    With sub-steps the container also moves during the step (previous pose given), so the sweep is checked too.
    """
    sdf, translation, rotation = container((0.4, 0.6, 0.4))
    net = SPNet(SPNetConfig(iterations=3, collision_substeps=substeps),
                FluidParams(pressure=4.0, cohesion=0.1, surface_tension=0.002, viscosity=60.0, dtype=DTYPE),
                sdfs=[sdf])
    positions, velocities = small_scene()
    with torch.no_grad():  # the floor really pushes particles in this step
        assert float(net.collision.penetration(positions + velocities / 60, translation, rotation).max()) > 0
    previous = {} if substeps == 1 else {"previous_translation": translation + 0.003,
                                         "previous_rotation": rotation.clone()}

    def step(p, lam_c, lam_v, t, q):
        params = {"params.cohesion": lam_c, "params.viscosity": lam_v}
        return functional_call(net, params, (p, velocities, t, q), previous)

    inputs = (
        positions.clone().requires_grad_(True),
        torch.tensor(0.1, dtype=DTYPE, requires_grad=True),
        torch.tensor(60.0, dtype=DTYPE, requires_grad=True),
        translation.clone().requires_grad_(True),
        (IDENTITY + torch.tensor([0.0, 0.01, 0.02, -0.01], dtype=DTYPE)).reshape(1, 1, 4).requires_grad_(True),
    )
    assert torch.autograd.gradcheck(step, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_settling_block_stays_in_box_near_rest_density() -> None:
    """1,000 particles dropped into a box settle for 300 steps: finite, inside, ρ near ρ₀, volume kept."""
    size = (0.5, 1.0, 0.5)
    sdf, translation, rotation = container(size, dtype=torch.float32)
    net = SPNet(SPNetConfig(), FluidParams(), sdfs=[sdf])
    positions = lattice((10, 10, 10), origin=(0.025, 0.1, 0.025), dtype=torch.float32)
    velocities = torch.zeros_like(positions)
    with torch.no_grad():
        for _ in range(300):
            positions, velocities = net(positions, velocities, translation, rotation)
    assert torch.isfinite(positions).all() and torch.isfinite(velocities).all()
    upper = torch.tensor(size)
    assert bool((positions >= 0).all()) and bool((positions <= upper).all())
    # Mean density as the solver sees it (the walls' share included). The residual compression of
    # 3 relaxed Jacobi iterations carrying ten layers is ~8 % (measured 7.6 %); 10 % is the bar.
    rho = net.density(positions, translation, rotation) / net.rest_density
    assert float(rho.mean()) == pytest.approx(1.0, abs=0.10)
    assert float(rho.max()) < 1.25
    # Volume: ten 5 cm layers of an incompressible liquid would stand 0.475 m high (top particle centre).
    assert float(positions[..., 1].max()) > 0.40
    assert float(velocities.norm(dim=-1).mean()) < 0.15  # settled up to solver jitter


def test_coincident_particles_step_is_finite_with_finite_gradients() -> None:
    """Several particles at one point: the step and its gradients stay finite."""
    sdf, translation, rotation = container((0.4, 0.4, 0.4))
    net = SPNet(SPNetConfig(), FluidParams(surface_tension=0.002, dtype=DTYPE), sdfs=[sdf])
    positions = torch.full((1, 6, 3), 0.2, dtype=DTYPE)
    positions[0, 4:] += 0.02
    positions.requires_grad_(True)
    new_p, new_v = net(positions, torch.zeros_like(positions), translation, rotation)
    (grad,) = torch.autograd.grad(new_p.square().sum() + new_v.square().sum(), positions)
    assert torch.isfinite(new_p).all() and torch.isfinite(new_v).all() and torch.isfinite(grad).all()


def test_checkpointed_gradients_equal_plain() -> None:
    """Per-step checkpointing reproduces the plain gradient to 1e-12 over a 4-step rollout."""
    sdf, translation, rotation = container((0.4, 0.6, 0.4))
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE), sdfs=[sdf])
    positions, velocities = small_scene(seed=3)

    def loss(checkpoint: bool) -> torch.Tensor:
        p0 = positions.clone().requires_grad_(True)
        traj_p, traj_v = net.rollout(p0, velocities, 4, poses=lambda t: (translation, rotation), checkpoint=checkpoint)
        value = traj_p[-1].square().sum() + traj_v[-1].square().sum()
        grads = torch.autograd.grad(value, [p0, net.params.viscosity])
        return torch.cat([g.reshape(-1) for g in grads])

    plain, checkpointed = loss(False), loss(True)
    assert torch.allclose(plain, checkpointed, rtol=1e-12, atol=1e-12)


def test_disabled_terms_are_not_computed(monkeypatch: pytest.MonkeyPatch) -> None:
    """A term off by configuration or with λ = 0 never calls its kernel, and equals the full model with λ = 0."""
    calls = {"cohesion": 0, "dspiky": 0}

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(pbf, "cohesion_kernel", counting("cohesion", pbf.cohesion_kernel))
    monkeypatch.setattr(pbf, "dspiky", counting("dspiky", pbf.dspiky))
    positions, velocities = small_scene()
    # The PyTorch reference path (the fused pass has no per-term kernel calls to count).
    lean = SPNet(SPNetConfig(fused_solver=False), FluidParams(cohesion=0.0, surface_tension=0.0, dtype=DTYPE))
    off = SPNet(SPNetConfig(terms=PhysicsTerms(pressure=False, cohesion=False, surface_tension=False),
                            fused_solver=False),
                FluidParams(dtype=DTYPE))
    full = SPNet(SPNetConfig(fused_solver=False), FluidParams(cohesion=0.0, surface_tension=0.0, dtype=DTYPE))
    full.active_terms = frozenset({"pressure", "cohesion", "surface_tension", "viscosity"})  # force the λ = 0 path
    calls.update(cohesion=0, dspiky=0)  # building the nets evaluates kernels on the rest lattice
    assert lean.active_terms == {"pressure", "viscosity"}
    lean_out = lean(positions, velocities)
    assert calls == {"cohesion": 0, "dspiky": 3}
    off(positions, velocities)
    assert calls == {"cohesion": 0, "dspiky": 3}
    full_out = full(positions, velocities)
    assert calls["cohesion"] == 3
    for a, b in zip(lean_out, full_out):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)


def test_stiff_viscosity_is_bounded_by_default() -> None:
    """λ_v = 400 at Δt = 1/60 (blend factor ≈ 5): the default limit never raises the top speed; explicit blows up."""
    gen = torch.Generator().manual_seed(0)
    positions = lattice((8, 8, 8)) + 0.002 * torch.rand(1, 512, 3, generator=gen, dtype=DTYPE)
    velocities = 0.5 * torch.randn(1, 512, 3, generator=gen, dtype=DTYPE)
    terms = PhysicsTerms(pressure=False, cohesion=False, surface_tension=False)
    speeds = {}
    default = SPNetConfig().viscosity_limit
    for limit in (default, None):
        net = SPNet(SPNetConfig(gravity=(0, 0, 0), terms=terms, viscosity_limit=limit, iterations=0),
                    FluidParams(viscosity=400.0, dtype=DTYPE))
        p, v = positions, velocities
        with torch.no_grad():
            for _ in range(5):
                p, v = p, net(p, v)[1]  # velocity smoothing only: freeze positions to isolate the viscosity map
        speeds[limit] = float(v.norm(dim=-1).max())
    assert speeds[default] <= float(velocities.norm(dim=-1).max())
    assert speeds[None] > 5 * speeds[default]


def test_two_dimensional_block() -> None:
    """D = 2: a block falls into a 2-D box and stays finite and inside."""
    sdf, translation, rotation = container((0.6, 0.8))
    net = SPNet(SPNetConfig(gravity=(0.0, -9.8)), FluidParams(), sdfs=[sdf])
    positions = lattice((8, 8), origin=(0.1, 0.2), dtype=torch.float32)
    velocities = torch.zeros_like(positions)
    with torch.no_grad():
        for _ in range(60):
            positions, velocities = net(positions, velocities, translation.float(), rotation.float())
    assert torch.isfinite(positions).all()
    assert bool((positions >= 0).all()) and bool((positions[..., 0] <= 0.6).all())


def test_empty_and_single_particle() -> None:
    """0 and 1 particles step without error; a lone particle falls freely."""
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE))
    for count in (0, 1):
        p = torch.zeros(1, count, 3, dtype=DTYPE)
        new_p, new_v = net(p, torch.zeros_like(p))
        assert new_p.shape == p.shape
    assert float(new_v[0, 0, 1].detach()) == pytest.approx(-9.8 / 60, rel=1e-6)


def test_bad_inputs_are_rejected() -> None:
    """Wrong shapes, missing poses and bad configuration raise ValueError naming the problem."""
    sdf, translation, rotation = container((0.4, 0.4, 0.4))
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE), sdfs=[sdf])
    p = torch.zeros(1, 4, 3, dtype=DTYPE)
    with pytest.raises(ValueError, match="velocities"):
        net(p, torch.zeros(1, 5, 3, dtype=DTYPE), translation, rotation)
    with pytest.raises(ValueError, match="translation"):
        net(p, p)
    with pytest.raises(ValueError, match="positions"):
        net(torch.zeros(4, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="timestep"):
        SPNetConfig(timestep=0.0)
    with pytest.raises(ValueError, match="iterations"):
        SPNetConfig(iterations=-1)
    with pytest.raises(ValueError, match="viscosity"):
        FluidParams(viscosity=float("nan"))


def test_compiled_and_pytorch_paths_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """The Numba CPU path and the pure-PyTorch path (used on GPUs) give the same step and gradients."""
    from spnets_gym.physics import neighbors, pair_ops

    sdf, translation, rotation = container((0.4, 0.6, 0.4))
    net = SPNet(SPNetConfig(), FluidParams(surface_tension=0.002, dtype=DTYPE), sdfs=[sdf])
    positions, velocities = small_scene(seed=5)

    def run():
        p0 = positions.clone().requires_grad_(True)
        p, v = net(p0, velocities, translation, rotation)
        p, v = net(p, v, translation, rotation)
        grads = torch.autograd.grad(p.square().sum() + v.square().sum(), [p0, net.params.cohesion])
        return p.detach(), v.detach(), grads

    compiled = run()
    original = neighbors.find_neighbors
    monkeypatch.setattr(pair_ops, "_compiled", lambda tensor: False)
    monkeypatch.setattr(pbf, "find_neighbors", lambda *a, **k: original(*a, **k, backend="torch"))
    fallback = run()
    for a, b in zip(compiled[:2] + tuple(compiled[2]), fallback[:2] + tuple(fallback[2])):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12)


def _slab_scene(substeps: int):
    """A 1 cm thick solid slab at x = 0.30 m inside a box; one particle flying at it at 6 m/s (10 cm per step)."""
    from spnets_gym.physics.sdf import UnionSDF

    box, box_t, box_r = container((0.6, 0.4, 0.4))
    slab = UnionSDF([BoxSDF([0.005, 0.2, 0.2])])
    translation = torch.cat([box_t, torch.tensor([[[0.30, 0.2, 0.2]]], dtype=DTYPE)], dim=1)
    rotation = torch.cat([box_r, IDENTITY.reshape(1, 1, 4)], dim=1)
    net = SPNet(SPNetConfig(gravity=(0.0, 0.0, 0.0), collision_substeps=substeps), FluidParams(dtype=DTYPE),
                sdfs=[box, slab])
    return net, translation, rotation


@pytest.mark.parametrize("substeps", [1, 32])
def test_collision_sweep_prevents_tunnelling(substeps: int) -> None:
    """Without sub-steps a 10 cm/step particle jumps a 1 cm wall; with 32 sub-steps it stays on its side."""
    net, translation, rotation = _slab_scene(substeps)
    positions = torch.tensor([[[0.24, 0.2, 0.2]]], dtype=DTYPE)
    velocities = torch.tensor([[[6.0, 0.0, 0.0]]], dtype=DTYPE)
    with torch.no_grad():
        for _ in range(3):
            positions, velocities = net(positions, velocities, translation, rotation)
    crossed = float(positions[0, 0, 0]) > 0.30
    assert crossed == (substeps == 1)


def test_moving_wall_sweeps_particles_along() -> None:
    """A slab moving 8 cm in one step (previous pose given) pushes resting particles ahead instead of passing them."""
    net, translation, rotation = _slab_scene(substeps=32)
    start = translation.clone()
    start[0, 1, 0] = 0.20  # slab from x = 0.20 ...
    end = translation.clone()
    end[0, 1, 0] = 0.28  # ... to 0.28 m within the step
    positions = torch.tensor([[[0.23, 0.2, 0.2], [0.25, 0.1, 0.15]]], dtype=DTYPE)
    velocities = torch.zeros_like(positions)
    with torch.no_grad():
        new_p, _ = net(positions, velocities, end, rotation, previous_translation=start, previous_rotation=rotation)
    assert bool((new_p[0, :, 0] >= 0.28 + 0.005 - 1e-6).all())  # ahead of the slab's front face
    with pytest.raises(ValueError, match="previous"):
        net(positions, velocities, end, rotation, previous_translation=start)


def test_degenerate_settings_and_batches() -> None:
    """Zero caps are rejected; an empty batch with objects steps; half precision and mixed dtypes are rejected."""
    with pytest.raises(ValueError, match="correction_limit"):
        SPNetConfig(correction_limit=0.0)
    with pytest.raises(ValueError, match="max_speed"):
        SPNetConfig(max_speed=0.0)
    sdf, translation, rotation = container((0.4, 0.4, 0.4))
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE), sdfs=[sdf])
    empty = torch.zeros(0, 5, 3, dtype=DTYPE)
    new_p, _ = net(empty, empty, translation[:0], rotation[:0])
    assert new_p.shape == (0, 5, 3)
    p = torch.full((1, 4, 3), 0.2, dtype=DTYPE)
    with pytest.raises(ValueError, match="float32 or float64"):
        net(p.half(), p.half(), translation.half(), rotation.half())
    with pytest.raises(ValueError, match="translation must have the dtype"):
        net(p, p, translation.float(), rotation)
    plain = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE))
    with pytest.raises(ValueError, match="current translation"):
        plain(p, p, previous_translation=translation, previous_rotation=rotation)


def _viscous_block(iterations: int | None, viscosity: float = 400.0, solver: str = "jacobi", seed: int = 3):
    """A jittered 4 × 4 × 4 block with random velocities, its neighbours, and an SPNet in float64."""
    from spnets_gym.physics.neighbors import find_neighbors

    generator = torch.Generator().manual_seed(seed)
    axis = torch.arange(4, dtype=torch.float64) * 0.04
    points = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(1, -1, 3)
    points = points + 0.005 * torch.randn(points.shape, generator=generator, dtype=torch.float64)
    velocities = torch.randn(points.shape, generator=generator, dtype=torch.float64)
    config = SPNetConfig(smoothing_radius=0.1, particle_spacing=0.05, viscosity_iterations=iterations,
                         viscosity_solver=solver)
    net = SPNet(config, FluidParams(viscosity=viscosity, dtype=torch.float64)).double()
    return net, points.reshape(-1, 3), velocities.reshape(-1, 3), find_neighbors(points, 0.1)


def _viscosity_system(net, flat, neighbors, viscosity: float):
    """The pair weights as a dense symmetric matrix ``W`` and the backward-Euler system ``diag(1 + s Σ W) − s W``."""
    from spnets_gym.physics.kernels import spiky
    from spnets_gym.physics.pair_ops import pair_geometry

    _, distance = pair_geometry(flat, neighbors, 1e-7 * 0.1)
    weight = spiky(distance, 0.1)
    count = flat.shape[0]
    dense = torch.zeros(count, count, dtype=torch.float64)
    dense.index_put_((neighbors.first, neighbors.second), weight, accumulate=True)
    dense = dense + dense.T
    s = net.config.timestep * viscosity / net.rest_density
    return dense, torch.diag(1.0 + s * dense.sum(1)) - s * dense


def test_implicit_viscosity_solves_the_backward_euler_system() -> None:
    """Many Jacobi sweeps give the dense solve of ``(1 + s Σ W) v_i − s Σ_j W_ij v_j = v*_i`` (λ_v = 400, far
    above the explicit blend's cap), which keeps the total momentum and damps the velocities' spread more than
    one capped explicit blend; one sweep is the closed form ``(v* + s W v*) / (1 + s Σ W)``."""
    net, flat, velocities, neighbors = _viscous_block(400)
    with torch.no_grad():
        solved = net._viscosity(flat, velocities, neighbors)
        dense, system = _viscosity_system(net, flat, neighbors, 400.0)
        s = net.config.timestep * 400.0 / net.rest_density
        torch.testing.assert_close(solved, torch.linalg.solve(system, velocities), rtol=0, atol=1e-10)
        torch.testing.assert_close(solved.sum(0), velocities.sum(0), rtol=0, atol=1e-10)
        explicit, _, _, _ = _viscous_block(None)
        blended = explicit._viscosity(flat, velocities, neighbors)
        assert (solved - solved.mean(0)).norm() < (blended - blended.mean(0)).norm()
        one, _, _, _ = _viscous_block(1)
        expected = (velocities + s * dense @ velocities) / (1.0 + s * dense.sum(1, keepdim=True))
        torch.testing.assert_close(one._viscosity(flat, velocities, neighbors), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("solver, viscosity, step", [("jacobi", 80.0, 1e-4), ("cg", 800.0, 1e-3)])
def test_implicit_viscosity_gradients_match_finite_differences(solver: str, viscosity: float, step: float) -> None:
    """Float64, 5 sweeps or CG iterations: gradcheck in the positions and velocities, and ∂/∂λ_v against a central
    difference."""
    net, flat, velocities, neighbors = _viscous_block(5, viscosity=viscosity, solver=solver)
    assert torch.autograd.gradcheck(lambda p, v: net._viscosity(p, v, neighbors),
                                    (flat.clone().requires_grad_(), velocities.clone().requires_grad_()))
    weight = torch.randn(velocities.shape, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    (grad,) = torch.autograd.grad((net._viscosity(flat, velocities, neighbors) * weight).sum(),
                                  net.params.viscosity)

    def value(lam: float) -> float:
        with torch.no_grad():
            net.params.viscosity.fill_(lam)
            return float((net._viscosity(flat, velocities, neighbors) * weight).sum())

    central = (value(viscosity + step) - value(viscosity - step)) / (2 * step)
    assert float(grad) == pytest.approx(central, rel=1e-6)


def test_conjugate_gradient_viscosity_solves_the_system_in_few_iterations() -> None:
    """At λ_v = 4000 (a hundred times the explicit cap) the conjugate gradient is within 1e-3 of the dense solve
    after 10 iterations and exact (1e-10) after 30, where as many Jacobi sweeps are 8.8 % and 3.2 % off; zero
    velocities stay exactly zero (no 0/0)."""
    errors = {}
    for solver in ("jacobi", "cg"):
        for iterations in (10, 30):
            net, flat, velocities, neighbors = _viscous_block(iterations, viscosity=4000.0, solver=solver)
            with torch.no_grad():
                exact = torch.linalg.solve(_viscosity_system(net, flat, neighbors, 4000.0)[1], velocities)
                errors[solver, iterations] = float((net._viscosity(flat, velocities, neighbors) - exact).norm()
                                                   / exact.norm())
    assert errors["cg", 10] < 1e-3 and errors["cg", 30] < 1e-10, errors
    assert errors["jacobi", 10] > 0.05 and errors["jacobi", 30] > 0.01, errors
    with torch.no_grad():
        assert torch.equal(net._viscosity(flat, torch.zeros_like(velocities), neighbors),
                           torch.zeros_like(velocities))


def test_conjugate_gradient_solves_each_batch_element_on_its_own() -> None:
    """Two blocks solved as one batch give each block's own result (each solve has its own step lengths), to
    round-off, at an iteration count far from convergence."""
    from spnets_gym.physics.neighbors import find_neighbors

    nets = [_viscous_block(4, viscosity=4000.0, solver="cg", seed=seed) for seed in (3, 5)]
    net = nets[0][0]
    alone = [n._viscosity(flat, velocities, neighbors) for n, flat, velocities, neighbors in nets]
    points = torch.stack([flat for _, flat, _, _ in nets])
    together = net._viscosity(points.reshape(-1, 3), torch.cat([v for _, _, v, _ in nets]),
                              find_neighbors(points, 0.1), batch_size=2)
    torch.testing.assert_close(together, torch.cat(alone), rtol=0, atol=1e-12)


def test_viscosity_iterations_must_be_a_positive_integer() -> None:
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="viscosity_iterations"):
            SPNetConfig(viscosity_iterations=bad)
    with pytest.raises(ValueError, match="viscosity_solver"):
        SPNetConfig(viscosity_solver="gauss-seidel")
