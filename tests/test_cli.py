"""The check and simulate commands: verdicts, JSON keys, series and plots."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bpe_mav.cli import main

pytestmark = pytest.mark.integration  # starts process swarms (run, sim, controllers)


def test_check_paper_2d_is_bpe(configs, tmp_path, capsys):
    out = tmp_path / "check.json"
    assert main(["check", str(configs / "paper_2d_square.toml"), "--window", "10", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "BPE: yes" in text and "Lemma 4" in text
    data = json.loads(out.read_text())
    assert data["bpe"] is True and data["window_s"] == 10.0
    assert data["mu"] == pytest.approx(4.173, abs=1e-3)  # T/2 - |sin(wT)|/(2w), w = pi/6
    assert [e["edge"] for e in data["edges"]] == [[1, 2], [2, 3], [3, 4]]
    assert all(e["pe_margin"] == pytest.approx(4.173, abs=1e-3) for e in data["edges"])
    assert data["bearing_laplacian_rank"] == 3


def test_check_static_square_is_not_bpe(configs, tmp_path, capsys):
    out = tmp_path / "check.json"
    assert main(["check", str(configs / "static_square_tree.toml"), "--json", str(out)]) == 1  # scripts can test it
    assert "BPE: NO" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["bpe"] is False and data["mu"] < 1e-9
    assert not any(e["pe"] for e in data["edges"])


def test_check_3d_pyramid_is_rigid(configs, tmp_path):
    out = tmp_path / "c.json"
    assert main(["check", str(configs / "paper_3d_pyramid.toml"), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["bpe"] and data["bearing_laplacian_rank"] == 8 == data["rigid_rank"] and "Lemma 3" in data["lemma"]


def test_simulate_writes_json_series_and_plots(configs, tmp_path, capsys):
    js, plots = tmp_path / "sim.json", tmp_path / "plots"
    assert main(["simulate", str(configs / "paper_2d_square.toml"), "--json", str(js), "--plots", str(plots)]) == 0
    assert "time to |delta| < 1e-2" in capsys.readouterr().out
    data = json.loads(js.read_text())
    for key in ("t_s", "p_tilde_norm", "delta_norm", "centroid", "min_distance_m", "time_to_delta_1e-2_s", "decay_rate_per_s"):
        assert key in data
    t = data["t_s"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(100.0)
    assert max(b - a for a, b in zip(t, t[1:])) <= 0.1 + 1e-9
    assert len(t) == len(data["delta_norm"]) == len(data["p_tilde_norm"])
    assert data["delta_norm"][-1] < 1e-2 and 80 < data["time_to_delta_1e-2_s"] < 95
    assert data["decay_rate_per_s"] == pytest.approx(data["linearised_rate_per_s"], rel=0.05)
    for name in ("formation.png", "errors.png"):
        png = (plots / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_simulate_continuous_and_delay_flags(configs, tmp_path):
    js = tmp_path / "c.json"
    assert main(["simulate", str(configs / "paper_2d_square.toml"), "--continuous", "--duration", "20", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["mode"] == "continuous"
    assert main(["simulate", str(configs / "paper_2d_square.toml"), "--rate", "10", "--delay", "0.2", "--naive-delay", "--duration", "20", "--json", str(js)]) == 0
    assert "naive" in json.loads(js.read_text())["mode"]


def test_simulate_static_square_does_not_reach_threshold(configs, tmp_path):
    js = tmp_path / "s.json"
    assert main(["simulate", str(configs / "static_square_tree.toml"), "--json", str(js)]) == 0
    data = json.loads(js.read_text())
    assert data["time_to_delta_1e-2_s"] is None and data["delta_norm"][-1] > 2.0


@pytest.mark.parametrize("args,message", [
    (["simulate", "{cfg}", "--rate", "-3"], "bpe-mav simulate: error: argument --rate: must be a positive number"),
    (["sim", "{cfg}", "--base-port", "0", "--duration", "1"], "bpe-mav sim: error: argument --base-port: must be 1-65535"),  # waited 31 s
    (["run", "{cfg}", "--swarm-base-port", "0"], "bpe-mav run: error: argument --swarm-base-port: must be 1-65535"),
])
def test_bad_flag_values_are_rejected_by_argparse(configs, args, message):
    """The subcommand's usage, then one line naming the flag."""
    cfg = str(configs / "paper_2d_square.toml")
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *[a.replace("{cfg}", cfg) for a in args]], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"usage: bpe-mav {args[0]} ") and proc.stderr.strip().splitlines()[-1].startswith(message)


