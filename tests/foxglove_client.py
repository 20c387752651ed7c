"""A Foxglove WebSocket client for the tests: the `websockets` package speaking Foxglove's
subprotocol, subscribing to every channel advertised and decoding each message with the
schema its channel advertised (protobuf descriptors, or JSON)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode: subscription id (u32), log time (u64), payload


def decoder(schema_name: str, encoding: str, schema: str, schema_encoding: str) -> Callable[[bytes], Any]:
    """How a channel's payloads decode, from its advertisement alone."""
    if encoding == "json":
        return lambda data: json.loads(data)
    assert encoding == "protobuf" and schema_encoding == "protobuf", (encoding, schema_encoding)
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema))
    pool = descriptor_pool.DescriptorPool()
    for fd in files.file:  # (dependencies first, as a FileDescriptorSet lists them)
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name)).FromString


@dataclass
class Received:
    channels: dict[str, dict] = field(default_factory=dict)  # topic -> its advertisement
    messages: list[tuple[str, int, Any]] = field(default_factory=list)  # (topic, log time, decoded)


async def _collect(uri: str, deadline: float, until: Callable[[Received], bool] | None) -> Received:
    got = Received()
    subs: dict[int, tuple[str, Callable[[bytes], Any]]] = {}
    async with websockets.connect(uri, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        while time.monotonic() < deadline:
            try:  # (a quiet server: ``until`` asked again every 0.2 s, what it waits on may come from elsewhere)
                frame = await asyncio.wait_for(ws.recv(), min(0.2, max(0.01, deadline - time.monotonic())))
            except asyncio.TimeoutError:
                if until is not None and until(got):
                    break
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        sid = len(subs) + 1
                        subs[sid] = (ch["topic"], decoder(ch["schemaName"], ch["encoding"], ch["schema"], ch.get("schemaEncoding", "")))
                        got.channels[ch["topic"]] = ch
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame[0] == MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                topic, decode = subs[sid]
                got.messages.append((topic, log_time, decode(frame[13:])))
                if until is not None and until(got):
                    break
    return got


def collect(uri: str, timeout_s: float, until: Callable[[Received], bool] | None = None) -> Received:
    """Everything the server at ``uri`` sends, subscribed to all, until it closes the
    connection (or ``until`` says enough after a message)."""
    return asyncio.run(_collect(uri, time.monotonic() + timeout_s, until))
