"""The one merge rule: a partial config changes exactly the keys it names, over *that scene's* defaults."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterator

import pytest
import yaml

from spnets_gym.config import ConfigError, from_dict, merge, to_dict
from spnets_gym.scenes import SCENES, load_scene_config, make_scene, scene_class
from spnets_gym.scenes.pouring import PouringConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _leaves(data: dict[str, Any], prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    for key, value in data.items():
        if isinstance(value, dict):
            yield from _leaves(value, prefix + (key,))
        else:
            yield prefix + (key,), value


def _nested(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    result: Any = value
    for key in reversed(path):
        result = {key: result}
    return result


def _candidates(value: Any) -> list[Any]:
    """Other valid-looking values of a leaf (tried in order until one passes the range checks)."""
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1]
    if isinstance(value, float):
        return [value * 1.25, value * 0.8, value + 0.01] if value else [0.01, 1.0]
    if value is None:
        return [1.0, 1]
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return [[value[0] + 0.01, *value[1:]], [value[0] - 0.01, *value[1:]]]
    return []


def _sections(config: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(config) if dataclasses.is_dataclass(getattr(config, f.name))]


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_overriding_one_key_of_a_section_changes_exactly_that_key(scene: str) -> None:
    """Every scene × every nested section × every key: a one-key mapping changes that key and nothing else."""
    default = scene_class(scene).config_class()
    before = dict(_leaves(to_dict(default)))
    tried = untried = 0
    for section in _sections(default):
        for path, value in _leaves(to_dict(getattr(default, section)), (section,)):
            for candidate in _candidates(value):
                try:
                    config = load_scene_config(scene, _nested(path, candidate))
                except ConfigError:
                    continue  # outside that key's range: try the next candidate
                after = dict(_leaves(to_dict(config)))
                changed = sorted(k for k in before if before[k] != after[k])
                assert changed == [path], f"{scene}: overriding {'.'.join(path)} changed {changed}"
                tried += 1
                break
            else:
                untried += 1
    assert tried >= 20 and untried <= 3, (tried, untried)


def test_the_issue_reproductions() -> None:
    """The four reported cases: physics, fluid and camera sections keep the scene's own other values."""
    config = from_dict(PouringConfig, {"physics": {"iterations": 4}})
    assert (config.physics.iterations, config.physics.collision_substeps, config.physics.max_speed) == (4, 6, 2.5)
    scene = make_scene("pouring", {"fluid": {"viscosity": 30.0}})
    assert (scene.config.fluid.viscosity, scene.config.fluid.cohesion) == (30.0, 0.0)
    config = load_scene_config("pouring", {"camera": {"width": 160}})
    assert config.camera == PouringConfig().camera
    assert merge(PouringConfig(), {"physics": {"terms": {"viscosity": False}}}).physics.terms.cohesion is False


def test_yaml_merges_like_a_mapping(tmp_path: Path) -> None:
    """A YAML file with a partial section equals the same mapping, over the scene's defaults."""
    path = tmp_path / "pouring.yaml"
    path.write_text("physics:\n  iterations: 3\nfluid: {viscosity: 30.0}\n")
    assert load_scene_config("pouring", path) == load_scene_config("pouring", yaml.safe_load(path.read_text()))
    assert load_scene_config("pouring", path).physics == PouringConfig().physics


def test_gym_make_config_merges_over_the_scene_defaults() -> None:
    """``gym.make(config={"physics": {"iterations": 3}})`` keeps Pouring's six collision sub-steps and speed cap."""
    import gymnasium as gym

    import spnets_gym  # noqa: F401

    env = gym.make("SPNets/Pouring-v0", obs_mode="state", config={"physics": {"iterations": 3}},
                   camera_size=(64, 48))
    config = env.unwrapped.scene.config
    assert config.physics == PouringConfig().physics
    assert config.camera.eye == PouringConfig().camera.eye and config.camera.width == 64
    env.close()


