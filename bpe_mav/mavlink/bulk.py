"""MAVLink 2 frames for many senders at once, with numpy (no per-message Python objects).

A simulator of a thousand vehicles sends some fifty thousand frames a second; framing
them one by one (header, trimmed payload, CRC) costs more than the whole frame budget.
Here one call frames the same message for every row of a payload array:

- ``wire_dtype(msg_id)``: the message's payload as a numpy structured dtype, fields in
  wire order (pymavlink's ``ordered_fieldnames``), so ``array.tobytes()`` is the packed
  payload.
- ``frame_rows``: unsigned MAVLink 2 frames of those payloads, each with its own
  sequence number and system id: byte for byte what ``Codec.encode`` and pymavlink's
  ``pack`` give (trailing zeros of the payload trimmed, keeping one byte; CRC-16/MCRF4XX
  over the header after the magic byte, the payload and the message's CRC_EXTRA).

The CRC is linear over GF(2): for an input of W bytes, crc(d) = crc(0...0) xor the xor
over k of T_W[k, d_k], where T_W[k, v] is what byte value v at position k contributes
(byte v run through the CRC from a zero register, then W-1-k zero bytes). So a whole
column of frames is checked with one table gather and one xor reduction.
"""

from __future__ import annotations

import functools
import re

import numpy as np

from bpe_mav.mavlink.codec import mavlink

_STRUCT_TO_NUMPY = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
                    "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8", "c": "S1", "s": "S"}


@functools.cache
def wire_dtype(msg_id: int) -> np.dtype:
    """Payload layout of message ``msg_id`` (full length, extensions included), wire order."""
    cls = mavlink.mavlink_map[msg_id]
    codes = re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format)
    fields, k = [], 0
    for name in cls.ordered_fieldnames:
        count, code = codes[k]
        k += 1
        count = int(count) if count else 1
        if code == "s":
            fields.append((name, f"S{count}"))
        elif count > 1:
            fields.append((name, _STRUCT_TO_NUMPY[code], (count,)))
        else:
            fields.append((name, _STRUCT_TO_NUMPY[code]))
    dt = np.dtype(fields)
    assert dt.itemsize == cls.unpacker.size, (msg_id, dt.itemsize, cls.unpacker.size)
    return dt


def _crc_byte_table() -> np.ndarray:
    """CRC-16/MCRF4XX (reflected polynomial 0x8408) of each byte from a zero register."""
    table = np.zeros(256, dtype=np.uint16)
    for v in range(256):
        crc = v
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table[v] = crc
    return table


_T1 = _crc_byte_table()


@functools.cache
def _crc_tables(width: int) -> tuple[np.ndarray, int]:
    """(T_W with shape (width, 256), crc of ``width`` zero bytes from 0xFFFF)."""
    rows = np.empty((width, 256), dtype=np.uint16)
    row = _T1.copy()
    for k in range(width - 1, -1, -1):
        rows[k] = row
        row = (row >> 8) ^ _T1[row & 0xFF]  # one more zero byte after it
    crc = 0xFFFF
    for _ in range(width):
        crc = (crc >> 8) ^ int(_T1[crc & 0xFF])
    return rows, crc


def crc_rows(data: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """CRC-16/MCRF4XX of ``data[r, :lengths[r]]`` for every row r (uint8 (m, W) -> uint16 (m,))."""
    out = np.empty(len(data), dtype=np.uint16)
    for w in np.unique(lengths):
        rows = np.flatnonzero(lengths == w)
        table, zero = _crc_tables(int(w))
        contrib = table[np.arange(w), data[rows, :w]]
        out[rows] = np.bitwise_xor.reduce(contrib, axis=1) ^ zero
    return out


def frame_rows(msg_id: int, payloads: np.ndarray, seq: np.ndarray, sysid: np.ndarray, compid: int) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned MAVLink 2 frames of message ``msg_id``, one per row.

    payloads: structured array of ``wire_dtype(msg_id)``, shape (m,); seq, sysid: (m,)
    integers. Returns (frames, sizes): frames uint8 (m, 12 + payload size), of which the
    first ``sizes[r]`` bytes of row r are its frame.
    """
    m = len(payloads)
    size = wire_dtype(msg_id).itemsize
    body = payloads.view(np.uint8).reshape(m, size)
    nonzero = body != 0
    # MAVLink 2 trims the payload's trailing zero bytes, keeping at least one
    length = np.where(nonzero.any(axis=1), size - np.argmax(nonzero[:, ::-1], axis=1), 1)
    frames = np.zeros((m, 12 + size + 1), dtype=np.uint8)  # one spare column for CRC_EXTRA
    frames[:, 0] = 0xFD
    frames[:, 1] = length
    frames[:, 4] = seq
    frames[:, 5] = sysid
    frames[:, 6] = compid
    frames[:, 7], frames[:, 8], frames[:, 9] = msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16
    frames[:, 10:10 + size] = body
    r = np.arange(m)
    end = 10 + length  # where the CRC goes
    frames[r, end] = mavlink.mavlink_map[msg_id].crc_extra  # hashed after the payload...
    crc = crc_rows(frames[:, 1:], end)  # ...bytes 1 .. end inclusive
    frames[r, end] = crc & 0xFF
    frames[r, end + 1] = crc >> 8
    return frames[:, :12 + size], (12 + length).astype(np.intp)
