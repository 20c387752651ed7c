"""The wheel as a user gets it: built from the checkout, installed into a fresh virtualenv,
flying a shipped scenario by name from an empty directory (no checkout on the path), its
shipped studies found by name.

Needs the package registry for the dependencies, so it runs on demand and in CI
(``python -m pytest -m packaging``), not in the default suite."""

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

pytestmark = pytest.mark.packaging
ROOT = Path(__file__).resolve().parent.parent


def test_a_wheel_in_a_fresh_virtualenv_flies_a_shipped_scenario_from_an_empty_directory(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
                   check=True, timeout=600)
    (wheel,) = wheels.glob("bpe_mav-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", str(wheel)], check=True, timeout=900)
    empty = tmp_path / "empty"
    empty.mkdir()
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    cli = [str(env_dir / "bin" / "bpe-mav")]
    listed = subprocess.run([*cli, "scenarios"], cwd=empty, env=clean, capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0 and "paper_2d_square" in listed.stdout and "paper_3d_pyramid" in listed.stdout
    run = subprocess.run([*cli, "run", "paper_2d_square", "--duration", "10"], cwd=empty, env=clean, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    summary = json.loads((empty / "runs" / "paper_2d_square" / "summary.json").read_text())
    assert summary["scenario"] == "paper_2d_square" and summary["t_s"][-1] == pytest.approx(10.0)
    assert summary["final_delta_norm"] == pytest.approx(summary["offline_final_delta_norm"], abs=2e-3)
    studies = subprocess.run([str(python), "-c", "from bpe_mav.study import load_study as s; print(s('rate_vs_mu').size(), s('delay').size())"],
                             cwd=empty, env=clean, capture_output=True, text=True, timeout=60)
    assert studies.stdout.split() == ["50", "40"], studies.stderr  # the shipped studies, by name
    where = subprocess.run([str(python), "-c", "import bpe_mav, bpe_mav.sim; print(bpe_mav.__file__, bpe_mav.sim.__file__)"], cwd=empty,
                           env=clean, capture_output=True, text=True, timeout=60).stdout
    # the simulator is installed under the package's name only: no top-level sim to shadow a user's
    top = subprocess.run([str(python), "-c", "import sim"], cwd=empty, env=clean, capture_output=True, text=True, timeout=60)
    assert top.returncode != 0 and "No module named 'sim'" in top.stderr
    assert str(ROOT) not in where and str(env_dir) in where  # the installed copy, not the checkout
