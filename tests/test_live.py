"""The live view and the recorded scene (bpe_mav/live.py, bpe_mav/scene.py, bpe_mav/replay.py):
a real Foxglove WebSocket client on a lockstep run, the scene file read back with mcap's
readers, a stalled client, the refusals."""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets.sync.client
from conftest import bpe_mav, free_port_block, pid_of
from foxglove_client import SUBPROTOCOL, collect
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bpe_mav.config import load_scenario
from bpe_mav.mavlink.frames import GeodeticOrigin, enu_to_geodetic
from bpe_mav.record.reader import read_messages
from bpe_mav.scene import topics

pytestmark = pytest.mark.integration
ON_LIVE_RUN = pytest.mark.xdist_group("live_run")  # the tests of one live run, on one worker: flown once
FLIGHT_S = 40


def start_run(out: Path, *extra: str, duration_s: float = FLIGHT_S) -> tuple[subprocess.Popen, str]:
    """``bpe-mav run --live 0`` in lockstep in one process; returns it and the address it printed."""
    proc = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", "paper_2d_square", "--in-process", "--duration", str(duration_s),
                             "--out", str(out), "--live", "0", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, await_address(proc)


def await_address(proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 1.0)
        if ready:
            line = proc.stdout.readline()
            if line.startswith("live"):
                return line.split("ws://", 1)[1].split()[0]
            if not line and proc.poll() is not None:
                break
    raise AssertionError(f"no live address printed; stderr: {proc.stderr.read() if proc.poll() is not None else ''}")


def truth_frames(sim_mcap: Path) -> dict[int, np.ndarray]:
    return {m.log_time_ns: np.asarray(m.data["positions_m"], float).reshape(-1, 3) for m in read_messages(sim_mcap, ["/truth/swarm"])}


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "run"
    proc, address = start_run(out)
    got = collect(f"ws://{address}", timeout_s=240)
    proc.wait(60)
    assert proc.returncode == 0, proc.stderr.read()
    return out, got


@ON_LIVE_RUN
def test_a_foxglove_client_sees_every_vehicle_where_the_simulator_has_it(live_run):
    """Subscribed to every channel advertised, decoded with the advertised schemas: each
    vehicle's transform and sphere at the simulator's ground truth of the same frame."""
    out, got = live_run
    assert set(got.channels) == set(topics(4))
    seen = {t for t, _, _ in got.messages}
    assert seen == set(topics(4))  # every channel carried something, and decoded
    truth = truth_frames(out / "sim.mcap")
    tfs = [(ns, m) for t, ns, m in got.messages if t == "/scene/tf"]
    assert len(tfs) >= 5
    for ns, m in tfs:
        assert ns in truth  # a frame of the simulator's
        pos = np.array([[tr.translation.x, tr.translation.y, tr.translation.z] for tr in m.transforms])
        assert [tr.child_frame_id for tr in m.transforms] == [f"vehicle_{i}" for i in range(1, 5)]
        assert {tr.parent_frame_id for tr in m.transforms} == {"world"}
        np.testing.assert_allclose(pos, truth[ns], atol=1e-9)
    for ns, m in ((ns, m) for t, ns, m in got.messages if t == "/scene/swarm"):
        ent = {e.id: e for e in m.entities}
        assert {f"vehicle_{i}" for i in range(1, 5)} | {"commands", "desired", "graph"} == set(ent)
        # each vehicle drawn in its own frame (the transforms above put it at the ground truth)
        assert all(ent[f"vehicle_{i}"].frame_id == f"vehicle_{i}" and ent[f"vehicle_{i}"].frame_locked for i in range(1, 5))
        assert [ent[f"vehicle_{i}"].texts[0].text for i in range(1, 5)] == ["1", "2", "3", "4"]
        tails = np.array([[a.pose.position.x, a.pose.position.y, a.pose.position.z] for a in ent["commands"].arrows])
        assert (np.linalg.norm(tails[:, None, :] - truth[ns][None, :, :], axis=2).min(axis=1) < 1e-9).all()  # each from a vehicle
        assert len(ent["graph"].lines[0].points) == 2 * 3  # the square's three sensing edges
    metrics = [m for t, _, m in got.messages if t == "/scene/metrics"]
    assert set(metrics[0]) == set(json.loads(got.channels["/scene/metrics"]["schema"])["properties"])
    assert all(b["t_s"] > a["t_s"] for a, b in zip(metrics, metrics[1:]))
    logs = [m.message for t, _, m in got.messages if t == "/scene/log"]
    assert any("phase fly" in text for text in logs)


