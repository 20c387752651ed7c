"""The simulator process: many vehicles, one UDP socket each, real time or lockstep.

Vehicle i is MAVLink system i+1, component 1. Like a PX4 SITL instance it streams to
``controller_host:base_port + i`` from a port of its own and answers whoever talks to
it on that socket; a ground-station stream of every vehicle goes to ``gcs_port``.

Clocks: in real time, frames are paced by the wall clock times a speed-up; in lockstep,
frame k+1 starts only once every participating vehicle has answered frame k, i.e. sent a
SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms echoes the GLOBAL_POSITION_INT of frame
k (bounded wait; a vehicle that stops answering is dropped from the wait until it
answers again: the gate in sim/clock.py). The fleet's physics is sim/physics.py, each
vehicle's autopilot sim/vehicle.py, the streams sim/telemetry.py; this module moves the
bytes, keeps the clocks and records.
"""

from __future__ import annotations

import gc
import logging
import selectors
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bpe_mav.errors import ConfigError
from bpe_mav.config import response_model
from bpe_mav.vehicle.response import ResponseModel
from bpe_mav.scenario import LinkImpairment, Scenario
from bpe_mav.mavlink.autopilot import PROFILES
from bpe_mav.mavlink.bulk import frame_rows
from bpe_mav.mavlink.codec import MAV_COMP_ID_AUTOPILOT1, Codec, signing_timestamp
from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic
from bpe_mav.mavlink.transport import Link, UdpLink, resolve_hosts
from bpe_mav.resources import require_open_files
from bpe_mav.record.schemas import EVENT_SCHEMA, METRICS, SWARM_STATE
from bpe_mav.record.writer import Recorder
from bpe_mav.sim import telemetry
from bpe_mav.sim.impairment import active, pipes
from bpe_mav.sim.telemetry import COLUMN, GLOBAL_POSITION_INT, HEARTBEAT, STREAMABLE, SYSTEM_TIME, Fleet, Streams
from bpe_mav.sim.clock import LockstepGate
from bpe_mav.sim.physics import FleetPhysics
from bpe_mav.sim.vehicle import ARDUPILOT_DEFAULT_HZ, GCS_DEFAULT_HZ, PX4_DEFAULT_HZ, Vehicle, VehicleSpec

log = logging.getLogger("bpe_mav.sim")

OFFBOARD_LINK, GCS_LINK = 0, 1
SET_POSITION_TARGET_LOCAL_NED = 84
MAX_BATCH = 1400  # bytes of MAVLink frames per datagram (all streams of one frame take under 450)
# from this many vehicles on, frames are built as arrays (below it, one by
# one is faster: 4 vehicles take 90 us a frame that way against 330 us as arrays)
BULK_MIN_SENDERS = 32
PUBLISHED_KEPT = 64  # positions whose publication time is kept for the answer latency (over a second at 50 Hz)


# Real time: warn once when, after this many frames, mission time runs below this share of
# the speed asked (the machine cannot keep up; --speedup 1e9 runs flat out).
BEHIND_AFTER_FRAMES = 100
BEHIND_SHARE = 0.9


