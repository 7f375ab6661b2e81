"""benchmarks/step_breakdown.py's bookkeeping: the headroom arithmetic of ``--grad``, and the call sites' timing
(each call counted once in its phase, the instrumented functions put back). The timings themselves are a
benchmark's, not a test's."""

from __future__ import annotations

import pytest

from benchmarks.step_breakdown import Totals, _block_stepper, grad_headroom, instrumented


def test_the_headroom_is_what_the_target_leaves_beside_the_solver_parts() -> None:
    step = {"forward": 10.0, "graph": 13.0, "backward": 12.0}
    parts = {"solver pass": {"forward": 5.0, "graph": 6.0, "backward": 8.0},
             "viscosity": {"forward": 1.0, "graph": 1.0, "backward": 2.0},
             "scene SDF": {"forward": 2.0, "graph": 3.0, "backward": 2.0},
             "neighbour search": {"forward": 1.5, "graph": 1.5, "backward": 0.0}}
    headroom = grad_headroom(parts, step, 2.0)
    assert headroom["solver_ms"] == pytest.approx(17.0)
    assert headroom["left_ms"] == pytest.approx(3.0)  # 2.0 × 10 − 17
    assert headroom["others_forward_ms"] == pytest.approx(4.0)  # 10 − 5 − 1
    assert headroom["bound"] == pytest.approx(2.1)  # (17 + 4) / 10
    assert headroom["bound_backward_as_forward"] == pytest.approx(2.3)  # + the SDF's 2, not the search's


def test_every_call_site_is_timed_once_a_phase_and_put_back() -> None:
    import spnets_gym.physics.fused_pass as fused_pass
    import spnets_gym.physics.fused_sdf as fused_sdf

    originals = (fused_pass._Plan.correction, fused_sdf._surface_adjoint, fused_sdf._Sweep.__dict__["backward"])
    totals = Totals()
    step = _block_stepper(300, "full", True, totals)
    step()  # compiled and warm before timing
    totals.clear()
    with instrumented(totals):
        step()
    assert (fused_pass._Plan.correction, fused_sdf._surface_adjoint, fused_sdf._Sweep.__dict__["backward"]) == originals
    assert set(totals.steps) == {"forward", "graph", "backward"}
    for phase in ("forward", "graph"):
        assert totals.calls[phase]["solver pass"] == 3  # one a solver iteration
        assert totals.calls[phase]["viscosity"] == 1
        assert totals.calls[phase]["neighbour search"] == 1
        assert totals.calls[phase]["scene SDF"] == 6  # the box's walls' query and collision, each iteration
    assert totals.calls["backward"]["solver pass"] == 3
    assert totals.calls["backward"]["viscosity"] == 1
    assert totals.calls["backward"]["scene SDF"] == 6
    assert "neighbour search" not in totals.calls["backward"]
    for phase, seconds in totals.seconds.items():  # the parts fit in their phase's step
        assert sum(seconds.values()) <= totals.steps[phase]
    assert totals.depth == 0
