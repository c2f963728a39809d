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
            environ: dict[str, str] | None = None, system_dir: Path = SYSTEM_DIR) -> ConfigDir:
    """The configuration directory by the precedence above; ConfigError when a named one is missing."""
    env = os.environ if environ is None else environ
    if flag is not None and str(flag) != "":
        return _existing(Path(flag), "--config")
    if env.get(ENV):
        return _existing(Path(env[ENV]), f"${ENV}")
    if service and system_dir.is_dir():
        return ConfigDir(system_dir, str(system_dir))
    return ConfigDir(packaged_dir(), "packaged defaults")


def _existing(path: Path, source: str) -> ConfigDir:
    if not path.is_dir():
        what = "not a directory" if path.exists() else "not found"
        raise ConfigError("<directory>", f"configuration directory {what} (from {source})", str(path))
    return ConfigDir(path, source)


def default_file(given: str | os.PathLike[str] | None, name: str, config: ConfigDir) -> Path:
    """A file option: as given when given, else `name` resolved through `config`."""
    return Path(given) if given is not None and str(given) != "" else config.file(name)
