"""The pouring scene's source option (cup | bottle) and fill fraction (the perception sequences, paper E.2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spnets_gym import geometry
from spnets_gym.config import ConfigError, from_dict
from spnets_gym.physics.sdf import RevolvedSDF
from spnets_gym.scenes.pouring import PouringConfig, PouringScene


def test_bottle_mesh_and_sdf_agree() -> None:
    """The bottle mesh is watertight and its RevolvedSDF is negative exactly inside the mesh (sampled points)."""
    mesh = geometry.bottle(segments=96)
    assert mesh.is_watertight and mesh.volume > 0
    sdf = RevolvedSDF(geometry.bottle_profile())
    rng = np.random.default_rng(0)
    points = rng.uniform((-0.05, -0.01, -0.05), (0.05, 0.16, 0.05), size=(2000, 3))
    distance = sdf(torch.as_tensor(points)).numpy()
    clear = np.abs(distance) > 2e-3  # away from the surface, where the 96-gon and the circle agree
    assert np.array_equal(mesh.contains(points[clear]), distance[clear] < 0)


def test_bottle_profile_rejects_parts_that_do_not_fit() -> None:
    """A neck wider than the body, or a body too short for its floor and wall, is a ValueError naming it."""
    with pytest.raises(ValueError, match="neck_radius"):
        geometry.bottle_profile(neck_radius=0.05)
    with pytest.raises(ValueError, match="bottom"):
        geometry.bottle_profile(height=0.06, neck_length=0.02, shoulder=0.02, wall=0.015, bottom=0.005)


@pytest.mark.parametrize("source", ["cup", "bottle"])
def test_fill_fraction_fills_the_source_and_more_is_more(source: str) -> None:
    """30/60/90 % fills start inside the source's cavity, clear of its walls, with more liquid the fuller."""
    counts = []
    for fraction in (0.3, 0.6, 0.9):
        scene = PouringScene(PouringConfig(source=source, fill_fraction=fraction, target_grams_min=10.0,
                                           target_grams_max=50.0))
        state = scene.initial_state(1)
        assert scene.objects[0].name == source
        assert bool((scene.object_distance(state) > 0).all())
        assert float(scene.metrics(state)["grams_in_cup"][0]) == scene.particle_count  # 1 g per particle
        counts.append(scene.particle_count)
    assert counts[0] < counts[1] <= counts[2]


def test_source_and_fill_fraction_are_validated() -> None:
    """An unknown source or a fill fraction outside (0, 1) is a ConfigError naming the key."""
    with pytest.raises(ConfigError, match="source"):
        from_dict(PouringConfig, {"source": "jug"})
    with pytest.raises(ConfigError, match="fill_fraction"):
        from_dict(PouringConfig, {"fill_fraction": 1.2})
