"""The paper's scenes (appendix D) as differentiable worlds: plate, pouring, catching, ladle.

The scenes are listed once, in :data:`spnets_gym.registry.SCENES` (re-exported here as ``SCENES``).

``make_scene("pouring")`` builds a scene from its code defaults, a YAML file or a mapping:
``make_scene("pouring", config="configs/scenes/pouring.yaml", dtype=torch.float64)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from spnets_gym.config import ConfigError, from_dict, load_yaml
from spnets_gym.registry import SCENES, import_object, scene_entry
from spnets_gym.scenes.base import Scene, SceneConfig

__all__ = ["SCENES", "scene_class", "make_scene", "load_scene_config", "resolve_scene_config"]


def scene_class(name: str) -> type[Scene]:
    """The Scene subclass of scene ``name`` (:data:`spnets_gym.registry.SCENES`); ``ValueError`` lists the known scenes."""
    return import_object(scene_entry(name).scene)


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


def resolve_scene_config(name: str, preset: str | Path | None, overrides: Mapping[str, Any] | None, *,
                         where: str = "") -> SceneConfig:
    """Scene ``name``'s config from a preset YAML file (``None``: the code defaults) with ``overrides`` merged in.

    Args:
        where: the config section that holds ``preset`` and ``overrides`` (``"env."``), for error messages.

    Raises:
        ConfigError: a missing preset file, an unknown key or a bad value (named).
    """
    from spnets_gym.config import merge

    if preset is not None and not Path(preset).is_file():
        raise ConfigError(f"{where}preset: config file not found: {str(preset)!r} (relative paths start at {Path.cwd()})")
    config = load_scene_config(name, None if preset is None else Path(preset))
    return merge(config, overrides, path=f"{where}overrides") if overrides else config


def make_scene(name: str, config: str | Path | Mapping[str, Any] | SceneConfig | None = None, **kwargs: Any) -> Scene:
    """Build scene ``name``; keyword arguments (``device``, ``dtype``) go to its constructor."""
    return scene_class(name)(load_scene_config(name, config), **kwargs)
