"""One output folder per launching process (issue 12): stages launched together never share a
folder, whatever their overrides, and each folder holds its own run's data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from tests.conftest import CONF_DIR
from tmaze.app import LAUNCH_ENV
from tmaze.config import register_configs


def _folders(monkeypatch: pytest.MonkeyPatch, launch_id: str, *overrides: str) -> tuple[str, str]:
    register_configs()
    monkeypatch.setenv(LAUNCH_ENV, launch_id)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("demonstrate", overrides=list(overrides), return_hydra_config=True)
        return str(cfg.hydra.run.dir), str(cfg.hydra.sweep.dir)


def test_folders_end_in_the_launch_id_and_ignore_user_values(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    run_a, sweep_a = _folders(monkeypatch, "111")
    run_b, sweep_b = _folders(monkeypatch, "222", "stage=../../x", "study=../y")
    for path, root in ((run_a, "outputs"), (sweep_a, "multirun"), (run_b, "outputs")):
        assert path.startswith(f"{root}/demonstrate/"), path
    assert run_a.endswith("_111") and sweep_a.endswith("_111") and run_b.endswith("_222")
    assert ".." not in run_b + sweep_b


def launch(cwd: Path, *args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
    env.pop(LAUNCH_ENV, None)  # each stage process sets its own
    return subprocess.Popen(
        [sys.executable, "-m", "pipelines.demonstrate", *args, "debug=quick", "tracking=off"],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def seed_of(folder: Path) -> int:
    with np.load(folder / "demos" / "demos.npz", allow_pickle=False) as data:
        config = str(data["config"])
    return int(next(ln for ln in config.splitlines() if ln.startswith("seed:")).split()[1])


def run_together(cwd: Path, seeds: list[int], *args: str) -> None:
    procs = [launch(cwd, f"seed={s}", *args) for s in seeds]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]


def test_stages_launched_together_get_their_own_folders(tmp_path: Path) -> None:
    seeds = [101, 102, 103]
    run_together(tmp_path, seeds)
    folders = sorted((tmp_path / "outputs" / "demonstrate").iterdir())
    assert len(folders) == len(seeds)
    assert sorted(seed_of(f) for f in folders) == seeds


@pytest.mark.slow
def test_eight_stages_and_two_sweeps_launched_together(tmp_path: Path) -> None:
    seeds = list(range(201, 209))
    run_together(tmp_path, seeds)
    folders = sorted((tmp_path / "outputs" / "demonstrate").iterdir())
    assert sorted(seed_of(f) for f in folders) == seeds
    sweeps = [launch(tmp_path, "-m", f"seed={a},{b}") for a, b in ((1, 2), (3, 4))]
    for p in sweeps:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    sweep_dirs = sorted((tmp_path / "multirun" / "demonstrate").iterdir())
    assert len(sweep_dirs) == 2
    found = sorted(seed_of(job) for d in sweep_dirs for job in d.iterdir() if job.is_dir())
    assert found == [1, 2, 3, 4]
