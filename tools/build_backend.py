"""The build backend: setuptools, plus mypy in the build environment when the compiled hot path
is asked for (RTCONTROL_COMPILE=1, see setup.py). Everything else is setuptools.build_meta."""

from __future__ import annotations

import os
from typing import Any

from setuptools import build_meta as _orig
from setuptools.build_meta import *  # noqa: F403 - this module is setuptools' backend, extended

COMPILE_ENV = "RTCONTROL_COMPILE"
MYPYC_REQUIREMENT = "mypy>=1.10"


def _compile() -> bool:
    return os.environ.get(COMPILE_ENV, "") not in ("", "0")


def get_requires_for_build_wheel(config_settings: dict[str, Any] | None = None) -> list[str]:
    extra = [MYPYC_REQUIREMENT] if _compile() else []
    return [*_orig.get_requires_for_build_wheel(config_settings), *extra]


def get_requires_for_build_editable(config_settings: dict[str, Any] | None = None) -> list[str]:
    extra = [MYPYC_REQUIREMENT] if _compile() else []
    return [*_orig.get_requires_for_build_editable(config_settings), *extra]
