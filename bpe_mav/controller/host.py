"""The event loop around controllers: one or many in one process, each with its own links.

``bpe-mav controller`` hosts one (the deployment on a companion computer); ``run --pack K``
hosts K per process, so that the wakeup a process pays per control step (its caches
cold after a sleep) is paid once for K vehicles. The host reads every link that is ready
and hands what arrived to its controller (controller/core.py) - in lockstep the vehicle's
link before the neighbours', in real time the neighbours' first -, ticks every
controller, and sleeps as they plan; after each call it does what the controller gave
back (``Hosted``: send, record). Nothing is shared between the controllers but the loop.
"""

from __future__ import annotations

import gc
import json
import logging
import select
import time
from collections import deque
from pathlib import Path

from bpe_mav.controller.core import Controller, ControllerConfig, check_vehicle, complete_steps, swarm_addresses
from bpe_mav.errors import BpeMavError
from bpe_mav.scenario import Scenario
from bpe_mav.mavlink.transport import Address, Link, LinkError, UdpLink, open_link
from bpe_mav.record.schemas import STEP
from bpe_mav.record.writer import Recorder

log = logging.getLogger("bpe_mav.controller")

READY_TEXT = "waiting for the HEARTBEAT"  # logged once the links are open (the launcher waits for it)
MAX_WAIT_S = 0.2  # the longest the loop waits for input without a tick


def open_recording(path: Path, scenario: Scenario, config: ControllerConfig) -> Recorder:
    """A controller's MCAP recording and its channels (MAVLink: a channel per message type on
    /mavlink/{in,out,neighbours}/, made as they come)."""
    rec = Recorder(path, flush_interval_s=config.record_flush_s, flush_phase=(config.vehicle * 0.6180339887) % 1.0, metadata={
        "scenario": {"json": json.dumps(scenario.to_dict()), "toml": scenario.text, "source": scenario.source},
        "run": {"process": "controller", "vehicle": config.vehicle + 1, "link": config.link,
                "mission_start_unix_us": config.mission_start_unix_us, "lockstep": config.lockstep},
    })
    rec.channel("/controller/step", STEP.name, STEP.schema)
    rec.channel("/controller/events", "bpe_mav.Event", {"type": "object"})
    rec.channel("/controller/neighbour_fix", "bpe_mav.NeighbourFix", {"type": "object"})
    rec.channel("/controller/separation", "bpe_mav.SeparationBreach", {"type": "object"})
    return rec


class Hosted:
    """A controller core with what it needs from outside: its link to the vehicle, its swarm
    link and its recording. Each call hands the core its input and then does what it gave
    back: answer the vehicle where it speaks from, send, record. A step that awaits its
    law is finished at once, alone, unless ``batched``: then the host finishes the steps of
    all its controllers together (``complete``) once it has handed them what arrived."""

    def __init__(self, core: Controller, link: Link, swarm: Link, recorder: Recorder | None = None) -> None:
        self.core, self.link, self.swarm, self.recorder = core, link, swarm, recorder
        self.batched = False

    def flush(self) -> None:
        c = self.core
        if c.awaiting is not None and not self.batched:
            complete_steps([c])
        if c.answer_to is not None:
            self.link.answer(c.answer_to)
            c.answer_to = None
        if c.outbox:
            link, swarm = self.link, self.swarm
            for addr, data in c.outbox:
                if addr is None:
                    link.send(data)
                else:
                    swarm.send_to(data, addr)
            c.outbox.clear()
        rec = self.recorder
        if c.mavlink_records:
            if rec is not None:
                for direction, ns, data in c.mavlink_records:
                    rec.write_mavlink(direction, ns, data)
            c.mavlink_records.clear()
        if c.records:
            if rec is not None:
                for topic, ns, payload in c.records:
                    rec.write(topic, ns, payload)
            c.records.clear()

    def on_vehicle(self) -> None:
        self.core.on_vehicle(self.link.recv())
        self.flush()

    def on_swarm(self) -> None:
        self.core.on_swarm(self.swarm.recv())
        self.flush()

    def tick(self) -> None:
        try:
            self.core.tick()
        finally:
            self.flush()

    def end_wait(self) -> None:
        self.core.end_wait()
        self.flush()

    def finish_ready(self) -> None:
        self.core.finish_ready()
        self.flush()

    def event(self, text: str, level: int = logging.INFO) -> None:
        self.core.event(text, level)
        self.flush()

    def close(self) -> None:
        """Hold the vehicle, send it, write the stats and close the recording and the links."""
        try:
            self.core.close()
            self.flush()
        finally:
            try:
                if self.recorder is not None and not self.recorder.closed:
                    self.recorder.metadata("stats", self.core.stats())
                    self.recorder.close()
            finally:
                self.link.close()
                self.swarm.close()


def open_controller(scenario: Scenario, config: ControllerConfig, *, record: Path | None = None) -> Hosted:
    """A controller with its links opened from its configuration: the vehicle's from
    ``config.link``, the swarm's on UDP swarm_base_port + vehicle. LinkError naming the flag."""
    check_vehicle(scenario, config)
    addresses = swarm_addresses(scenario, config)
    try:
        link = open_link(config.link)
    except LinkError as exc:
        raise LinkError(f"--link {exc}") from None
    port = config.swarm_base_port + config.vehicle
    try:
        swarm = UdpLink(f"--swarm-base-port {config.swarm_base_port} (vehicle {config.vehicle + 1}: UDP {port})",
                        bind=("0.0.0.0", port), peer=None)
    except LinkError:
        link.close()
        raise
    recorder = None
    try:
        recorder = open_recording(record, scenario, config) if record else None
        core = Controller(scenario, config, addresses=addresses, recording=recorder is not None, stream=link.stream)
        return Hosted(core, link, swarm, recorder)
    except BaseException:
        link.close()
        swarm.close()
        if recorder is not None:
            recorder.close()
        raise


