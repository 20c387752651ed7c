"""One controller core, three hostings: a process per vehicle, one process for all the
controllers (run --pack), and the simulator with every controller in one process over
in-memory links (run --in-process). In lockstep they fly the same mission frame by frame."""

import json

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block, run_args

from bpe_mav.analysis import load_truth
from bpe_mav.config import load_scenario
from bpe_mav.record.reader import read_messages

pytestmark = pytest.mark.integration

HOSTINGS = {"processes": ("--pack", "1"), "packed": ("--pack", "4"), "in_process": ("--in-process",)}


def test_a_process_per_vehicle_a_packed_host_and_the_in_process_swarm_fly_the_same_frames(configs, tmp_path):
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    runs = {}
    for name, flags in HOSTINGS.items():
        out = tmp_path / name
        bpe_mav("run", str(cfg), "--duration", "10", "--out", str(out), *run_args(free_port_block()), *flags)
        summary = json.loads((out / "summary.json").read_text())
        steps = [[r.data for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/step"])] for i in range(4)]
        runs[name] = (load_truth(out / "sim.mcap", sc), summary, steps)
    assert [runs[k][1]["controller_processes"] for k in HOSTINGS] == [4, 1, 0]
    truth, summary, steps = runs["processes"]
    assert truth.frames == 501
    for name in ("packed", "in_process"):
        other, other_summary, other_steps = runs[name]
        assert other.frames == truth.frames, name
        assert np.abs(other.positions_m - truth.positions_m).max() < 1e-9, name  # every vehicle, every frame
        for i in range(4):
            a = np.array([s["command_enu_m_s"] for s in steps[i]])
            b = np.array([s["command_enu_m_s"] for s in other_steps[i]])
            assert a.shape == b.shape == (501, 3) and np.abs(a - b).max() < 1e-9, (name, i)
        assert other_summary["final_delta_norm"] == pytest.approx(summary["final_delta_norm"], abs=1e-9)
