"""spnets-gym: differentiable liquids for robot learning.

Importing the package registers the Gymnasium environments ``SPNets/Plate-v0``, ``SPNets/Pouring-v0``
and ``SPNets/Catching-v0`` (see :mod:`spnets_gym.registration`). The physics core
(:mod:`spnets_gym.physics`) and the scenes (:mod:`spnets_gym.scenes`) do not need Gymnasium: without
it, the package imports and only the registration is skipped.
"""

from importlib.util import find_spec as _find_spec

__version__ = "0.1.0"

try:
    _has_gymnasium = _find_spec("gymnasium") is not None
except ValueError:  # sys.modules["gymnasium"] is None: deliberately unimportable
    _has_gymnasium = False

if _has_gymnasium:
    from spnets_gym.registration import register_envs

    register_envs()
