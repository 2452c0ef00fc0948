"""What the frozen scene configs (lane change, intersection) share: control-step
timing, strict building from plain values, and field replacement.

A scene config is a frozen dataclass with ``duration`` [s],
``simulation_frequency`` and ``policy_frequency`` [Hz], and names its nested
dataclass fields in ``_nested`` (field name -> class), so that a YAML mapping
builds them and an override changes only the sub-fields it names.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

import numpy as np

from ..config import ConfigError


def _check_fields(name: str, cls: type, values: Mapping[str, Any]) -> None:
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ConfigError(f"{name}: unknown field(s) {unknown}")


def _build(name: str, cls: type, values: Mapping[str, Any]):
    """``cls(**values)``, with unknown and missing required fields named."""
    _check_fields(name, cls, values)
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in values
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{name}: missing field(s) {missing}")
    return cls(**values)


def check_finite_fields(obj, prefix: str = "") -> None:
    """Raise ``ConfigError`` naming the field if any number in ``obj``'s fields
    (or in a tuple of them, at any depth) is NaN or infinite."""

    def walk(name: str, v) -> None:
        if isinstance(v, (tuple, list)):
            for i, x in enumerate(v):
                walk(f"{name}[{i}]", x)
        elif isinstance(v, (float, np.floating)) and not np.isfinite(v):
            raise ConfigError(f"{prefix}{name}: expected a finite number, got {v}")

    for f in dataclasses.fields(obj):
        walk(f.name, getattr(obj, f.name))


class SceneConfigMixin:
    """Mixed into the scene dataclasses (see the module docstring)."""

    #: nested dataclass fields: name -> class (built from a mapping by from_dict / replace)
    _nested: ClassVar[dict[str, type]] = {}

    def _check_nested(self, required: tuple[str, ...] = ()) -> None:
        """Raise unless every ``_nested`` field holds its class (or None, unless it
        is ``required``)."""
        for name, kind in self._nested.items():
            value = getattr(self, name)
            optional = name not in required
            if not (isinstance(value, kind) or (optional and value is None)):
                raise ConfigError(f"{name}: expected {'None or ' if optional else ''}a {kind.__name__} "
                                  f"(or a mapping of its fields), got {value!r}")

    def _check_timing(self) -> None:
        """Raise unless the frequencies are positive integers, the simulation's a
        multiple of the control rate, and the duration whole control steps."""
        for name in ("simulation_frequency", "policy_frequency"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"{name}: expected a positive integer [Hz], got {v!r}")
        if self.simulation_frequency % self.policy_frequency:
            raise ConfigError(f"simulation_frequency: {self.simulation_frequency} Hz is not a multiple of "
                              f"policy_frequency {self.policy_frequency} Hz (env.time would drift from the simulation)")
        steps = self.duration * self.policy_frequency
        if not self.duration > 0 or abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"duration: {self.duration} s is not a positive whole number of "
                              f"{1 / self.policy_frequency} s control steps")

    @property
    def duration_steps(self) -> int:
        """Episode length in control steps."""
        return int(round(self.duration * self.policy_frequency))

    @property
    def substeps(self) -> int:
        """Simulator sub-steps per control step."""
        return self.simulation_frequency // self.policy_frequency

    @property
    def dt(self) -> float:
        """Control step [s]."""
        return 1.0 / self.policy_frequency

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """Build from plain values, nested mappings for the ``_nested`` fields;
        an unknown field, at either level, is an error that names it."""
        d = dict(d)
        _check_fields(cls.__name__, cls, d)
        for name, sub in cls._nested.items():
            value = d.get(name)
            if isinstance(value, Mapping):
                d[name] = _build(name, sub, value)
            elif value is not None and not isinstance(value, sub):
                raise ConfigError(f"{name}: expected a mapping of {sub.__name__} fields, got {value!r}")
        return cls(**d)

    def replace(self, **overrides):
        """A copy with some fields changed. A mapping for a nested field changes
        only the sub-fields it names of the current value (where that is None,
        it builds one from the mapping and the sub-config's defaults)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in overrides.items():
            current = values.get(name)
            if name in self._nested and isinstance(value, Mapping) and current is not None:
                _check_fields(name, type(current), value)
                value = dataclasses.replace(current, **value)
            values[name] = value
        return type(self).from_dict(values)
