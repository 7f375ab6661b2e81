"""Configuration loading: unknown keys, wrong types, non-finite numbers and bad ranges are rejected by name."""

from __future__ import annotations

import pytest

from spnets_gym.config import ConfigError, from_dict, load_yaml, to_dict
from spnets_gym.physics.pbf import FluidConfig, SPNetConfig
from spnets_gym.jobs.simulate import FallingBlockConfig


def test_nested_values_and_defaults() -> None:
    """Nested dataclasses, tuples and optional values load; missing keys keep their defaults."""
    config = from_dict(FallingBlockConfig, {"steps": 5, "physics": {"iterations": 4, "relaxation": None,
                                                                    "terms": {"cohesion": False}}})
    assert config.steps == 5 and config.physics.iterations == 4 and config.physics.relaxation is None
    assert config.physics.terms.cohesion is False and config.physics.terms.pressure is True
    assert config.fluid == FluidConfig()
    assert from_dict(FallingBlockConfig, to_dict(config)) == config


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"stepz": 3}, "stepz"),
        ({"physics": {"iteration": 3}}, "physics.iteration"),
        ({"physics": {"timestep": float("nan")}}, "physics.timestep"),
        ({"physics": {"timestep": float("inf")}}, "physics.timestep"),
        ({"physics": {"gravity": [0, "down", 0]}}, r"physics.gravity\[1\]"),
        ({"physics": {"iterations": 2.5}}, "physics.iterations"),
        ({"fluid": {"viscosity": -1.0}}, "viscosity"),
        ({"physics": {"timestep": 0.0}}, "timestep"),
        ({"video_format": "avi"}, "video_format"),
        ({"block_particles": [10, 10]}, "block_particles"),
    ],
)
def test_bad_values_are_rejected_by_name(data, message) -> None:
    """Each bad entry raises ConfigError whose message names the key."""
    with pytest.raises(ConfigError, match=message):
        from_dict(FallingBlockConfig, data)


def test_load_yaml_reports_the_file(tmp_path) -> None:
    """A YAML file with a typo raises an error that names the file and the key."""
    path = tmp_path / "bad.yaml"
    path.write_text("physics:\n  smoothing_radiuss: 0.1\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.*smoothing_radiuss"):
        load_yaml(FallingBlockConfig, path)
    with pytest.raises(ConfigError, match="not found"):
        load_yaml(SPNetConfig, tmp_path / "missing.yaml")


def test_shipped_configs_load() -> None:
    """Every YAML preset under configs/simulate loads."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs" / "simulate"
    paths = sorted(root.glob("*.yaml"))
    assert paths
    for path in paths:
        load_yaml(FallingBlockConfig, path)


def test_yaml_reads_exponent_floats_without_a_dot(tmp_path) -> None:
    """YAML 1.2 floats: ``1e-3`` is a number in files and in ``--set`` (PyYAML's 1.1 rules made it a string)."""
    from spnets_gym.jobs.base import parse_set_options
    from spnets_gym.config import load_yaml_text, read_yaml

    assert load_yaml_text("a: 1e-3\nb: 2.5e-5\nc: 1E5\nd: -3e+2\ne: 7\nf: 1e3x\ng: .5") == {
        "a": 1e-3, "b": 2.5e-5, "c": 1e5, "d": -300.0, "e": 7, "f": "1e3x", "g": 0.5}
    assert isinstance(load_yaml_text("e: 7")["e"], int)
    path = tmp_path / "c.yaml"
    path.write_text("learning_rate: 1e-3\n")
    assert read_yaml(path) == {"learning_rate": 1e-3}
    assert parse_set_options(["algorithm.learning_rate=1e-3"]) == {"algorithm": {"learning_rate": 1e-3}}


def test_yaml_rejects_a_key_given_twice(tmp_path) -> None:
    """A key twice in one mapping is an error naming the key and the file (PyYAML keeps the last silently);
    the same key in different mappings, and a merge key overridden by the mapping, are fine."""
    from spnets_gym.config import load_yaml_text, read_yaml

    path = tmp_path / "twice.yaml"
    path.write_text("algorithm:\n  action_noise: 0.3\n  critic: {hidden: [8]}\n  action_noise: 0.2\n")
    with pytest.raises(ConfigError, match=r"(?s)twice.yaml.*duplicate key 'action_noise' \(first on line 2\)"):
        read_yaml(path)
    assert load_yaml_text("a: {x: 1}\nb: {x: 2}\n") == {"a": {"x": 1}, "b": {"x": 2}}
    assert load_yaml_text("base: &b {x: 1, y: 2}\nover: {<<: *b, x: 3}\n")["over"] == {"x": 3, "y": 2}
