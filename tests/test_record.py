"""The MCAP writer (record/writer.py), checked with the mcap library's own readers."""

from __future__ import annotations

import zlib

import orjson
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from bpe_mav.record.reader import is_complete, read_last, read_messages, read_metadata
from bpe_mav.record.writer import Recorder


def test_round_trip_in_file_order(tmp_path):
    path = tmp_path / "x.mcap"
    with Recorder(path, metadata={"run": {"process": "test"}}) as rec:
        rec.channel("/a", "bpe_mav.Test", {"type": "object"})
        for k in range(2000):
            rec.write("/a", 1_000 + k, {"k": k, "v": [k * 0.5, -k]})
    got = list(read_messages(path))
    assert [m.data["k"] for m in got] == list(range(2000)) and got[7].data["v"] == [3.5, -7] and got[7].log_time_ns == 1007


def test_the_summary_and_indexes_are_what_mcap_readers_expect(tmp_path):
    """Several chunks, channels registered mid-run, metadata between chunks, times out of
    order: mcap's indexed reader finds every message by topic and in time order, the
    statistics count them, every chunk's CRC holds."""
    path = tmp_path / "x.mcap"
    with Recorder(path, metadata={"run": {"process": "test", "n": 3}}) as rec:
        rec.channel("/a", "bpe_mav.A", {"type": "object"})
        rec.channel("/b", "bpe_mav.A", {"type": "object"})
        for k in range(3000):
            rec.write("/a" if k % 3 else "/b", 10_000 + 10 * k, {"k": k})
            if k in (1000, 2000):
                rec.flush()
                rec.metadata(f"at_{k}", {"k": k})
        rec.channel("/c", "bpe_mav.C", {"type": "string"})
        rec.write("/c", 5, b'"early"')  # older than everything else
    assert is_complete(path)
    assert read_metadata(path) == {"run": {"process": "test", "n": "3"}, "at_1000": {"k": "1000"}, "at_2000": {"k": "2000"}}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        stats = summary.statistics
        assert (stats.message_count, stats.channel_count, stats.schema_count, stats.chunk_count, stats.metadata_count) == (3001, 3, 2, 3, 3)
        assert (stats.message_start_time, stats.message_end_time) == (5, 10_000 + 10 * 2999)
        topics = {c.id: c.topic for c in summary.channels.values()}
        assert {topics[cid]: n for cid, n in stats.channel_message_counts.items()} == {"/a": 2000, "/b": 1000, "/c": 1}
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=True)]
        assert len(times) == 3001 and times == sorted(times) and times[0] == 5
        b = [m.log_time for _, _, m in reader.iter_messages(topics=["/b"])]
        assert b == [10_000 + 10 * k for k in range(0, 3000, 3)]
        assert [m.data for _, _, m in reader.iter_messages(topics=["/c"])] == [b'"early"']
        assert len(summary.chunk_indexes) == 3 and all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == 3
    for c in chunks:
        raw = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size)
        assert len(raw) == c.uncompressed_size and zlib.crc32(raw) == c.uncompressed_crc != 0
    with open(path, "rb") as f:
        assert sum(1 for _ in StreamReader(f, validate_crcs=True).records) > 3000


def test_a_file_cut_short_reads_up_to_the_cut(tmp_path):
    """What a SIGKILL leaves: the flushed chunks, no summary."""
    path = tmp_path / "x.mcap"
    rec = Recorder(path)
    rec.channel("/a", "bpe_mav.A", {"type": "object"})
    for k in range(100):
        rec.write("/a", k, {"k": k})
    rec.flush()
    for k in range(100, 150):
        rec.write("/a", k, {"k": k})  # not flushed: lost with the process
    data = path.read_bytes()
    path.write_bytes(data + b"\x05\x40\x00")  # and a record torn in the middle
    assert not is_complete(path)
    assert [m.data["k"] for m in read_messages(path)] == list(range(100))
    assert read_last(path, "/a").data == {"k": 99} and read_last(path, "/b") is None  # the last before the cut


