"""The benchmark runs end to end and writes its figures (no timing assertions: the numbers
depend on the machine and its load)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def test_quick_benchmark_writes_results_and_plot(tmp_path: Path) -> None:
    out, png = tmp_path / "results.json", tmp_path / "scaling.png"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.closed_loop",
            "--quick",
            "--output",
            str(out),
            "--plot",
            str(png),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ratio batched/reference" in proc.stdout
    results = json.loads(out.read_text())
    assert {
        "command",
        "machine",
        "cell",
        "whole_process",
        "batch_size_scaling",
        "reservoir_size_scaling",
    } <= results.keys()
    assert {"cpu_count", "numpy", "blas"} <= results["machine"].keys()
    cell = results["cell"]
    for key in ("reference", "batched_float64", "batched_float32"):
        assert cell[key]["robot_steps_per_s"] > 0
    assert cell["ratio_batched_over_reference"] > 0
    agreement = cell["agreement_float64_vs_reference"]
    assert agreement["outcomes_identical"] and agreement["max_abs_command_diff"] < 1e-9
    assert {"outcomes_identical", "max_abs_command_diff"} <= cell[
        "agreement_float32_vs_reference"
    ].keys()
    whole = results["whole_process"]
    assert whole["baseline"]["commit"] == "1510f7c"
    for tree in ("this", "baseline"):
        assert all(w > 0 for mode in ("off", "on") for w in whole["wall_s"][tree][mode])
    # the same seed gives the same tables as the world's reference commit, every run; the
    # baseline's world is not the calibrated one (issue 8), so identity to it is reported
    assert whole["tables_identical_to_reference"] and whole["tables_identical_across_runs"]
    assert isinstance(whole["tables_identical_to_baseline"], bool)
    for mode in ("off", "on"):
        phases = whole["phases"][mode]["phases_cpu_s"]
        assert phases["closed loop"] > 0 and phases["reservoir init (spectral radius)"] > 0
    assert whole["phases"]["on"]["phases_cpu_s"]["logging: controllers as pyfunc models"] > 0
    for mode in ("off", "on"):
        assert whole["critical_path_cpu_s"]["this"][mode] > 0
        assert len(whole["critical_path"][mode]["worker_cpu_s"]) >= 1
    # tracking off: the logging calls return at once
    assert whole["phases"]["off"]["phases_cpu_s"]["logging: controllers as pyfunc models"] < 0.05
    assert [r["robots"] for r in results["batch_size_scaling"]] == [1, 10, 30]
    assert all(r["robot_steps_per_s"] > 0 for r in results["batch_size_scaling"])
    assert [r["units"] for r in results["reservoir_size_scaling"]] == [50, 100]
    assert png.stat().st_size > 0
