"""The numpy cores do no I/O: the paper's mathematics (bpe_mav/formation/), the vehicle
models (bpe_mav/vehicle/), the scenario's validation (bpe_mav/scenario.py) and the scene
made of a run's records (bpe_mav/scene.py, bpe_mav/wire.py) import no
clock, socket, file system, MAVLink, MCAP or process, and read or write no file."""

import ast
from pathlib import Path

import bpe_mav.formation

FORBIDDEN = {"socket", "time", "pymavlink", "mcap", "subprocess", "os", "threading", "asyncio", "matplotlib", "logging",
             "pathlib", "io", "shutil", "tempfile", "glob", "gzip", "zipfile", "pickle", "sqlite3", "urllib", "select"}
# calls that read or write a file whatever they are called on: open(), print(), Path.read_text,
# json/tomllib/numpy load and dump, numpy save and fromfile
FILE_CALLS = {"read_text", "write_text", "read_bytes", "write_bytes", "open", "load", "dump", "save", "savez", "savez_compressed",
              "savetxt", "loadtxt", "genfromtxt", "fromfile", "tofile", "memmap"}
PACKAGE = Path(bpe_mav.formation.__file__).parent.parent


def _io_in(f: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        found += [f"{f.name} imports {n}" for n in names if n.split(".")[0] in FORBIDDEN or n in ("bpe_mav.config", "bpe_mav.record")]
        if isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id in ("open", "print", "input", "__import__"):
                found.append(f"{f.name} calls {func.id}() at line {node.lineno}")
            if isinstance(func, ast.Attribute) and func.attr in FILE_CALLS:
                found.append(f"{f.name} calls .{func.attr}() at line {node.lineno}")
    return found


def test_the_numpy_cores_do_no_io():
    files = sorted((PACKAGE / "formation").glob("*.py")) + sorted((PACKAGE / "vehicle").glob("*.py")) + [PACKAGE / "scenario.py",
                                                                                                         PACKAGE / "scene.py", PACKAGE / "wire.py"]
    assert len(files) >= 15
    assert [x for f in files for x in _io_in(f)] == []


def test_the_io_check_sees_file_io(tmp_path):
    """The check above finds reading and writing however it is spelled."""
    probe = tmp_path / "probe.py"
    probe.write_text("import json\nfrom pathlib import Path\n\ndef f(p):\n    return json.load(p.open()), Path(p).read_text(), open(p)\n")
    assert _io_in(probe) == ["probe.py imports pathlib", "probe.py calls .load() at line 5", "probe.py calls .read_text() at line 5",
                             "probe.py calls open() at line 5", "probe.py calls .open() at line 5"]


def test_the_paper_mathematics_knows_nothing_of_vehicles_scenarios_or_mavlink():
    """bpe_mav/formation/ (graph, bearings, the law, excitation, observer, metrics) imports
    only itself, numpy and the errors."""
    found = []
    for f in sorted((PACKAGE / "formation").glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bpe_mav"):
                if not (node.module.startswith("bpe_mav.formation") or node.module == "bpe_mav.errors"):
                    found.append(f"{f.name} imports {node.module}")
    assert found == []


def test_only_the_command_line_a_runs_plan_and_the_in_process_swarm_reach_into_the_simulator():
    """The controller, protocol, recording and analysis layers know nothing of sim/ (the
    record schemas they share live in bpe_mav/record/schemas.py); only what sits on top of
    both does: the command line (cli.py, commands/), a run's plan (bpe_mav/plan.py: the simulator's settings
    for a run) and the swarm in one process (bpe_mav/swarm.py)."""
    root = Path(bpe_mav.formation.__file__).parent.parent
    offenders = []
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root).as_posix()
        if rel in ("cli.py", "plan.py", "swarm.py") or rel.startswith("commands/"):
            continue
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
            offenders += [f"{rel} imports {n}" for n in names if n == "bpe_mav.sim" or n.startswith("bpe_mav.sim.") or n.split(".")[0] == "sim"]
    assert offenders == []


def test_the_controller_core_sends_records_and_reads_the_wall_clock_through_its_host_only():
    """controller/core.py gives back what to send and what to record (Hosted does both): it
    imports no socket, select or recording writer and calls no send, write or time.time."""
    core = Path(bpe_mav.formation.__file__).parent.parent / "controller" / "core.py"
    tree = ast.parse(core.read_text(), filename=str(core))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"imports {n}" for n in names if n.split(".")[0] in ("socket", "select") or n == "bpe_mav.record.writer"]
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            if node.func.attr in ("send", "send_to", "write", "write_mavlink", "recv", "time", "time_ns", "sleep"):
                found.append(f"calls .{node.func.attr}() at line {node.lineno}")
    assert found == []