def test_the_last_message_of_a_topic_is_read_from_the_end(tmp_path):
    """read_last: the newest message of one topic, whichever chunk it is in (a run's final
    /sim/stats), equal to the last that reading everything gives."""
    path = tmp_path / "x.mcap"
    with Recorder(path) as rec:
        rec.channel("/often", "bpe_mav.A", {"type": "object"})
        rec.channel("/rare", "bpe_mav.A", {"type": "object"})
        for k in range(3000):
            rec.write("/often", k, {"k": k})
            if k % 700 == 0 and k < 2000:
                rec.write("/rare", k, {"k": k})
            if k % 1000 == 999:
                rec.flush()  # three chunks; the newest /rare sits in the last but one
    assert read_last(path, "/rare").data == {"k": 1400} == list(read_messages(path, ["/rare"]))[-1].data
    assert read_last(path, "/often").log_time_ns == 2999 and read_last(path, "/none") is None


def _library(path, topics):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, orjson.loads(m.data)) for _, c, m in make_reader(f).iter_messages(topics=topics, log_time_order=False)]


def test_messages_of_some_topics_are_found_through_the_message_indexes_as_the_library_finds_them(tmp_path):
    """read_messages(path, topics) on a complete file unpacks only the records its chunks'
    message indexes point to: the same messages, in the same order, as mcap's reader gives,
    for one topic, several, all, none; a file of mcap's own writer (lz4, no index that
    read_messages uses) goes through the library."""
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "x.mcap"
    with Recorder(path) as rec:
        for topic in ("/a", "/b", "/c"):
            rec.channel(topic, "bpe_mav.A", {"type": "object"})
        for k in range(3000):
            rec.write(("/a", "/b", "/c")[k % 7 % 3], 10_000 + 10 * k, {"k": k, "x": [k * 0.25]})
            if k % 900 == 899:
                rec.flush()  # four chunks
    for topics in (["/a"], ["/c", "/b"], ["/a", "/b", "/c"], ["/none"]):
        got = [(m.topic, m.log_time_ns, m.data) for m in read_messages(path, topics)]
        assert got == _library(path, topics) and (len(got) > 400 or topics == ["/none"]), topics
    other = tmp_path / "library.mcap"
    with open(other, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        w.start()
        schema = w.register_schema("A", "jsonschema", b"{}")
        ids = [w.register_channel(t, "json", schema) for t in ("/a", "/b")]
        for k in range(500):
            w.add_message(ids[k % 2], log_time=k, data=orjson.dumps({"k": k}), publish_time=k)
        w.finish()
    assert [m.data["k"] for m in read_messages(other, ["/b"])] == list(range(1, 500, 2))


def test_the_projects_own_topics_are_cdr_that_mcaps_ros2_decoder_reads_as_the_reader_does(tmp_path):
    """/truth/swarm, /truth/metrics and /controller/step of a flight in one process: mcap's ROS 2
    decoder reads every record to the reader's values (rows flattened, NaN for None), and the
    simulator's truth read as columns in one pass equals it record by record."""
    import math

    import numpy as np
    from mcap_ros2.decoder import DecoderFactory

    import bpe_mav
    from bpe_mav.record.reader import read_columns

    bpe_mav.fly("paper_2d_square", duration_s=2, out=tmp_path)
    def flat(v):
        if isinstance(v, list):
            return [x for item in v for x in (flat(item) if isinstance(item, list) else [math.nan if item is None else item])]
        return v

    seen = {}
    for name in ("sim.mcap", "controller_2.mcap"):
        factory = DecoderFactory()  # (one a file: it keeps its decoders by schema id)
        with open(tmp_path / name, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(topics=["/truth/swarm", "/truth/metrics", "/controller/step"]):
                assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr" and schema.name.startswith("bpe_mav/msg/")
                seen.setdefault(channel.topic, []).append(factory.decoder_for("cdr", schema)(message.data))
    assert {k: len(v) for k, v in seen.items()} == {"/truth/swarm": 101, "/truth/metrics": 101, "/controller/step": 101}
    for topic, path in (("/truth/swarm", "sim.mcap"), ("/truth/metrics", "sim.mcap"), ("/controller/step", "controller_2.mcap")):
        ours = [m.data for m in read_messages(tmp_path / path, [topic])]
        for theirs, mine in zip(seen[topic], ours):
            for key, value in mine.items():
                got = getattr(theirs, key, None)
                if key == "bearings":  # read back from the three parallel sequences
                    assert list(theirs.bearing_vehicle) == [b["vehicle"] for b in value]
                    assert list(theirs.bearing_g) == [x for b in value for x in b["g"]]
                    assert list(theirs.bearing_age_s) == [b["age_s"] for b in value]
                elif key in ("bearing_vehicle", "stale"):
                    assert list(got) == value, key
                elif key == "modes":
                    assert list(got) == value, key
                elif isinstance(value, list) or value is None and isinstance(got, list):
                    assert np.array_equal(np.array(flat(value or []), dtype=float), np.array(list(got), dtype=float), equal_nan=True), key
                elif value is None:
                    assert math.isnan(got), key
                else:
                    assert got == value, key
    times, cols = read_columns(tmp_path / "sim.mcap", "/truth/swarm")
    ours = [m.data for m in read_messages(tmp_path / "sim.mcap", ["/truth/swarm"])]
    assert cols["positions_m"].shape == (101, 4, 3) and len(times) == 101
    assert np.array_equal(cols["positions_m"], np.array([r["positions_m"] for r in ours]))
    assert np.array_equal(cols["t_s"], [r["t_s"] for r in ours]) and cols["t_s"][50] == 1.0


def test_a_damaged_chunk_is_skipped_counted_and_the_rest_read(tmp_path):
    """One flipped byte inside a compressed chunk of a run's recordings: analyze and identify
    read everything else, say how many records were lost, and raise nothing."""
    import json as json_

    from mcap.reader import make_reader

    from conftest import bpe_mav
    from bpe_mav.record.reader import damage, read_messages

    out = tmp_path / "run"
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "30", "--response", "arducopter", "--out", str(out))
    before = {f.name: sum(1 for _ in read_messages(f)) for f in (out / "sim.mcap", out / "controller_2.mcap")}
    for name in before:
        path = out / name
        with open(path, "rb") as fh:
            chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        assert len(chunks) >= 2  # a chunk a second of wall time
        middle = chunks[len(chunks) // 2]
        data = bytearray(path.read_bytes())
        data[middle.chunk_start_offset + middle.chunk_length - 40] ^= 0x5A  # inside its compressed records
        path.write_bytes(bytes(data))
        chunks_lost, records_lost = damage(path)
        after = sum(1 for _ in read_messages(path))
        assert chunks_lost == 1 and 0 < records_lost < before[name] and after == before[name] - records_lost
    proc = bpe_mav("analyze", str(out), "--json", str(tmp_path / "a.json"))
    assert "Traceback" not in proc.stderr
    notes = json_.loads((tmp_path / "a.json").read_text())["notes"]
    assert sum("1 damaged chunk(s) skipped" in n and "records lost, the rest read" in n for n in notes) == 2
    proc = bpe_mav("identify", str(out / "controller_2.mcap"), check=False)
    assert "Traceback" not in proc.stderr and proc.returncode in (0, 2)


def test_a_file_followed_as_it_is_written_reads_as_the_finished_file(tmp_path):
    """record/tail.py, what the live view follows: a recording written while a Tail polls it
    (each flush a chunk, records split across polls at any byte) gives the messages the
    finished file gives, in order; a chunk damaged on disk is skipped and counted."""
    import random

    from bpe_mav.record.tail import Tail

    path = tmp_path / "live.mcap"
    tail = Tail(path, ["/a", "/b"])
    newest = Tail(path, ["/a", "/b"], newest=["/b"])  # of /b, a chunk's newest message only (a live view's steps)
    got, got_newest = [], []
    rec = Recorder(path, metadata={"run": {"process": "test", "vehicle": 3}}, flush_interval_s=1e9)
    rec.channel("/a", "bpe_mav.Test", {"type": "object"})
    assert tail.poll() == [] and tail.metadata == {}  # nothing on disk yet
    rec.flush()
    assert tail.poll() == [] and tail.metadata == {"run": {"process": "test", "vehicle": "3"}}
    rng = random.Random(4)
    for k in range(3000):
        if k == 1000:
            rec.channel("/b", "bpe_mav.Test", {"type": "object"})
            rec.channel("/c", "bpe_mav.Test", {"type": "object"})  # not asked for
        for topic in ("/a", "/b", "/c") if k >= 1000 else ("/a",):
            rec.write(topic, 1_000 + k, {"k": k, "topic": topic})
        if rng.random() < 0.02:
            rec.flush()
        got += tail.poll()
        got_newest += newest.poll()
    rec.close()
    got += tail.poll()
    got_newest += newest.poll()
    assert tail.ended
    want = list(read_messages(path, ["/a", "/b"]))
    assert [(m.topic, m.log_time_ns, m.data) for m in got] == [(m.topic, m.log_time_ns, m.data) for m in want]
    assert len(got) == 3000 + 2000
    with open(path, "rb") as fh:
        spans = [(c.message_start_time, c.message_end_time) for c in make_reader(fh).get_summary().chunk_indexes]
    b_times = [m.log_time_ns for m in want if m.topic == "/b"]
    last_b = sorted({max(t for t in b_times if lo <= t <= hi) for lo, hi in spans if any(lo <= t <= hi for t in b_times)})
    assert [m for m in got_newest if m.topic == "/a"] == [m for m in got if m.topic == "/a"]
    assert [m.log_time_ns for m in got_newest if m.topic == "/b"] == last_b and 20 < len(last_b) < 2000
    # a byte flipped in a chunk's compressed records: that chunk skipped, the rest read
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length - 10] ^= 0x5A
    path.write_bytes(bytes(data))
    again = Tail(path, ["/a", "/b"])
    kept = again.poll()
    assert again.damaged == 1 and 0 < len(got) - len(kept) < len(got) and again.ended


def test_a_file_another_writer_wrote_is_followed_record_by_record(tmp_path):
    """A file not of this project's Recorder (mcap's own writer, which puts schemas and
    channels inside its chunks) is read record by record, not by its message indexes: the
    same messages as the finished file gives."""
    import json as json_

    from mcap.writer import Writer

    from bpe_mav.record.tail import Tail

    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=2000)
        w.start()
        sid = w.register_schema("bpe_mav.Test", "jsonschema", b'{"type": "object"}')
        a, b = (w.register_channel(t, "json", sid) for t in ("/a", "/b"))
        for k in range(500):
            w.add_message(a if k % 3 else b, log_time=k, data=json_.dumps({"k": k}).encode(), publish_time=k)
        w.finish()
    tail = Tail(path, ["/b"])
    got = tail.poll()
    assert not tail._ours and tail.ended
    want = list(read_messages(path, ["/b"]))
    assert [(m.topic, m.log_time_ns, m.data) for m in got] == [(m.topic, m.log_time_ns, m.data) for m in want]
    assert len(got) == 167


