"""Fuzzing the simulator's vehicle port over real UDP: 100,000 random, truncated, bit-flipped
and well-formed-but-hostile datagrams. It must neither crash nor stall, and must count
every bad one."""

import socket
import threading
import time

import numpy as np
import pytest
from conftest import free_port_block
from test_sim_protocol import Peer

from bpe_mav.config import load_scenario
from bpe_mav.mavlink.codec import Codec, mavlink as m
from bpe_mav.mavlink.translate import command_long, velocity_target
from bpe_mav.sim.server import SimConfig, Simulator

pytestmark = pytest.mark.integration
N = 100_000


def corpus(rng: np.random.Generator, n: int) -> tuple[list[bytes], dict[str, int]]:
    tx1 = Codec(1, 191)
    good = [tx1.encode(velocity_target(np.array([0.3, 0.0, 0.0]), 0, 1)), tx1.encode(command_long(1, 31000)),
            tx1.encode(m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))]
    kinds = {"random": 0, "truncated": 0, "bitflip": 0, "nan": 0, "huge": 0, "wrong_target": 0, "mavlink1": 0}
    out = []
    v1 = m.MAVLink(None, srcSystem=1, srcComponent=191)  # a MAVLink 1 sender
    for k in range(n):
        r = k % 7
        if r == 0:
            out.append(rng.bytes(int(rng.integers(1, 300))))
            kinds["random"] += 1
        elif r == 1:
            g = good[k % 3]
            out.append(g[: int(rng.integers(1, len(g) - 1))])
            kinds["truncated"] += 1
        elif r == 2:
            g = bytearray(good[k % 3])
            g[int(rng.integers(1, len(g)))] ^= 1 << int(rng.integers(0, 8))
            out.append(bytes(g))
            kinds["bitflip"] += 1
        elif r == 3:
            out.append(tx1.encode(velocity_target(np.array([np.nan, 0.0, np.inf]), 0, 1)))
            kinds["nan"] += 1
        elif r == 4:
            out.append(tx1.encode(velocity_target(np.array([1e9, -1e9, 0.0]), 0, 1)))
            kinds["huge"] += 1
        elif r == 5:
            out.append(tx1.encode(velocity_target(np.array([0.1, 0.0, 0.0]), 0, int(rng.integers(2, 256)))))
            kinds["wrong_target"] += 1
        else:
            out.append(m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(v1, force_mavlink1=True))
            kinds["mavlink1"] += 1
    return out, kinds


def test_hundred_thousand_hostile_datagrams_neither_crash_nor_stall_the_simulator(configs):
    sc = load_scenario(configs / "paper_2d_square.toml")
    base = free_port_block()
    peers = [Peer(base + i) for i in range(sc.n)]
    sim = Simulator(sc, SimConfig(start="paper", speedup=1.0, base_port=base, gcs_port=None))
    errors = []

    def run():
        try:
            sim.run()
        except BaseException as exc:  # a crash is the failure this test looks for
            errors.append(exc)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    packets, kinds = corpus(np.random.default_rng(11), N)
    port = sim.links[0].local_port
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        t0 = time.monotonic()
        stats = sim.codecs[0][0].stats
        for k, p in enumerate(packets):
            s.sendto(p, ("127.0.0.1", port))
            if k % 500 == 499:
                # stay within the socket buffer (a drop there would not be the simulator's doing)
                deadline = time.monotonic() + 5.0
                while stats.packets_in < k - 1500 and time.monotonic() < deadline:
                    time.sleep(0.001)
        sent_s = time.monotonic() - t0
        time.sleep(1.0)
        # still serving: a command gets its ACK, the stream goes on
        ack = peers[0].command(1, 31000)
        assert ack.result == 3
        before = sim.frame
        time.sleep(0.5)
        assert sim.frame > before + 10 and th.is_alive() and not errors
    finally:
        sim.request_stop()
        th.join(10)
        s.close()
        for p in peers:
            p.close()
    v, st = sim.vehicles[0], sim.codecs[0][0].stats
    bad_bytes = kinds["random"] + kinds["truncated"] + kinds["bitflip"]
    assert st.malformed >= bad_bytes * 0.99  # (a random datagram may, very rarely, hold nothing detectable)
    assert v.counters.setpoints_rejected == kinds["nan"] + kinds["huge"]
    assert v.counters.wrong_target == kinds["wrong_target"]
    assert v.counters.by_type.get("HEARTBEAT", 0) >= kinds["mavlink1"]  # MAVLink 1 is still MAVLink: parsed, harmless
    print(f"{N} datagrams in {sent_s:.1f} s; malformed counted {st.malformed}, rejected {v.counters.setpoints_rejected}, "
          f"wrong target {v.counters.wrong_target}")


