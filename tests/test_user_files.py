"""Nothing of the user's is touched: only files bpe-mav wrote, told by their contents, are
ever replaced (convert's output, a run directory cleared with --overwrite)."""

import os

from conftest import bpe_mav

from bpe_mav.launcher import holds_a_run

DATA = __import__("pathlib").Path(__file__).parent / "data"


def test_convert_replaces_only_a_recording_it_wrote_and_never_its_input(tmp_path):
    tlog = tmp_path / "flight.tlog"
    tlog.write_bytes(__import__("gzip").decompress((DATA / "px4-sih.tlog.gz").read_bytes()))
    before = tlog.read_bytes()
    notes = tmp_path / "notes.mcap"  # the user's file, whatever its name says
    notes.write_text("my notes\n")
    proc = bpe_mav("convert", str(tlog), "-o", str(notes), check=False)
    assert proc.returncode == 2 and "exists and is not a recording bpe-mav wrote" in proc.stderr
    assert notes.read_text() == "my notes\n"
    link = tmp_path / "link.mcap"
    os.link(tlog, link)  # the input under another name
    proc = bpe_mav("convert", str(tlog), "-o", str(link), check=False)
    assert proc.returncode == 2 and "that is the input log" in proc.stderr and tlog.read_bytes() == before
    out = tmp_path / "flight.mcap"
    first = bpe_mav("convert", str(tlog), "-o", str(out)).stdout
    again = bpe_mav("convert", str(tlog), "-o", str(out)).stdout  # its own recording: replaced
    assert again == first and " messages" in first and tlog.read_bytes() == before
    exported = tmp_path / "back.tlog"
    exported.write_text("a telemetry log cannot be told from any other file\n")
    proc = bpe_mav("convert", str(out), "-o", str(exported), check=False)
    assert proc.returncode == 2 and exported.read_text().startswith("a telemetry log")


def test_overwrite_clears_only_a_run_bpe_mav_wrote(tmp_path):
    """A folder that never held a run keeps every file, --overwrite or not; an earlier run's
    files are replaced, and of its analysis/ and csv/ only what analyze wrote."""
    mine = tmp_path / "mine"
    (mine / "analysis").mkdir(parents=True)
    (mine / "analysis" / "thesis.tex").write_text("chapter 1\n")
    (mine / "csv").mkdir()
    (mine / "csv" / "budget.csv").write_text("item,cost\n")
    (mine / "summary.json").write_text('{"mine": true}\n')
    assert not holds_a_run(mine)
    proc = bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(mine), "--overwrite", check=False)
    assert proc.returncode == 2 and "which a run would write but bpe-mav did not" in proc.stderr
    assert (mine / "analysis" / "thesis.tex").exists() and (mine / "csv" / "budget.csv").exists()
    assert (mine / "summary.json").read_text() == '{"mine": true}\n'

    run = tmp_path / "run"
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(run))
    bpe_mav("analyze", str(run), "--plots", str(run / "analysis"), "--csv", str(run / "csv"))
    assert holds_a_run(run) and (run / "analysis" / "errors.png").exists() and any((run / "csv").glob("sim__*.csv"))
    (run / "analysis" / "my-notes.txt").write_text("keep me\n")
    (run / "csv" / "budget.csv").write_text("item,cost\n")
    bpe_mav("run", "paper_2d_square", "--in-process", "--duration", "1", "--out", str(run), "--overwrite")
    assert sorted(p.name for p in (run / "analysis").iterdir()) == ["my-notes.txt"]
    assert sorted(p.name for p in (run / "csv").iterdir()) == ["budget.csv"]
    assert (run / "summary.json").exists() and (run / "sim.mcap").exists()