@pytest.mark.parametrize("argv", [["--help"], ["check", "--help"], ["simulate", "--help"]])
def test_every_entry_point_answers_help(argv):
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "usage: bpe-mav" in proc.stdout


@pytest.mark.parametrize("args,message", [
    (["controller", "{cfg}", "--vehicle", "1", "--mission-start", "0", "--swarm-hosts", "a,b"],
     "--swarm-hosts: 2 hosts for 4 vehicles"),
    (["controller", "{cfg}", "--vehicle", "1", "--mission-start", "0", "--swarm-hosts", "a.invalid,b,c,d"],
     "--swarm-hosts: cannot resolve"),
    (["sim", "{cfg}", "--controller-host", "127.0.0.1,127.0.0.2", "--duration", "1"],
     "--controller-host: 2 hosts for 4 vehicles"),
    (["sim", "{cfg}", "--controller-host", "not.a.host.invalid", "--duration", "1"],  # ran at 1/16 speed, rc 0
     "--controller-host: cannot resolve 'not.a.host.invalid'"),
    (["sim", "{cfg}", "--gcs-host", "not.a.host.invalid", "--duration", "1"], "--gcs-host: cannot resolve 'not.a.host.invalid'"),
])
def test_wrong_host_lists_get_one_line(configs, args, message):
    cfg = str(configs / "paper_2d_square.toml")
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *[a.replace("{cfg}", cfg) for a in args]],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args,message", [
    (["run", "{cfg}", "--swarm-base-port", "65534"], "--swarm-base-port 65534: 4 vehicles need ports 65534-65537, past 65535"),
    (["run", "{cfg}", "--base-port", "65533"], "--base-port 65533: 4 vehicles need ports 65533-65536"),
    (["sim", "{cfg}", "--base-port", "65535", "--duration", "1"], "--base-port 65535: 4 vehicles need ports"),
    (["controller", "{cfg}", "--vehicle", "1", "--mission-start", "0", "--swarm-base-port", "65533"], "--swarm-base-port 65533: 4 vehicles"),
])
def test_port_blocks_past_65535_are_one_line(configs, tmp_path, args, message):
    cfg = str(configs / "paper_2d_square.toml")
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *[a.replace("{cfg}", cfg) for a in args], *(["--out", str(tmp_path)] if args[0] == "run" else [])],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_convert_refuses_to_overwrite_its_input(tmp_path):
    log = tmp_path / "flight.tlog"
    data = (Path(__file__).parent / "data" / "px4-response.tlog.gz").read_bytes()
    log.write_bytes(data)
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "convert", str(log), "-o", str(tmp_path / "." / "flight.tlog")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "that is the input log" in proc.stderr and log.read_bytes() == data


