"""The whole swarm in one process: the simulator and every controller over in-memory links.

The same simulator (sim/server.py) and controllers (controller/core.py) as ``bpe-mav run``
flies with one process each, speaking the same MAVLink bytes, recording the same MCAP
files; only the links are in memory (mavlink/transport.py: MemoryNetwork) and one thread
runs everything: whenever the simulator waits for input, the controllers handle what
reached them until nothing more moves, and are ticked; the steps due meanwhile are
stepped together (controller/host.py: complete). In lockstep the run is
deterministic and equals the multi-process one frame by frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from bpe_mav.config import response_files
from bpe_mav.controller.core import Controller, ControllerConfig
from bpe_mav.controller.host import Hosted, complete, open_recording
from bpe_mav.vehicle.response import ResponseModel
from bpe_mav.scenario import LinkImpairment, Scenario
from bpe_mav.mavlink.transport import MemoryNetwork

MAX_IDLE_WAIT_S = 0.2


@dataclass(frozen=True, slots=True, kw_only=True)
class SwarmOptions:
    """How the in-process swarm flies: the simulator's side (flavour, start, clock,
    impairment, clock offsets, response) and the controllers' (command path, lead,
    bearing stamping), as ``bpe-mav run`` takes them."""

    lockstep: bool = True
    speedup: float = 1.0
    flavour: str = "px4"
    start: str = "paper"
    bringup_s: float = 0.0
    response: ResponseModel | None = None  # the simulated vehicles' (None: the scenario's)
    controller_response: str | None = None  # the controllers' model name (None: the scenario's)
    command: str | None = None
    lead_s: float | None = None
    stamp_bearings: bool = True
    impairment: LinkImpairment = LinkImpairment()
    clock_offsets_s: tuple[float, ...] = ()
    progress_every_s: float | None = None
    live: bool = False  # a live view follows the recordings (bpe_mav/live.py: their flush intervals)


class Swarm:
    """The simulator and one controller per vehicle, wired in memory; ``run`` flies them."""

    def __init__(self, scenario: Scenario, duration_s: float, opts: SwarmOptions = SwarmOptions(), *,
                 out: Path | None = None, epoch_unix_us: int | None = None) -> None:
        from bpe_mav.live import flush_s
        from bpe_mav.sim.server import SimConfig, Simulator

        n = scenario.n
        epoch = epoch_unix_us if epoch_unix_us is not None else int(time.time()) * 1_000_000
        self.mission_start_us = epoch + int(round(opts.bringup_s * 1e6))
        net = self.network = MemoryNetwork()
        swarm_addresses = [("swarm", j) for j in range(n)]
        ctl_links = [net.link(f"memory:controller_{i + 1}", bind=("controller", i)) for i in range(n)]
        sim_links = [net.link(f"memory:sim_vehicle_{i + 1}", peer=("controller", i)) for i in range(n)]
        swarm_links = [net.link(f"memory:swarm_{j + 1}", bind=a) for j, a in enumerate(swarm_addresses)]
        cfg = SimConfig(flavour=opts.flavour, start=opts.start, lockstep=opts.lockstep, speedup=opts.speedup,
                        duration_s=duration_s + opts.bringup_s, gcs_port=None, epoch_unix_us=epoch,
                        mission_start_unix_us=self.mission_start_us, response=opts.response,
                        clock_offsets_s=opts.clock_offsets_s, impairment=opts.impairment,
                        progress_every_s=opts.progress_every_s, record_flush_s=flush_s("sim", opts.live))
        self.sim = Simulator(scenario, cfg, record=out / "sim.mcap" if out else None, links=sim_links)
        self.hosted: list[Hosted] = []
        for i in range(n):
            c = ControllerConfig(response_files=response_files(opts.controller_response, scenario.vehicle.response), vehicle=i, link=ctl_links[i].url, mission_start_unix_us=self.mission_start_us,
                                 lockstep=opts.lockstep, response=opts.controller_response, command=opts.command,
                                 lead_s=opts.lead_s, stamp_bearings=opts.stamp_bearings, record_flush_s=flush_s("controller", opts.live))
            rec = open_recording(out / f"controller_{i + 1}.mcap", scenario, c) if out else None
            core = Controller(scenario, c, addresses=swarm_addresses, recording=rec is not None)
            self.hosted.append(Hosted(core, ctl_links[i], swarm_links[i], rec))
            self.hosted[-1].batched = True
        self.controllers: list[Controller] = [h.core for h in self.hosted]
        self._ends = list(zip(self.hosted, ctl_links, swarm_links))  # each controller's own (in-memory) ends
        self.sim.idle = self._idle
        self.wall_s = 0.0

    def _idle(self) -> float:
        """Let the controllers handle what reached them until nothing more moves, then tick
        them; returns how long the simulator may wait before they need the next tick.

        In lockstep, once the frame is out and its answers are awaited, a controller still
        waiting for a neighbour's position then waits for nothing: every datagram in memory
        has been handled, and simulated time stands still until it answers. Its wait ends
        at once, with the step its deadline would have given it with a process per vehicle,
        without the wall time (over impaired links: 9.6 -> 5.4 s for 40 s at a 0.2 s
        latency with reordering)."""
        moved = True
        while moved:
            moved = False
            for h, link, swarm in self._ends:  # the neighbours first, as a host reads them (controller/host.py)
                if swarm.inbox:
                    h.on_swarm()
                    moved = True
                if link.inbox:
                    h.on_vehicle()
                    moved = True
        for h in self.hosted:
            h.finish_ready()  # (the steps whose neighbours came, with those already due: one evaluation)
        complete(self.hosted)
        now = time.monotonic()
        wait = MAX_IDLE_WAIT_S
        for h in self.hosted:
            h.tick()
            if self.sim.awaiting_answers:
                h.end_wait()
            wait = min(wait, h.core.wake_plan(now)[1])
        complete(self.hosted)  # every step due in this pass, in one evaluation
        return wait

    def request_stop(self, *_: object) -> None:
        self.sim.request_stop()

    def run(self) -> int:
        """Fly to the end of the mission; returns the frames simulated."""
        wall0 = time.monotonic()
        try:
            frames = self.sim.run()
        finally:
            for h in self.hosted:
                h.close()
        self.wall_s = time.monotonic() - wall0
        return frames
