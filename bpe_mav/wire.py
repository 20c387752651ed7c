"""Foxglove messages of a fixed shape as protobuf bytes, made again each scene with numpy.

A scene of n vehicles is the same messages every time but for some doubles (positions,
orientations, lengths, colours) and the timestamp: building them as foxglove-sdk objects
costs about 3.7 ms a scene at 50 vehicles (some 700 objects), most of a live view's
budget. A ``Template`` is the message encoded once by foxglove-sdk itself, from a sample
whose every variable double is a distinct sentinel and whose timestamps are a sentinel
Timestamp; the sentinels' places in the bytes are found, and a scene's bytes are the
template's with its values written in those places (one numpy assignment).

This stays valid protobuf of the same schema: a double is a fixed64 field whatever its
value (one that is 0.0 is written, where proto3 would leave it out: readers take both),
so the nested lengths do not change; a Timestamp's seconds and nanoseconds are varints,
so a template is made for each length of their encoding (a handful) and kept.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from foxglove.messages import Timestamp

Build = Callable[[list[float], Timestamp], list[Any]]  # (values, stamp) -> foxglove-sdk messages


def _varint_len(v: int) -> int:
    n = 1
    while v >= 0x80:
        v >>= 7
        n += 1
    return n


def stamp_shape(ns: int) -> tuple[int, int]:
    """The byte lengths of a Timestamp's seconds and nanoseconds varints (0: left out, as zero)."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return (_varint_len(sec) if sec else 0), (_varint_len(nsec) if nsec else 0)


def _varint(v: int) -> bytes:
    out = bytearray()
    while v >= 0x80:
        out.append(0x80 | (v & 0x7F))
        v >>= 7
    out.append(v)
    return bytes(out)


def stamp_bytes(ns: int) -> bytes:
    """A Timestamp's protobuf encoding (google.protobuf.Timestamp: seconds, field 1, and
    nanoseconds, field 2, as varints; a zero left out)."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return (b"\x08" + _varint(sec) if sec else b"") + (b"\x10" + _varint(nsec) if nsec else b"")


def _sentinel_stamp(shape: tuple[int, int], k: int) -> int:
    """A time (ns) of the given varint lengths, its bytes unlike anything else in a message."""
    def value(length: int, salt: int, below: int) -> int:
        if length == 0:
            return 0
        low = 1 << (7 * (length - 1)) if length > 1 else 1
        high = min(1 << (7 * length), below)
        return low + (0x2B5A3C1D * (salt + 1)) % (high - low)
    return value(shape[0], k, 1 << 63) * 1_000_000_000 + value(shape[1], k + 7, 1_000_000_000)


def _sentinels(count: int, k: int) -> list[float]:
    base = 1.0 + k * 2.0 ** -12
    return [base * (1.0 + (i + 1) * 2.0 ** -40) * 7.3e-201 for i in range(count)]


def _places(data: bytes, values: list[float]) -> np.ndarray | None:
    """Where each double of ``values`` is in ``data`` (once each), or None."""
    if len(data) < 8:
        return None if values else np.zeros(0, np.int64)
    b = np.frombuffer(data, np.uint8)
    words = np.zeros(len(b) - 7, np.uint64)  # the 8 bytes from each place, as a little-endian word
    for k in range(8):
        words |= b[k:len(b) - 7 + k].astype(np.uint64) << np.uint64(8 * k)
    want = np.asarray(values, "<f8").view(np.uint64)
    order = np.argsort(words, kind="stable")
    lo = np.searchsorted(words[order], want, "left")
    hi = np.searchsorted(words[order], want, "right")
    if not np.all(hi - lo == 1):
        return None
    return order[lo].astype(np.int64)


class Template:
    """Messages of ``count`` variable doubles in all and any number of timestamps, made by
    ``build`` (values in its order, the stamp) as a list of foxglove-sdk messages."""

    def __init__(self, build: Build, count: int) -> None:
        self.build = build
        self.count = count
        self._made: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, int, list[int]]] = {}

    def _make(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, list[int]]:
        for k in range(8):  # (another set of sentinels on a clash with the messages' other bytes)
            values = _sentinels(self.count, k)
            ns = _sentinel_stamp(shape, k)
            if stamp_shape(ns) != shape:
                continue
            parts = [m.encode() for m in self.build(values, Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000))]
            data = b"".join(parts)
            places = _places(data, values)
            if places is None:
                continue
            stamp = stamp_bytes(ns)
            stamps: list[int] = []
            at = data.find(stamp) if stamp else -1
            while at >= 0:
                stamps.append(at)
                at = data.find(stamp, at + len(stamp))
            value_at = (places[:, None] + np.arange(8)).ravel()
            stamp_at = (np.asarray(stamps, np.int64)[:, None] + np.arange(len(stamp))).ravel()
            ends = np.cumsum([len(p) for p in parts]).tolist()
            return np.frombuffer(data, np.uint8).copy(), value_at, stamp_at, len(stamps), ends
        raise ValueError("no sentinels found a place in the message")  # (not seen: 8 tries of 2**-40 apart doubles)

    def fill(self, values: np.ndarray, ns: int) -> list[bytes]:
        """Each message's bytes with ``values`` (``count`` doubles, in the order ``build``
        takes them) and every timestamp at ``ns``."""
        shape = stamp_shape(ns)
        made = self._made.get(shape)
        if made is None:
            made = self._made[shape] = self._make(shape)
        data, value_at, stamp_at, stamps, ends = made
        out = data.copy()
        out[value_at] = np.ascontiguousarray(values, "<f8").reshape(-1).view(np.uint8)
        if stamps:
            out[stamp_at] = np.tile(np.frombuffer(stamp_bytes(ns), np.uint8), stamps)
        raw = out.tobytes()
        if len(ends) == 1:
            return [raw]
        return [raw[a:b] for a, b in zip([0] + ends[:-1], ends)]
