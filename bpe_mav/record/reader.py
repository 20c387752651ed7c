"""MCAP reader: complete files through the index, truncated ones (a killed process) record by record."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from bpe_mav.errors import BpeMavError


class RecordingReadError(BpeMavError, OSError):
    """A recording cannot be read at all."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    log_time_ns: int
    data: dict[str, Any]


def _stream_records(path: Path) -> Iterator[Any]:
    """Every record up to the first damaged one (the non-seeking reader needs no summary)."""
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        try:
            yield from reader.records
        except (McapError, EOFError, ValueError, KeyError, OSError, RuntimeError, struct.error):  # torn at the end
            return


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
    """Decoded JSON messages of one file in file order (``log_time`` order within a process).

    Works on files cut short by a crash: everything before the damage is returned.
    """
    p = Path(path)
    if not p.exists():
        raise RecordingReadError(f"{p}: no such recording")
    wanted = set(topics) if topics is not None else None
    channels: dict[int, str] = {}
    for rec in _stream_records(p):
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Message):
            topic = channels.get(rec.channel_id)
            if topic is None or (wanted is not None and topic not in wanted):
                continue
            try:
                data = json.loads(rec.data)
            except ValueError:
                continue
            yield RecordedMessage(topic, rec.log_time, data)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """All metadata records of a file (name -> key/value)."""
    out = {}
    for rec in _stream_records(Path(path)):
        if isinstance(rec, Metadata):
            out[rec.name] = dict(rec.metadata)
    return out


def is_complete(path: str | Path) -> bool:
    """True when the file has its summary (cleanly closed)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (McapError, EOFError, ValueError, OSError, RuntimeError):
        return False