def test_a_run_whose_simulator_is_stopped_early_fails_and_says_so(configs, tmp_path):
    """SIGTERM to the simulator under `run`: it stops cleanly (exit 0), but the flight is
    3 s of 100: the run fails with that in one line, and keeps what was recorded."""
    import signal
    import time

    from conftest import free_port_block, pid_of, run_args

    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "bpe_mav.cli", "run", str(configs / "paper_2d_square.toml"), "--speedup", "1",
                            "--out", str(out), *run_args(free_port_block())], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        sim = pid_of("sim", str(out / "sim.mcap"), wait_s=60)
        deadline = time.monotonic() + 60
        while not (out / "sim.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(3.0)  # a few seconds of flight
        os.kill(sim, signal.SIGTERM)
        stdout, stderr = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 2, stderr
    assert "the run was cut short: the simulator ended at mission time" in stderr and "of 100 s" in stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert (out / "sim.mcap").stat().st_size > 0 and (out / "controller_1.mcap").exists()


def test_a_run_never_mixes_with_an_earlier_one(configs, tmp_path):
    """runs/NAME moves on to NAME-2, NAME-3; an --out that holds a run is refused, or with
    --overwrite cleared of that run's files only; a file or an unwritable place is one line."""
    from bpe_mav.errors import ConfigError
    from bpe_mav.launcher import prepare_out
    from bpe_mav.record.writer import Recorder

    default = tmp_path / "runs" / "paper_2d_square"
    assert prepare_out(default, explicit=False, overwrite=False) == default
    Recorder(default / "controller_2.r1.mcap").close()  # an earlier run's recording (bpe-mav's, by its header)
    second = prepare_out(default, explicit=False, overwrite=False)
    assert second == default.with_name("paper_2d_square-2") and second.is_dir()
    (second / "summary.json").write_text("{}")
    assert prepare_out(default, explicit=False, overwrite=False) == default.with_name("paper_2d_square-3")
    with pytest.raises(ConfigError, match="holds an earlier run .controller_2.r1.mcap.; give a new directory, or --overwrite"):
        prepare_out(default, explicit=True, overwrite=False)
    (default / "analysis").mkdir()
    (default / "notes.txt").write_text("mine")
    assert prepare_out(default, explicit=True, overwrite=True) == default
    assert sorted(p.name for p in default.iterdir()) == ["notes.txt"]
    (tmp_path / "afile").write_text("")
    with pytest.raises(ConfigError, match="not a directory"):
        prepare_out(tmp_path / "afile", explicit=True, overwrite=False)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.geteuid() != 0:  # root writes anywhere
            with pytest.raises(ConfigError, match="cannot write there"):
                prepare_out(locked / "run", explicit=True, overwrite=False)
    finally:
        locked.chmod(0o700)
    out = tmp_path / "given"
    out.mkdir()
    Recorder(out / "sim.mcap").close()
    old = (out / "sim.mcap").read_bytes()
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "run", str(configs / "paper_2d_square.toml"), "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "holds an earlier run (sim.mcap)" in proc.stderr and (out / "sim.mcap").read_bytes() == old


def test_every_subcommand_and_option_says_what_it_is():
    import argparse

    from bpe_mav.cli import build_parser

    missing = []
    for group in build_parser()._subparsers._group_actions:
        for name, sub in group.choices.items():
            if not sub.description:
                missing.append(f"{name}: no description")
            missing += [f"{name} {act.option_strings or act.dest}" for act in sub._actions
                        if act.help is None and not isinstance(act, argparse._HelpAction)]
    assert missing == []


def test_an_unstable_sampled_law_is_warned_about(configs, tmp_path):
    """k_p dt lambda_max(L_B) >= 2: the sampled law overshoots its fastest mode every step
    (k_p = 1e6 ended at 7e4 m, silently). The warning names the bound; k_p = 1 has none."""
    from bpe_mav.config import load_scenario
    from bpe_mav.formation.bearing import bearings
    from bpe_mav.formation.control import sampled_gain

    sc = load_scenario(configs / "paper_2d_square.toml")
    g = bearings(sc.motion().positions(0.0), sc.graph().tails, sc.graph().heads)
    assert sampled_gain(sc.graph(), g, 1.0, 0.02) == pytest.approx(0.04)  # the desired square: lambda_max(L_B) = 2
    g0 = bearings(sc.initial_positions(), sc.graph().tails, sc.graph().heads)
    assert sampled_gain(sc.graph(), g0, 1.0, 0.02) == pytest.approx(0.0575, abs=1e-3)  # the initial positions
    bad = tmp_path / "kp.toml"
    bad.write_text((configs / "paper_2d_square.toml").read_text().replace("kp = 1.0", "kp = 1e6"))
    for cfg, warned in ((bad, True), (configs / "paper_2d_square.toml", False)):
        proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "simulate", str(cfg), "--duration", "1"],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0
        assert ("k_p dt lambda_max(L_B) = 5.75e+04 >= 2" in proc.stderr and "below 34.8" in proc.stderr) == warned, proc.stderr


