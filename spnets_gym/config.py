"""Configuration as data: YAML files validated into frozen dataclasses.

:func:`from_dict` builds a (possibly nested) dataclass from a mapping and rejects, with an error that
names the offending key path, anything a typo or a bad edit would silently change: unknown keys,
wrong types, NaN/inf numbers. Range checks live in each dataclass's ``__post_init__`` and are
re-raised with the key path. Defaults live in code, so an installed wheel works without ``configs/``.

**The merge rule** (one rule, wherever a config enters: code, YAML, a mapping, ``gym.make(config=...)``,
trainer configs): a mapping is merged key by key over a *base* config. Keys it does not name keep the
base's value, and a nested section (a dataclass-valued field) given as a mapping is merged the same way
over the base's section — the section of *this* config class (e.g. ``PouringConfig().physics``, with its
six collision sub-steps), never the section class's own defaults. A free-form mapping field (an env's
``overrides``, a start ``variation``) merges key by key over the base's mapping in the same way, so
``--set env.overrides.physics.smooth=true`` adds to a trainer config's overrides instead of dropping them.
Lists and scalars replace whole.
Without an explicit base the base is the class's defaults.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence, TypeVar

import yaml

__all__ = ["ConfigError", "from_dict", "merge", "read_yaml", "load_yaml", "to_dict", "require_numbers",
           "require_integers", "field_default"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type, non-finite or out of range."""


def _check_number(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    return value


def field_default(cls: type, name: str) -> Any:
    """The default value of dataclass field ``name`` of ``cls`` (its factory called), or ``MISSING``."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
            return f.default
    raise KeyError(name)


def _merged_mapping(base: Mapping[str, Any], value: Mapping[str, Any]) -> dict[str, Any]:
    """``value`` merged key by key over ``base`` (nested mappings the same way; anything else replaces)."""
    merged = dict(base)
    for key, item in value.items():
        below = merged.get(key)
        merged[key] = _merged_mapping(below, item) if isinstance(below, Mapping) and isinstance(item, Mapping) else item
    return merged


def _convert(value: Any, annotation: Any, path: str, base: Any = dataclasses.MISSING) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:  # free-form (EnvSpec.overrides, StartConfig.variation): mappings merge key by key too
        if dataclasses.is_dataclass(base) and not isinstance(base, type) and isinstance(value, Mapping):
            return from_dict(type(base), value, path=path, base=base)  # a section typed by another field (a trainer's)
        return _merged_mapping(base, value) if isinstance(base, Mapping) and isinstance(value, Mapping) else value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                option_base = base if dataclasses.is_dataclass(option) and isinstance(base, option) else dataclasses.MISSING
                return _convert(value, option, path, option_base)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: {value!r} matches none of {args}")
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        return from_dict(annotation, value, path=path, base=None if base is dataclasses.MISSING else base)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {list(args)}, got {value!r}")
        return value
    if annotation is float:
        return float(_check_number(value, path))
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported field type {annotation!r}")  # pragma: no cover - a code bug


def from_dict(cls: type[T], data: Mapping[str, Any] | None, *, path: str = "", base: T | None = None) -> T:
    """Build dataclass ``cls`` from ``data`` merged over ``base`` (default: ``cls``'s defaults).

    Keys ``data`` does not name keep the base's values; a nested section given as a mapping merges key by
    key over the base's section (see the module docs: one merge rule everywhere).

    Raises:
        ConfigError: unknown key, wrong type, non-finite number or a range error from ``__post_init__``.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or cls.__name__}: expected a mapping, got {data!r}")
    if base is not None and not isinstance(base, cls):
        raise ConfigError(f"{path or cls.__name__}: the base must be a {cls.__name__}, got {type(base).__name__}")
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    known = {f.name for f in fields}
    unknown = sorted(str(k) for k in set(data) - known)
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(f"unknown key(s) {', '.join(where + k for k in unknown)} for {cls.__name__}; "
                          f"known keys: {', '.join(sorted(known))}")
    kwargs: dict[str, Any] = {}
    if base is not None:
        kwargs = {f.name: getattr(base, f.name) for f in fields}
    for key, value in data.items():
        section = getattr(base, key) if base is not None else dataclasses.MISSING
        if section is dataclasses.MISSING and isinstance(value, Mapping):
            section = field_default(cls, key)  # the nested section of *this* class, e.g. PouringConfig().physics
        kwargs[key] = _convert(value, hints[key], f"{path}.{key}" if path else key, section)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{path or cls.__name__}: {error}") from error


def merge(config: T, overrides: Mapping[str, Any] | None, *, path: str = "") -> T:
    """``config`` with ``overrides`` merged in by the module's merge rule (a new, validated object)."""
    return from_dict(type(config), overrides, path=path, base=config)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats and unique keys.

    - ``1e-3``, ``1E5`` and ``2e+2`` are numbers, not strings: PyYAML follows YAML 1.1, where a float needs a
      dot (``1.0e-3``), so ``learning_rate: 1e-3`` would be the string ``"1e-3"`` and fail validation.
    - A key given twice in one mapping is an error naming it and both lines (YAML requires unique keys;
      PyYAML would silently keep the last value).
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:  # the mapping's own keys (merge keys ``<<`` may be overridden)
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, (str, int, float, bool)) and key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark,
                    f"duplicate key {key!r} (first on line {seen[key].line + 1})", key_node.start_mark)
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load_yaml_text(text: Any) -> Any:
    """Parse YAML text (or a stream) like ``yaml.safe_load``, with YAML 1.2 floats (``1e-3`` is a number)."""
    return yaml.load(text, Loader=_Loader)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML file (empty for an empty file); ``ConfigError`` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    with path.open() as handle:
        try:
            data = load_yaml_text(handle)
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: not valid YAML: {error}") from error
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of config keys at the top level, got {type(data).__name__}")
    return dict(data)


