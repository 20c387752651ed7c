"""MCAP recording: one writer API for every process, and a reader that recovers crashed files."""

from bpe_mav.record.reader import RecordedMessage, read_messages, read_metadata
from bpe_mav.record.writer import Recorder

__all__ = ["Recorder", "RecordedMessage", "read_messages", "read_metadata"]
