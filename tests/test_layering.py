"""The numpy core does no I/O: no import of clocks, sockets, MAVLink, MCAP or processes."""

import ast
from pathlib import Path

import bpe_mav.formation

FORBIDDEN = {"socket", "time", "pymavlink", "mcap", "subprocess", "os", "threading", "asyncio", "matplotlib", "logging"}


def test_formation_core_imports_no_io():
    root = Path(bpe_mav.formation.__file__).parent
    files = sorted(root.glob("*.py"))
    assert len(files) >= 8
    for f in files:
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in FORBIDDEN, f"{f.name} imports {name}"
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id not in ("open", "print"), f"{f.name} calls {node.func.id}()"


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
            offenders += [f"{rel} imports {n}" for n in names if n.split(".")[0] == "sim"]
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
