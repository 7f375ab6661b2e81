"""Gymnasium environments of spnets-gym (installed as ``spnets_gym.envs``).

The environments (``SPNets/Plate-v0``, ``SPNets/Pouring-v0``, ``SPNets/Catching-v0``) are built on
the scenes of :mod:`spnets_gym`; until they land this package exports nothing.
"""

__all__: list[str] = []
