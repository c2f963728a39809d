"""Which per-cycle modules run compiled (mypyc extension modules) and which run as pure Python.

The pure-Python sources are the reference and the fallback: `tools/build-compiled` compiles the
modules in HOT_MODULES from the same typed sources into extension modules beside them (Python
imports an extension module before a .py of the same name); without them, or with
RTCONTROL_PURE=1 in the environment, everything runs as pure Python. `rtcontrol --version` and
the log metadata (`rtcontrol/build`) report the kind of every module.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from collections.abc import Sequence
from types import ModuleType

# The per-cycle code, in dependency order. Only these are compiled.
HOT_MODULES = (
    "rtcontrol.core.smallmath",
    "rtcontrol.core.geometry",
    "rtcontrol.core.kinematics",
    "rtcontrol.core.validate",
    "rtcontrol.core.direct_kinematics",
    "rtcontrol.core.control",
    "rtcontrol.core.distribution",
    "rtcontrol.core.safety",
    "rtcontrol.core.dynamics",
    "rtcontrol.core.spd_blocks",
    "rtcontrol.core.predictive",
    "rtcontrol.core.velocity_observer",
    "rtcontrol.runtime.tickio",
    "rtcontrol.runtime.tick",
    "rtcontrol.drivers.emulator.mechanism",
    "rtcontrol.drivers.emulator.drive",
    "rtcontrol.drivers.emulator.emulator",
    "rtcontrol.drivers.transport",
)

# The shared library mypyc builds for the group (rtcontrol/hot__mypyc.*.so).
GROUP_NAME = "rtcontrol.hot"
PURE_ENV = "RTCONTROL_PURE"


def pure_forced() -> bool:
    return os.environ.get(PURE_ENV, "") not in ("", "0")


class _SourceOnly(importlib.abc.MetaPathFinder):
    """Finds the hot modules as .py sources only, so built extension modules are ignored."""

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in HOT_MODULES or not path:
            return None
        leaf = fullname.rpartition(".")[2]
        for entry in path:
            src = os.path.join(entry, leaf + ".py")
            if os.path.isfile(src):
                return importlib.util.spec_from_file_location(fullname, src)
        return None


def install_pure_finder() -> None:
    """With RTCONTROL_PURE=1, make the hot modules import from their sources (idempotent)."""
    if pure_forced() and not any(isinstance(f, _SourceOnly) for f in sys.meta_path):
        sys.meta_path.insert(0, _SourceOnly())


def module_kind(name: str) -> str:
    """'compiled' or 'pure' for an importable module."""
    mod = importlib.import_module(name)
    spec = getattr(mod, "__spec__", None)
    loader = getattr(spec, "loader", None)
    return "compiled" if isinstance(loader, importlib.machinery.ExtensionFileLoader) else "pure"


def kinds() -> dict[str, str]:
    """Every hot module's kind, by module name."""
    return {name: module_kind(name) for name in HOT_MODULES}


def summary(k: dict[str, str] | None = None) -> str:
    """One line: 'compiled (mypyc): all 13 hot modules', 'pure Python', or the mix."""
    k = kinds() if k is None else k
    comp = [n for n, v in k.items() if v == "compiled"]
    if not comp:
        return "pure Python" + (f" ({PURE_ENV}=1)" if pure_forced() else "")
    if len(comp) == len(k):
        return f"compiled (mypyc): all {len(k)} hot modules"
    pure = [n.rpartition(".")[2] for n, v in k.items() if v != "compiled"]
    return f"compiled (mypyc): {len(comp)} of {len(k)} hot modules; pure: {', '.join(pure)}"
