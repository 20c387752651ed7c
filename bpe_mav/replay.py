"""A run's recordings as the scene (bpe_mav/scene.py): ``scene.mcap``, written beside them at
the end of every run and by ``analyze --scene`` for older runs and converted telemetry logs.

The records of the ground truth (the simulator's, or a telemetry log's) and of every
controller are read, put in time order and replayed into the scene 20 times a second of
flight. The file is this project's recording (record/writer.py, ``run`` metadata
``process = scene``), with Foxglove's messages in protobuf: opened in Foxglove with the
shipped layout (``bpe-mav layout``), it shows what the live view showed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bpe_mav.analysis import find_files, scenario_of
from bpe_mav.errors import ConfigError
from bpe_mav.record.reader import read_lazily, read_metadata
from bpe_mav.record.writer import Recorder, written_here
from bpe_mav.scene import LAZY, RATE_HZ, TOPICS, encode, replay, schema_of

SCENE_FILE = "scene.mcap"


def mission_start_ns(paths: list[Path]) -> int:
    """The run's mission start (Unix ns) from the first recording that names it."""
    for p in paths:
        start = read_metadata(p).get("run", {}).get("mission_start_unix_us")
        if start is not None and str(start).lstrip("-").isdigit():
            return int(start) * 1000
    raise ConfigError(f"{paths[0] if paths else 'the run'}: no recording names the mission start")


class SceneFile:
    """The scene's sink into an MCAP file: a channel per topic, made as its first message comes."""

    def __init__(self, path: Path, metadata: dict[str, dict[str, Any]]) -> None:
        self.recorder = Recorder(path, metadata=metadata)

    def __call__(self, ns: int, messages: list[tuple[str, Any]]) -> None:
        rec = self.recorder
        for topic, msg in messages:
            (name, schema_encoding, schema), _ = schema_of(topic)
            rec.channel(topic, name, json.loads(schema) if schema_encoding == "jsonschema" else schema, schema_encoding)
            rec.write(topic, ns, encode(msg))

    def close(self) -> None:
        self.recorder.close()


def write_scene(paths: list[Path], out: Path | None = None) -> tuple[Path, int]:
    """The scene of the run recorded in ``paths`` (a run directory, or its files) into
    ``out`` (default: scene.mcap beside them); returns the file and how many scenes."""
    run = find_files(paths)
    sources: list[tuple[Path, int | None]] = ([(run.sim, None)] if run.sim else []) + [
        (f, v) for v, fs in sorted(run.controllers.items()) for f in fs]
    if not sources:
        raise ConfigError(f"{paths[0]}: no recordings of a run to make a scene of")
    scenario = scenario_of(run)
    start = mission_start_ns([f for f, _ in sources])
    records = sorted(((m.topic, m.log_time_ns, m.data, v) for f, v in sources for m in read_lazily(f, TOPICS, LAZY)),
                     key=lambda r: r[1])
    if out is None:
        first = paths[0]
        out = (first if first.is_dir() else first.parent) / SCENE_FILE
    if out.exists() and not written_here(out):
        raise ConfigError(f"{out}: exists and is not a recording of bpe-mav: move it away to write the scene there")
    sink = SceneFile(out, {"scenario": {"json": json.dumps(scenario.to_dict()), "toml": scenario.text, "source": scenario.source},
                           "run": {"process": "scene", "mission_start_unix_us": start // 1000, "rate_hz": RATE_HZ}})
    try:
        count = replay(scenario, start, records, sink, truth=run.sim is not None)
    finally:
        sink.close()
    return out, count
