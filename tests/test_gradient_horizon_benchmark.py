"""The long-horizon gradient benchmark (``benchmarks/gradient_horizon.py``): its estimators and one tiny case."""

from __future__ import annotations

import math

import pytest

from benchmarks.gradient_horizon import agreeing_horizon, growth, measure


def test_growth_recovers_a_geometric_rate() -> None:
    rows = [{"T": t, "gradient_norm": 0.5 * 3.0**t} for t in (1, 2, 5, 10, 20)]
    assert growth(rows, "gradient_norm", fit_from=5) == pytest.approx(3.0, rel=1e-12)
    assert growth(rows, "gradient_norm", fit_from=1) == pytest.approx(3.0, rel=1e-12)
    # Non-finite and zero values are left out; fewer than two points give NaN.
    rows.append({"T": 30, "gradient_norm": math.inf})
    assert growth(rows, "gradient_norm", fit_from=5) == pytest.approx(3.0, rel=1e-12)
    assert math.isnan(growth(rows, "gradient_norm", fit_from=20))


def test_agreeing_horizon_stops_at_the_first_miss() -> None:
    rows = [{"T": t, "d": d} for t, d in ((1, 0.01), (5, 0.1), (10, 0.3), (15, 0.05), (20, math.nan))]
    assert agreeing_horizon(rows, "d", 0.2) == 5  # 15 agrees again, but 10 did not
    assert agreeing_horizon(rows, "d", 0.001) == 0
    assert agreeing_horizon(rows, "d", 1.0) == 15  # NaN never agrees


def test_a_short_scene_rollout_agrees_three_ways() -> None:
    """Autograd, the central difference and float32 agree over 2 steps of the plate; the twins see the same size."""
    rows = measure("plate", horizons=[1, 2], eps=1e-8, particles=0)
    assert {(r["output"], r["T"]) for r in rows} == {(o, t) for o in ("random", "centroid", "task") for t in (1, 2)}
    for row in rows:
        assert row["finite64"] and row["finite32"]
        assert row["fd_rel_diff"] < 1e-3, row
        assert row["float32_rel_diff"] < 1e-3, row
    random = [r for r in rows if r["output"] == "random"]
    for row in random:  # ‖J^T w‖ and ‖J d‖ for random unit w, d: the same order of magnitude
        assert 0.2 < row["gradient_norm"] / row["separation"] < 5.0, row