def load_yaml(cls: type[T], path: str | Path, *, section: str | None = None, base: T | None = None) -> T:
    """Load ``cls`` from a YAML file (optionally one top-level ``section`` of it), merged over ``base``."""
    data = read_yaml(path)
    if section is not None:
        data = data.get(section, {})
    try:
        return from_dict(cls, data, base=base)
    except ConfigError as error:
        raise ConfigError(f"{path}: {error}") from error


def to_dict(config: Any) -> dict[str, Any]:
    """Plain ``dict`` (tuples as lists) of a dataclass, ready for YAML/JSON."""
    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value
    return plain(dataclasses.asdict(config))


def require_numbers(config: Any, names: Sequence[str], *, minimum: float | None = None, strict: bool = False) -> None:
    """Check that each field ``names`` of ``config`` is a finite number (``> minimum`` if ``strict``, else ``>=``).

    For ``__post_init__`` range checks; raises ``ValueError("<Class>.<field> must be ...")``.
    """
    owner = type(config).__name__
    for name in names:
        value = getattr(config, name)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok and minimum is not None:
            ok = value > minimum if strict else value >= minimum
        if not ok:
            bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
            raise ValueError(f"{owner}.{name} must be a finite number{bound}, got {value!r}")


def require_integers(config: Any, names: Sequence[str], *, minimum: int = 0, allow_none: bool = False) -> None:
    """Check that each field ``names`` of ``config`` is an integer (not a bool) ``>= minimum``.

    For ``__post_init__`` range checks; raises ``ValueError("<Class>.<field> must be an integer >= ...")``.
    ``allow_none`` also accepts ``None`` (an optional setting left unset).
    """
    owner = type(config).__name__
    for name in names:
        value = getattr(config, name)
        if value is None and allow_none:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            either = "None or " if allow_none else ""
            raise ValueError(f"{owner}.{name} must be {either}an integer >= {minimum}, got {value!r}")
