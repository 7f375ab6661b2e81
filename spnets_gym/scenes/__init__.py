"""The paper's scenes (appendix D) as differentiable worlds: plate, pouring, catching, ladle.

``make_scene("pouring")`` builds a scene from its code defaults, a YAML file or a mapping:
``make_scene("pouring", config="configs/scenes/pouring.yaml", dtype=torch.float64)``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any, Mapping

from spnets_gym.config import ConfigError, from_dict, load_yaml
from spnets_gym.scenes.base import Scene, SceneConfig

__all__ = ["SCENES", "scene_class", "make_scene", "load_scene_config"]

#: Scene name -> "module:Class" (imported on first use).
SCENES: dict[str, str] = {
    "plate": "spnets_gym.scenes.plate:PlateScene",
    "pouring": "spnets_gym.scenes.pouring:PouringScene",
    "catching": "spnets_gym.scenes.catching:CatchingScene",
    "ladle": "spnets_gym.scenes.ladle:LadleScene",
}


def scene_class(name: str) -> type[Scene]:
    """The Scene subclass registered as ``name``; ``ValueError`` lists the known scenes."""
    try:
        module_name, class_name = SCENES[name].split(":")
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; expected one of {sorted(SCENES)}") from None
    return getattr(importlib.import_module(module_name), class_name)


def load_scene_config(name: str, config: str | Path | Mapping[str, Any] | SceneConfig | None = None) -> SceneConfig:
    """The scene's config from defaults (``None``), a YAML path, a mapping or a ready config object.

    A mapping or a YAML file is merged key by key over the scene's own defaults, nested sections
    included (:mod:`spnets_gym.config`'s merge rule).

    Raises:
        ConfigError: an unknown key, a wrong type or range, another scene's config object, or a ``config``
            that is none of the accepted kinds.
    """
    cls = scene_class(name).config_class
    if config is None:
        return cls()
    if isinstance(config, SceneConfig):
        if not isinstance(config, cls):
            raise ConfigError(f"scene {name!r} needs a {cls.__name__}, got {type(config).__name__}")
        return config
    if isinstance(config, Mapping):
        return from_dict(cls, config)
    if isinstance(config, (str, Path)):
        return load_yaml(cls, config)
    raise ConfigError(f"scene {name!r}: config must be None, a YAML path, a mapping or a {cls.__name__}, "
                      f"got {type(config).__name__} {config!r}")


def make_scene(name: str, config: str | Path | Mapping[str, Any] | SceneConfig | None = None, **kwargs: Any) -> Scene:
    """Build scene ``name``; keyword arguments (``device``, ``dtype``) go to its constructor."""
    return scene_class(name)(load_scene_config(name, config), **kwargs)
