"""A term switched off launches none of its computations and equals the full model with its λ = 0."""

from __future__ import annotations

import pytest
import torch

from spnets_gym.physics import convsdf, pbf
from spnets_gym.physics.fused_sdf import FusedSceneSDF
from spnets_gym.physics.pbf import FluidParams, PhysicsTerms, SPNet, SPNetConfig
from spnets_gym.physics.sdf import BoxSDF

DTYPE = torch.float64
PAIR_OPS = ("pair_scatter", "pair_scatter_scaled", "pair_convolve", "pair_sum")
#: Every computation of the step that can be elided.
ALL = frozenset({"pressure", "cohesion", "surface_tension", "viscosity", "collisions", "boundary_density"})


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of the ConvSP pair primitives, the kernels and the ConvSDF scene-SDF evaluation."""
    counts: dict[str, int] = {}

    def counting(module, name):
        original = getattr(module, name)
        counts[name] = 0

        def wrapped(*args, **kwargs):
            counts[name] += 1
            return original(*args, **kwargs)
        monkeypatch.setattr(module, name, wrapped)

    for name in PAIR_OPS + ("dspiky", "cohesion_kernel"):
        counting(pbf, name)
    counting(convsdf, "scene_sdf")
    # The fused kernel replaces scene_sdf where it applies: count its evaluations as scene-SDF calls too.
    for method in ("__call__", "surface", "collide"):
        def counted(self, *args, _original=getattr(FusedSceneSDF, method), **kwargs):
            counts["scene_sdf"] += 1
            return _original(self, *args, **kwargs)
        monkeypatch.setattr(FusedSceneSDF, method, counted)
    return counts


def scene():
    """27 jittered particles moving onto the floor of a 0.4 m box (walls within h of many particles)."""
    gen = torch.Generator().manual_seed(2)
    axes = torch.arange(3, dtype=DTYPE) * 0.05
    p = torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(1, -1, 3)
    p = p + torch.tensor([0.12, 0.01, 0.13], dtype=DTYPE) + 0.004 * torch.rand(1, 27, 3, generator=gen, dtype=DTYPE)
    v = 0.3 * torch.randn(1, 27, 3, generator=gen, dtype=DTYPE)
    translation = torch.full((1, 1, 3), 0.2, dtype=DTYPE)
    rotation = torch.tensor([1.0, 0, 0, 0], dtype=DTYPE).reshape(1, 1, 4)
    return p, v, translation, rotation


LAMBDAS = {"pressure": 4.0, "cohesion": 0.1, "surface_tension": 0.002, "viscosity": 60.0}


@pytest.mark.parametrize("term", ["pressure", "cohesion", "surface_tension", "viscosity"])
def test_switched_off_term_is_not_computed_and_equals_lambda_zero(term: str, calls: dict[str, int]) -> None:
    """Off via PhysicsTerms: fewer pair/kernel calls, none of the term's own; state equal to λ = 0 computed."""
    p, v, translation, rotation = scene()
    box = [BoxSDF([0.2, 0.2, 0.2], inside_out=True)]
    # The PyTorch reference pass (the fused pass elides a term by a flag inside one kernel call).
    lean = SPNet(SPNetConfig(terms=PhysicsTerms(**{term: False}), fused_solver=False),
                 FluidParams(**LAMBDAS, dtype=DTYPE), sdfs=box)
    full = SPNet(SPNetConfig(fused_solver=False), FluidParams(**{**LAMBDAS, term: 0.0}, dtype=DTYPE), sdfs=box)
    full.active_terms = ALL  # compute the term (and the walls' density) with λ = 0
    assert term not in lean.active_terms
    if term == "pressure":
        assert "boundary_density" not in lean.active_terms  # the walls' share only feeds the pressure
    for key in calls:
        calls[key] = 0
    lean_out = lean(p, v, translation, rotation)
    lean_calls = dict(calls)
    for key in calls:
        calls[key] = 0
    full_out = full(p, v, translation, rotation)
    full_calls = dict(calls)
    iterations = lean.config.iterations
    own = {"pressure": ("dspiky", "pair_sum"), "cohesion": (), "surface_tension": (), "viscosity": ()}[term]
    for name in own:
        assert lean_calls[name] == 0 and full_calls[name] == iterations
    if term == "cohesion":  # the kernel is shared with surface tension, which is on here
        assert lean_calls["cohesion_kernel"] == full_calls["cohesion_kernel"] == iterations
    if term == "surface_tension":  # its normals are one scatter and one convolution per pass
        assert full_calls["pair_convolve"] - lean_calls["pair_convolve"] == iterations
        assert full_calls["pair_scatter_scaled"] - lean_calls["pair_scatter_scaled"] == iterations
    if term == "viscosity":  # one convolution and one scatter after the solver
        assert full_calls["pair_convolve"] - lean_calls["pair_convolve"] == 1
        assert full_calls["pair_scatter"] - lean_calls["pair_scatter"] == 1
    if term == "pressure":  # no wall-distance queries without the walls' density: collisions only
        assert lean_calls["scene_sdf"] < full_calls["scene_sdf"]
    # Never more pair passes; pressure off trades its density scatter + ω gather for the relaxation's count.
    assert sum(lean_calls[k] for k in PAIR_OPS) <= sum(full_calls[k] for k in PAIR_OPS)
    for a, b in zip(lean_out, full_out):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_collisions_off_evaluates_no_sdf_and_equals_no_objects(calls: dict[str, int]) -> None:
    """terms.collisions = False with objects given: no scene-SDF call at all; same state as a net without objects."""
    p, v, _, _ = scene()
    box = [BoxSDF([0.2, 0.2, 0.2], inside_out=True)]
    off = SPNet(SPNetConfig(terms=PhysicsTerms(collisions=False)), FluidParams(dtype=DTYPE), sdfs=box)
    bare = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE))
    assert off.collision is None and not ({"collisions", "boundary_density"} & off.active_terms)
    for key in calls:
        calls[key] = 0
    out = off(p, v)
    assert calls["scene_sdf"] == 0
    for a, b in zip(out, bare(p, v)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
