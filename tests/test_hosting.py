"""One controller core, three hostings: a process per vehicle, one process for all the
controllers (run --pack), and the simulator with every controller in one process over
in-memory links (run --in-process). In lockstep they fly the same mission frame by frame,
over an impaired link too."""

import json

import numpy as np
import pytest
from conftest import bpe_mav, free_port_block, run_args

from bpe_mav.analysis import load_truth
from bpe_mav.config import load_scenario
from bpe_mav.record.reader import read_messages

pytestmark = pytest.mark.integration

HOSTINGS = {"processes": ("--pack", "1"), "packed": ("--pack", "4"), "in_process": ("--in-process",)}


def test_three_hostings_fly_the_same_frames_over_a_lossy_link_and_a_run_flown_again_is_the_same(configs, tmp_path):
    """10% loss both ways: each packet's fate is keyed by what it is and its instant
    (sim/impairment.py), and a step never uses a neighbour's position whose arrival
    depends on how the processes' reads fell (Controller._held), so the three hostings
    fly the same frames, and a process per vehicle flown again flies them again."""
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    runs = {}
    for name, flags in (*HOSTINGS.items(), ("processes_again", HOSTINGS["processes"])):
        out = tmp_path / name
        bpe_mav("run", str(cfg), "--duration", "10", "--loss", "0.1", "--seed", "3", "--out", str(out),
                *run_args(free_port_block()), *flags)
        summary = json.loads((out / "summary.json").read_text())
        steps = [[r.data for r in read_messages(out / f"controller_{i + 1}.mcap", ["/controller/step"])] for i in range(4)]
        heard = [{(r.data["vehicle"], r.data["time_boot_ms"]) for r in read_messages(out / f"controller_{i + 1}.mcap",
                                                                                   ["/controller/neighbour_fix"])} for i in range(4)]
        runs[name] = (load_truth(out / "sim.mcap", sc), summary, steps, heard)
    assert [runs[k][1]["controller_processes"] for k in HOSTINGS] == [4, 1, 0]
    truth, summary, steps, heard = runs["processes"]
    assert truth.frames == 501
    commands = [len(s) for s in steps]
    assert all(400 < c < 495 for c in commands), commands  # about a tenth of the positions or the commands lost
    # steps that took a neighbour's older position although the one of their instant came
    # (not waited for after a loss; whether it came before the step ended was a race)
    held = sum(any(b["age_s"] > 0 and (b["vehicle"], s["time_boot_ms"]) in heard[i] for b in s["bearings"])
               for i in range(4) for s in steps[i])
    assert held > 10, held
    for name in ("packed", "in_process", "processes_again"):
        other, other_summary, other_steps, _ = runs[name]
        assert other.frames == truth.frames, name
        assert np.abs(other.positions_m - truth.positions_m).max() < 1e-9, name  # every vehicle, every frame
        for i in range(4):
            assert [s["time_boot_ms"] for s in other_steps[i]] == [s["time_boot_ms"] for s in steps[i]], (name, i)
            a = np.array([s["command_enu_m_s"] for s in steps[i]])
            b = np.array([s["command_enu_m_s"] for s in other_steps[i]])
            assert np.abs(a - b).max() < 1e-9, (name, i)
        assert other_summary["final_delta_norm"] == pytest.approx(summary["final_delta_norm"], abs=1e-9)
