"""Helpers shared by every config: validation errors that name the field, JSON round trips,
and a named registry with a "did you mean" lookup."""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Callable, Iterable
from typing import Any, Generic, TypeVar


class ConfigError(ValueError):
    """A config field holds a value outside its allowed range (raised before allocation)."""


def check(condition: bool, field: str, message: str) -> None:
    """Raise a ConfigError naming `field` unless `condition` holds."""
    if not condition:
        raise ConfigError(f"config field {field!r}: {message}")


def check_choice(value: str, choices: Iterable[str], field: str) -> None:
    choices = tuple(choices)
    if value not in choices:
        hint = difflib.get_close_matches(value, choices, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise ConfigError(f"config field {field!r}: got {value!r}, expected one of {choices}{extra}")


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def to_json(config: Any) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) frozen dataclass from `to_dict` output; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown config fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = from_dict(hint, value)
        elif _is_tuple_hint(hint) and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _is_tuple_hint(hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if origin is tuple:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_is_tuple_hint(arg) for arg in typing.get_args(hint))
    return False


C = TypeVar("C")


class Registry(Generic[C]):
    """Named configs, built lazily by zero-argument factories."""

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[[], C]] = {}

    def register(self, name: str) -> Callable[[Callable[[], C]], Callable[[], C]]:
        def decorator(factory: Callable[[], C]) -> Callable[[], C]:
            if name in self._factories:
                raise ValueError(f"{self.kind} config {name!r} registered twice")
            self._factories[name] = factory
            return factory

        return decorator

    def names(self) -> list[str]:
        return sorted(self._factories)

    def get(self, name: str) -> C:
        if name not in self._factories:
            hints = difflib.get_close_matches(name, self._factories, n=3, cutoff=0.5)
            hint = f" Did you mean {' or '.join(repr(h) for h in hints)}?" if hints else ""
            raise KeyError(
                f"unknown {self.kind} config {name!r}.{hint} Known: {', '.join(self.names())}"
            )
        return self._factories[name]()
