"""The differentiable physics core of spnets-gym (SPNets, Schenck & Fox 2018).

Pure PyTorch (plus optional compiled Numba loops for the non-differentiable neighbour search and the
pair scatter/gather primitives); knows nothing of Gymnasium or Stable-Baselines3.

* :class:`ConvSP` — particle–particle smoothing layer, ``(B, N, D) × (B, N, C) → (B, N, C)``.
* :class:`ConvSDF` — particle–object layer over signed distance fields with poses.
* :class:`SPNet` — one Position Based Fluids step; :class:`FluidParams` holds the learnable λ's.
* SDFs: :class:`BoxSDF` and :class:`RevolvedSDF` (exact), :class:`UnionSDF` (placed parts),
  :class:`GridSDF` (sampled, from trimesh meshes, cached on disk).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

#: Each public name and the submodule that defines it. Imported on first use (PEP 562): the compiled kernel
#: modules and :mod:`~spnets_gym.physics.kernel_manifest` live in this package and import no torch, so a process
#: that only compiles kernels (a warm-up worker) starts in ~0.6 s instead of ~2.5–3 s.
_EXPORTS = {
    "set_threads": "_host",
    "ConvSP": "convsp",
    "ConvSDF": "convsdf",
    "SDFCollision": "convsdf",
    "SPNet": "pbf",
    "SPNetConfig": "pbf",
    "PhysicsTerms": "pbf",
    "FluidConfig": "pbf",
    "FluidParams": "pbf",
    "RestLattice": "pbf",
    "rest_lattice_constants": "pbf",
    "water_particle_mass": "pbf",
    "SDF": "sdf",
    "BoxSDF": "sdf",
    "BoxShellSDF": "sdf",
    "GridSDF": "grid_sdf",
    "RevolvedSDF": "sdf",
    "UnionSDF": "sdf",
    "NeighborList": "neighbors",
    "find_neighbors": "neighbors",
    "KERNELS": "kernels",
    "get_kernel": "kernels",
    "spiky": "kernels",
    "dspiky": "kernels",
    "cohesion": "kernels",
    "constant": "kernels",
    "axis_angle_to_quaternion": "transforms",
    "identity_rotation": "transforms",
    "quaternion_multiply": "transforms",
    "quaternion_to_matrix": "transforms",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    """A public name, imported from its submodule on first use (then cached here); a submodule's name gives the
    submodule, as when this package imported them all."""
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    elif not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


if TYPE_CHECKING:  # what the names are, for type checkers and IDEs
    from spnets_gym.physics._host import set_threads
    from spnets_gym.physics.convsdf import ConvSDF, SDFCollision
    from spnets_gym.physics.convsp import ConvSP
    from spnets_gym.physics.grid_sdf import GridSDF
    from spnets_gym.physics.kernels import KERNELS, cohesion, constant, dspiky, get_kernel, spiky
    from spnets_gym.physics.neighbors import NeighborList, find_neighbors
    from spnets_gym.physics.pbf import (FluidConfig, FluidParams, PhysicsTerms, RestLattice, SPNet, SPNetConfig,
                                        rest_lattice_constants, water_particle_mass)
    from spnets_gym.physics.sdf import SDF, BoxSDF, BoxShellSDF, RevolvedSDF, UnionSDF
    from spnets_gym.physics.transforms import (axis_angle_to_quaternion, identity_rotation, quaternion_multiply,
                                               quaternion_to_matrix)