def test_non_config_inputs_are_config_errors() -> None:
    """``config=42`` or another scene's config object is a ConfigError, not a TypeError."""
    with pytest.raises(ConfigError, match="config must be"):
        load_scene_config("pouring", 42)
    with pytest.raises(ConfigError, match="PouringConfig"):
        load_scene_config("pouring", scene_class("plate").config_class())
    with pytest.raises(ConfigError, match="physics.iteratons"):
        load_scene_config("pouring", {"physics": {"iteratons": 3}})


def test_presets_hold_only_values_that_differ_from_the_code() -> None:
    """Every key of every YAML preset under configs/ changes its config: presets are not copies of defaults."""
    from spnets_gym.identify import IdentifyConfig
    from spnets_gym.identify_external import ExternalIdentifyConfig
    from spnets_gym.jobs.evaluate import EvaluateConfig
    from spnets_gym.jobs.simulate import FallingBlockConfig
    from spnets_gym.jobs.train import TrainConfig
    from spnets_gym.perception.train import PerceptionConfig

    schemas = {f"scenes/{name}.yaml": scene_class(name).config_class for name in SCENES}
    schemas.update({"identify/[!s]*.yaml": IdentifyConfig, "identify/splishsplash*.yaml": ExternalIdentifyConfig,
                    "simulate/*.yaml": FallingBlockConfig,
                    "control/*.yaml": EvaluateConfig, "train/*.yaml": TrainConfig,
                    "perception/*.yaml": PerceptionConfig})
    naming = {("env", "scene"), ("trainer",)}  # name what the file is about, even where it is the default
    checked = 0
    for pattern, cls in schemas.items():
        for path in sorted(CONFIGS.glob(pattern)):
            data = yaml.safe_load(path.read_text()) or {}
            preset = from_dict(cls, data)
            for key, _ in _leaves(data):
                if key in naming:
                    continue
                try:
                    without = from_dict(cls, _without(data, key))
                except ConfigError:
                    continue  # the other keys need it
                assert without != preset, \
                    f"{path.relative_to(CONFIGS)}: {'.'.join(key)} repeats the code default (remove it)"
            checked += 1
    assert checked >= 19


def _without(data: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    """``data`` without the leaf at ``path`` (and without sections that become empty)."""
    copy = dict(data)
    if len(path) == 1:
        copy.pop(path[0])
        return copy
    inner = _without(copy[path[0]], path[1:])
    if inner:
        copy[path[0]] = inner
    else:
        copy.pop(path[0])
    return copy


def test_free_form_mappings_merge_key_by_key() -> None:
    """An env's ``overrides`` (and a start ``variation``) merge over the base's mapping, nested keys too:
    ``--set env.overrides.physics.smooth=true`` keeps the trainer config's other overrides."""
    from spnets_gym.config import from_dict, merge
    from spnets_gym.jobs.base import parse_set_options
    from spnets_gym.jobs.train import TrainConfig

    base = from_dict(TrainConfig, {"env": {"scene": "pouring", "obs_mode": "state",
                                           "overrides": {"switch_grams": 2.0, "physics": {"iterations": 4}}},
                                   "algorithm": {"start": {"variation": {"target_grams": 100.0}}}})
    for option in ("env.overrides.physics.smooth=true", "env.overrides={physics: {smooth: true}}"):
        merged = merge(base, parse_set_options([option]))
        assert merged.env.overrides == {"switch_grams": 2.0, "physics": {"iterations": 4, "smooth": True}}
    assert base.env.overrides == {"switch_grams": 2.0, "physics": {"iterations": 4}}  # the base is untouched
    merged = merge(base, parse_set_options(["env.overrides.physics.iterations=2"]))
    assert merged.env.overrides["physics"] == {"iterations": 2}
    assert merged.env.scene_config().physics.iterations == 2
    merged = merge(base, {"algorithm": {"start": {"variation": {"target_grams": 150.0, "extra": 1}}}})
    assert merged.algorithm.start.variation == {"target_grams": 150.0, "extra": 1}
