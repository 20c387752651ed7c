"""Numbers, sizes and waits with a bound: non-finite or out-of-range values, a scenario
that cannot be one, a window longer than the mission, a swarm larger than the ports, each
refused in one line before anything is allocated, on the real command line."""

import resource
import subprocess
import sys

import pytest
from conftest import bpe_mav

LOG = __import__("pathlib").Path(__file__).parent / "data" / "px4-sih.tlog.gz"


@pytest.mark.parametrize("args,says", [
    (["controller", "paper_2d_square", "--vehicle", "1", "--mission-start", "nan"], "--mission-start: must be a Unix time in seconds"),
    (["controller", "paper_2d_square", "--vehicle", "1", "--mission-start", "inf"], "--mission-start: must be a Unix time in seconds"),
    (["convert", str(LOG), "-o", "{tmp}/x.mcap", "--mission-start=-inf"], "--mission-start: must be a Unix time in seconds"),
    (["sim", "paper_2d_square", "--epoch-us", "-1"], "--epoch-us: must be a Unix time in microseconds"),
    (["sim", "paper_2d_square", "--epoch-us", "123456789012345678901"], "--epoch-us: must be a Unix time in microseconds"),
    (["identify", str(LOG), "--window", "nan:inf"], "--window 'nan:inf': START and END must be finite seconds"),
    (["identify", str(LOG), "--window", "90:30"], "START before END"),
    (["check", "/dev/zero"], "/dev/zero: not a scenario file: over 32 MiB"),
    (["sim", "--count", "10000000", "--duration", "1"], "--base-port 14540: 10000000 vehicles need ports"),
])
def test_a_value_without_bound_is_one_line(tmp_path, args, says):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    limit = 2 << 30  # 2 GiB of address space: refusing must not need more (check /dev/zero grew to 23 GB)
    proc = subprocess.run([sys.executable, "-m", "bpe_mav.cli", *args], capture_output=True, text=True, timeout=60,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    assert proc.returncode == 2 and says in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("bpe-mav")


def test_analyze_refuses_a_window_longer_than_the_mission(tmp_path):
    out = tmp_path / "run"
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "2", "--out", str(out))
    proc = bpe_mav("analyze", str(out), "--window", "1e6", check=False)
    assert proc.returncode == 2 and "--window 1e+06 s must be shorter than the mission (100 s)" in proc.stderr
