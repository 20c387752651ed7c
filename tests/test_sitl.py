"""``run --sitl`` without firmware: its refusals, the firmware command lines, and the
telemetry recorder against the built-in simulator's ground-station stream (real UDP)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from bpe_mav.analysis import convert_tlog, load_truth
from bpe_mav.config import load_scenario
from bpe_mav.record.tlog import read_tlog
from bpe_mav.sitl import Firmware, TelemetryRecorder
from conftest import CONFIGS, free_port_block

pytestmark = pytest.mark.integration  # starts process swarms (run, sim, controllers)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bpe_mav.cli", "run", str(CONFIGS / "paper_2d_square.toml"), *args],
                          capture_output=True, text=True, timeout=60)


def _fake_binary(tmp_path: Path, rel: str) -> Path:
    path = tmp_path / rel
    path.parent.mkdir(parents=True)
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(0o755)
    return path


@pytest.mark.parametrize("args,message", [
    (["--sitl", "px4"], "--sitl px4: give the firmware binary with --sitl-bin PATH"),
    (["--sitl", "ardupilot", "--sitl-bin", "/no/such/arducopter"], "--sitl-bin /no/such/arducopter: no such file"),
    (["--sitl", "px4", "--sitl-bin", "{px4}", "--lockstep"], "--lockstep: real firmware runs in its own time"),
    (["--sitl", "px4", "--sitl-bin", "{px4}", "--loss", "0.1"], "only for the built-in simulator"),
    (["--sitl", "ardupilot", "--sitl-bin", "{px4}"], "copter.parm"),
])
def test_sitl_refusals_are_one_line(tmp_path, args, message):
    px4 = _fake_binary(tmp_path, "build/px4_sitl_default/bin/px4")
    proc = _run(*[a.replace("{px4}", str(px4)) for a in args], "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_firmware_command_lines_follow_each_projects_sitl_conventions(tmp_path):
    px4 = _fake_binary(tmp_path, "PX4/build/px4_sitl_default/bin/px4")
    (px4.parent.parent / "etc").mkdir()
    fw = Firmware.locate("px4", px4)
    argv, env = fw.command(2, home=(47.1, 8.2, 488.0), start_unix_s=1_800_000_000, speedup=1.0)
    assert argv == [str(px4), "-d", "-i", "2", str(px4.parent.parent / "etc")]
    assert env == {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_HOME_LAT": "47.1000000", "PX4_HOME_LON": "8.2000000", "PX4_HOME_ALT": "488.00"}
    assert fw.controller_link(2) == "udpin:127.0.0.1:14542" and fw.telemetry_links(4) == ["udpin:127.0.0.1:14550"]
    with pytest.raises(Exception, match="11 vehicles"):
        fw.check_count(11)
    ap = _fake_binary(tmp_path, "ardupilot/build/sitl/bin/arducopter")
    parm = tmp_path / "ardupilot/Tools/autotest/default_params/copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_text("")
    fw = Firmware.locate("ardupilot", ap)
    argv, env = fw.command(1, home=(47.1, 8.2, 488.0), start_unix_s=1_800_000_000, speedup=2.0)
    assert argv == [str(ap), "--model", "+", "--speedup", "2", "-I", "1", "--sysid", "2", "-w", "--home", "47.1000000,8.2000000,488.00,0",
                    "--defaults", str(parm), "--start-time", "1800000000"] and env == {}
    assert fw.controller_link(1) == "tcp:127.0.0.1:5770"
    assert fw.telemetry_links(2) == ["tcp:127.0.0.1:5762", "tcp:127.0.0.1:5772"]


def test_recorder_logs_every_vehicle_and_follows_its_mission_clock(tmp_path):
    """The simulator's ground-station stream stands in for PX4's: the recorder hears four
    vehicles on one UDP port, writes a tlog every tool reads, and knows when every vehicle's
    clock has passed a mission time; the tlog converts to the truth ``analyze`` reads."""
    base = free_port_block(8)
    gcs = base + 6
    epoch = int(time.time() * 1e6)
    start = epoch + 1_000_000  # mission time 0, one second after the simulator's frame 0
    recorder = TelemetryRecorder([f"udpin:127.0.0.1:{gcs}"], 4, tmp_path / "vehicles.tlog", start)
    recorder.start()
    sim = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", str(CONFIGS / "paper_2d_square.toml"), "--speedup", "4",
                            "--duration", "6", "--base-port", str(base), "--gcs-port", str(gcs), "--epoch-us", str(epoch)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not recorder.reached(3.0) and time.monotonic() < deadline and sim.poll() is None:
            time.sleep(0.05)
        assert recorder.reached(3.0), recorder.mission_t_s
        assert recorder.heard == {1, 2, 3, 4}
    finally:
        sim.wait(timeout=30)
        recorder.stop()
    kinds: dict[int, set[str]] = {}
    for _, msg in read_tlog(tmp_path / "vehicles.tlog"):
        kinds.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())
    assert all({"GLOBAL_POSITION_INT", "SYSTEM_TIME", "HEARTBEAT"} <= kinds[s] for s in (1, 2, 3, 4)), kinds
    scenario = load_scenario(CONFIGS / "paper_2d_square.toml")
    convert_tlog(tmp_path / "vehicles.tlog", tmp_path / "truth.mcap", scenario, start)
    truth = load_truth(tmp_path / "truth.mcap", scenario)
    assert truth.frames > 100 and truth.t_s[0] < 0.0 < 3.0 < truth.t_s[-1]
    # the simulator starts its vehicles at the scenario's initial positions
    k = int(abs(truth.t_s).argmin())
    assert abs(truth.positions_m[k] - scenario.initial_positions()).max() < 0.3


def test_px4_sitl_and_a_simulator_never_meet_on_the_default_ports(tmp_path):
    """run --sitl px4 takes PX4 SITL's own offboard ports (UDP 14540+i), which it cannot move:
    held by another run (a simulator on the default ports), it is refused in one line."""
    import socket

    px4 = _fake_binary(tmp_path, "build/px4_sitl_default/bin/px4")
    (tmp_path / "build" / "px4_sitl_default" / "etc").mkdir()  # the build's data, beside bin/
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("0.0.0.0", 14543))
    try:
        proc = _run("--sitl", "px4", "--sitl-bin", str(px4), "--out", str(tmp_path / "out"))
    finally:
        held.close()
    assert proc.returncode == 2 and "--sitl px4: UDP port 14543 of PX4 SITL's offboard ports 14540-14543 is in use" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