@ON_LIVE_RUN
def test_the_run_records_the_same_scene_for_foxglove(live_run):
    """scene.mcap, read with mcap's reader and its protobuf decoder: 20 scenes a second of
    flight, each vehicle at the ground truth of its frame, |delta| as the simulator's own
    metric, every sensing edge green (fresh bearings), the fixes on the map where the
    ground truth puts them."""
    out, _ = live_run
    truth = truth_frames(out / "sim.mcap")
    metrics = {m.log_time_ns: m.data for m in read_messages(out / "sim.mcap", ["/truth/metrics"])}
    sc = load_scenario("paper_2d_square")
    origin = GeodeticOrigin(sc.site.origin_lat_deg, sc.site.origin_lon_deg, sc.site.origin_alt_m)
    by_topic: dict[str, list] = {}
    protobuf = DecoderFactory()
    with open(out / "scene.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            decode = json.loads if channel.message_encoding == "json" else protobuf.decoder_for(channel.message_encoding, schema)
            by_topic.setdefault(channel.topic, []).append((message.log_time, decode(message.data)))
    assert set(by_topic) == set(topics(4))
    assert len(by_topic["/scene/tf"]) == FLIGHT_S * 20 + 1
    for ns, m in by_topic["/scene/tf"]:
        np.testing.assert_allclose([[t.translation.x, t.translation.y, t.translation.z] for t in m.transforms], truth[ns], atol=1e-9)
    for ns, m in by_topic["/scene/metrics"]:
        assert m["delta_norm"] == pytest.approx(metrics[ns]["delta_norm"], abs=1e-9)
        assert m["p_tilde_norm"] == pytest.approx(metrics[ns]["p_tilde_norm"], abs=1e-9)
        assert m["shape_error_m"] <= m["p_tilde_norm"] + 1e-12
    green = [c for _, m in by_topic["/scene/swarm"][20:] for e in m.entities if e.id == "graph" for c in e.lines[0].colors]
    assert green and all(c.g == 1.0 and c.r == 0.0 for c in green)
    ns, fix = by_topic["/scene/vehicle_3/fix"][-1]
    lat, lon, alt = enu_to_geodetic(truth[ns], origin)
    assert (fix.latitude, fix.longitude, fix.altitude) == pytest.approx((lat[2], lon[2], alt[2]), abs=1e-9)
    rows = by_topic["/scene/vehicles"][-1][1]["vehicles"]
    assert [r["vehicle"] for r in rows] == [1, 2, 3, 4] and all(r["command_age_s"] <= 0.05 for r in rows)


def test_a_stalled_client_holds_up_neither_the_flight_nor_another_viewer(tmp_path):
    """One client subscribes to everything and then stops reading (a 4 kB receive buffer,
    so the server's queue for it fills at once); the run flies to its end, a second client
    still receives the scene to the end, and the live view's memory stays bounded."""
    out = tmp_path / "run"
    proc, address = start_run(out)
    sock = socket.create_connection(tuple(address.rsplit(":", 1)[0:1]) + (int(address.rsplit(":", 1)[1]),))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled = websockets.sync.client.connect(f"ws://{address}", sock=sock, subprotocols=[SUBPROTOCOL], max_queue=1, max_size=None,
                                             legacy=True)
    channels = []
    while len(channels) < len(topics(4)):
        msg = json.loads(stalled.recv(timeout=60))
        if msg["op"] == "advertise":
            channels += msg["channels"]
    stalled.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]}))
    live_pid = pid_of("live", "--until-stdin-closes", str(out))
    rss = []

    def sample() -> None:
        while proc.poll() is None:
            try:
                rss.append(int(next(x for x in Path(f"/proc/{live_pid}/status").read_text().splitlines() if x.startswith("VmRSS")).split()[1]))
            except (OSError, StopIteration):
                return
            time.sleep(0.1)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    got = collect(f"ws://{address}", timeout_s=240)
    proc.wait(60)
    assert proc.returncode == 0, proc.stderr.read()
    sampler.join(5)
    stalled.close_socket()
    tfs = [ns for t, ns, _ in got.messages if t == "/scene/tf"]
    end = max(truth_frames(out / "sim.mcap"))
    assert len(tfs) >= 5 and tfs[-1] == end  # the healthy viewer saw the flight to its last frame
    assert rss and max(rss) < 300_000  # kB


def test_live_on_an_address_in_use_or_not_this_machines_is_one_line(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    for address, why in ((str(port), "Address already in use"), ("192.0.2.1:0", "Cannot assign requested address")):
        proc = bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(tmp_path / "r"), "--overwrite",
                       "--live", address, check=False)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "--live" in lines[0] and why in lines[0], proc.stderr
    taken.close()


