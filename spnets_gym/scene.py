"""Compatibility alias: the scene base classes live in :mod:`spnets_gym.scenes.base`."""

from spnets_gym.scenes.base import Scene, SceneConfig, SceneObject, SceneState, WorldBounds

__all__ = ["SceneConfig", "SceneObject", "SceneState", "Scene", "WorldBounds"]
