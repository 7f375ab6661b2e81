"""The differentiable physics core of spnets-gym (SPNets, Schenck & Fox 2018).

Pure PyTorch (plus optional compiled Numba loops for the non-differentiable neighbour search and the
pair scatter/gather primitives); knows nothing of Gymnasium or Stable-Baselines3.

* :class:`ConvSP` — particle–particle smoothing layer, ``(B, N, D) × (B, N, C) → (B, N, C)``.
* :class:`ConvSDF` — particle–object layer over signed distance fields with poses.
* :class:`SPNet` — one Position Based Fluids step; :class:`FluidParams` holds the learnable λ's.
* SDFs: :class:`BoxSDF` and :class:`RevolvedSDF` (exact), :class:`UnionSDF` (placed parts),
  :class:`GridSDF` (sampled, from trimesh meshes, cached on disk).
"""

from spnets_gym.physics._compiled import set_threads
from spnets_gym.physics.convsdf import ConvSDF, SDFCollision
from spnets_gym.physics.convsp import ConvSP
from spnets_gym.physics.kernels import KERNELS, cohesion, constant, dspiky, get_kernel, spiky
from spnets_gym.physics.neighbors import NeighborList, find_neighbors
from spnets_gym.physics.pbf import (
    FluidConfig,
    FluidParams,
    PhysicsTerms,
    RestLattice,
    SPNet,
    SPNetConfig,
    rest_lattice_constants,
    water_particle_mass,
)
from spnets_gym.physics.grid_sdf import GridSDF
from spnets_gym.physics.sdf import SDF, BoxSDF, BoxShellSDF, RevolvedSDF, UnionSDF
from spnets_gym.physics.transforms import (
    axis_angle_to_quaternion,
    identity_rotation,
    quaternion_multiply,
    quaternion_to_matrix,
)

__all__ = [
    "set_threads",
    "ConvSP",
    "ConvSDF",
    "SDFCollision",
    "SPNet",
    "SPNetConfig",
    "PhysicsTerms",
    "FluidConfig",
    "FluidParams",
    "RestLattice",
    "rest_lattice_constants",
    "water_particle_mass",
    "SDF",
    "BoxSDF",
    "BoxShellSDF",
    "GridSDF",
    "RevolvedSDF",
    "UnionSDF",
    "NeighborList",
    "find_neighbors",
    "KERNELS",
    "get_kernel",
    "spiky",
    "dspiky",
    "cohesion",
    "constant",
    "axis_angle_to_quaternion",
    "identity_rotation",
    "quaternion_multiply",
    "quaternion_to_matrix",
]
