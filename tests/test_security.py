"""Forged and replayed MAVLink against a flying swarm: a foreign process on the same host
sends unsigned, wrongly signed and replayed (sniffed off the loopback wire) setpoints,
arming and mode commands to every vehicle, and neighbour positions under false sysids
to every controller. Nothing of it is accepted and the swarm flies as it would alone."""

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port_block, pid_of, run_args

from bpe_mav.analysis import load_truth, truth_summary
from bpe_mav.config import load_scenario
from bpe_mav.formation.metrics import delta_series, norms
from bpe_mav.vehicle.simulate import simulate_sampled
from bpe_mav.mavlink.codec import Codec, mavlink, signing_timestamp
from bpe_mav.record.reader import read_messages, read_metadata

pytestmark = pytest.mark.integration

ETH_P_ALL = 0x0003


def _udp_ports_of(pid: int) -> set[int]:
    """Local UDP ports of a process's sockets (from /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        if cols[9] in inodes:
            ports.add(int(cols[1].split(":")[1], 16))
    return ports


class Sniffer:
    """Reads UDP datagrams off the loopback interface (AF_PACKET, as root): what any local
    process with that right could capture."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        self.sock.bind(("lo", 0))
        self.sock.settimeout(0.2)

    def capture(self, seconds: float, want) -> list[tuple[int, int, bytes]]:
        """(src port, dst port, payload) of UDP datagrams for which want(src, dst) holds."""
        out, seen, end = [], set(), time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                frame = self.sock.recv(65535)
            except TimeoutError:
                continue
            if len(frame) < 42 or frame[12:14] != b"\x08\x00" or frame[23] != 17:
                continue
            ihl = (frame[14] & 0x0F) * 4
            src, dst, length = struct.unpack("!HHH", frame[14 + ihl:20 + ihl])
            payload = frame[22 + ihl:14 + ihl + length]
            key = (src, dst, payload)
            if want(src, dst) and key not in seen:  # loopback shows each datagram twice
                seen.add(key)
                out.append(key)
        return out

    def close(self) -> None:
        self.sock.close()


def _frames_with_id(payload: bytes, msgid: int) -> list[bytes]:
    """MAVLink 2 frames of ``msgid`` in a datagram."""
    out, k = [], 0
    while k + 12 <= len(payload):
        if payload[k] != 0xFD:
            k += 1
            continue
        n, incompat = payload[k + 1], payload[k + 2]
        size = 12 + n + (13 if incompat & 1 else 0)
        if int.from_bytes(payload[k + 7:k + 10], "little") == msgid:
            out.append(payload[k:k + size])
        k += size
    return out


