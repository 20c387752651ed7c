"""The event loop around controllers: one or many in one process, each with its own links.

``bpe-mav controller`` hosts one (the deployment on a companion computer); ``run --pack K``
hosts K per process, so that the wakeup a process pays per control step (its caches
cold after a sleep) is paid once for K vehicles. The host reads every link that is ready
and hands what arrived to its controller (controller/core.py) - in lockstep the vehicle's
link before the neighbours', in real time the neighbours' first -, ticks every
controller, and sleeps as they plan. Nothing is shared between the controllers but the
loop.
"""

from __future__ import annotations

import gc
import logging
import select
import time
from collections import deque
from pathlib import Path

from bpe_mav.controller.core import Controller, ControllerConfig, check_vehicle, swarm_addresses
from bpe_mav.errors import BpeMavError
from bpe_mav.formation.scenario import Scenario
from bpe_mav.mavlink.transport import Address, Link, LinkError, UdpLink, open_link

log = logging.getLogger("bpe_mav.controller")

READY_TEXT = "waiting for the HEARTBEAT"  # logged once the links are open (the launcher waits for it)
MAX_WAIT_S = 0.2  # the longest the loop waits for input without a tick


def open_controller(scenario: Scenario, config: ControllerConfig, *, record: Path | None = None) -> Controller:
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
        recorder = Controller.open_recording(record, scenario, config) if record else None
        return Controller(scenario, config, link=link, swarm=swarm, addresses=addresses, recorder=recorder)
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


class Host:
    """Runs ``controllers`` on one loop until stopped; each keeps its own links and recording."""

    def __init__(self, controllers: list[Controller]) -> None:
        self.controllers = controllers
        self.stop_requested = False
        self.local: dict[Address, LocalSwarm] = {}
        self._local_of: dict[int, LocalSwarm] = {}  # vehicle index -> its controller's swarm link here
        if len(controllers) > 1:  # relays between the controllers hosted here stay in memory
            for c in controllers:
                c.swarm = self._local_of[c.index] = LocalSwarm(c.swarm, c.swarm_addresses[c.index], self.local)

    def request_stop(self, *_: object) -> None:
        self.stop_requested = True

    def run(self) -> int:
        """Fly until stopped; returns 0. A controller's BpeMavError (LinkTimeout, BringUpError)
        ends the loop for all, after each has held its vehicle and closed its recording."""
        gc.collect()
        gc.freeze()  # the long-lived state (modules, scenario) is never scanned again
        ctls = self.controllers
        for c in ctls:
            c.event(f"{READY_TEXT} of system {c.sysid} on {c.cfg.link}")
        try:
            while not self.stop_requested:
                for c in ctls:
                    c.tick()
                now = time.monotonic()
                sleep_until, timeout = now + MAX_WAIT_S, MAX_WAIT_S
                for c in ctls:
                    quiet, wait = c.wake_plan(now)
                    sleep_until, timeout = min(sleep_until, quiet), min(timeout, wait)
                if sleep_until > now:
                    time.sleep(sleep_until - now)
                fds: list[int] = []
                for c in ctls:
                    for link in (c.link, c.swarm):
                        fd = link.fileno()  # a TCP link reconnects with a new socket
                        if fd >= 0:
                            fds.append(fd)
                try:
                    ready = set(select.select(fds, [], [], timeout)[0])
                except InterruptedError:
                    continue
                for c in ctls:
                    # lockstep: own first, as the pace of each neighbour is judged by whether
                    # its position was here before our next one; real time: neighbours first, so
                    # a position of theirs that waited with ours (controller/sleep.py) is used now
                    own, swarm = c.link.fileno(), c.swarm.fileno()
                    if c.cfg.lockstep:
                        if own in ready:
                            c.on_vehicle(c.link.recv())
                        if swarm in ready or self._relayed(c):
                            c.on_swarm(c.swarm.recv())
                    else:
                        if swarm in ready or self._relayed(c):
                            c.on_swarm(c.swarm.recv())
                        if own in ready:
                            c.on_vehicle(c.link.recv())
                moved = bool(self.local)
                while moved:  # what the controllers relayed to each other meanwhile
                    moved = False
                    for c in ctls:
                        if self._relayed(c):
                            c.on_swarm(c.swarm.recv())
                            moved = True
        except BpeMavError as exc:
            for c in ctls:
                c.event(f"error: {exc}", logging.DEBUG)  # recorded; the command line prints it once
            raise
        finally:
            self.close()
        return 0

    def _relayed(self, c: Controller) -> bool:
        local = self._local_of.get(c.index)
        return local is not None and bool(local.inbox)

    def close(self) -> None:
        for c in self.controllers:
            try:
                c.close()
            finally:
                c.link.close()
                c.swarm.close()