def test_a_flooded_controller_keeps_flying_its_vehicle(configs, tmp_path):
    """The same flood on a controller's two ports (its vehicle link and its neighbour port):
    it keeps commanding its vehicle, answers only where the vehicle speaks from, and counts
    the garbage."""
    import subprocess
    import sys

    from bpe_mav.record.reader import read_metadata

    base = free_port_block()
    cfg = configs / "paper_2d_square.toml"
    rec = tmp_path / "c1.mcap"
    ctl = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "controller", str(cfg), "--vehicle", "1",
                            "--link", f"udpin:127.0.0.1:{base}", "--mission-start", "0", "--swarm-base-port", str(base + 20),
                            "--record", str(rec)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sc = load_scenario(cfg)
    now_us = int(time.time()) * 1_000_000
    sim = Simulator(sc, SimConfig(start="paper", speedup=1.0, base_port=base, gcs_port=None, epoch_unix_us=now_us,
                                  mission_start_unix_us=now_us))
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    rng = np.random.default_rng(5)
    packets, kinds = corpus(rng, N // 2)  # on each of the two ports
    stranger = Codec(7, 1)  # well formed, from a system that is nobody's neighbour
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        deadline = time.monotonic() + 20.0
        while sim.vehicles[0].counters.setpoints_applied <= 20 and time.monotonic() < deadline:
            time.sleep(0.1)
        applied_before = sim.vehicles[0].counters.setpoints_applied
        assert applied_before > 20  # it flies (alone, so it holds)
        for k, p in enumerate(packets):
            if kinds and k % 7 in (3, 4, 5):  # hostile setpoints mean nothing to a controller: send a stranger's position
                p = stranger.encode(m.MAVLink_global_position_int_message(k, 10, 20, 30, 0, 0, 0, 0, 0))
            s.sendto(p, ("127.0.0.1", base))
            s.sendto(p, ("127.0.0.1", base + 20))
            if k % 100 == 99:
                time.sleep(0.01)  # up to 20,000 datagrams/s: a flood, within what the socket buffers hold
        during = sim.vehicles[0].counters.setpoints_applied - applied_before
        time.sleep(1.5)
        after = sim.vehicles[0].counters.setpoints_applied - applied_before - during
        assert ctl.poll() is None
        # still commanding its vehicle through the flood, and at its rate again once it ends
        # (1.5 s at 50 Hz is 75; a loaded 2-core machine, a CPU hog beside the suite, gave 32 in all)
        assert during > 0 and after > 15, (during, after)
    finally:
        ctl.terminate()
        _, err = ctl.communicate(timeout=20)
        sim.request_stop()
        th.join(10)
        s.close()
    assert ctl.returncode == 0 and "Traceback" not in err
    stats = read_metadata(rec)["stats"]
    bad = kinds["random"] + kinds["truncated"] + kinds["bitflip"]
    assert int(stats["malformed"]) >= 2 * bad * 0.99  # on both ports
    strangers = sum(1 for k in range(len(packets)) if k % 7 in (3, 4, 5))
    assert int(stats["spoofed"]) >= 0.99 * strangers  # positions of a system that is no neighbour, on the neighbour port
