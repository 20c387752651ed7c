"""The live view: a run's scene (bpe_mav/scene.py) served to Foxglove while the run flies.

    bpe-mav live RUN_DIR_OR_FILES... --listen [HOST:]PORT

``run --live``, ``sim --live`` and ``fly(live=...)`` start it as a process of its own beside
the run, so that the simulator's and the controllers' loops never wait for a viewer: it
follows the run's recordings as they are written (record/tail.py; with a live view they
flush a chunk every ``FLUSH_S``), feeds them to the scene in time order, and publishes a
scene at each 1/``RATE_HZ`` of flight (further apart in a run faster than real time: at
most ``RATE_HZ`` a second of wall time) on a Foxglove WebSocket server (foxglove-sdk,
subprotocol ``foxglove.sdk.v1``). A client that stops reading has
its oldest messages dropped once ``BACKLOG`` are queued for it: nothing waits for it and
its queue is bounded.

It prints ``live: ws://HOST:PORT`` once it listens (the address to give Foxglove), or one
line saying why it cannot, and exits 2. SIGTERM or SIGINT (and, started by a run, its
standard input closing) ends it after a last look at the recordings.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from bpe_mav.errors import ConfigError
from bpe_mav.record.tail import Tail
from bpe_mav.scenario import parse_scenario

RATE_HZ = 20.0  # scenes a second at most (bpe_mav/scene.py: RATE_HZ)
EVERY_NS = int(1e9 / RATE_HZ)  # of flight between scenes, in real time

# a recording's chunk interval when a live view follows it (1 s otherwise): the simulator's,
# which carries the ground truth the scene shows, once a scene; the controllers' (their steps:
# the bearings' and commands' ages) four times a second
FLUSH_S = {"sim": 1.0 / RATE_HZ, "controller": 0.25}
# a recording is read every this many scenes (1 unless given): a controller's as often as it
# flushes, the files taken in turn (a fifth of them at each scene)
POLL_EVERY = {"controller": round(FLUSH_S["controller"] * RATE_HZ)}
READ_LAG_S = FLUSH_S["controller"] + POLL_EVERY["controller"] / RATE_HZ  # how late a controller's step may be read


def flush_s(process: str, live: bool) -> float:
    """How often ``process`` ("sim" or "controller") flushes its recording."""
    return FLUSH_S[process] if live else 1.0
LINGER_S = 0.5  # after the last scene, before the server stops
BACKLOG = 256  # messages queued for a client before its oldest are dropped
DEFAULT_HOST = "127.0.0.1"
SOURCES = ("sim.mcap", "controller_*.mcap")


def parse_address(text: str, flag: str = "--live") -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); 127.0.0.1 unless a host is given; port 0: any free one."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{flag} {text}: give [HOST:]PORT with a port in 0-65535")
    return host, int(port)


class Server:
    """The scene of ``n`` vehicles into a Foxglove WebSocket server. Its channels are made
    before it listens, so that a client gets them all in the advertisement it gets on
    connecting (foxglove-sdk 0.30 advertises a channel made while a client is connected
    before it takes subscriptions to it: a client that subscribes at once is told
    "Unknown channel ID" and never gets that topic)."""

    def __init__(self, host: str, port: int, n: int, flag: str = "--live") -> None:
        import foxglove  # (47 ms to import: only where a view is served)

        from bpe_mav.scene import schema_of, topics

        self.context = foxglove.Context()
        self.channels: dict[str, Any] = {}
        for topic in topics(n):
            (name, schema_encoding, schema), message_encoding = schema_of(topic)
            self.channels[topic] = foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding=schema_encoding, data=schema),
                                                    message_encoding=message_encoding, context=self.context)
        try:
            self.server = foxglove.start_server(name="bpe-mav", host=host, port=port, context=self.context,
                                                message_backlog_size=BACKLOG)
        except RuntimeError as exc:
            raise ConfigError(f"{flag} {host}:{port}: cannot listen there: {str(exc).removeprefix('FoxgloveError: ')}") from None
        self.host, self.port = host, self.server.port

    def __call__(self, ns: int, messages: list[tuple[str, Any]]) -> None:
        from bpe_mav.scene import encode

        for topic, msg in messages:
            self.channels[topic].log(encode(msg), log_time=ns)

    def close(self) -> None:
        self.server.stop()


class _Followed:
    """One recording followed: its Tail, what wrote it (from its metadata, once read) and its
    turn among the files read every few scenes."""

    __slots__ = ("tail", "process", "vehicle", "turn")

    def __init__(self, tail: Tail, turn: int) -> None:
        self.tail, self.turn = tail, turn
        self.process: str | None = None
        self.vehicle: int | None = None


class Follower:
    """A run's recordings followed as they grow (files, or the run files a directory comes to hold)."""

    def __init__(self, where: list[Path]) -> None:
        self.where = where
        self.followed: dict[Path, _Followed] = {}
        self.polls = 0
        self.simulated = False  # a simulator's recording is among them (the scene waits for its ground truth)
        self.state: Any = None  # bpe_mav/scene.py: SceneState, once a recording names the scenario
        self.replay: Any = None  # bpe_mav/scene.py: Replay, of the state
        self._pace: list[tuple[float, int]] = []  # (wall s, flight ns) of the last polls
        self.pending: list[tuple[str, int, dict[str, Any], int | None]] = []  # read before the scene was known

    def _files(self) -> list[Path]:
        out = []
        for p in self.where:
            out += sorted(f for pattern in SOURCES for f in p.glob(pattern)) if p.is_dir() else [p]
        return out

    def poll(self, everything: bool = False) -> list[tuple[str, int, dict[str, Any], int | None]]:
        """The records written since the last poll, of every file due (``everything``: of
        every file, new ones looked for), in time order."""
        from bpe_mav.scene import LAZY, TOPICS

        self.polls += 1
        if everything or self.polls % int(RATE_HZ) == 1 or self.state is None:  # (new files looked for once a second)
            for f in self._files():
                if f not in self.followed and f.exists():
                    # (of a controller's steps, a scene shows the newest: a chunk's others are not read)
                    self.followed[f] = _Followed(Tail(f, TOPICS, LAZY, newest=("/controller/step",)), len(self.followed))
        new = []
        polls = self.polls
        for fw in self.followed.values():
            every = POLL_EVERY.get(fw.process, 1) if fw.process is not None else 1
            if every > 1 and not everything and (polls + fw.turn) % every:
                continue  # (a controller's recording flushes every few scenes: read it as often)
            tail = fw.tail
            got = tail.poll()
            if (fw.process is None or self.state is None) and "run" in tail.metadata:
                self._identify(fw)  # (until the scene is known: a file's scenario may come a poll after its run)
            if got:
                vehicle = fw.vehicle
                new += [(m.topic, m.log_time_ns, m.data, vehicle) for m in got]
        new.sort(key=lambda r: r[1])
        return new

    def _identify(self, fw: _Followed) -> None:
        """What wrote a recording, from its metadata; the scene made from the first that names the scenario."""
        from bpe_mav.scene import SceneState

        meta = fw.tail.metadata
        fw.process = meta["run"].get("process", "")
        who = meta["run"].get("vehicle")
        fw.vehicle = int(who) if who is not None and who.isdigit() else None
        if self.state is None and "scenario" in meta:
            start = meta["run"].get("mission_start_unix_us", meta["run"].get("epoch_unix_us", "0"))
            self.state = SceneState(parse_scenario(meta["scenario"]["toml"], meta["scenario"].get("source", str(fw.tail.path))),
                                    int(start) * 1000)
            self.state.lag_s = READ_LAG_S
        self.simulated = self.simulated or fw.process == "sim"
        if self.state is not None and self.simulated:
            self.state.truth_coming = True  # (its file is opened before any controller's)

    def step(self, sink: Server, wall_s: float) -> int:
        """Read what is new and give ``sink`` its scenes, at most RATE_HZ a second of
        ``wall_s`` (a run faster than real time: scenes further apart in flight); how many."""
        records = self.pending + self.poll()
        self.pending = []
        if self.state is None:
            return 0
        if self.replay is None:
            from bpe_mav.scene import Replay

            self.replay = Replay(self.state, EVERY_NS)
        r = self.replay
        before = r.count
        r.feed(records, sink)
        if not records:
            r.finish(sink)  # nothing more has come: the newest instant is as whole as it will be for now
        ns = self.state.time_ns
        if ns is not None:  # the flight's pace over the last second or so
            self._pace.append((wall_s, ns))
            while len(self._pace) > 2 and wall_s - self._pace[1][0] >= 1.0:
                self._pace.pop(0)
            (w0, f0), (w1, f1) = self._pace[0], self._pace[-1]
            speed = (f1 - f0) / 1e9 / (w1 - w0) if w1 > w0 else 1.0
            r.every_ns = max(EVERY_NS, int(EVERY_NS * speed))
        return r.count - before

    def finish(self, sink: Server) -> None:
        if self.replay is not None:
            self.replay.feed(self.pending + self.poll(everything=True), sink)
            self.replay.finish(sink)


def serve(where: list[Path], host: str, port: int, *, stop: threading.Event, n: int | None = None, say=print,
          flag: str = "--live") -> None:
    """Follow ``where`` and serve its scene of ``n`` vehicles on HOST:PORT until ``stop`` is
    set (then a last look). ``n`` None: listen once a recording there names its scenario."""
    follower = Follower(where)
    if n is None:
        while follower.state is None and not stop.wait(1.0 / RATE_HZ):
            follower.pending += follower.poll()
        if follower.state is None:
            return
        n = follower.state.n
    server = Server(host, port, n, flag)
    say(f"live: ws://{server.host}:{server.port}")
    try:
        while not stop.wait(1.0 / RATE_HZ):
            follower.step(server, time.monotonic())
        follower.finish(server)
        time.sleep(LINGER_S)  # the last scenes on their way to the clients (stopping drops what is queued)
    finally:
        server.close()
