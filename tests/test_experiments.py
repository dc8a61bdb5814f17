"""The calibration script runs end to end on a tiny protocol and renders its report (no
assertion on the numbers: those are the script's output, committed in
experiments/calibration.json)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def calibrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "experiments.calibrate", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=900,
    )


def test_quick_search_and_report(tmp_path: Path) -> None:
    out = tmp_path / "calibration.json"
    proc = calibrate("--quick", "--stage", "search", "--jobs", "1", "--output", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    store = json.loads(out.read_text())
    worlds = store["search"]
    assert len(worlds) == 2 and store["quick"] is True
    for agg in worlds.values():
        assert len(agg["entries_mean"]) == 16 and agg["seeds"] == [1000, 1001]
        assert set(agg["checks"]) >= {"cue_perceived_while_driving", "gap_A_at_least_5"}
    report = calibrate("--stage", "report", "--output", str(out))
    assert report.returncode == 0, report.stderr[-2000:]
    assert "### search" in report.stdout and "| world | mean of 16 |" in report.stdout


def test_reported_seeds_are_refused() -> None:
    from experiments.calibrate import evaluate_many

    with pytest.raises(SystemExit, match="not calibration seeds"):
        evaluate_many({"x": []}, [0], jobs=1)
