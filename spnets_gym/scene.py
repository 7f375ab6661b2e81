"""Compatibility alias: the scene base classes live in :mod:`spnets_gym.scenes.base`."""

from spnets_gym.scenes.base import (FrictionConfig, ObjectFriction, Scene, SceneConfig, SceneObject, SceneState,
                                    WorldBounds)

__all__ = ["FrictionConfig", "ObjectFriction", "SceneConfig", "SceneObject", "SceneState", "Scene", "WorldBounds"]