def test_a_live_recording_flushes_its_own_topics_often_and_the_mavlink_frames_once_a_second(tmp_path, monkeypatch):
    """With a short flush interval (a live view follows the file), the project's own topics
    go out in a chunk each interval and the MAVLink frames in one a second
    (MAVLINK_FLUSH_S): 2 s at 20 flushes a second, about 40 own chunks and 2 or 3 of frames
    (one a second, the rest at close); every record read back."""
    import types

    import bpe_mav.record.writer as writer
    from bpe_mav.mavlink.codec import Codec, mavlink

    clock = [100.0]
    monkeypatch.setattr(writer, "time", types.SimpleNamespace(monotonic=lambda: clock[0], time_ns=lambda: int(clock[0] * 1e9)))
    path = tmp_path / "live.mcap"
    rec = Recorder(path, flush_interval_s=0.05)
    rec.channel("/own", "bpe_mav.Test", {"type": "object"})
    codec = Codec(1, 1)
    for k in range(200):  # 10 ms apart
        clock[0] += 0.01
        rec.write("/own", 1_000_000 + k, {"k": k})
        rec.write_mavlink("out", 1_000_000 + k, codec.encode(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))
    rec.close()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    own = {cid for cid, ch in summary.channels.items() if ch.topic == "/own"}
    lanes = [set(c.message_index_offsets) <= own for c in summary.chunk_indexes]
    assert 39 <= sum(lanes) <= 41 and 2 <= len(lanes) - sum(lanes) <= 3, lanes
    assert len(list(read_messages(path))) == 400
