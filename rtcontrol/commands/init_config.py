"""`rtcontrol init-config DIR`: an editable copy of the packaged configuration; `--system` installs
the service's configuration and systemd files from the installed package (docs/daemon.md).

Nothing is overwritten without --force, and every conflict is found before the first file is
written, so a refusal leaves the target as it was.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from pathlib import Path

from rtcontrol.configdir import SYSTEM_DIR, packaged_dir
from rtcontrol.exitcodes import CommandError, ExitCode

HELP = "write an editable copy of the default configuration (or, with --system, install the service)"

# Not configuration: installed by --system to where systemd reads them.
SYSTEM_PARTS = ("systemd", "sysusers.d", "tmpfiles.d")
UNIT = "rtcontrol@.service"
PACKAGED_EXEC = "/opt/rtcontrol/venv/bin/rtcontrol"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", nargs="?", type=Path, metavar="DIR",
                        help="where the configuration set goes (created; not with --system)")
    parser.add_argument("--force", action="store_true", help="overwrite files that exist")
    parser.add_argument("--system", action="store_true",
                        help=f"install for the service: the configuration in {SYSTEM_DIR} (bus.toml set "
                             f"to socketcan), /etc/systemd/system/{UNIT}, sysusers.d and tmpfiles.d "
                             "entries, ExecStart= pointing at this installation")
    parser.add_argument("--root", type=Path, default=Path("/"), metavar="DIR",
                        help="with --system: install below DIR instead of / (packaging, tests)")


def config_files() -> dict[str, Path]:
    """Relative name -> packaged file, for the configuration set (not the systemd parts)."""
    base = packaged_dir()
    out: dict[str, Path] = {}
    for path in sorted(base.rglob("*")):
        rel = path.relative_to(base)
        if path.is_file() and rel.parts[0] not in SYSTEM_PARTS and "__pycache__" not in rel.parts:
            out[rel.as_posix()] = path
    return out


def executable() -> str:
    """The console script of this installation, for ExecStart=."""
    beside = Path(sys.executable).parent / "rtcontrol"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rtcontrol") or PACKAGED_EXEC


def unit_text(exec_path: str) -> str:
    text = (packaged_dir() / "systemd" / UNIT).read_text()
    return text.replace(PACKAGED_EXEC, exec_path)


def system_bus_toml(text: str) -> str:
    """The packaged bus.toml names the in-process virtual bus; the service runs on SocketCAN
    (under the unit template the channel comes from the instance name, rtcontrol@can0)."""
    text = re.sub(r'(?m)^interface = "virtual"( *)', r'interface = "socketcan"\1', text, count=1)
    return re.sub(r'(?m)^channel = "rtcontrol"( *)', r'channel = "can0"   \1', text, count=1)


def plan_files(args: argparse.Namespace) -> dict[Path, str | Path]:
    """Target path -> packaged source file or text, for what this invocation writes."""
    if args.system:
        if args.directory is not None:
            raise CommandError(ExitCode.USAGE, "--system installs to fixed places: give no DIR "
                               "(use --root to install below another root)")
        root = args.root
        etc = root / "etc"
        conf = root / SYSTEM_DIR.relative_to("/")
        out: dict[Path, str | Path] = {conf / rel: src for rel, src in config_files().items()}
        out[conf / "bus.toml"] = system_bus_toml((packaged_dir() / "bus.toml").read_text())
        out[etc / "systemd" / "system" / UNIT] = unit_text(executable())
        out[etc / "sysusers.d" / "rtcontrol.conf"] = packaged_dir() / "sysusers.d" / "rtcontrol.conf"
        out[etc / "tmpfiles.d" / "rtcontrol.conf"] = packaged_dir() / "tmpfiles.d" / "rtcontrol.conf"
        return out
    if args.directory is None:
        raise CommandError(ExitCode.USAGE, "give the target DIR (or --system)")
    if args.root != Path("/"):
        raise CommandError(ExitCode.USAGE, "--root goes with --system")
    if args.directory.exists() and not args.directory.is_dir():
        raise CommandError(ExitCode.CONFIG, f"{args.directory}: exists and is not a directory")
    return {args.directory / rel: src for rel, src in config_files().items()}


def run(args: argparse.Namespace) -> int:
    files = plan_files(args)
    existing = sorted(str(p) for p in files if p.exists() or p.is_symlink())
    if existing and not args.force:
        more = f" and {len(existing) - 1} more" if len(existing) > 1 else ""
        raise CommandError(ExitCode.REFUSED, f"{existing[0]}{more} exist(s); nothing written "
                           "(--force overwrites)")
    try:
        for target, source in files.items():
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(source, Path):
                shutil.copyfile(source, target)
            else:
                target.write_text(source)
    except OSError as exc:
        raise CommandError(ExitCode.CONFIG, f"{exc.filename or ''}: cannot write: "
                           f"{exc.strerror or exc}") from None
    if args.system:
        root = "" if args.root == Path("/") else f" --root={args.root}"
        print(f"installed {len(files)} files below {args.root}; next:\n"
              f"  systemd-sysusers{root}            # user and group rtcontrol\n"
              f"  systemd-tmpfiles --create{root}   # /var/lib/rtcontrol, /var/log/rtcontrol\n"
              f"  edit {SYSTEM_DIR}/*.toml, then: rtcontrol check-config {SYSTEM_DIR}\n"
              "  systemctl daemon-reload && systemctl enable --now rtcontrol@can0")
    else:
        print(f"wrote {len(files)} files to {args.directory}; edit them, check with "
              f"`rtcontrol check-config {args.directory}`, use with --config {args.directory}")
    return ExitCode.OK