class DelayHistogram:
    """Delays (how late real-time frames start, how long a position waits for its answer),
    in 0.1 ms bins up to 10 s: fixed memory however long the run."""

    BIN_S, BINS = 1e-4, 100_000

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.max_ms = 0.0

    def add(self, late_s: float) -> None:
        late_s = max(0.0, late_s)
        self.counts[min(int(late_s / self.BIN_S), self.BINS)] += 1
        self.max_ms = max(self.max_ms, late_s * 1e3)

    def percentile_ms(self, q: float) -> float:
        total = int(self.counts.sum())
        if total == 0:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100 * total))
        return min(k * self.BIN_S * 1e3, self.max_ms)


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameState:
    """What the recording keeps of one frame (ENU arrays copied out of the fleet's)."""

    t: float
    frame: int
    pos: np.ndarray
    vel: np.ndarray
    commands: list
    armed: list
    modes: list
    events: list
    stats: dict | None


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """How the simulator runs (the scenario says what it flies).

    flavour: "px4" or "ardupilot". start: "paper" (armed, airborne, in offboard mode at
    the scenario's initial positions) or "ground" (disarmed at home). lockstep: wait
    for every participating vehicle each frame; else real time times ``speedup``.
    rate_hz: frame rate (default: the scenario's control rate). duration_s: stop after
    this simulated time (None: run until stopped). epoch_unix_us: Unix time of frame 0
    (SYSTEM_TIME); mission_start_unix_us: recorded for the analysis. ready_s: time until arming is allowed. lockstep_timeout_s: wall
    seconds to wait for a frame's answers; startup_timeout_s: for the first answers.
    response: how the vehicles follow targets (vehicle/response.py); None: the
    scenario's [vehicle] response, "autopilot" there meaning the flavour's identified one.
    clock_offsets_s: seconds added to each vehicle's GPS (SYSTEM_TIME) clock, one per
    vehicle (empty: all agree), as SITL instances started one after another disagree.
    impairment: applied to both directions of every vehicle link (sim/impairment.py).
    signing_key: MAVLink 2 signing: everything sent is signed, and unsigned or badly
    signed input (or a replay) is counted and dropped.
    """

    flavour: str = "px4"
    start: str = "paper"
    lockstep: bool = False
    speedup: float = 1.0
    rate_hz: float | None = None
    duration_s: float | None = None
    base_port: int = 14540
    controller_host: str = "127.0.0.1"  # or one host per vehicle, comma-separated
    gcs_host: str = "127.0.0.1"
    gcs_port: int | None = 14550
    epoch_unix_us: int = 0
    mission_start_unix_us: int = 0
    ready_s: float | None = None
    response: ResponseModel | None = None  # None: the scenario's [vehicle] response
    clock_offsets_s: tuple[float, ...] = ()  # per vehicle, added to its SYSTEM_TIME (SITL instances disagree)
    impairment: LinkImpairment = LinkImpairment()
    signing_key: bytes | None = None
    lockstep_timeout_s: float = 1.0
    startup_timeout_s: float = 30.0
    progress_every_s: float | None = None
    record_flush_s: float = 1.0  # the recording's chunk interval (bpe_mav/live.py: FLUSH_S)