class LocalSwarm(Link):
    """A controller's swarm link in a host of several: a relay to a controller on the same
    loop is handed over in memory (no syscall, no second wakeup), from the address the
    neighbour's spoof filter expects; the rest goes out on the UDP link, whence the rest
    comes in."""

    def __init__(self, udp: Link, address: Address, local: dict[Address, "LocalSwarm"]) -> None:
        super().__init__(udp.url)
        self.udp, self.address, self.local = udp, address, local
        self.inbox: deque[tuple[bytes, Address]] = deque()
        local[address] = self

    def fileno(self) -> int:
        return self.udp.fileno()

    def send(self, data: bytes) -> None:
        self.udp.send(data)

    def send_to(self, data: bytes, addr: Address) -> None:
        dest = self.local.get(addr)
        if dest is None:
            self.udp.send_to(data, addr)
        else:
            dest.inbox.append((bytes(data), self.address))
            self.stats.bytes_out += len(data)

    def recv(self, limit: int = 1 << 30) -> list[tuple[bytes, Address | None]]:
        out: list[tuple[bytes, Address | None]] = list(self.inbox)
        self.inbox.clear()
        return out + self.udp.recv(limit)

    def close(self) -> None:
        super().close()
        self.udp.close()


def complete(hosted: list[Hosted]) -> None:
    """The steps of ``hosted`` that await their law, finished together (controller/core.py:
    complete_steps), and what they gave back done."""
    due = [h for h in hosted if h.core.awaiting is not None]
    if due:
        complete_steps([h.core for h in due])
        for h in due:
            h.flush()


class Host:
    """Runs ``controllers`` on one loop until stopped; each keeps its own links and recording.
    Their steps due in one pass of the loop are stepped together (``complete``)."""

    def __init__(self, controllers: list[Hosted]) -> None:
        self.controllers = controllers
        for h in controllers:
            h.batched = True
        self.stop_requested = False
        self.local: dict[Address, LocalSwarm] = {}
        self._local_of: dict[int, LocalSwarm] = {}  # vehicle index -> its controller's swarm link here
        if len(controllers) > 1:  # relays between the controllers hosted here stay in memory
            for h in controllers:
                c = h.core
                h.swarm = self._local_of[c.index] = LocalSwarm(h.swarm, c.swarm_addresses[c.index], self.local)

    def request_stop(self, *_: object) -> None:
        self.stop_requested = True

    def run(self) -> int:
        """Fly until stopped; returns 0. A controller's BpeMavError (LinkTimeout, BringUpError)
        ends the loop for all, after each has held its vehicle and closed its recording."""
        gc.collect()
        gc.freeze()  # the long-lived state (modules, scenario) is never scanned again
        hosted = self.controllers
        for h in hosted:
            h.event(f"{READY_TEXT} of system {h.core.sysid} on {h.core.cfg.link}")
        try:
            while not self.stop_requested:
                for h in hosted:
                    h.tick()
                complete(hosted)
                now = time.monotonic()
                sleep_until, timeout = now + MAX_WAIT_S, MAX_WAIT_S
                for h in hosted:
                    quiet, wait = h.core.wake_plan(now)
                    sleep_until, timeout = min(sleep_until, quiet), min(timeout, wait)
                if sleep_until > now:
                    time.sleep(sleep_until - now)
                fds: list[int] = []
                for h in hosted:
                    for link in (h.link, h.swarm):
                        fd = link.fileno()  # a TCP link reconnects with a new socket
                        if fd >= 0:
                            fds.append(fd)
                try:
                    ready = set(select.select(fds, [], [], timeout)[0])
                except InterruptedError:
                    continue
                for h in hosted:
                    # neighbours first: in lockstep, a neighbour's relay of our previous instant,
                    # sent before its answer and so before our next position, is then always read
                    # before that position (the step does not depend on how reads fall:
                    # Controller._held); in real time, a position of theirs that waited with ours
                    # (controller/sleep.py) is used now
                    if h.swarm.fileno() in ready or self._relayed(h):
                        h.on_swarm()
                    if h.link.fileno() in ready:
                        h.on_vehicle()
                moved = bool(self.local)
                while moved:  # what the controllers relayed to each other meanwhile
                    moved = False
                    for h in hosted:
                        if self._relayed(h):
                            h.on_swarm()
                            moved = True
                for h in hosted:
                    h.finish_ready()  # (the steps whose neighbours came, with those already due: one evaluation)
                complete(hosted)
        except BpeMavError as exc:
            for h in hosted:
                h.event(f"error: {exc}", logging.DEBUG)  # recorded; the command line prints it once
            raise
        finally:
            self.close()
        return 0

    def _relayed(self, h: Hosted) -> bool:
        local = self._local_of.get(h.core.index)
        return local is not None and bool(local.inbox)

    def close(self) -> None:
        errors = []
        for h in self.controllers:
            try:
                h.close()
            except BpeMavError as exc:  # a recording that cannot be finished: the others still are
                errors.append(exc)
        if errors:
            raise errors[0]
