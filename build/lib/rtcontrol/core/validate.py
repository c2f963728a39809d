"""Typed access to parsed TOML tables with errors that name the key.

Pure: works on dicts already parsed; reading files belongs to the caller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


class ConfigError(ValueError):
    """An invalid configuration value; the message names the file and key."""

    def __init__(self, key: str, message: str, source: str = "") -> None:
        self.key = key
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {message}")


class Table:
    """A view on one TOML table that remembers its dotted path for error messages."""

    def __init__(self, data: Mapping[str, Any], path: str = "", source: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path or "<root>", "expected a table", source)
        self.data = data
        self.path = path
        self.source = source
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ConfigError:
        return ConfigError(self.key(name), message, self.source)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self._used.add(name)
        if name not in self.data:
            if default is ...:
                raise self.error(name, "missing required key")
            return default
        return self.data[name]

    def table(self, name: str, default: Any = ...) -> Table:
        value = self.raw(name, {} if default is not ... else ...)
        if not isinstance(value, Mapping):
            raise self.error(name, f"expected a table, got {type(value).__name__}")
        return Table(value, self.key(name), self.source)

    def number(self, name: str, default: Any = ..., *, min: float | None = None,
               max: float | None = None, positive: bool = False, nonnegative: bool = False) -> float:
        value = self.raw(name, default)
        return check_number(value, self.key(name), self.source, min=min, max=max,
                            positive=positive, nonnegative=nonnegative)

    def integer(self, name: str, default: Any = ..., *, min: int | None = None,
                max: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {value!r}")
        if min is not None and value < min:
            raise self.error(name, f"must be >= {min}, got {value}")
        if max is not None and value > max:
            raise self.error(name, f"must be <= {max}, got {value}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {value!r}")
        return value

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def vector(self, name: str, length: int, default: Any = ..., *, broadcast: bool = False,
               **bounds: Any) -> tuple[float, ...]:
        """A list of `length` numbers; with broadcast, one number stands for all."""
        value = self.raw(name, default)
        key = self.key(name)
        if broadcast and not isinstance(value, list):
            value = [value] * length
        if not isinstance(value, list) or len(value) != length:
            raise ConfigError(key, f"expected a list of {length} numbers, got {value!r}", self.source)
        return tuple(check_number(v, f"{key}[{i}]", self.source, **bounds) for i, v in enumerate(value))

    def unknown_keys(self) -> list[str]:
        return [self.key(k) for k in self.data if k not in self._used]


def check_number(value: Any, key: str, source: str = "", *, min: float | None = None,
                 max: float | None = None, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, f"expected a number, got {value!r}", source)
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(key, f"must be finite, got {value!r}", source)
    if positive and v <= 0.0:
        raise ConfigError(key, f"must be > 0, got {value!r}", source)
    if nonnegative and v < 0.0:
        raise ConfigError(key, f"must be >= 0, got {value!r}", source)
    if min is not None and v < min:
        raise ConfigError(key, f"must be >= {min}, got {value!r}", source)
    if max is not None and v > max:
        raise ConfigError(key, f"must be <= {max}, got {value!r}", source)
    return v