def _attack(out: Path, base: int, n: int, swarm_base: int, report: dict, signed: bool) -> None:
    """What a foreign process on the host tries: with signing on, forged and replayed
    commands to every vehicle; always, neighbour positions under false sysids to every
    controller (from its own address, so unsigned they fail the address check)."""
    sim_pid = pid_of("sim", str(out / "sim.mcap"))  # the run's simulator (its own recording names it)
    sniffer = Sniffer()
    try:
        deadline = time.monotonic() + 20
        sim_ports: set[int] = set()
        while len(sim_ports) < n and time.monotonic() < deadline:  # the vehicles' ports (GCS stream off)
            sim_ports = _udp_ports_of(sim_pid)
            time.sleep(0.05)
        # learn which sim port is which vehicle, and sniff the controllers' own (signed) packets
        packets = sniffer.capture(1.5, lambda s, d: (s in sim_ports and base <= d < base + n) or (base <= s < base + n and d in sim_ports))
    finally:
        sniffer.close()
    port_of = {d - base: s for s, d, _ in packets if s in sim_ports}
    captured: dict[int, list[bytes]] = {i: [] for i in range(n)}
    for s, _, payload in packets:
        if base <= s < base + n:
            captured[s - base] += _frames_with_id(payload, 84) + _frames_with_id(payload, 76)
    report["vehicles_found"] = sorted(port_of)
    report["captured"] = {i: len(f) for i, f in captured.items()}
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    now = signing_timestamp(time.time()) + 10**9  # a key-less attacker can pick any timestamp
    codecs = {}
    for sysid in [255, *range(1, n + 1)]:
        compid = 190 if sysid == 255 else 1
        wrong = Codec(sysid, compid, signing_key=bytes(range(32)))
        wrong.set_signing_timestamp(now)
        codecs[sysid] = [Codec(sysid, compid)] + ([wrong] if signed else [])
    sent = {i: {"unsigned": 0, "wrong": 0, "replayed": 0} for i in range(n)}
    report["swarm_sent"] = 0
    for _ in range(20):
        for i in range(n):
            sysid = i + 1
            if signed:
                hostile = [
                    mavlink.MAVLink_set_position_target_local_ned_message(0, sysid, 1, 1, 0b0000_1111_1100_0111, 0, 0, 0, 5.0, 5.0, -5.0, 0, 0, 0, 0, 0),
                    mavlink.MAVLink_command_long_message(sysid, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),  # force disarm
                    mavlink.MAVLink_command_long_message(sysid, 1, 176, 0, 1, 1, 0, 0, 0, 0, 0),  # leave offboard
                    mavlink.MAVLink_set_mode_message(sysid, 1, 1),
                ]
                for msg in hostile:
                    for codec, kind in zip(codecs[255], ("unsigned", "wrong")):
                        attacker.sendto(codec.encode(msg), ("127.0.0.1", port_of[i]))
                        sent[i][kind] += 1
                for frame in captured[i][:5]:
                    attacker.sendto(frame, ("127.0.0.1", port_of[i]))
                    sent[i]["replayed"] += 1
            # vehicle i's position, 100 m off, under its own sysid, to every other controller
            fake = mavlink.MAVLink_global_position_int_message(int(time.time() * 1000) % 2**32, 473986420, 85459400, 588000, 100000, 0, 0, 0, 0)
            for codec in codecs[sysid]:
                for j in range(n):
                    if j != i:
                        attacker.sendto(codec.encode(fake), ("127.0.0.1", swarm_base + j))
                        report["swarm_sent"] += 1
        time.sleep(0.1)
    report["sent"] = sent
    attacker.close()


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_forged_commands_and_positions_are_not_accepted(configs, tmp_path, signed):
    cfg = configs / "paper_2d_square.toml"
    sc = load_scenario(cfg)
    out = tmp_path / "run"
    base = free_port_block()
    args = run_args(base)
    swarm_base = base + 20
    report: dict = {}
    cmd = [sys.executable, "-m", "bpe_mav.cli", "run", str(cfg), "--duration", "40", "--out", str(out), *args]
    if signed:
        cmd.append("--sign")
    run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    attack = threading.Thread(target=_attack, args=(out, base, sc.n, swarm_base, report, signed))
    time.sleep(1.0)
    attack.start()
    stdout, stderr = run.communicate(timeout=300)
    attack.join(30)
    assert run.returncode == 0, stderr
    assert report["vehicles_found"] == [0, 1, 2, 3], report

    # the simulator counted every foreign packet as rejected: none was accepted
    stats = [r.data for r in read_messages(out / "sim.mcap", ["/sim/stats"])][-1]["vehicles"]
    for i, v in enumerate(stats):
        s = report["sent"][i]
        assert v["unsigned_rejected"] == (s["unsigned"] if signed else 0)
        assert v["bad_signature"] == s["wrong"] + s["replayed"]
        if signed:
            assert s["unsigned"] == 80 and s["wrong"] == 80 and s["replayed"] == 100 and report["captured"][i] >= 5
    events = [r.data["text"] for r in read_messages(out / "sim.mcap", ["/sim/events"])]
    assert not any("disarm" in e.lower() or "mode" in e.lower() for e in events), events
    # no controller took a forged neighbour position
    spoof_counts = []
    for i in range(sc.n):
        st = read_metadata(out / f"controller_{i + 1}.mcap")["stats"]
        spoof_counts.append(int(st["spoofed"]) + int(st["unsigned_rejected"]) + int(st["bad_signature"]))
    assert sum(spoof_counts) == report["swarm_sent"]

    # and the swarm flew exactly as it does alone (lockstep: the offline law, step for step)
    truth = load_truth(out / "sim.mcap", sc)
    off = simulate_sampled(sc.graph(), sc.motion(), sc.initial_positions(), kp=sc.control.kp, rate_hz=50.0, duration_s=40.0)
    every_second = np.arange(0, 2001, 50)
    gap = np.abs(truth_summary(truth, sc).delta_norm[every_second] - norms(delta_series(off.positions_m, off.desired_m))[every_second])
    assert gap.max() < 2e-3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lockstep_timeouts"] == 0
