"""Argument helpers shared by the commands (not a command itself)."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from rtcontrol.configdir import ConfigDir, resolve
from rtcontrol.exitcodes import CommandError, ExitCode

CONFIG_HELP = ("configuration directory (default: $RTCONTROL_CONFIG, else the packaged defaults; "
               "`rtcontrol init-config DIR` writes a copy to edit)")


def add_config_argument(parser: argparse.ArgumentParser, help: str = CONFIG_HELP) -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="DIR", help=help)


def config_dir(args: argparse.Namespace, *, service: bool = False) -> ConfigDir:
    return resolve(getattr(args, "config", None), service=service)


def require_plotting(option: str = "--plot") -> None:
    """Fail before any work when the plotting extra is missing."""
    if importlib.util.find_spec("matplotlib") is None:
        raise CommandError(ExitCode.USAGE, f"{option} needs matplotlib, which is not installed: "
                           "pip install 'rtcontrol[plot]'")


def output_dir(path: str | Path, what: str) -> Path:
    """Create an output directory up front, so a bad path fails before the work starts."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(ExitCode.CONFIG, f"{what} {p}: cannot create: {exc.strerror or exc}") from None
    if not p.is_dir():
        raise CommandError(ExitCode.CONFIG, f"{what} {p}: not a directory")
    return p


def output_file(path: str | Path, what: str) -> Path:
    """The parent directory of an output file must exist and be a directory."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise CommandError(ExitCode.CONFIG, f"{what} {p}: directory {parent} not found")
    if p.is_dir():
        raise CommandError(ExitCode.CONFIG, f"{what} {p}: is a directory")
    return p

