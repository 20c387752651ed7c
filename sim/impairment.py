"""Seeded link impairment: loss, latency, jitter, duplication and reordering.

Configured by the scenario's ``[link]`` (LinkImpairment). One pipe per direction of each vehicle link. Time is simulation time, so an impaired
run is as deterministic in lockstep as a clean one. A packet is

- dropped with probability ``loss``;
- otherwise delayed by ``latency_s`` plus a uniform jitter in [0, ``jitter_s``];
- held back a further REORDER_DELAY_S (50 ms) with probability ``reorder``, so that
  packets sent after it overtake it;
- delivered twice with probability ``duplicate``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bpe_mav.scenario import LinkImpairment


REORDER_DELAY_S = 0.05


def active(spec: LinkImpairment) -> bool:
    """Whether ``spec`` changes anything at all."""
    return any((spec.loss, spec.latency_s, spec.jitter_s, spec.duplicate, spec.reorder))


@dataclass(slots=True)
class PipeStats:
    offered: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    delivered: int = 0
    delay_sum_s: float = 0.0


@dataclass(slots=True)
class ImpairedPipe:
    """Items pushed at a time come out of ``due`` once their delivery time has come.

    Each ``stream`` of items draws its fates from its own generator, derived from the
    pipe's seed: a controller's HEARTBEAT, sent on its own wall clock once a second, then
    cannot shift the draws of the setpoints, which lockstep sends once a frame. Stream 0
    draws from the pipe's seed itself (the downlink's datagrams all go there)."""

    spec: LinkImpairment
    seed: np.random.SeedSequence
    stats: PipeStats = field(default_factory=PipeStats)
    _heap: list = field(default_factory=list)
    _order: int = 0
    _rngs: dict[int, np.random.Generator] = field(default_factory=dict)

    def _rng(self, stream: int) -> np.random.Generator:
        rng = self._rngs.get(stream)
        if rng is None:
            seed = self.seed if stream == 0 else np.random.SeedSequence(self.seed.entropy, spawn_key=(*self.seed.spawn_key, stream))
            rng = self._rngs[stream] = np.random.default_rng(seed)
        return rng

    def push(self, item: Any, now_s: float, stream: int = 0) -> None:
        s, rng = self.spec, self._rng(stream)
        self.stats.offered += 1
        if s.loss and rng.random() < s.loss:
            self.stats.dropped += 1
            return
        copies = 2 if s.duplicate and rng.random() < s.duplicate else 1
        self.stats.duplicated += copies - 1
        for _ in range(copies):
            delay = s.latency_s + (rng.random() * s.jitter_s if s.jitter_s else 0.0)
            if s.reorder and rng.random() < s.reorder:
                delay += REORDER_DELAY_S
                self.stats.reordered += 1
            self._order += 1
            heapq.heappush(self._heap, (now_s + delay, self._order, item))
            self.stats.delay_sum_s += delay

    def due(self, now_s: float) -> list[Any]:
        out = []
        heap = self._heap
        while heap and heap[0][0] <= now_s + 1e-9:
            out.append(heapq.heappop(heap)[2])
        self.stats.delivered += len(out)
        return out

    def __len__(self) -> int:
        return len(self._heap)


def pipes(spec: LinkImpairment, n: int) -> tuple[list[ImpairedPipe], list[ImpairedPipe]]:
    """(downlink, uplink) pipes of ``n`` vehicles, each with its own seed."""
    seeds = np.random.SeedSequence(spec.seed).spawn(2 * n)
    down = [ImpairedPipe(spec, seeds[2 * i]) for i in range(n)]
    up = [ImpairedPipe(spec, seeds[2 * i + 1]) for i in range(n)]
    return down, up