def test_sim_live_serves_the_simulator_alone(tmp_path):
    """``sim --live`` with its recording: the vehicles where the simulator has them, with no controller."""
    base = free_port_block()
    rec = tmp_path / "sim.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "sim", "paper_2d_square", "--duration", "4", "--speedup", "2",
                             "--record", str(rec), "--live", "0", "--base-port", str(base), "--gcs-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    address = await_address(proc)
    got = collect(f"ws://{address}", timeout_s=60)
    proc.wait(30)
    assert proc.returncode == 0, proc.stderr.read()
    truth = truth_frames(rec)
    tfs = [(ns, m) for t, ns, m in got.messages if t == "/scene/tf"]
    assert len(tfs) >= 5
    for ns, m in tfs:
        np.testing.assert_allclose([[t.translation.x, t.translation.y, t.translation.z] for t in m.transforms], truth[ns], atol=1e-9)
    ages = [r["command_age_s"] for t, _, m in got.messages if t == "/scene/vehicles" for r in m["vehicles"]]
    assert ages and all(a is None for a in ages)  # no controller: no command
    assert bpe_mav("sim", "paper_2d_square", "--duration", "1", "--live", "0", check=False).stderr.strip().endswith(
        "--live 0: give --record PATH too (the live view follows the recording)")


def test_analyze_scene_makes_the_scene_of_a_converted_telemetry_log(tmp_path):
    """A ground station's telemetry log of a run (the simulator's MAVLink, exported by
    ``convert``), converted to a recording, then ``analyze --scene``: the scene's vehicles
    where the log's GLOBAL_POSITION_INT puts them, 20 scenes a second."""
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "5", "--out", str(tmp_path / "run"))
    tlog = tmp_path / "gcs.tlog"
    bpe_mav("convert", str(tmp_path / "run" / "sim.mcap"), "-o", str(tlog))
    mcap = tmp_path / "log" / "gcs.mcap"
    mcap.parent.mkdir()
    bpe_mav("convert", str(tlog), "-o", str(mcap), "--config", "paper_2d_square")
    proc = bpe_mav("analyze", str(mcap), "--scene")
    scene = mcap.parent / "scene.mcap"
    assert f"in {scene}" in proc.stdout
    truth = truth_frames(mcap)
    with open(scene, "rb") as f:
        tfs = [(m.log_time, d) for _, _, m, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/scene/tf"])]
    span = (max(truth) - min(truth)) / 1e9
    assert len(tfs) >= 20 * span * 0.9
    for ns, m in tfs:
        np.testing.assert_allclose([[t.translation.x, t.translation.y, t.translation.z] for t in m.transforms], truth[ns], atol=1e-9)
    (mcap.parent / "scene.mcap").unlink()
    (mcap.parent / "scene.mcap").write_text("mine")
    refused = bpe_mav("analyze", str(mcap), "--scene", check=False)
    assert refused.returncode == 2 and "is not a recording of bpe-mav" in refused.stderr
    assert (mcap.parent / "scene.mcap").read_text() == "mine"


def test_the_shipped_layout_shows_only_topics_the_scene_publishes(tmp_path):
    out = tmp_path / "layout.json"
    bpe_mav("layout", "--out", str(out))
    text = out.read_text()
    layout = json.loads(text)
    assert layout["content"]["type"] == "split"
    used = {s.split(".")[0] for s in __import__("re").findall(r'"(/scene/[^"]+)"', text)}
    assert used and used <= set(topics(4)) | set(topics(17)) | {f"/scene/vehicle_{i}/fix" for i in range(1, 17)}
    panels = __import__("re").findall(r'"panelType": "(\w+)"', text)
    assert {"ThreeDee", "Map", "Plot", "Table", "Log"} <= set(panels)
    assert bpe_mav("layout", "--out", str(out), check=False).returncode == 2


def test_live_follows_a_run_started_on_its_own_until_ctrl_c(tmp_path):
    """``bpe-mav live DIR``, started before the run that writes there (no --live: chunks
    flushed once a second): it listens once the run's recordings name the scenario, the
    scene follows the run to its last frame, and SIGINT ends it with status 0."""
    import signal

    out = tmp_path / "run"
    view = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "live", str(out), "--listen", "0"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end: list[int] = []  # the run's last frame, once it has flown
    got: list = []

    def at_the_end(r) -> bool:
        return bool(end) and any(t == "/scene/vehicles" and ns == end[0] for t, ns, _ in r.messages[-40:])  # the last scene's table

    def fly() -> None:
        bpe_mav("run", "paper_2d_square", "--in-process", "--speedup", "2", "--duration", "10", "--out", str(out))
        end.append(max(truth_frames(out / "sim.mcap")))

    runner = threading.Thread(target=fly, daemon=True)
    runner.start()
    address = await_address(view)
    client = threading.Thread(target=lambda: got.append(collect(f"ws://{address}", timeout_s=120, until=at_the_end)), daemon=True)
    client.start()
    runner.join(120)
    client.join(60)
    view.send_signal(signal.SIGINT)
    assert view.wait(20) == 0, view.stderr.read()
    tfs = [ns for t, ns, _ in got[0].messages if t == "/scene/tf"]
    assert len(tfs) >= 3 and tfs[-1] == end[0]  # (a chunk a second of wall time: 5 s of it)
