"""Live view: the log's channels served over the Foxglove WebSocket protocol.

Runs inside the log writer process (never the loop's process): the writer hands it what it
decoded from the shared-memory ring, decimated, with one thread-safe call per batch. The server
is the `websockets` package's asyncio server on a thread of its own, speaking the protocol's
server side (serverInfo, advertise, subscribe, unsubscribe, binary message data). Both names of
the protocol are accepted: `foxglove.websocket.v1` (Foxglove Studio, Lichtblick, older Foxglove)
and `foxglove.sdk.v1` (current Foxglove and foxglove-sdk clients); the two are the same protocol
(foxglove-sdk's own server accepts only the second, which is why it is not used here).

Each client has a bounded queue: when a slow client falls behind, its oldest messages are
dropped (and counted), so neither the writer nor other clients ever wait for it.
"""

from __future__ import annotations

import asyncio
import base64
import ipaddress
import json
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

DEFAULT_HOST = "127.0.0.1"
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
BACKLOG = 512                    # messages queued per client before the oldest are dropped
_MESSAGE_DATA = struct.Struct("<BIQ")   # opcode 0x01, subscription id, log time ns
OP_MESSAGE_DATA = 0x01


class LiveError(ValueError):
    """The live address is malformed or cannot be served."""


def parse_address(text: str) -> tuple[str, int]:
    """'[HOST:]PORT' -> (host, port); HOST defaults to localhost. IPv6 hosts in brackets."""
    raw = str(text).strip()
    host, sep, port_s = raw.rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, raw
    elif host.count(":") and not host.startswith("["):
        raise LiveError(f"live: put an IPv6 host in brackets, e.g. [::1]:8765 (got {text!r})")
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
            labels = host.split(".")
            if not all(lab and lab.replace("-", "").isalnum() for lab in labels):
                raise LiveError(f"live: bad host {host!r}") from None
    return host, port


@dataclass(eq=False)      # identity: clients live in sets
class _Client:
    ws: Any
    queue: deque[bytes] = field(default_factory=lambda: deque(maxlen=BACKLOG))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    subs: dict[int, int] = field(default_factory=dict)       # subscription id -> channel id
    dropped: int = 0


