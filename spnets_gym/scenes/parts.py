"""Pieces every scene builds from: the liquid's rest lattice, its jitter, and the ground.

:func:`liquid_lattice` is the one filler of the scenes' initial liquid: the points of a cubic lattice
(per-axis start and count, at the rest spacing), optionally clipped by a mask, with the particle count
checked against the config's limits *before* anything is allocated. :func:`jittered` copies it into a
batch with a per-element uniform jitter. Both live in :mod:`spnets_gym.scenes.lattice` (which
:mod:`~spnets_gym.scenes.base` imports too) and are re-exported here. :func:`ground_object` is the solid
ground below ``y = 0``.
"""

from __future__ import annotations

import torch
import trimesh
from torch import Tensor

from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.scenes.base import SceneObject
from spnets_gym.scenes.lattice import jittered, lattice_count, liquid_lattice

__all__ = ["GROUND_HALF_EXTENTS", "lattice_count", "liquid_lattice", "jittered", "ground_object", "GROUND_TRANSLATION",
           "fall_time"]

#: Half extents [m] of the ground box; its top face is ``y = 0``.
GROUND_HALF_EXTENTS = (2.0, 0.5, 2.0)
#: Translation [m] of the ground box (its centre, half a height below ``y = 0``).
GROUND_TRANSLATION = (0.0, -GROUND_HALF_EXTENTS[1], 0.0)


def ground_object(color: tuple[int, int, int] = (120, 120, 120)) -> SceneObject:
    """The ground, named ``"ground"``: a solid box below ``y = 0``, posed at :data:`GROUND_TRANSLATION`.

    Its SDF and mesh are in the object's frame (centred on the box), as for every object.
    """
    mesh = trimesh.creation.box(extents=[2.0 * e for e in GROUND_HALF_EXTENTS])
    return SceneObject("ground", BoxSDF(GROUND_HALF_EXTENTS), mesh, color)


def fall_time(vy: Tensor, height: Tensor, gravity: float, eps: float = 1e-12) -> Tensor:
    """Time [s] for a ballistic particle ``height`` [m] (≥ 0) above a plane to reach it: ``h + v_y t − g t²/2 = 0``.

    The larger root ``(v_y + sqrt(v_y² + 2 g h + ε)) / g`` (``gravity`` = g > 0 [m/s²], ``vy`` [m/s]); the ε
    keeps the root's gradient finite at ``v_y = h = 0``, where the particle is already on the plane.
    """
    return (vy + torch.sqrt(vy * vy + 2.0 * gravity * height + eps)) / gravity