def test_more_vehicles_than_mavlink_system_ids_is_one_line(configs, tmp_path):
    """A controller per vehicle needs a sysid each (1-255): vehicle 300 was a struct.error."""
    import numpy as np

    n = 300
    xy = [[float(5 * (i % 20)), float(5 * (i // 20))] for i in range(n)]
    edges = [[i + 1, i + 2] for i in range(n - 1)]
    text = (f'name = "big"\ndimension = 2\n[graph]\nedges = {edges}\n[desired]\npositions_m = {xy}\n'
            f'rotation_rate_rad_s = 0.1\n[initial]\npositions_m = {(np.array(xy) + 0.5).tolist()}\n[control]\nkp = 1.0\nrate_hz = 10.0\n')
    cfg = tmp_path / "big.toml"
    cfg.write_text(text)
    for args, message in ((["controller", str(cfg), "--vehicle", "300", "--mission-start", "0"], "--vehicle 300: MAVLink system ids go up to 255"),
                          (["run", str(cfg), "--out", str(tmp_path / "out")], "300 vehicles; one controller per vehicle needs a MAVLink system id each")):
        proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_run_works_from_a_directory_with_a_sim_folder(configs, tmp_path):
    """The children cannot pick up the user's files (the parent here is started with -P, as the
    bpe-mav entry point is, so only the children could): a sim/ package where the user stands
    (it made every run fail with "No module named 'sim.server'")."""
    from conftest import free_port_block, run_args

    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "__init__.py").write_text("raise ImportError('the user s own sim package')\n")
    (tmp_path / "bpe_mav").mkdir()
    (tmp_path / "bpe_mav" / "__init__.py").write_text("raise ImportError('the user s own bpe_mav')\n")
    proc = subprocess.run([sys.executable, "-P", "-m", "bpe_mav.cli", "run", str(configs / "paper_2d_square.toml"),
                           "--duration", "2", "--out", "out", *run_args(free_port_block())],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "summary.json").exists() and "Traceback" not in proc.stderr


def test_shipped_scenarios_by_name_from_anywhere(tmp_path):
    """The scenarios ship with the package: listed by `scenarios`, taken by name from a
    directory without configs/, and an unknown name lists the shipped ones."""
    cli = [sys.executable, "-P", "-m", "bpe_mav.cli"]
    listed = subprocess.run([*cli, "scenarios"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0 and [line.split()[0] for line in listed.stdout.splitlines()] == [
        "paper_2d_square", "paper_3d_pyramid", "static_square_tree"]
    check = subprocess.run([*cli, "check", "paper_2d_square"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert check.returncode == 0 and "BPE: yes, mu(T) = 4.173 s" in check.stdout
    unknown = subprocess.run([*cli, "check", "paper_2d"], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2 and "shipped scenarios: paper_2d_square, paper_3d_pyramid, static_square_tree" in unknown.stderr


def test_an_output_place_that_cannot_be_written_is_one_line(configs, tmp_path):
    """simulate --plots/--json under a file (NotADirectoryError even as root): one line naming the path."""
    blocker = tmp_path / "afile"
    blocker.write_text("")
    for flag, value in (("--plots", blocker / "plots"), ("--json", blocker / "run.json")):
        proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "simulate", str(configs / "paper_2d_square.toml"), "--duration", "1",
                               flag, str(value)], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr and str(blocker) in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("cmd,flags", [("simulate", ["--duration", "1e12"]), ("simulate", ["--rate", "1e9"]),
                                       ("simulate", ["--continuous", "--duration", "1e9"]), ("run", ["--duration", "1e10"])])
def test_a_mission_too_long_for_memory_is_refused_before_it_starts(configs, tmp_path, cmd, flags):
    """--duration 1e12 at 50 Hz asked numpy for 146 TiB: now estimated first, in one line naming the keys."""
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", cmd, str(configs / "paper_2d_square.toml"), *flags,
                           *(["--out", str(out)] if cmd == "run" else [])], capture_output=True, text=True, timeout=60)
    line = proc.stderr.strip()
    assert proc.returncode == 2 and "\n" not in line and line.startswith(f"bpe-mav {cmd}: error: the offline law of {cmd} ("), line
    assert "of memory needed, this machine has" in line and "shorten duration_s (--duration)" in line
    assert ("TiB" in line or "PiB" in line) and not out.exists()  # nothing started, nothing written


def test_check_of_a_thousand_agents_on_a_path_is_bounded_and_readable(tmp_path):
    """Was 53.6 GiB for the (windows x 2m x 2m) eigenproblems; on a tree the margin is per edge."""
    n = 1000
    pts = [[5.0 * (k % 32), 5.0 * (k // 32)] for k in range(n)]
    edges = [[k + 1, k + 2] for k in range(n - 1)]
    path = tmp_path / "path1000.toml"
    path.write_text(f'name = "path1000"\ndimension = 2\n[graph]\nedges = {edges}\n[desired]\npositions_m = {pts}\n'
                    f'rotation_rate_rad_s = 0.1\n[initial]\npositions_m = {pts}\n[control]\nkp = 1.0\n')
    js = tmp_path / "check.json"
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "check", str(path), "--json", str(js)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) < 30 and "999 edges, 999 PE; the 20 smallest margins" in proc.stdout
    data = json.loads(js.read_text())
    assert "BPE: yes" in proc.stdout and len(data["edges"]) == 999
    assert data["mu"] == pytest.approx(5.0 - math.sin(1.0) / 0.2, abs=2e-4)  # T/2 - sin(wT)/(2w) at w = 0.1, T = 10


def test_a_run_on_busy_ports_moves_or_refuses_and_rejected_setpoints_are_reported(configs, tmp_path):
    """A port held by another swarm: with the flag given, one line naming it; without, free
    ports, said in one line. k_p = 1e6: every setpoint is rejected, and the run says so."""
    import socket

    from conftest import free_port_block

    base = free_port_block()
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("0.0.0.0", base + 1))
    default = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        default.bind(("0.0.0.0", 14541))  # the default block; already held by someone else is as good
    except OSError:
        pass
    cli = [sys.executable, "-m", "bpe_mav.cli", "run"]
    try:
        proc = subprocess.run([*cli, str(configs / "paper_2d_square.toml"), "--base-port", str(base), "--out", str(tmp_path / "a")],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stderr.strip() == (
            f"bpe-mav run: error: --base-port {base}: UDP port {base + 1} is in use (another swarm or autopilot?): "
            "give another --base-port, or leave it out to use free ports")
        bad = tmp_path / "kp.toml"
        bad.write_text((configs / "paper_2d_square.toml").read_text().replace("kp = 1.0", "kp = 1e6"))
        proc = subprocess.run([*cli, str(bad), "--duration", "2", "--gcs-port", "0", "--out", str(tmp_path / "b")],
                              capture_output=True, text=True, timeout=120)
    finally:
        held.close()
        default.close()
    # every setpoint rejected: the vehicles did not fly the mission, a failure that says why
    assert proc.returncode == 2 and "the vehicles did not fly the mission" in proc.stderr, proc.stderr
    assert "they rejected" in proc.stderr.splitlines()[-1] and "Traceback" not in proc.stderr
    assert "is in use (another swarm?): --base-port " in proc.stdout
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    rejected = sum(v["sim_setpoints_rejected"] for v in summary["vehicles"])
    assert rejected > 100 and all(v["sim_setpoints_applied"] == 0 for v in summary["vehicles"])
    assert f"bpe-mav: warning: the vehicles rejected {rejected} setpoints and applied 0 (vehicles 1-4)" in proc.stderr
    assert "vehicles 1-4 (4): setpoint rejected" in (tmp_path / "b" / "sim.log").read_text()  # one line, not four


def test_a_simulator_that_cannot_keep_up_says_so(configs):
    """--speedup 1e9 ran flat out without a word; now a warning and a progress line with the speed."""
    from conftest import free_port_block

    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "sim", str(configs / "paper_2d_square.toml"), "--speedup", "1e9",
                           "--duration", "10", "--gcs-port", "0", "--base-port", str(free_port_block())],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "slower than the x1e+09 asked (--speedup): this machine cannot keep up" in proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith("sim t=10.0s wall=") and "x real time)" in proc.stdout


def test_more_sockets_than_the_open_file_limit_is_one_line(tmp_path):
    """sim --count 20000 on a machine allowing 20,000 open files: EMFILE mid-start-up, now one line first."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (100, 100))

    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "sim", "--count", "200", "--duration", "1", "--base-port", "30000"],
                          capture_output=True, text=True, timeout=60, preexec_fn=limit)
    assert proc.returncode == 2 and proc.stderr.strip() == (
        "bpe-mav sim: error: the simulator's 200 vehicles (a UDP socket each): 265 open files needed, this process may open 100 "
        "at most (ulimit -n): raise the limit (ulimit -n) or fly fewer vehicles")


def test_validation_scales_to_twenty_thousand_vehicles():
    """Edge de-duplication was O(E^2) and the coincidence check O(n^2) in Python (90 s and 17 GB
    for 20,000): both are now linear. A coincident pair is still found among 20,000."""
    from bpe_mav.errors import ConfigError
    from bpe_mav.scenario import grid_scenario_toml, parse_scenario

    text = grid_scenario_toml(20000)
    assert parse_scenario(text).n == 20000  # 0.7 s here (tools/bench_sim.py has the figures)
    clash = text.replace("[initial]\npositions_m = [[0.0, 0.0], [5.0, 0.0]", "[initial]\npositions_m = [[0.0, 0.0], [0.0, 0.0]", 1)
    assert clash != text
    with pytest.raises(ConfigError, match="initial.positions_m: agents 1 and 2 coincide"):
        parse_scenario(clash)


def test_a_controller_on_a_busy_port_names_the_flag_that_moves_it(configs):
    import socket

    from conftest import free_port_block

    base = free_port_block()
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("0.0.0.0", base))
    cli = [sys.executable, "-m", "bpe_mav.cli", "controller", str(configs / "paper_2d_square.toml"), "--vehicle", "1",
           "--mission-start", "0", "--connect-timeout", "1"]
    try:
        link = subprocess.run([*cli, "--link", f"udpin:0.0.0.0:{base}", "--swarm-base-port", str(base + 20)],
                              capture_output=True, text=True, timeout=60)
        swarm = subprocess.run([*cli, "--link", f"udpin:0.0.0.0:{base + 1}", "--swarm-base-port", str(base)],
                               capture_output=True, text=True, timeout=60)
    finally:
        held.close()
    assert link.returncode == 2 and link.stderr.strip().startswith(f"bpe-mav controller: error: --link udpin:0.0.0.0:{base}: cannot bind")
    assert swarm.returncode == 2 and swarm.stderr.strip().startswith(
        f"bpe-mav controller: error: --swarm-base-port {base} (vehicle 1: UDP {base}): cannot bind")
    assert "Address already in use" in link.stderr and "Address already in use" in swarm.stderr
