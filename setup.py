"""Optional compiled hot path for a wheel or `pip install`: RTCONTROL_COMPILE=1 compiles the
per-cycle modules (rtcontrol.compiled.HOT_MODULES) with mypyc from the same sources; without it,
without a C compiler, or when the compilation fails, the package installs as pure Python and
runs the same. The project's metadata is in pyproject.toml."""

from __future__ import annotations

import os
import shutil
import sys

from setuptools import setup
from setuptools.command.build import build
from setuptools.command.build_ext import build_ext


def _hot_modules() -> tuple[tuple[str, ...], str]:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    try:
        from rtcontrol.compiled import GROUP_NAME, HOT_MODULES
    finally:
        sys.path.pop(0)
    return HOT_MODULES, GROUP_NAME


def _compiled_extensions() -> list:
    if os.environ.get("RTCONTROL_COMPILE", "") in ("", "0"):
        return []
    cc = os.environ.get("CC", "").split()
    compiler = cc[0] if cc else "cc"
    if shutil.which(compiler) is None and (cc or shutil.which("gcc") is None):
        print(f"RTCONTROL_COMPILE: no C compiler ({compiler}); installing the pure-Python modules",
              file=sys.stderr)
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        print("RTCONTROL_COMPILE: mypyc (mypy) is not installed in the build environment; "
              "installing the pure-Python modules", file=sys.stderr)
        return []
    modules, group = _hot_modules()
    paths = [m.replace(".", "/") + ".py" for m in modules]
    exts = mypycify(paths, opt_level="3", group_name=group)
    for ext in exts:
        # CPython rounds a*b and +c separately: no fused multiply-add, bit-identical to pure
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


class FreshBuild(build):
    """No extension module left in build/ by an earlier build goes into this one: a pure build
    stays pure, a compiled one holds only what this build compiled from these sources."""

    def run(self) -> None:
        for base in {self.build_lib, self.build_platlib, self.build_purelib}:
            root = os.path.join(base, "rtcontrol")
            for folder, _dirs, files in os.walk(root):
                for name in files:
                    if name.endswith((".so", ".pyd")):
                        os.remove(os.path.join(folder, name))
        super().run()


class OptionalBuildExt(build_ext):
    """A failed compilation leaves the pure-Python package, complete and working."""

    def finalize_options(self) -> None:
        super().finalize_options()
        self.force = True    # never an object or module of an earlier build

    def run(self) -> None:
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back to pure
            print(f"RTCONTROL_COMPILE: compiling failed ({exc}); installing the pure-Python modules",
                  file=sys.stderr)
            # a module's stub built without the group's shared library would not import
            for ext in self.extensions:
                path = self.get_ext_fullpath(ext.name)
                if os.path.exists(path):
                    os.remove(path)
            self.extensions = []


exts = _compiled_extensions()
setup(ext_modules=exts, cmdclass={"build": FreshBuild, "build_ext": OptionalBuildExt})
