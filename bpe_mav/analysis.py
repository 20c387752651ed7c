"""What happened in a run, from its recordings: ground truth against the desired formation."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bpe_mav.formation.metrics import Summary, summarize
from bpe_mav.formation.scenario import Scenario
from bpe_mav.record.reader import read_messages, read_metadata


@dataclass(frozen=True, slots=True, eq=False)
class Truth:
    """The simulator's ground truth. t_s: (N,) mission time; positions_m: (N, n, d) scenario coordinates."""

    t_s: np.ndarray
    positions_m: np.ndarray
    commanded: np.ndarray  # (N, n) bool: a velocity target was held
    frames: int


def load_truth(path: str | Path, scenario: Scenario) -> Truth:
    """Read ``/truth/swarm`` from a simulator recording (complete or cut short)."""
    meta = read_metadata(path).get("run", {})
    epoch = int(meta.get("epoch_unix_us", 0))
    start = int(meta.get("mission_start_unix_us", epoch))
    offset = (epoch - start) / 1e6
    t, pos, cmd = [], [], []
    for rec in read_messages(path, ["/truth/swarm"]):
        t.append(rec.data["t_s"] + offset)
        pos.append(rec.data["positions_m"])
        cmd.append([c is not None for c in rec.data["commands_m_s"]])
    if not t:
        return Truth(np.zeros(0), np.zeros((0, scenario.n, scenario.dimension)), np.zeros((0, scenario.n), bool), 0)
    return Truth(np.array(t), scenario.from_enu(np.array(pos)), np.array(cmd), len(t))


def truth_summary(truth: Truth, scenario: Scenario) -> Summary:
    """Convergence figures from mission time 0 on (the same definitions as ``simulate``)."""
    keep = truth.t_s >= -1e-9
    t = truth.t_s[keep]
    p = truth.positions_m[keep]
    desired = scenario.motion().positions(t)
    return summarize(t, p, desired, np.zeros(p.shape[:2], dtype=bool))


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
