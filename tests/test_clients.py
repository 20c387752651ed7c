"""Real third-party clients against the simulator: MAVSDK (PyPI binding), MAVProxy, and
pymavlink's own log tools on MAVProxy's telemetry log."""

import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_port_block

pytestmark = pytest.mark.integration
HERE = Path(__file__).parent
BIN = Path(sys.executable).parent


def start_sim(configs, *args, log_path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", str(configs / "paper_2d_square.toml"), *args],
                            stdout=open(log_path, "w"), stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen) -> int:
    proc.terminate()
    return proc.wait(10)


def test_mavsdk_connects_arms_and_flies_offboard(configs, tmp_path):
    base = free_port_block()
    sim = start_sim(configs, "--flavour", "px4", "--start", "ground", "--speedup", "1", "--base-port", str(base),
                    "--gcs-port", "0", "--ready-s", "1", "--record", str(tmp_path / "sim.mcap"), log_path=tmp_path / "sim.log")
    try:
        proc = subprocess.run([sys.executable, str(HERE / "clients" / "mavsdk_fly.py"), str(base), "1"],
                              capture_output=True, text=True, timeout=60)
    finally:
        assert stop(sim) == 0  # clean shutdown on SIGTERM
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["connection"] == "SUCCESS"
    assert out["health"] == {"global": True, "home": True, "armable": True}
    assert out["armed"] and out["mode_after_start"] == "OFFBOARD" and out["mode_after_stop"] == "HOLD"
    north_m = (out["end"]["lat"] - out["start"]["lat"]) * 111_195
    assert north_m == pytest.approx(2.0, abs=0.15)  # 1 m/s north for 2 s
    assert out["end"]["rel_alt"] == pytest.approx(3.0, abs=0.15)  # 1 m/s up for 3 s
    assert out["start"]["lon"] == pytest.approx(out["end"]["lon"], abs=2e-7)


class Console:
    """MAVProxy on pipes (no --daemon: it must keep reading stdin)."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("DISPLAY", None)
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=cwd, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)

    def expect(self, text: str, timeout: float = 15.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:  # prompts are glued onto lines: search, not startswith
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n{''.join(self.seen[-30:])}")

    def ask(self, command: str, text: str, timeout: float = 15.0) -> str:
        """Repeat ``command`` until a line containing ``text`` appears (status prints only what it has)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.send(command)
            try:
                return self.expect(text, timeout=1.0)
            except AssertionError:
                continue
        raise AssertionError(f"{command!r} never gave {text!r}; last lines:\n{''.join(self.seen[-30:])}")

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # closing stdin shuts MAVProxy down
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def test_mavproxy_sees_the_swarm_switches_to_guided_and_arms(configs, tmp_path):
    mavproxy = BIN / "mavproxy.py"  # from the test extra
    base = free_port_block()
    gcs = base + 30
    sim = start_sim(configs, "--flavour", "ardupilot", "--start", "ground", "--speedup", "1", "--ready-s", "2",
                    "--base-port", str(base), "--gcs-port", str(gcs), log_path=tmp_path / "sim.log")
    tlog = tmp_path / "mav.tlog"
    con = Console([sys.executable, str(mavproxy), f"--master=udpin:127.0.0.1:{gcs}", f"--logfile={tlog}", "--target-system=1"], tmp_path)
    try:
        # MAVProxy buffers its telemetry log and writes the tail only on a clean exit, which a
        # loaded machine does not always give it within close()'s 15 s: flush every packet
        con.send("set flushlogs True")
        detected = set()
        while len(detected) < 4:  # the whole swarm on one ground-station port, in any order
            line = con.expect("Detected vehicle ")
            detected.add(line.split("Detected vehicle ")[1].split()[0])
        assert detected == {"1:1", "2:1", "3:1", "4:1"}
        con.expect("Received 5 parameters")  # FTP NAK'd at once, then the parameter protocol
        line = con.ask("status GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT {")  # it asked for streams
        assert "lat : 4739775" in line  # the home of vehicle 1 (1 m north of the origin)
        con.send("mode GUIDED")
        con.expect("DO_SET_MODE: ACCEPTED")
        con.expect("Mode GUIDED")
        con.send("arm throttle")  # past --ready-s by now: the position estimate is ready
        con.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        con.expect("ARMED")
        hb = con.ask("status HEARTBEAT", "HEARTBEAT {type : 2, autopilot : 3")
        assert "custom_mode : 4" in hb and "base_mode : 217" in hb  # GUIDED, armed
        time.sleep(3.0)  # a few seconds of streams into the telemetry log
    finally:
        con.close()
        assert stop(sim) == 0
    # pymavlink's own tools read the telemetry log MAVProxy wrote of our stream
    dump = subprocess.run([sys.executable, str(BIN / "mavlogdump.py"), "--types", "GLOBAL_POSITION_INT", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0 and dump.stdout.count("GLOBAL_POSITION_INT {") > 10
    loss = subprocess.run([sys.executable, str(BIN / "mavloss.py"), str(tlog)], capture_output=True, text=True, timeout=60)
    assert loss.returncode == 0 and " 0 lost 0.0%" in loss.stdout  # sequence numbers contiguous per link
