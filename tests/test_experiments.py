"""The calibration path (docs/calibration.md): every candidate of ``conf/calibrate/`` is a
valid config; a calibration sweep of the paper stage on ``debug=quick`` is tracked in MLflow
and ``experiments.calibrate report`` scores it against the paper from MLflow alone; runs on
the reported seeds are refused."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_sweeps import run_stage, stage_env, sweep_runs

REPO = Path(__file__).resolve().parents[1]
CANDIDATES = sorted((REPO / "conf" / "calibrate").glob("*/*.yaml"))
SWEEPS = sorted((REPO / "conf" / "sweep").glob("calibrate_*.yaml"))


def test_every_candidate_is_a_valid_config() -> None:
    """A candidate is an override set of the normal config: merged into it (struct mode: an
    unknown key raises) it validates. Bundles that choose other options by a defaults list
    are composed by Hydra in the slow tests and by every sweep before its first job."""
    from omegaconf import OmegaConf

    from tmaze.app import compose_config
    from tmaze.config import validate
    from tmaze.products import read_yaml

    base = compose_config("paper")
    OmegaConf.set_struct(base, True)
    merged = 0
    for path in CANDIDATES:
        bundle = read_yaml(path) or {}
        if "defaults" in bundle:
            continue
        validate(OmegaConf.merge(base, bundle))
        merged += 1
    assert merged > len(CANDIDATES) // 2


@pytest.mark.slow
@pytest.mark.parametrize(
    "path",
    [p for p in CANDIDATES if "defaults:" in p.read_text()],
    ids=lambda p: f"{p.parent.name}/{p.stem}",
)
def test_every_bundle_with_defaults_composes(path: Path) -> None:
    from tmaze.app import compose_config
    from tmaze.config import validate

    validate(compose_config("paper", [f"+calibrate/{path.parent.name}={path.stem}"]))


def test_every_candidate_a_sweep_names_exists() -> None:
    """The option lists of the calibration sweeps name files that exist (and every option
    file is run by some sweep, or it is dead weight)."""
    from tmaze.products import read_yaml

    named = set()
    for sweep in SWEEPS:
        params = read_yaml(sweep)["hydra"]["sweeper"]["params"]
        for key, values in params.items():
            if key.startswith("+calibrate/"):
                named |= {f"{key[1:]}/{v.strip()}" for v in str(values).split(",")}
    files = {f"calibrate/{p.parent.name}/{p.stem}" for p in CANDIDATES}
    assert named - files == set()
    # sensitivity bundles may include the search's (defaults lists); those are used too
    included = {
        m.group(1) + "/" + m.group(2)
        for p in CANDIDATES
        for m in re.finditer(r"- /(calibrate/\w+): (\S+)", p.read_text())
    }
    assert files - named - included == set()


def calibrate(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = stage_env()
    env["PYTHONPATH"] = str(REPO)  # experiments/ is not an installed package
    return subprocess.run(
        [sys.executable, "-m", "experiments.calibrate", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_unknown_candidate_is_refused_before_any_job(tmp_path: Path) -> None:
    proc = run_stage(
        tmp_path, "paper", "sweep=calibrate_sensitivity", "+calibrate/sensitivity=nope", check=False
    )
    assert proc.returncode != 0
    assert "nope" in proc.stderr.strip().splitlines()[0]
    assert not (tmp_path / "mlruns").exists()


@pytest.mark.slow
def test_sensitivity_sweep_and_report_from_mlflow(tmp_path: Path) -> None:
    run_stage(
        tmp_path,
        "paper",
        "sweep=calibrate_sensitivity",
        "+calibrate/sensitivity=calibrated,sign_5_longer",
        "seed=1000",
    )
    parents, children = sweep_runs(tmp_path)
    (parent,) = parents
    kids = children[parent.info.run_id]
    assert len(kids) == 2 and {r.data.params["seed"] for r in kids} == {"1000"}
    assert {r.data.params["env.sign_y_max"] for r in kids} == {"60.0", "65.0"}

    out = tmp_path / "report.md"
    proc = calibrate(tmp_path, "report", "--parent", "calibrate_sensitivity", "--output", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert text.strip() == proc.stdout.strip()
    assert "### sensitivity (seeds [1000])" in text
    rows: dict[str, list[str]] = {}  # the first table's rows by world (the second: changes)
    for line in text.splitlines():
        if line.startswith("| "):
            cols = [c.strip() for c in line.split("|")]
            rows.setdefault(cols[1], cols)
    # the mean of 16 the report scores is the mean success each run logged
    for kid in kids:
        name = "sensitivity=" + next(
            o.split("=", 1)[1]
            for o in kid.data.params["hydra.overrides"].split()
            if o.startswith("+calibrate/sensitivity=")
        )
        assert name in rows, text
        assert rows[name][2] == f"{kid.data.metrics['success_mean']:.3f}"
    assert "Change of each entry from the first row" in text

    # the same report by the parent's run id; an unknown parent is one line
    by_id = calibrate(tmp_path, "report", "--parent", parent.info.run_id)
    assert by_id.returncode == 0 and by_id.stdout == proc.stdout
    missing = calibrate(tmp_path, "report", "--parent", "calibrate_best")
    assert missing.returncode == 2
    (only,) = missing.stderr.strip().splitlines()
    assert only.startswith("calibration error: --parent calibrate_best: no sweep parent run")

    # a training is chosen on validation episodes only: the test-episode runs are refused
    as_best = calibrate(tmp_path, "report", "--parent", "calibrate_sensitivity", "--stage", "best")
    assert as_best.returncode == 2
    (only,) = as_best.stderr.strip().splitlines()
    assert only.endswith(
        "protocol.split is 'test'; the best stage chooses a training on validation episodes only"
    )

    # a run on a reported seed never informs the calibration
    run_stage(tmp_path, "paper", "sweep=calibrate_protocol", "experiment=paper", "seed=0")
    refused = calibrate(tmp_path, "report", "--parent", "calibrate_protocol")
    assert refused.returncode == 2
    (only,) = refused.stderr.strip().splitlines()
    assert re.fullmatch(r"calibration error: run \w+: seed 0 is not a calibration seed .*", only)
