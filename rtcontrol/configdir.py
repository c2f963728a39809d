"""Where a command finds its configuration.

The configuration directory is, in this order: `--config DIR`, then `$RTCONTROL_CONFIG`, then
/etc/rtcontrol for the service (`rtcontrol run`) when it exists, then the defaults packaged with
rtcontrol (rtcontrol/configs). A directory named explicitly (flag or variable) must exist: a typo
is an error, never a silent fall-back to the defaults. Default files (robot.toml, emulator.toml,
the demo trajectory, ...) are taken from the resolved directory and, where it has none, from the
packaged set; paths given on the command line are used as given.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rtcontrol.core.validate import ConfigError

ENV = "RTCONTROL_CONFIG"
SYSTEM_DIR = Path("/etc/rtcontrol")
DEFAULT_TRAJECTORY = "trajectories/paper_spiral_arc.toml"


def packaged_dir() -> Path:
    """The default configuration shipped inside the package (a real directory: rtcontrol is
    installed unzipped by pip, editable or not)."""
    return Path(str(resources.files("rtcontrol") / "configs"))


@dataclass(frozen=True)
class ConfigDir:
    path: Path
    source: str          # "--config", "$RTCONTROL_CONFIG", "/etc/rtcontrol" or "packaged defaults"

    def file(self, name: str) -> Path:
        """`name` (relative, e.g. "robot.toml" or "trajectories/x.toml") in this directory, else
        in the packaged defaults; the first when neither has it, so the error names it."""
        own = self.path / name
        if own.exists():
            return own
        fallback = packaged_dir() / name
        return fallback if fallback.exists() else own

    def describe(self) -> str:
        return f"{self.path} ({self.source})"


def resolve(flag: str | os.PathLike[str] | None, *, service: bool = False,
            environ: Mapping[str, str] | None = None, system_dir: Path = SYSTEM_DIR,
            flag_name: str = "--config") -> ConfigDir:
    """The configuration directory by the precedence above; ConfigError when a named one is missing."""
    found = candidate(flag, service=service, environ=environ, system_dir=system_dir, flag_name=flag_name)
    if not found.path.is_dir():
        what = "not a directory" if found.path.exists() else "not found"
        raise ConfigError("<directory>", f"configuration directory {what} (from {found.source})",
                          str(found.path))
    return found


def candidate(flag: str | os.PathLike[str] | None, *, service: bool = False,
              environ: Mapping[str, str] | None = None, system_dir: Path = SYSTEM_DIR,
              flag_name: str = "--config") -> ConfigDir:
    """The directory the precedence picks, not yet checked (the service checks it itself, so that
    systemd's STATUS= carries the reason)."""
    env = os.environ if environ is None else environ
    if flag is not None and str(flag) != "":
        return ConfigDir(Path(flag), flag_name)
    if env.get(ENV):
        return ConfigDir(Path(env[ENV]), f"${ENV}")
    if service and system_dir.is_dir():
        return ConfigDir(system_dir, str(system_dir))
    return ConfigDir(packaged_dir(), "packaged defaults")


def default_file(given: str | os.PathLike[str] | None, name: str, config: ConfigDir) -> Path:
    """A file option: as given when given, else `name` resolved through `config`."""
    return Path(given) if given is not None and str(given) != "" else config.file(name)
