"""End to end through the real CLI: `rimr reproduce cars --scale smoke` writes a report with both tables
and figures, and a rerun skips every finished step."""
import json
import re

import pytest

from rimr.cli.main import cli
from rimr.cli.reproduce import load_plan


def test_reproduce_smoke_end_to_end(tmp_path):
    out = tmp_path / "smoke"
    cli.main(args=["reproduce", "cars", "--scale", "smoke", "--out", str(out), "--workers", "1"],
             prog_name="rimr", standalone_mode=False)
    report = (out / "report.md").read_text()
    assert "## Table I" in report and "## Table II" in report
    # our rows and the paper's rows are in both tables
    assert re.search(r"\| rimr 3DRIMR-Cars \| [\d.]+ cm", report)
    assert "| classical (cfar) |" in report and "| 3DRIMR-Cars (paper) | 16 cm" in report
    for label in ("| 3DRIMR |", "| DPN |", "| CLN |", "| rimr-fold (ours) |", "| coarse input"):
        assert label in report
    figures = re.findall(r"!\[[^]]*\]\(([^)]+)\)", report)
    assert any("stage1.png" in f for f in figures) and len(figures) >= 2
    for f in figures:
        assert (out / f).stat().st_size > 10_000
    metrics = json.loads((out / "eval2" / "metrics.json").read_text())
    assert {"3drimr", "dpn", "cln", "fold", "coarse_input"} <= set(metrics)
    state = json.loads((out / "steps.json").read_text())
    assert all(s.get("finished") for s in state.values())

    # a rerun with the same arguments skips every step and rewrites the same tables
    before = {p: p.stat().st_mtime_ns for p in (out / "stage1").glob("checkpoint.pt")}
    cli.main(args=["reproduce", "cars", "--scale", "smoke", "--out", str(out), "--workers", "1"],
             prog_name="rimr", standalone_mode=False)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    again = (out / "report.md").read_text()
    assert again.split("## Figures")[0].split("- total time")[1].split("\n", 1)[1] == \
        report.split("## Figures")[0].split("- total time")[1].split("\n", 1)[1]


def test_unknown_plan_lists_what_exists():
    with pytest.raises(KeyError, match="cars/smoke"):
        load_plan("cars", "huge")