class LiveServer:
    """A Foxglove WebSocket server with one channel per log topic."""

    def __init__(self, address: str, name: str = "rtcontrol") -> None:
        host, port = parse_address(address)
        self.name = name
        self.host = host
        self.port = port
        self.session = str(time.time_ns())
        self.channels: dict[str, dict[str, Any]] = {}       # topic -> advertised channel
        self.subscribed: dict[int, set[tuple[_Client, int]]] = {}   # channel id -> (client, sub id)
        self.clients: set[_Client] = set()
        self.dropped = 0
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: Any = None
        self._thread = threading.Thread(target=self._run, name="rtcontrol-live", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None or self._server is None:
            raise LiveError(f"live: cannot serve on {self.address}: {self._error or 'no answer'}")

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    # --- server thread ------------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._start())
        except BaseException as exc:  # noqa: BLE001 - reported to the constructor
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        self.loop.run_forever()

    async def _start(self) -> None:
        from websockets.asyncio.server import serve  # noqa: PLC0415

        self._server = await serve(self._connection, self.host, self.port,
                                   subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
                                   select_subprotocol=_select, compression=None, max_size=1 << 20)
        sock = next(iter(self._server.sockets))
        self.port = int(sock.getsockname()[1])

    async def _connection(self, ws: Any) -> None:
        client = _Client(ws)
        self.clients.add(client)
        sender = asyncio.ensure_future(self._send_loop(client))
        try:
            await ws.send(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                                      "supportedEncodings": [], "metadata": {}, "sessionId": self.session}))
            if self.channels:
                await ws.send(json.dumps({"op": "advertise", "channels": list(self.channels.values())}))
            async for frame in ws:
                if isinstance(frame, str):
                    self._client_message(client, frame)
        except Exception:  # noqa: BLE001 - a client that goes away or misbehaves is dropped
            pass
        finally:
            sender.cancel()
            self.clients.discard(client)
            for sid, cid in list(client.subs.items()):
                self.subscribed.get(cid, set()).discard((client, sid))

    def _client_message(self, client: _Client, text: str) -> None:
        try:
            msg = json.loads(text)
        except ValueError:
            return
        op = msg.get("op") if isinstance(msg, dict) else None
        if op == "subscribe":
            known = {ch["id"] for ch in self.channels.values()}
            for s in msg.get("subscriptions", []):
                try:
                    sid, cid = int(s["id"]), int(s["channelId"])
                except (KeyError, TypeError, ValueError):
                    continue
                if cid in known and sid not in client.subs:
                    client.subs[sid] = cid
                    self.subscribed.setdefault(cid, set()).add((client, sid))
        elif op == "unsubscribe":
            for sid in msg.get("subscriptionIds", []):
                if isinstance(sid, int) and sid in client.subs:
                    cid = client.subs.pop(sid)
                    self.subscribed.get(cid, set()).discard((client, sid))

    async def _send_loop(self, client: _Client) -> None:
        while True:
            await client.wake.wait()
            client.wake.clear()
            while client.queue:
                await client.ws.send(client.queue.popleft())

    def _dispatch(self, items: list[tuple[int, int, bytes]]) -> None:
        for cid, t, data in items:
            for client, sid in self.subscribed.get(cid, ()):
                if len(client.queue) == BACKLOG:
                    client.dropped += 1
                    self.dropped += 1
                client.queue.append(_MESSAGE_DATA.pack(OP_MESSAGE_DATA, sid, t) + data)
                client.wake.set()

    def _advertise(self, ch: dict[str, Any]) -> None:
        for client in list(self.clients):
            asyncio.ensure_future(client.ws.send(json.dumps({"op": "advertise", "channels": [ch]})))

    # --- writer thread ------------------------------------------------------------------------
    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str) -> None:
        if topic in self.channels:
            return
        text = (base64.b64encode(schema_data).decode() if schema_encoding in ("protobuf", "flatbuffer")
                else schema_data.decode())
        ch = {"id": len(self.channels) + 1, "topic": topic, "encoding": message_encoding,
              "schemaName": schema_name, "schema": text, "schemaEncoding": schema_encoding}
        self.channels[topic] = ch
        self.loop.call_soon_threadsafe(self._advertise, ch)

    def wanted(self, topic: str) -> bool:
        """Whether any client subscribes to `topic` (a racy read: at worst one batch late)."""
        ch = self.channels.get(topic)
        return ch is not None and bool(self.subscribed.get(ch["id"]))

    def publish_many(self, messages: list[tuple[str, bytes, int]]) -> None:
        """(topic, data, log time ns) messages, handed to the server thread in one call."""
        items = []
        for topic, data, t in messages:
            ch = self.channels.get(topic)
            if ch is not None and self.subscribed.get(ch["id"]):
                items.append((ch["id"], max(0, int(t)), data))
        if items:
            self.loop.call_soon_threadsafe(self._dispatch, items)

    def publish(self, topic: str, data: bytes, log_time: int) -> None:
        self.publish_many([(topic, data, log_time)])

    def close(self) -> None:
        async def stop() -> None:
            if self._server is not None:
                self._server.close()            # closes every connection, then its handler ends
                await self._server.wait_closed()
            rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in rest:
                t.cancel()
            await asyncio.gather(*rest, return_exceptions=True)

        if self._thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(stop(), self.loop).result(5)
            except Exception:  # noqa: BLE001 - best effort at exit
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(5)
        if not self._thread.is_alive():
            self.loop.close()


def _select(connection: Any, offered: Any) -> Any:
    for p in offered:
        if p in SUBPROTOCOLS:
            return p
    return None