def vehicle_list(sysids: list[int]) -> str:
    """[1, 2, 3, 5, 7, 8] -> '1-3, 5, 7-8': runs of consecutive system ids."""
    out: list[str] = []
    ids = sorted(set(sysids))
    start = prev = ids[0]
    for i in [*ids[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out)


def group_events(events: list[tuple[int, str]]) -> list[str]:
    """One log line per distinct event text of a frame, naming every vehicle it happened to
    ('vehicles 1-200: mode AUTO.LOITER'), in the order the texts first occurred."""
    who: dict[str, list[int]] = {}
    for sysid, text in events:
        who.setdefault(text, []).append(sysid)
    return [f"vehicle {ids[0]}: {text}" if len(ids) == 1 else f"vehicles {vehicle_list(ids)} ({len(ids)}): {text}"
            for text, ids in who.items()]


class Simulator:
    def __init__(self, scenario: Scenario, config: SimConfig, *, record: Path | None = None,
                 links: Sequence[Link] | None = None) -> None:
        """``links``: one per vehicle to its controller (default: UDP to controller_host:base_port + i)."""
        self.scenario = scenario
        self.config = config
        self.profile = PROFILES[config.flavour]
        self.dt = 1.0 / (config.rate_hz or scenario.control.rate_hz)
        self.origin = GeodeticOrigin(scenario.site.origin_lat_deg, scenario.site.origin_lon_deg, scenario.site.origin_alt_m)
        airborne = config.start == "paper"
        ready = config.ready_s if config.ready_s is not None else (40.0 if config.flavour == "ardupilot" else 5.0)
        spawn = scenario.to_enu(scenario.initial_positions())
        phases = (np.arange(scenario.n) * 0.6180339887) % 1.0  # golden-ratio spread of the vehicles' stream phases
        by_default = self.profile.streams_by_default
        self.streams = [Streams(PX4_DEFAULT_HZ if by_default else ARDUPILOT_DEFAULT_HZ, phases),
                        Streams(GCS_DEFAULT_HZ if by_default else ARDUPILOT_DEFAULT_HZ, phases)]  # OFFBOARD_LINK, GCS_LINK
        self.response = config.response or response_model(scenario.vehicle.response, config.flavour)
        offsets = config.clock_offsets_s
        if offsets and len(offsets) != scenario.n:
            raise ConfigError(f"--clock-offsets: {len(offsets)} offsets for {scenario.n} vehicles (give one per vehicle)")
        self.clock_offset_us = np.round(np.array(offsets) * 1e6).astype(np.int64) if offsets else None
        self.vehicles: list[Vehicle] = []
        for i in range(scenario.n):
            home = (float(spawn[i, 0]), float(spawn[i, 1]), 0.0)
            spec = VehicleSpec(
                home_enu_m=home, spawn_enu_m=tuple(float(x) for x in spawn[i]) if airborne else home,
                airborne=airborne, ready_s=ready, response=self.response, frame_s=self.dt,
            )
            self.vehicles.append(Vehicle(i, self.profile, spec, streams=self.streams, describe=self.describe))
        # every vehicle's state in arrays, stepped at once (sim/physics.py)
        self.physics = FleetPhysics(self.vehicles, self.response, setpoint_timeout_s=self.profile.setpoint_timeout_s,
                                    drift_start_s=(config.mission_start_unix_us - config.epoch_unix_us) / 1e6)
        self.home_geo = np.column_stack(enu_to_geodetic(self.physics.homes, self.origin))
        for v, geo in zip(self.vehicles, self.home_geo.tolist()):
            v.home_geo = tuple(geo)
        self.geo = np.column_stack(enu_to_geodetic(self.physics.pos, self.origin))
        self.ready_s = np.array([v.spec.ready_s for v in self.vehicles])
        self.sysids = np.array([v.sysid for v in self.vehicles])
        self.bulk_messages_out = np.zeros((2, len(self.vehicles)), dtype=np.int64)  # frames sent by _publish, per link
        self.codecs = [[Codec(v.sysid, MAV_COMP_ID_AUTOPILOT1, signing_key=config.signing_key, link_id=k) for k in range(2)]
                       for v in self.vehicles]
        if config.signing_key is not None:
            for pair in self.codecs:
                for c in pair:
                    c.set_signing_timestamp(signing_timestamp(config.epoch_unix_us / 1e6))
        self.gcs: Link | None = None
        if links is not None:
            if len(links) != len(self.vehicles):
                raise ConfigError(f"{len(links)} links for {len(self.vehicles)} vehicles")
            self.links = list(links)
        else:
            hosts = config.controller_host.split(",")
            if len(hosts) not in (1, len(self.vehicles)):
                raise ConfigError(f"--controller-host: {len(hosts)} hosts for {len(self.vehicles)} vehicles (give one, or one per vehicle)")
            hosts = resolve_hosts("--controller-host", hosts)
            require_open_files(len(self.vehicles) + 1, f"the simulator's {len(self.vehicles)} vehicles (a UDP socket each)",
                               "raise the limit (ulimit -n) or fly fewer vehicles")
            self.links = [UdpLink(f"sim vehicle {v.sysid}", bind=None, peer=(hosts[v.index % len(hosts)], config.base_port + v.index))
                          for v in self.vehicles]
        gcs_port = config.gcs_port if links is None else None  # given links: no ground-station stream beside them
        if gcs_port and len(self.vehicles) > 255:
            log.warning("%d vehicles but MAVLink has 255 system ids: the ground-station stream is off", len(self.vehicles))
        elif gcs_port:
            self.gcs = UdpLink("sim gcs", bind=None, peer=(resolve_hosts("--gcs-host", [config.gcs_host])[0], config.gcs_port))
        self.gcs_decoder = Codec(0, 0, signing_key=config.signing_key)
        self.selector = selectors.DefaultSelector()  # epoll: thousands of sockets
        for link, v in zip(self.links, self.vehicles):
            self.selector.register(link.fileno(), selectors.EVENT_READ, v)
        if self.gcs is not None:
            self.selector.register(self.gcs.fileno(), selectors.EVENT_READ, None)
        # called before each wait for input, returning how long the wait may be at most:
        # the in-process swarm (bpe_mav/swarm.py) runs its controllers there
        self.idle: Callable[[], float] | None = None
        self.awaiting_answers = False  # lockstep: the frame is out (every datagram due delivered), its answers not yet in
        # lockstep start-up: simulated time stands still until every vehicle answers frame 0, so
        # no latency could elapse; what the controllers send meanwhile (stream and AUTOPILOT_VERSION
        # requests) is handled and answered past the impairment, as frame 0 is republished
        self.starting = False
        self.progress: Callable[[str], None] = lambda line: print(line, flush=True)  # every progress_every_s of mission
        self.lateness = DelayHistogram()
        self.answer_latency = DelayHistogram()  # a position's publication -> the setpoint echoing it arrives
        self.published_wall: dict[int, float] = {}  # time_boot_ms of recent positions -> wall time published
        self.answered_ms = [-1] * len(self.vehicles)  # newest position whose answer was timed, per vehicle
        self.run_wall_s = 0.0
        self.run_cpu_s = 0.0
        self.gate = LockstepGate(len(self.vehicles))  # who answered the frame (sim/clock.py)
        self.down, self.up = pipes(config.impairment, len(self.vehicles)) if active(config.impairment) else (None, None)
        self.now_s = 0.0
        self.stop_requested = False
        self.frame = 0
        self.motion = scenario.motion()
        self.centroid0: np.ndarray | None = None
        self.recorder = self._open_recorder(record) if record else None

    # ------------------------------------------------------------ recording

    def _open_recorder(self, path: Path) -> Recorder:
        import json

        rec = Recorder(path, flush_interval_s=self.config.record_flush_s, metadata={
            "scenario": {"json": json.dumps(self.scenario.to_dict()), "toml": self.scenario.text, "source": self.scenario.source},
            "run": {"process": "sim", "flavour": self.config.flavour, "start": self.config.start,
                    "lockstep": self.config.lockstep, "rate_hz": 1.0 / self.dt,
                    "epoch_unix_us": self.config.epoch_unix_us, "mission_start_unix_us": self.config.mission_start_unix_us},
        })
        rec.channel("/truth/swarm", SWARM_STATE.name, SWARM_STATE.schema)
        rec.channel("/sim/events", "bpe_mav.Event", EVENT_SCHEMA)
        rec.channel("/sim/stats", "bpe_mav.SimStats", {"type": "object"})
        rec.channel("/truth/metrics", METRICS.name, METRICS.schema)
        return rec  # (MAVLink: a channel per message type on /mavlink/{in,out,gcs_in}/, made as they come)

    def _snapshot(self, t: float) -> FrameState | None:
        """Frame ``t`` once its answers are in: its events are logged now, and what the
        recording needs is kept for ``_write_frame``, which runs after the next frame is
        published, while the controllers work on it (in lockstep they would wait otherwise)."""
        events = []
        for v in self.vehicles:
            while v.events:
                events.append((v.sysid, v.events.pop(0)))
        if events:
            for line in group_events(events):
                log.info("%s (t=%.2f s)", line, t)
        if self.recorder is None:
            return None
        return FrameState(
            t=t, frame=self.frame, pos=self.physics.pos.copy(), vel=self.physics.vel.copy(),
            commands=[None if v.sp_velocity is None else v.sp_velocity.tolist() for v in self.vehicles],
            armed=[v.armed for v in self.vehicles], modes=[v.mode_name for v in self.vehicles], events=events,
            stats=self.stats() if self.frame % max(1, int(round(1.0 / self.dt))) == 0 else None)

    def _write_frame(self, f: FrameState) -> None:
        rec = self.recorder
        t, ns = f.t, self._log_ns(f.t)
        for sysid, text in f.events:
            rec.write("/sim/events", ns, {"t_s": t, "vehicle": sysid, "text": text})
        rec.write("/truth/swarm", ns, SWARM_STATE.encode({
            "t_s": t,
            "time_boot_ms": int(round(t * 1000)),
            "positions_m": f.pos.tolist(),
            "velocities_m_s": f.vel.tolist(),
            "commands_m_s": f.commands,
            "armed": f.armed,
            "modes": f.modes,
        }))
        self._record_metrics(t, ns, f.pos)
        if f.stats is not None:
            rec.write("/sim/stats", ns, f.stats)

    def _record_metrics(self, t: float, ns: int, pos_enu: np.ndarray) -> None:
        """|p~|, |delta| and the closest pair as plain scalars, from mission time 0 on (they plot
        directly in Foxglove; ``analyze`` recomputes them from /truth/swarm)."""
        t_m = t + (self.config.epoch_unix_us - self.config.mission_start_unix_us) / 1e6
        if t_m < -1e-9:
            return
        p = self.scenario.from_enu(pos_enu)
        p_tilde = p - self.motion.positions(t_m)
        if self.centroid0 is None:
            self.centroid0 = p_tilde.mean(axis=0)
        delta = p_tilde - self.centroid0
        diff = p[:, None, :] - p[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        np.fill_diagonal(dist, np.inf)
        self.recorder.write("/truth/metrics", ns, METRICS.encode({
            "t_s": t_m, "p_tilde_norm": float(np.linalg.norm(p_tilde)), "delta_norm": float(np.linalg.norm(delta)),
            "min_distance_m": float(dist.min()) if len(self.vehicles) > 1 else None}))

    def _record_mavlink(self, direction: str, msg) -> None:
        """A message received, as the bytes it came in (record/mavlink.py)."""
        self.recorder.write_mavlink(direction, self._log_ns(self.now_s), msg.get_msgbuf())

    def timing(self) -> dict:
        """Wall and CPU seconds after frame 0, how late real-time frames started, and how long
        positions waited for the setpoints answering them (from publication to arrival here)."""
        late = self.lateness
        answer = self.answer_latency
        return {"frames": self.frame, "wall_s": self.run_wall_s, "cpu_s": self.run_cpu_s,
                "lateness_p50_ms": late.percentile_ms(50), "lateness_p99_ms": late.percentile_ms(99), "lateness_max_ms": late.max_ms,
                "answer_latency_p50_ms": answer.percentile_ms(50), "answer_latency_p99_ms": answer.percentile_ms(99)}

    def _log_ns(self, t: float) -> int:
        return self.config.epoch_unix_us * 1000 + int(round(t * 1e9))

    def stats(self) -> dict:
        return {
            "frame": self.frame,
            "lockstep_timeouts": self.gate.timeouts,
            "vehicles": [
                {"sysid": v.sysid, "setpoints_applied": v.counters.setpoints_applied,
                 "setpoints_ignored": v.counters.setpoints_ignored, "setpoints_rejected": v.counters.setpoints_rejected,
                 "wrong_target": v.counters.wrong_target, "commands": v.counters.commands,
                 "failsafes": v.counters.failsafes,
                 "frames_offboard": int(v.frames[0]), "frames_fresh": int(v.frames[1]),
                 "malformed": self.codecs[v.index][0].stats.malformed + self.codecs[v.index][1].stats.malformed,
                 "bad_signature": self.codecs[v.index][0].stats.bad_signature,
                 "unsigned_rejected": self.codecs[v.index][0].stats.unsigned_rejected,
                 "messages_in": self.codecs[v.index][0].stats.messages_in,
                 "messages_out": self.codecs[v.index][0].stats.messages_out + int(self.bulk_messages_out[OFFBOARD_LINK, v.index])}
                for v in self.vehicles
            ],
            "gcs_malformed": self.gcs_decoder.stats.malformed,
            "timing": self.timing(),
            "impairment": None if self.down is None else [
                {"sysid": v.sysid, "down": _pipe_stats(self.down[v.index]), "up": _pipe_stats(self.up[v.index])} for v in self.vehicles],
        }

    # ------------------------------------------------------------ I/O

    def _fleet(self, t: float) -> Fleet:
        ph = self.physics
        return Fleet(t, self.config.epoch_unix_us, ph.pos, ph.velocity_estimate(), ph.homes, self.geo, self.home_geo,
                     self.ready_s, self.vehicles, self.clock_offset_us)

    def describe(self, index: int, msg_id: int, t: float):
        """Vehicle ``index``'s message ``msg_id`` now, as a pymavlink message (replies, the start-up gate)."""
        return telemetry.message(msg_id, telemetry.payloads(msg_id, self._fleet(t), np.array([index]))[0])

    def _publish(self, t: float) -> None:
        """Every vehicle's due streams, one datagram per vehicle and link.

        The messages are packed for the whole fleet at once (sim/telemetry.py) and, from
        BULK_MIN_SENDERS vehicles on, framed at once too (bpe_mav/mavlink/bulk.py); only
        the sending is per vehicle. Fewer vehicles are framed one message at a time
        (numpy's fixed costs outweigh the gain), signed links through pymavlink.
        """
        self.geo = np.column_stack(enu_to_geodetic(self.physics.pos, self.origin))
        fleet = self._fleet(t)
        beat = [i for i, v in enumerate(self.vehicles) if v.heartbeat_now]  # a mode or arming change: HEARTBEAT now
        for i in beat:
            self.vehicles[i].heartbeat_now = False
        gpi_ms = int(round(t * 1000)) & 0xFFFFFFFF
        published = self.published_wall
        published[gpi_ms] = time.monotonic()
        if len(published) > PUBLISHED_KEPT:
            del published[next(iter(published))]
        for link_index in (OFFBOARD_LINK, GCS_LINK):
            if link_index == GCS_LINK and self.gcs is None:
                continue
            due = self.streams[link_index].due(t)
            due[beat, COLUMN[HEARTBEAT]] = True
            senders = np.flatnonzero(due.any(axis=1))
            if not senders.size:
                continue
            codecs = [self.codecs[i][link_index] for i in senders.tolist()]
            per_message = [(STREAMABLE[k], rows, telemetry.payloads(STREAMABLE[k], fleet, rows))
                           for k, rows in ((k, np.flatnonzero(due[:, k])) for k in np.flatnonzero(due.any(axis=0)).tolist())]
            has_gpi = due[:, COLUMN[GLOBAL_POSITION_INT]]
            signed = self.config.signing_key is not None
            if signed or len(senders) < BULK_MIN_SENDERS:
                order = {i: [] for i in senders.tolist()}
                for mid, rows, pl in per_message:
                    for r, row in zip(rows.tolist(), pl):
                        order[r].append((mid, row))
                for i, codec in zip(senders.tolist(), codecs):
                    frames = [codec.encode(telemetry.message(mid, row)) if signed else codec.frame(mid, row.tobytes())
                              for mid, row in order[i]]
                    self._send_frames(self.vehicles[i], link_index, frames, gpi_ms if has_gpi[i] else None)
                continue
            datagrams = self._frame_fleet(per_message, senders, codecs, self.sysids)
            self.bulk_messages_out[link_index] += due.sum(axis=1)
            if link_index == GCS_LINK:
                for data in datagrams:
                    self.gcs.send(data)
            elif self.down is None and self.recorder is None and not self.config.lockstep:
                links = self.links
                for i, data in zip(senders.tolist(), datagrams):  # the hot loop: one syscall per vehicle
                    links[i].send(data)
                self.gate.delivered_all(has_gpi, gpi_ms)
            else:
                for i, data in zip(senders.tolist(), datagrams):
                    self._send_frames(self.vehicles[i], link_index, [data], gpi_ms if has_gpi[i] else None)
        self._flush_downlink(t)

    @staticmethod
    def _frame_fleet(per_message: list, senders: np.ndarray, codecs: list, sysids: np.ndarray) -> list[bytes]:
        """One datagram per sender: its due messages framed back to back in STREAMABLE order,
        numbered on from each codec's sequence counter (which is advanced)."""
        n = len(sysids)
        seq = np.zeros(n, dtype=np.int64)
        seq[senders] = [c.mav.seq for c in codecs]
        count = np.zeros(n, dtype=np.int64)  # frames so far, per vehicle
        used = np.zeros(n, dtype=np.int64)  # bytes so far, per vehicle
        framed = []
        for mid, rows, pl in per_message:
            frames, sizes = frame_rows(mid, pl, (seq[rows] + count[rows]) & 0xFF, sysids[rows], MAV_COMP_ID_AUTOPILOT1)
            framed.append((rows, frames, sizes, used[rows]))
            count[rows] += 1
            used[rows] += sizes
        start = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(used, out=start[1:])
        flat = np.empty(int(start[-1]), dtype=np.uint8)
        for rows, frames, sizes, before in framed:
            width = frames.shape[1]
            keep = np.arange(width) < sizes[:, None]
            flat[((start[rows] + before)[:, None] + np.arange(width))[keep]] = frames[keep]
        for c, k in zip(codecs, ((seq[senders] + count[senders]) & 0xFF).tolist()):
            c.mav.seq = k
        buf = flat.tobytes()
        return [buf[a:b] for a, b in zip(start[senders].tolist(), start[senders + 1].tolist())]

    def _republish(self, t: float) -> None:
        """Send the current frame's time and position again (lockstep start-up gate).

        Sent past the impairment: the gate only connects the controllers, and with a
        latency nothing would arrive while simulated time stands still.
        """
        for v in self.vehicles:
            ids = [HEARTBEAT, SYSTEM_TIME] + ([GLOBAL_POSITION_INT] if self.streams[OFFBOARD_LINK].enabled(v.index, GLOBAL_POSITION_INT) else [])
            codec = self.codecs[v.index][OFFBOARD_LINK]
            for msg in (self.describe(v.index, i, t) for i in ids):
                data = codec.encode(msg)
                if self.recorder is not None:
                    self.recorder.write_mavlink("out", self._log_ns(t), data)
                self._deliver(v.index, data, msg.time_boot_ms if msg.get_msgId() == GLOBAL_POSITION_INT else None)

    def _send(self, v: Vehicle, link_index: int, msgs: list) -> None:
        """Encode ``msgs`` (replies, re-published state) and send them."""
        if not msgs:
            return
        codec = self.codecs[v.index][link_index]
        gpi_ms = None
        for msg in msgs:
            if msg.get_msgId() == GLOBAL_POSITION_INT:
                gpi_ms = msg.time_boot_ms
        self._send_frames(v, link_index, [codec.encode(msg) for msg in msgs], gpi_ms)

    def _send_frames(self, v: Vehicle, link_index: int, frames: list[bytes], gpi_ms: int | None) -> None:
        """Send MAVLink frames back to back in as few datagrams as fit (as PX4 and ArduPilot
        fill their UDP packets): one syscall per vehicle per frame. ``gpi_ms``: the time of
        the GLOBAL_POSITION_INT among them (sent last), for the lockstep accounting."""
        chunks, size, batch = [], 0, []
        for frame in frames:
            if size + len(frame) > MAX_BATCH and batch:
                chunks.append(b"".join(batch))
                batch, size = [], 0
            batch.append(frame)
            size += len(frame)
        chunks.append(b"".join(batch))
        if self.recorder is not None and link_index == OFFBOARD_LINK:
            ns = self._log_ns(self.now_s)
            for data in chunks:
                self.recorder.write_mavlink("out", ns, data)
        if link_index == GCS_LINK:
            for data in chunks:
                self.gcs.send(data)
            return
        last = len(chunks) - 1
        for k, data in enumerate(chunks):
            gpi = gpi_ms if k == last else None
            if self.down is not None and not self.starting:
                # keyed by the frame's time, the chunk's place and its first message (sim/impairment.py)
                self.down[v.index].push((data, gpi), self.now_s, k << 24 | data[7] | data[8] << 8 | data[9] << 16,
                                        round(self.now_s * 1000))
            else:
                self._deliver(v.index, data, gpi)

    def _deliver(self, index: int, data: bytes, gpi_ms: int | None) -> None:
        """Put a datagram on vehicle ``index``'s wire; note the position time it carries (lockstep)."""
        self.links[index].send(data)
        if gpi_ms is not None:
            self.gate.delivered(index, gpi_ms)

    def _flush_downlink(self, t: float) -> None:
        if self.down is None:
            return
        for i, pipe in enumerate(self.down):
            for data, gpi_ms in pipe.due(t):
                self._deliver(i, data, gpi_ms)

    def _apply_uplink(self, t: float) -> None:
        if self.up is None:
            return
        for v, pipe in zip(self.vehicles, self.up):
            for msg in pipe.due(t):
                self._send(v, OFFBOARD_LINK, v.handle(msg, t, OFFBOARD_LINK))
        self._flush_downlink(t)

    def _poll(self, timeout_s: float, t: float) -> int:
        """Wait up to ``timeout_s`` for input and handle everything that arrived; returns
        how many links had input."""
        if self.idle is not None:
            timeout_s = min(timeout_s, self.idle())
        try:
            events = self.selector.select(max(0.0, timeout_s))
        except InterruptedError:
            return 0
        for key, _ in events:
            v = key.data
            if v is None:
                self._handle_gcs(self.gcs, t)
                continue
            link = self.links[v.index]
            codec = self.codecs[v.index][OFFBOARD_LINK]
            for datagram, _ in link.recv(limit=1):  # epoll reports the socket again while more wait
                for msg in codec.decode(datagram):
                    if self.recorder is not None:
                        self._record_mavlink("in", msg)
                    if msg.get_msgId() == SET_POSITION_TARGET_LOCAL_NED and v.addressed(msg.target_system, msg.target_component):
                        echo = msg.time_boot_ms
                        self.gate.echoed(v.index, echo, self.config.lockstep)
                        if echo > self.answered_ms[v.index] and echo in self.published_wall:
                            self.answered_ms[v.index] = echo
                            self.answer_latency.add(time.monotonic() - self.published_wall[echo])
                    if self.up is not None and not self.starting:
                        # keyed by what it is and the instant it answers, else when it came (sim/impairment.py)
                        mid = msg.get_msgId()
                        self.up[v.index].push(msg, t, mid, msg.time_boot_ms if mid == SET_POSITION_TARGET_LOCAL_NED else round(t * 1000))
                    else:
                        self._send(v, OFFBOARD_LINK, v.handle(msg, t, OFFBOARD_LINK))
        self._apply_uplink(t)
        return len(events)

    def _handle_gcs(self, link: Link, t: float) -> None:
        for datagram, _ in link.recv():
            for msg in self.gcs_decoder.decode(datagram):
                if self.recorder is not None:
                    self._record_mavlink("gcs_in", msg)
                target = getattr(msg, "target_system", None)
                if target is None:
                    continue
                for v in self.vehicles:
                    if target in (0, v.sysid):
                        self._send(v, GCS_LINK, v.handle(msg, t, GCS_LINK))

    # ------------------------------------------------------------ clock

    def _await_answers(self, t: float, first: bool) -> None:
        """Lockstep: block until every participating vehicle sent this frame's answer."""
        start = time.monotonic()
        if first:
            self.starting = True
            try:
                self._await_start(start, t)
            finally:
                self.starting = False
            return
        deadline = start + self.config.lockstep_timeout_s
        self.awaiting_answers = True
        try:
            while not self.stop_requested:
                waiting = self.gate.waiting()
                if not waiting:
                    return
                now = time.monotonic()
                if now >= deadline:
                    self.gate.leave_out(waiting)
                    for i in waiting:
                        self.vehicles[i].events.append("stopped answering: left out of lockstep until it answers again")
                    return
                self._poll(deadline - now, t)
        finally:
            self.awaiting_answers = False

    def _await_start(self, start: float, t: float) -> None:
        """Lockstep: block until every vehicle answered frame 0 (bounded), republishing it."""
        deadline = start + self.config.startup_timeout_s
        next_republish = start + 0.25
        while not self.stop_requested:
            if len(self.gate.answered()) == len(self.vehicles):
                return
            now = time.monotonic()
            if now >= deadline:
                missing = sorted(v.sysid for v in self.vehicles if v.index not in self.gate.answered())
                log.warning("lockstep start: no answer from vehicles %s after %.0f s; going on without them", missing, self.config.startup_timeout_s)
                return
            if now >= next_republish:
                self._republish(t)
                next_republish = now + 0.25
            if not self._poll(min(0.05 if self.idle is None else 0.01, deadline - now), t) and self.idle is not None:
                # one process (the in-process swarm): its controllers have handled all
                # there was and are quiet, so nothing comes until they are asked again
                # (they took the first position connecting, without answering it)
                next_republish = now

    def _serve_until(self, wall_deadline: float, t: float) -> None:
        """Handle input until the next frame is due, and at least once (epoll waits in whole
        milliseconds, so the last millisecond is slept precisely instead)."""
        while not self.stop_requested:
            remaining = wall_deadline - time.monotonic()
            if remaining <= 0:
                self._poll(0.0, t)  # behind time: still take what arrived, or catching up starves the vehicles
                return
            if remaining < 0.0015:
                time.sleep(remaining)
                return
            self._poll(remaining - 0.001, t)

    # ------------------------------------------------------------ run

    def request_stop(self, *_: object) -> None:
        self.stop_requested = True

    def run(self) -> int:
        """Fly until the duration ends or a stop is requested; returns frames simulated."""
        cfg = self.config
        dt = self.dt
        gc.collect()
        gc.freeze()  # the long-lived state is never collected again: no full-heap pauses mid-frame
        wall0 = time.monotonic()
        started = None  # wall and CPU time once frame 0 is done (start-up excluded from the figures)
        next_progress = cfg.progress_every_s
        recorded = None  # the previous frame, written once this one is published
        behind_said = False
        try:
            while not self.stop_requested:
                t = self.frame * dt
                self.now_s = t
                if not cfg.lockstep and self.frame:
                    self.lateness.add(time.monotonic() - (wall0 + self.frame * dt / cfg.speedup))
                self.gate.new_frame()
                if cfg.lockstep:
                    self._poll(0.0, t)  # whatever arrived meanwhile (it also applies the due uplink)
                else:
                    self._apply_uplink(t)
                self._publish(t)
                if recorded is not None:
                    self._write_frame(recorded)
                    recorded = None
                if cfg.lockstep:
                    self._await_answers(t, first=self.frame == 0)
                else:
                    self._serve_until(wall0 + (self.frame + 1) * dt / cfg.speedup, t)
                recorded = self._snapshot(t)
                if next_progress is not None and t + 1e-9 >= next_progress:
                    wall = time.monotonic() - wall0
                    self.progress(f"sim t={t:.1f}s wall={wall:.2f}s ({t / wall:.1f}x real time)")
                    next_progress += cfg.progress_every_s
                if not cfg.lockstep and not behind_said and self.frame >= BEHIND_AFTER_FRAMES:
                    speed = t / max(time.monotonic() - wall0, 1e-9)
                    if speed < BEHIND_SHARE * cfg.speedup:
                        behind_said = True
                        log.warning("running at %.3gx real time, slower than the x%g asked (--speedup): this machine cannot keep up, "
                                    "so mission time runs slower than asked", speed, cfg.speedup)
                if cfg.duration_s is not None and t + 1e-9 >= cfg.duration_s:
                    break
                self.physics.step(dt, t)
                self.frame += 1
                if started is None:
                    started = (time.monotonic(), time.process_time())
                    # real time runs from the end of the first frame (start-up costs excluded)
                    wall0 = started[0] - dt / cfg.speedup
        finally:
            if started is not None:
                self.run_wall_s = time.monotonic() - started[0]
                self.run_cpu_s = time.process_time() - started[1]
            if recorded is not None:
                self._write_frame(recorded)
            self.close()
        return self.frame

    def close(self) -> None:
        if self.recorder is not None and not self.recorder.closed:
            self.recorder.write("/sim/stats", self._log_ns(self.frame * self.dt), self.stats())
            self.recorder.close()
        self.selector.close()
        for link in self.links:
            link.close()
        if self.gcs:
            self.gcs.close()


def _pipe_stats(pipe) -> dict:
    st = pipe.stats
    return {"offered": st.offered, "dropped": st.dropped, "duplicated": st.duplicated, "reordered": st.reordered,
            "delivered": st.delivered, "mean_delay_s": st.delay_sum_s / max(1, st.offered - st.dropped + st.duplicated)}


def install_signal_handlers(sim: Simulator) -> None:
    signal.signal(signal.SIGINT, sim.request_stop)
    signal.signal(signal.SIGTERM, sim.request_stop)
