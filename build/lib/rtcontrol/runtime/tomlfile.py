"""Reading a TOML file: every problem becomes one ConfigError naming the file."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from rtcontrol.core.validate import ConfigError


def read_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    """(parsed dict, file text); a missing or unreadable file, non-UTF-8 text and TOML syntax
    errors are ConfigError."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read: {exc.strerror or exc}", str(p)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError("<file>", f"not UTF-8 text: {exc}", str(p)) from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<syntax>", f"invalid TOML: {exc}", str(p)) from None
