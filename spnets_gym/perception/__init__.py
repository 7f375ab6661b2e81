"""Perception in the loop: track liquid with SPNets corrected by a camera (SOLVEPERCEPTION, paper §5.4, App. E).

* :mod:`~spnets_gym.perception.fields` — distance fields of label images and their gradients;
* :mod:`~spnets_gym.perception.occlusion` — which particles the camera sees (from the scene's SDFs);
* :mod:`~spnets_gym.perception.blend` — the blending network (4 convolutions, sigmoid);
* :mod:`~spnets_gym.perception.constraint` — :class:`SolvePerception`, the solver constraint;
* :mod:`~spnets_gym.perception.data` — the mismatched "real" pouring sequences and their noisy labels;
* :mod:`~spnets_gym.perception.track` — open- and closed-loop tracking, losses, IOU;
* :mod:`~spnets_gym.perception.train` — pre-training and end-to-end training, the ``train.py perceive`` job.
"""

from spnets_gym.perception.blend import BlendNet
from spnets_gym.perception.constraint import PerceptionFrame, SolvePerception, SolvePerceptionConfig
from spnets_gym.perception.fields import correction_field, distance_field, distance_gradient
from spnets_gym.perception.occlusion import visible_points

__all__ = ["BlendNet", "PerceptionFrame", "SolvePerception", "SolvePerceptionConfig", "correction_field",
           "distance_field", "distance_gradient", "visible_points"]
