"""The systemd notification protocol (sd_notify) over $NOTIFY_SOCKET, with the standard library only.

The service manager passes an AF_UNIX datagram socket address in $NOTIFY_SOCKET: a filesystem path
("/run/systemd/notify") or an abstract-namespace name written with a leading "@". Each datagram is a
newline-separated list of assignments (READY=1, STATUS=..., WATCHDOG=1, STOPPING=1).

The watchdog is enabled when $WATCHDOG_USEC is set and, if $WATCHDOG_PID is set too, it names this
process (otherwise the variables were meant for a parent and are ignored, as sd_watchdog_enabled()
does). systemd expects a ping at least every WATCHDOG_USEC; pinging at half that interval is the
documented recommendation.

Without $NOTIFY_SOCKET (run from a shell) every call is a no-op that returns False, so the daemon
needs no special case for running outside systemd. A failing send never raises: a lost notification
must not take the controller down.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Mapping, MutableMapping

log = logging.getLogger(__name__)

ENV_SOCKET = "NOTIFY_SOCKET"
ENV_WATCHDOG_USEC = "WATCHDOG_USEC"
ENV_WATCHDOG_PID = "WATCHDOG_PID"

# An AF_UNIX address is at most 108 bytes including the terminator (sun_path).
_MAX_PATH = 107


class NotifyError(ValueError):
    """$NOTIFY_SOCKET or $WATCHDOG_USEC holds something this implementation cannot use."""


def parse_address(value: str) -> str | bytes:
    """The socket address for `socket.sendto`: a path (str) or an abstract name (bytes, leading NUL)."""
    if not value:
        raise NotifyError(f"{ENV_SOCKET} is empty")
    if value.startswith("@"):
        name = value[1:].encode()
        if len(name) + 1 > _MAX_PATH:
            raise NotifyError(f"{ENV_SOCKET}: abstract name too long ({len(name)} bytes)")
        return b"\0" + name
    if value.startswith("/"):
        if len(value.encode()) > _MAX_PATH:
            raise NotifyError(f"{ENV_SOCKET}: path too long ({len(value.encode())} bytes)")
        return value
    # systemd >= 254 also knows vsock: addresses (for VMs); a controller never runs that way.
    raise NotifyError(f"{ENV_SOCKET}={value!r}: only absolute paths and '@' abstract names are supported")


def watchdog_interval_s(env: Mapping[str, str], pid: int) -> float | None:
    """The watchdog timeout in seconds that applies to process `pid`, or None when there is none."""
    usec_text = env.get(ENV_WATCHDOG_USEC)
    if not usec_text:
        return None
    pid_text = env.get(ENV_WATCHDOG_PID)
    if pid_text:
        try:
            if int(pid_text) != pid:
                return None
        except ValueError as exc:
            raise NotifyError(f"{ENV_WATCHDOG_PID}={pid_text!r} is not a process id") from exc
    try:
        usec = int(usec_text)
    except ValueError as exc:
        raise NotifyError(f"{ENV_WATCHDOG_USEC}={usec_text!r} is not an integer") from exc
    if usec <= 0:
        raise NotifyError(f"{ENV_WATCHDOG_USEC}={usec} must be positive")
    return usec / 1e6


def _clean(value: str) -> str:
    # A newline inside a value would start a new assignment in the datagram.
    return " ".join(str(value).split())


class Notifier:
    """One datagram socket to the service manager, shared by all threads."""

    def __init__(self, address: str | bytes | None, watchdog_s: float | None = None) -> None:
        self.address = address
        self.watchdog_s = watchdog_s if address is not None else None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._failed = False
        self.sent = 0
        self.errors = 0
        if address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @classmethod
    def from_environ(cls, env: MutableMapping[str, str] | None = None, unset: bool = True,
                     pid: int | None = None) -> Notifier:
        """Read $NOTIFY_SOCKET, $WATCHDOG_USEC and $WATCHDOG_PID.

        With `unset` the variables are removed from the environment afterwards (like sd_notify's
        unset_environment), so child processes such as the log writer cannot mistake them for theirs.
        """
        env = os.environ if env is None else env
        pid = os.getpid() if pid is None else pid
        raw = env.get(ENV_SOCKET)
        address = parse_address(raw) if raw else None
        watchdog = watchdog_interval_s(env, pid)
        if unset:
            for name in (ENV_SOCKET, ENV_WATCHDOG_USEC, ENV_WATCHDOG_PID):
                env.pop(name, None)
        return cls(address, watchdog)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    @property
    def watchdog_enabled(self) -> bool:
        return self.watchdog_s is not None

    def send(self, **fields: object) -> bool:
        """Send one datagram with `NAME=value` lines, e.g. send(READY=1, STATUS="idle")."""
        if self._sock is None:
            return False
        payload = "\n".join(f"{name}={_clean(str(value))}" for name, value in fields.items())
        with self._lock:
            if self._sock is None:
                return False
            try:
                # never block: a notify socket nobody reads must not hang the service
                self._sock.sendto(payload.encode(), socket.MSG_DONTWAIT, self.address)  # type: ignore[arg-type]
            except OSError as exc:
                self.errors += 1
                if not self._failed:  # say it once, not at every watchdog ping
                    log.warning("sd_notify to %r failed: %s", self.address, exc)
                    self._failed = True
                return False
            self.sent += 1
            self._failed = False
            return True

    def ready(self, status: str | None = None) -> bool:
        if status is None:
            return self.send(READY=1)
        return self.send(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        return self.send(STATUS=text)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        if status is None:
            return self.send(STOPPING=1)
        return self.send(STOPPING=1, STATUS=status)

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more time in the current start-up or stop phase (EXTEND_TIMEOUT_USEC)."""
        return self.send(EXTEND_TIMEOUT_USEC=int(seconds * 1e6))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
