"""Scenario files: the shipped ones match the paper; broken ones get one clear line."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bpe_mav.config import load_scenario
from bpe_mav.errors import ConfigError

BAD = Path(__file__).parent / "bad_configs"


def test_paper_2d_numbers(configs):
    sc = load_scenario(configs / "paper_2d_square.toml")
    m = sc.motion()
    assert sc.edges == ((0, 1), (1, 2), (2, 3)) and sc.control.kp == 1.0
    # p*_i(t) = R(t)^T p*_i(0) + [t/10, 0] with R(t) the rotation by pi t / 6
    for t in (0.0, 1.3, 7.0, 55.5):
        a = np.pi * t / 6
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        expected = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]]) @ r + [t / 10, 0]
        assert np.allclose(m.positions(t), expected, atol=1e-12)
    assert np.allclose(sc.initial_positions(), [[1, 1], [-1, 2], [1, -1], [-1, -2]])


def test_paper_3d_numbers_with_the_rotation_typo_fixed(configs):
    sc = load_scenario(configs / "paper_3d_pyramid.toml")
    assert len(sc.edges) == 6 and sc.control.kp == 0.5
    m = sc.motion()
    s3 = np.sqrt(3)
    q = np.array([[0, 0, 0], [1, 0, 0], [0.5, -s3 / 2, 0], [s3 / 2, -0.5, 1]])
    for t in (0.0, 2.0, 9.1):
        a = np.pi * t / 6
        r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])  # third row [0 0 1]
        assert np.allclose(m.positions(t), q @ r, atol=1e-12)  # R(t)^T p*_i(0), row-wise
    assert np.allclose(m.positions(5.0)[0], 0.0)  # rotates about agent 1


def test_desired_velocity_is_the_derivative_of_desired_position(configs):
    for name in ("paper_2d_square", "paper_3d_pyramid"):
        m = load_scenario(configs / f"{name}.toml").motion()
        h = 1e-6
        for t in (0.3, 4.0):
            fd = (m.positions(t + h) - m.positions(t - h)) / (2 * h)
            assert np.allclose(m.velocities(t), fd, atol=1e-7)


# A corpus of broken scenario files (each the paper's 2-D file with one fault) and the
# text the one-line error must contain.
CASES = {
    "unknown_key.toml": "control.gian: unknown key",
    "missing_agent.toml": "graph.edges[2]: agent 7 does not exist",
    "disconnected.toml": "graph.edges: the graph is not connected",
    "wrong_dimension.toml": "initial.positions_m[0]: must be a list of 2 numbers",
    "bad_dimension.toml": "dimension: must be 2 or 3",
    "coincident.toml": "initial.positions_m: agents 1 and 2 coincide",
    "zero_gain.toml": "control.kp: must be > 0",
    "negative_rate.toml": "control.rate_hz: must be > 0",
    "not_toml.toml": "not valid TOML",
    "string_gain.toml": "control.kp: must be a number",
    "self_loop.toml": "graph.edges[1]: [2, 2] joins an agent to itself",
    "axis_in_2d.toml": "desired.rotation_axis: only for dimension = 3",
    "shape_count.toml": "desired.positions_m: has 3 agents but initial.positions_m has 4",
    "missing_control.toml": "control: missing table",
    "name_escapes.toml": "name: must be 1-100 letters, digits",  # it names runs/NAME: no way out of runs/
    "name_absolute.toml": "name: must be 1-100 letters, digits",
    "huge_position.toml": "initial.positions_m[0][0]: must be within +-1e+06 m, got 1e+300",
    "runaway_growth.toml": "desired: the formation reaches 5.18e+21 m from the origin by t = 100 s",
    "collapse.toml": "desired.scale_rate_per_s: -0.5 /s shrinks an edge to 2.73e-22 m by t = 100 s",
}


def test_the_corpus_is_complete():
    assert sorted(p.name for p in BAD.glob("*.toml")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_broken_config_raises_config_error_naming_file_and_key(name):
    path = BAD / name
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert str(path) in msg and CASES[name] in msg and "\n" not in msg


@pytest.mark.parametrize("name", ["unknown_key.toml", "missing_agent.toml", "coincident.toml"])
def test_cli_prints_one_line_and_no_traceback(name):
    path = BAD / name
    for cmd in ("check", "simulate"):
        proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", cmd, str(path)], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2
        assert proc.stdout == ""
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr
        assert lines[0].startswith(f"bpe-mav {cmd}: error: {path}")


def test_missing_file_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", "check", "nope.toml"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.strip() == "bpe-mav check: error: nope.toml: no such scenario file"


def test_the_manual_documents_every_key_a_scenario_file_takes(configs):
    """docs/scenarios.md's table names exactly the keys the reader accepts: each table's
    allowed keys, as its error for an unknown key lists them."""
    import re
    import tomllib

    from bpe_mav.scenario import parse_scenario

    text = (configs / "paper_2d_square.toml").read_text()
    data = tomllib.loads(text)
    accepted = set()
    for table in ("", "graph", "initial", "desired", "control", "site", "link", "safety", "vehicle"):
        probe = text.replace("[graph]", "bogus_key = 1\n\n[graph]", 1) if not table else (
            text + f"\n[{table}]\nbogus_key = 1\n" if table not in data else text.replace(f"[{table}]\n", f"[{table}]\nbogus_key = 1\n", 1))
        with pytest.raises(ConfigError, match="unknown key") as err:
            parse_scenario(probe, "probe.toml")
        allowed = str(err.value).split("allowed here: ", 1)[1].rstrip(")").split(", ")
        accepted |= {f"{table}.{k}" if table else k for k in allowed if k not in ("graph", "initial", "desired", "control", "site",
                                                                                     "link", "safety", "vehicle")}
    manual = (Path(__file__).parent.parent / "docs" / "scenarios.md").read_text().split("## Every key", 1)[1]
    documented = set(re.findall(r"^\| `([a-z_.]+)` \|", manual, flags=re.M))
    assert documented == accepted, (sorted(accepted - documented), sorted(documented - accepted))
