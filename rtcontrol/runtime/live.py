"""Live view: the log's channels served over the Foxglove WebSocket protocol (foxglove.websocket.v1).

Runs inside the log writer process (never the loop's): the writer hands it what it decoded from
the shared-memory ring, decimated. The server is foxglove-sdk's (`foxglove.start_server`), whose
network I/O runs on its own native threads; publishing is a non-blocking hand-over, and a slow
client loses its oldest messages (bounded backlog), never stalls the writer.
"""

from __future__ import annotations

import ipaddress
from typing import Any

DEFAULT_HOST = "127.0.0.1"
BACKLOG = 256


class LiveError(ValueError):
    """The live address is malformed or cannot be served."""


def parse_address(text: str) -> tuple[str, int]:
    """'[HOST:]PORT' -> (host, port); HOST defaults to localhost. IPv6 hosts in brackets."""
    raw = str(text).strip()
    host, sep, port_s = raw.rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, raw
    host = host.strip("[]") or DEFAULT_HOST
    try:
        port = int(port_s)
    except ValueError:
        raise LiveError(f"live: expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise LiveError(f"live: port {port} outside 0..65535")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if not all(part.isalnum() or "-" in part for part in host.split(".")):
                raise LiveError(f"live: bad host {host!r}") from None
    return host, port


class LiveServer:
    """A Foxglove WebSocket server with one channel per log topic."""

    def __init__(self, address: str, name: str = "rtcontrol") -> None:
        import foxglove  # noqa: PLC0415 - only the writer process needs it

        self._fg = foxglove
        host, port = parse_address(address)
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                message_backlog_size=BACKLOG)
        except Exception as exc:  # the SDK raises its own error type for bind failures
            raise LiveError(f"live: cannot serve on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self.server.port)
        self.channels: dict[str, Any] = {}

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        if topic in self.channels:
            return
        fg = self._fg
        schema = fg.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        self.channels[topic] = fg.Channel(topic, schema=schema, message_encoding=message_encoding,
                                          context=self.context)

    def wanted(self, topic: str) -> bool:
        """Whether a client subscribes to `topic` (lets the writer skip slicing for nobody)."""
        ch = self.channels.get(topic)
        return ch is not None and bool(ch.has_sinks())

    def publish(self, topic: str, data: bytes, log_time: int) -> None:
        ch = self.channels.get(topic)
        if ch is not None:
            ch.log(data, log_time=max(0, int(log_time)))

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
