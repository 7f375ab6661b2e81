"""Declarative task variations: each scene lists its keys once, the base class parses and samples them.

A scene's variation (target bowl, target grams, catching's switch time, ...) is a mapping of ``(B,)``
tensors in :attr:`SceneState.variation`. Scenes declare one :class:`VariationSpec` per key
(:meth:`Scene.variation_specs`); :func:`parse_variation` turns what a user passes — a scalar for the
whole batch or ``B`` values, as Python numbers, NumPy values or tensors — into checked tensors, and
samples every key that was not given. Anything that is not a real number (``None``, strings, bools,
complex numbers, dates, masked arrays), a non-integer for an integer key, a value outside the range or
not among the choices raises ``ValueError`` naming the key and the accepted values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["VariationSpec", "parse_variation", "real_array"]


@dataclass(frozen=True)
class VariationSpec:
    """One key of a scene's task variation.

    Attributes:
        name: the key (``"target_bowl"``).
        kind: ``"int"`` (a ``(B,)`` long tensor) or ``"float"`` (a ``(B,)`` tensor in the scene's dtype).
        low: smallest accepted value (``None``: unbounded).
        high: largest accepted value (``None``: unbounded).
        exclusive: ``low`` and ``high`` themselves are not accepted (an open interval).
        choices: the only accepted values, if any.
        sample_from: values drawn uniformly when the key is not given (default: ``choices``; without
            either, integers uniformly in ``[low, high]`` or reals uniformly in ``[low, high)``).
        unit: the unit, for messages (``"g"``, ``"s"``).
    """

    name: str
    kind: Literal["int", "float"]
    low: float | None = None
    high: float | None = None
    exclusive: bool = False
    choices: tuple[float, ...] | None = None
    sample_from: tuple[float, ...] | None = None
    unit: str = ""

    def describe(self) -> str:
        """The accepted values in words (for error messages)."""
        unit = f" {self.unit}" if self.unit else ""
        if self.choices is not None:
            return f"one of {list(self.choices)}{unit}"
        kind = "integers" if self.kind == "int" else "numbers"
        if self.low is None and self.high is None:
            return f"finite {kind}"
        brackets = "()" if self.exclusive else "[]"
        return f"{kind} in {brackets[0]}{self.low:g}, {self.high:g}{brackets[1]}{unit}"


def real_array(value: Any, what: str) -> np.ndarray:
    """``value`` as a float64 NumPy array if it holds only real numbers (ints or floats), else ``ValueError``.

    Rejects ``None``, strings, bools, complex numbers, dates and durations, objects, masked arrays;
    tensors are detached and moved to the CPU (``requires_grad`` is fine).
    """
    if isinstance(value, np.ma.MaskedArray):
        raise ValueError(f"{what} must be real numbers, got a masked array")
    if isinstance(value, Tensor):
        if value.dtype == torch.bool or value.is_complex():
            raise ValueError(f"{what} must be real numbers, got a {value.dtype} tensor")
        return value.detach().cpu().double().numpy()
    if isinstance(value, int) and not isinstance(value, bool):
        value = float(value)  # an int beyond int64 (2**64) is still a real number, just out of any range
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{what} must be real numbers, got {value!r}") from error
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{what} must be real numbers, got {value!r} ({array.dtype})")
    return array.astype(np.float64)


def _parse_one(spec: VariationSpec, value: Any, batch_size: int, scene: str) -> np.ndarray:
    key = f"{scene}: variation {spec.name!r}"
    array = real_array(value, key)
    if array.ndim == 0:
        array = np.full(batch_size, float(array))
    if array.shape != (batch_size,):
        raise ValueError(f"{key} must be a number or have shape ({batch_size},), got shape {array.shape}")
    bad = ~np.isfinite(array)
    if spec.kind == "int":
        bad |= np.isfinite(array) & (array != np.round(array))
    if spec.choices is not None:
        bad |= ~np.isin(array, np.asarray(spec.choices, dtype=np.float64))
    if spec.low is not None:
        bad |= (array <= spec.low) if spec.exclusive else (array < spec.low)
    if spec.high is not None:
        bad |= (array >= spec.high) if spec.exclusive else (array > spec.high)
    if bad.any():
        raise ValueError(f"{key} must be {spec.describe()}, got {value!r}")
    return array


def _sample(spec: VariationSpec, batch_size: int, generator: torch.Generator | None) -> Tensor:
    pool = spec.sample_from if spec.sample_from is not None else spec.choices
    if pool is not None:
        index = torch.randint(len(pool), (batch_size,), generator=generator)
        return torch.tensor(pool, dtype=torch.float64)[index]
    if spec.low is None or spec.high is None:  # pragma: no cover - a scene's declaration bug
        raise ValueError(f"variation {spec.name!r} has no range or choices to sample from")
    if spec.kind == "int":
        return torch.randint(int(spec.low), int(spec.high) + 1, (batch_size,), generator=generator).double()
    device = generator.device if generator is not None else "cpu"
    u = torch.rand(batch_size, generator=generator, dtype=torch.float64, device=device).cpu()
    return spec.low + (spec.high - spec.low) * u


def parse_variation(specs: Sequence[VariationSpec], variation: Mapping[str, Any] | None, batch_size: int, *,
                    generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None, scene: str = "scene") -> dict[str, Tensor]:
    """Checked ``(B,)`` tensors for every key of ``specs``: the given values, and samples for the others.

    Keys are sampled in the order of ``specs`` from ``generator`` (the global RNG without one).

    Raises:
        ValueError: ``variation`` is not a mapping, has an unknown key, or a value ``specs`` rejects.
    """
    if variation is None:
        variation = {}
    if not isinstance(variation, Mapping):
        raise ValueError(f"{scene}: variation must be a mapping, got {type(variation).__name__}")
    names = [spec.name for spec in specs]
    unknown = sorted(str(key) for key in variation if key not in names)
    if unknown:
        expected = f"some of {names}" if names else "none (this scene has no variation)"
        raise ValueError(f"{scene}: unknown variation key(s) {unknown}; expected {expected}")
    result: dict[str, Tensor] = {}
    for spec in specs:
        if spec.name in variation:
            values = torch.from_numpy(_parse_one(spec, variation[spec.name], batch_size, scene))
        else:
            values = _sample(spec, batch_size, generator)
        target = torch.long if spec.kind == "int" else dtype
        result[spec.name] = values.to(dtype=target, device=device)
    return result

