"""Real firmware, on demand: the paper's square on four real SITL instances.

Not part of the default run (CI has no firmware): ``pytest -m firmware`` runs these,
with the SITL binaries named in the environment:

    BPE_MAV_ARDUCOPTER=.../build/sitl/bin/arducopter
    BPE_MAV_PX4=.../build/px4_sitl_default/bin/px4

(see docs/autopilots.md for the versions tested and where their build instructions
are). A binary not given fails its test with that message; it is never skipped.
Each flight takes the mission's 100 s plus the bring-up, in real time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from bpe_mav.record.tlog import read_tlog
from conftest import CONFIGS, free_port_block

pytestmark = [pytest.mark.firmware, pytest.mark.timeout(1200), pytest.mark.xdist_group("firmware")]  # one firmware swarm at a time

FLIGHTS = [  # autopilot, environment variable, abs(delta(100 s)) at most (m)
    ("ardupilot", "BPE_MAV_ARDUCOPTER", 0.05),
    ("px4", "BPE_MAV_PX4", 0.1),
]


@pytest.mark.parametrize("autopilot,variable,goal_m", FLIGHTS, ids=[f[0] for f in FLIGHTS])
def test_real_firmware_flies_the_paper_square(tmp_path, autopilot, variable, goal_m):
    binary = os.environ.get(variable)
    if not binary:
        pytest.fail(f"{variable} is not set: give the path of the {autopilot} SITL binary")
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "bpe_mav.cli", "run", str(CONFIGS / "paper_2d_square.toml"), "--sitl", autopilot,
         "--sitl-bin", binary, "--out", str(out), "--swarm-base-port", str(free_port_block(8))],
        capture_output=True, text=True, timeout=900)
    print(proc.stdout, proc.stderr[-2000:])
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    steps = 50.0 * 100.0
    # every vehicle took off by itself (10 m above home at the end) and was commanded all mission
    top = {}
    for _, msg in read_tlog(out / "vehicles.tlog"):
        if msg.get_type() == "GLOBAL_POSITION_INT" and 1 <= msg.get_srcSystem() <= 4:
            top[msg.get_srcSystem()] = msg.relative_alt / 1000.0
    assert sorted(top) == [1, 2, 3, 4] and min(top.values()) > 8.0, top
    for v in summary["vehicles"]:
        assert v["commands_sent"] >= 0.95 * steps, v
    final = summary["final_delta_norm"]
    predicted = summary["offline_final_delta_norm"]
    print(f"{autopilot}: |delta(100 s)| {final:.4f} m flown, {predicted:.4f} m predicted for the same plant")
    assert final <= goal_m
