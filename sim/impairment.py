"""Seeded link impairment: loss, latency, jitter, duplication and reordering.

Configured by the scenario's ``[link]`` (LinkImpairment). One pipe per direction of each
vehicle link. Time is simulation time, and each packet's fate is drawn from its pipe's
seed and the packet's own key (what it is and the instant it belongs to, ``Keys``), not
from a count of the packets before it: a controller's HEARTBEAT or bring-up command, sent
on its own wall clock, then shifts no other packet's fate, and an impaired run is as
repeatable in lockstep as a clean one, whatever its hosting. A packet is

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


_M64 = (1 << 64) - 1
_UNIT = 2.0 ** -53


def _mix(x: int) -> int:
    """SplitMix64's finaliser: 64 bits in, 64 well-mixed bits out."""
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


class Keys:
    """A packet's key: (domain, instant in ms, how many packets of that domain and instant
    came before it). The domain says what the packet is (a message id, a chunk of a frame),
    the instant which frame it belongs to (a setpoint's echoed time_boot_ms, a datagram's
    frame time): the same packet has the same key in every run. Counts older than
    ``KEEP_MS`` behind the newest instant are forgotten."""

    KEEP_MS = 10_000

    def __init__(self) -> None:
        self._seen: dict[tuple[int, int], int] = {}
        self._newest = 0

    def __call__(self, domain: int, ms: int) -> int:
        k = (domain, ms)
        occurrence = self._seen.get(k, 0)
        self._seen[k] = occurrence + 1
        if ms > self._newest + self.KEEP_MS:
            self._newest = ms
            self._seen = {key: n for key, n in self._seen.items() if key[1] >= ms - self.KEEP_MS}
        return _mix(_mix(_mix(domain) ^ (ms & _M64)) ^ occurrence)


@dataclass(slots=True)
class ImpairedPipe:
    """Items pushed at a time come out of ``due`` once their delivery time has come. An
    item's fate is drawn from the pipe's seed and its key alone (``Keys``)."""

    spec: LinkImpairment
    seed: np.random.SeedSequence
    stats: PipeStats = field(default_factory=PipeStats)
    keys: Keys = field(default_factory=Keys)
    _heap: list = field(default_factory=list)
    _order: int = 0
    _seed64: int = 0

    def __post_init__(self) -> None:
        self._seed64 = int(self.seed.generate_state(1, np.uint64)[0])

    def push(self, item: Any, now_s: float, domain: int, ms: int) -> None:
        """Offer ``item`` at simulation time ``now_s``; ``domain`` and ``ms`` make its key."""
        s = self.spec
        h = _mix(self._seed64 ^ self.keys(domain, ms))
        draws = (_UNIT * (_mix(h + k) >> 11) for k in range(8))  # this packet's own uniforms, in order
        self.stats.offered += 1
        if s.loss and next(draws) < s.loss:
            self.stats.dropped += 1
            return
        copies = 2 if s.duplicate and next(draws) < s.duplicate else 1
        self.stats.duplicated += copies - 1
        for _ in range(copies):
            delay = s.latency_s + (next(draws) * s.jitter_s if s.jitter_s else 0.0)
            if s.reorder and next(draws) < s.reorder:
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
