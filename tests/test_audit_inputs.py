"""The inputs and faults issue 19's audit found reaching a traceback, silent nonsense, a
leftover or a hang (items 5 and 6): each is one line before any work.

Fast tests check the checks themselves; the ``slow`` ones run the stage as a user would."""

from __future__ import annotations

import errno
import json
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from omegaconf import OmegaConf, open_dict

from tests.conftest import CONF_DIR, compose_config
from tmaze.app import check_hydra, check_sweep, task_overrides
from tmaze.config import TRACKING_SCHEMES, ConfigError

ROOT = Path(__file__).resolve().parents[1]


def rejected(stage: str, *overrides: str) -> ConfigError:
    """The one-line ConfigError a stage's checks raise for ``overrides``."""
    from tests.test_validation import checked

    with pytest.raises(ConfigError) as err:
        checked(stage, *overrides)
    message = str(err.value)
    assert "\n" not in message and "; allowed: " in message, message
    return err.value


# -- tracking URIs ---------------------------------------------------------------------------


def test_the_allowed_schemes_are_what_this_mlflow_opens_without_the_file_store() -> None:
    from mlflow.tracking._tracking_service.utils import _tracking_store_registry

    assert set(TRACKING_SCHEMES) == set(_tracking_store_registry._registry) - {"", "file"}


@pytest.mark.parametrize(
    ("uri", "why"),
    [
        ("garbage://x", "scheme 'garbage' is not one MLflow opens"),
        ("file:///tmp/mlruns", "MLflow 3 no longer opens a file store"),
        ("file:mlruns", "MLflow 3 no longer opens a file store"),
        ("mlruns", "MLflow 3 no longer opens a file store"),
        ("sqlite://relative.db", "not sqlite:///<path>"),
        ("s3://bucket/x", "scheme 's3' is not one MLflow opens"),
    ],
)
def test_tracking_uri_schemes_are_checked(uri: str, why: str) -> None:
    err = rejected("demonstrate", f"tracking.uri={uri}")
    assert err.key == "tracking.uri" and why in err.problem
    assert "sqlite:///<path>" in err.allowed


@pytest.mark.parametrize("uri", ["sqlite:///mlruns/mlflow.db", "http://127.0.0.1:5000"])
def test_supported_tracking_uris_pass(uri: str) -> None:
    from tmaze.config import check_tracking_uri

    check_tracking_uri(uri)


@pytest.mark.parametrize(
    ("uri", "driver"),
    [
        ("postgresql://u@h/db", "psycopg"),
        ("postgresql+psycopg2://u@h/db", "psycopg2"),
        ("mysql+pymysql://u@h/db", "pymysql"),
        ("mssql+pyodbc://u@h/db", "pyodbc"),
    ],
)
def test_a_database_uri_passes_only_with_its_driver_installed(uri: str, driver: str) -> None:
    """A missing driver was a traceback from inside MLflow's store after the folder was made."""
    import importlib.util

    from tmaze.config import check_tracking_uri

    if importlib.util.find_spec(driver) is not None:
        check_tracking_uri(uri)
        return
    err = rejected("demonstrate", f"tracking.uri={uri}")
    assert err.key == "tracking.uri" and f"driver module {driver} is not installed" in err.problem
    assert "pip install" in err.allowed


@pytest.mark.parametrize("uri", ["sqlite:///:memory:", "sqlite:///", "sqlite:///:memory:?x=1"])
def test_an_in_memory_store_is_refused(uri: str) -> None:
    err = rejected("demonstrate", f"tracking.uri='{uri}'")
    assert "in-memory database keeps no run" in err.problem


# -- names, hues, the probe ------------------------------------------------------------------


@pytest.mark.parametrize("key", ["study", "env.name", "tracking.experiment"])
def test_names_have_a_length_limit(key: str) -> None:
    err = rejected("demonstrate", f"{key}={'s' * 5000}")
    assert err.key == key and "at most 100" in err.allowed
    assert len(str(err)) < 400


@pytest.mark.parametrize("group", ["experiment", "env"])
def test_a_long_group_option_is_refused_before_hydra_looks_for_its_file(group: str) -> None:
    from tmaze.app import check_group_overrides

    with pytest.raises(ConfigError) as err:
        check_group_overrides([f"{group}={'s' * 5000}"])
    assert err.value.key == group and err.value.allowed.startswith("null or one of ")


def test_a_name_of_the_limit_passes() -> None:
    from tmaze.errors import NAME_MAX_LENGTH, is_safe_name

    assert is_safe_name("s" * NAME_MAX_LENGTH) and not is_safe_name("s" * (NAME_MAX_LENGTH + 1))


@pytest.mark.parametrize(
    ("stage", "overrides"),
    [
        ("demonstrate", ["env.wall_hue=0.0"]),  # the sign's red: the cue is invisible
        ("demonstrate", ["env.sign_hue=0.6"]),  # 0.067 from the walls, noise sigma 0.05
        ("evaluate", ["evaluator.sensor_noise=0.2"]),  # the test's noise blurs 0.667 away
        ("paper", ["protocol.noises=[0.01,0.2]"]),  # one cell of the paper's
    ],
)
def test_a_cue_the_sensors_cannot_tell_from_the_walls_is_refused(stage, overrides) -> None:
    err = rejected(stage, *overrides)
    assert err.key == "env.sign_hue"
    assert "a cue the sensors cannot tell from the walls" in err.problem


def test_the_expert_probe_is_bounded_by_the_budget() -> None:
    from tmaze.budget import check_probe

    overrides = ["env.horizon=1000000", "demonstrator.n_demos=20", "limits.max_memory_gb=100"]
    began = time.perf_counter()
    err = rejected("demonstrate", *overrides)
    assert time.perf_counter() - began < 20  # no probe driven for minutes
    assert err.key == "limits.max_robot_steps" and "the expert probe" in err.problem
    check_probe(compose_config("demonstrate", [*overrides, "limits.max_robot_steps=2e9"]))
    check_probe(compose_config("serve", ["env=long"]))  # the shipped worlds are far inside


# -- hydra.* and interpolations --------------------------------------------------------------


def test_hydra_job_chdir_is_refused_and_the_directory_changed_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    job = tmp_path / "outputs" / "run"
    job.mkdir(parents=True)
    monkeypatch.chdir(job)  # where Hydra put a job with chdir=true
    hydra_cfg = OmegaConf.create({"job": {"chdir": True}, "runtime": {"cwd": str(tmp_path)}})
    with pytest.raises(ConfigError, match=r"^hydra\.job\.chdir: got true: .*; allowed: false"):
        check_hydra(hydra_cfg)
    assert Path.cwd() == tmp_path
    check_hydra(OmegaConf.create({"job": {"chdir": False}, "runtime": {"cwd": "/"}}))


@pytest.mark.parametrize(
    ("override", "problem"),
    [
        ("env.horizon=${nope}", "Interpolation key 'nope' not found"),
        ("env.horizon=${env.horizon}", "Recursive interpolation"),
        ("model.name=${oc.env:TMAZE_SURELY_UNSET}", "TMAZE_SURELY_UNSET"),
    ],
)
def test_an_unresolvable_interpolation_is_refused_before_hydra_starts(override, problem) -> None:
    """Checked on the command line before Hydra runs (so before it makes any folder)."""
    from hydra.core.global_hydra import GlobalHydra

    from tmaze.app import check_interpolations

    assert not GlobalHydra.instance().is_initialized()
    with pytest.raises(ConfigError, match=r"cannot be resolved") as err:
        check_interpolations("demonstrate", [override, "debug=quick"])
    assert problem in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "override",
    ["env.horizon=${oc.env:TMAZE_SURELY_UNSET,40}", "study=${hydra:job.name}", "env.horizon=40"],
)
def test_a_resolvable_or_hydra_interpolation_passes_the_early_check(override) -> None:
    from tmaze.app import check_interpolations

    check_interpolations("demonstrate", [override])


@pytest.mark.parametrize(
    ("override", "key", "problem"),
    [
        ("hydra.output_subdir=../../x", "hydra.output_subdir", "inside the output folder"),
        ("hydra.output_subdir=/tmp/x", "hydra.output_subdir", "inside the output folder"),
        ("hydra.job.name=../x", "hydra.job.name", "names its log after it"),
        ("hydra.searchpath=[file:///nonexistent]", "hydra.searchpath[0]", "no such folder"),
        ("hydra.searchpath=[pkg://surely_no_such_pkg]", "hydra.searchpath[0]", "no such package"),
        ("hydra.searchpath=[nowhere/at/all]", "hydra.searchpath[0]", "no such folder"),
        ("hydra.searchpath=[s3://bucket]", "hydra.searchpath[0]", "got 's3://bucket'"),
    ],
)
def test_hydra_settings_that_become_paths_are_checked_before_hydra_runs(
    override: str, key: str, problem: str
) -> None:
    """``hydra.output_subdir=../../x`` wrote the job's config outside its folder; a missing
    search path entry was skipped without a word."""
    from tmaze.app import check_group_overrides

    with pytest.raises(ConfigError) as err:
        check_group_overrides([override])
    assert err.value.key == key and problem in err.value.problem, str(err.value)


@pytest.mark.parametrize(
    "override",
    [
        "hydra.output_subdir=null",
        "hydra.output_subdir=.cfg",
        "hydra.job.name=my_job",
        "hydra.searchpath=[pkg://tmaze]",
    ],
)
def test_plain_hydra_path_settings_pass(override: str, tmp_path: Path) -> None:
    from tmaze.app import check_group_overrides

    check_group_overrides([override, f"hydra.searchpath=[file://{tmp_path}]"])


def test_task_overrides_keep_an_interpolation_as_text() -> None:
    """Reading the overrides must not resolve ``${nope}`` (it raised before any check)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    from tmaze.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("demonstrate", ["env.horizon=${nope}"], return_hydra_config=True)
        HydraConfig.instance().set_config(cfg)
        try:
            assert task_overrides() == ["env.horizon=${nope}"]
        finally:
            HydraConfig.instance().cfg = None
    err = rejected("demonstrate", "env.horizon=${nope}")
    assert err.key == "env.horizon" and "cannot be resolved" in err.problem


def test_a_multirun_checks_every_job_before_any_is_launched() -> None:
    from hydra import compose, initialize_config_dir

    from tmaze.config import register_configs
    from tmaze.tracking.sweep import sweep_jobs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        config = compose("demonstrate", [], return_hydra_config=True)
        with open_dict(config):
            config.hydra.job.config_name = "demonstrate"
            config.hydra.overrides.task = ["env.horizon=40,-1", "robot=sensors3,sensors7"]
        jobs = sweep_jobs(config)
        assert jobs == [
            ["env.horizon=40", "robot=sensors3"],
            ["env.horizon=40", "robot=sensors7"],
            ["env.horizon=-1", "robot=sensors3"],
            ["env.horizon=-1", "robot=sensors7"],
        ]
        problems = check_sweep(config, jobs)
        assert check_sweep(config, jobs[:2]) == []
    assert problems == [
        f"job {n} (env.horizon=-1 robot={robot}): env.horizon: got -1; allowed: an int >= 1"
        for n, robot in ((2, "sensors3"), (3, "sensors7"))
    ]


def test_a_refused_multirun_exits_before_the_parent_run(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from tmaze.tracking import sweep

    monkeypatch.setattr(sweep, "sweep_jobs", lambda config: [["a=1"], ["a=2"]])
    monkeypatch.setattr("tmaze.app.check_sweep", lambda config, jobs: ["job 1 (a=2): a: bad"])
    opened = []
    monkeypatch.setattr(sweep, "configure", lambda cfg: opened.append(cfg))
    callback = sweep.MLflowSweepCallback()
    with pytest.raises(SystemExit) as exit_:
        callback.on_multirun_start(config=OmegaConf.create({"tracking": {"enabled": True}}))
    assert exit_.value.code == 2
    assert opened == [] and callback.parent_run_id is None  # no store opened, no parent run
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "config error: job 1 (a=2): a: bad",
        "config error: multirun refused: 1 of 2 jobs fail their checks (listed above); "
        "allowed: a sweep whose every job passes them -- no job was launched",
    ]


# -- output folders and a full disk ----------------------------------------------------------


def test_a_sweep_folder_that_cannot_be_made_exits_before_the_parent_run(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from tmaze.tracking.sweep import check_sweep_dir

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exit_:
        check_sweep_dir(OmegaConf.create({"hydra": {"sweep": {"dir": str(blocker / "sweep")}}}))
    assert exit_.value.code == 2
    assert capsys.readouterr().err.startswith("config error: hydra.sweep.dir: cannot create ")
    fine = tmp_path / "multirun" / "demonstrate" / "now"
    check_sweep_dir(OmegaConf.create({"hydra": {"sweep": {"dir": str(fine)}}}))
    assert not (tmp_path / "multirun").exists()  # made and removed again: nothing left


def test_an_output_folder_that_cannot_be_made_is_one_line(
    capsys: pytest.CaptureFixture,
) -> None:
    from tmaze.app import _report_folder_error

    err = FileNotFoundError(errno.ENOENT, "No such file or directory", "/proc/nope")
    assert _report_folder_error(err, multirun=False) == 2
    assert capsys.readouterr().err == (
        "config error: hydra.run.dir: cannot create or write /proc/nope (No such file or "
        "directory); allowed: a folder this user can create and write\n"
    )
    assert _report_folder_error(err, multirun=True) == 2
    assert capsys.readouterr().err.startswith("config error: hydra.sweep.dir: ")


def test_a_full_disk_before_hydras_config_write_is_one_line_and_leaves_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from tmaze.app import _report_folder_error

    run = tmp_path / "outputs" / "demonstrate" / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("sta")  # cut short
    err = OSError(errno.ENOSPC, "No space left on device", str(run / ".hydra" / "config.yaml"))
    assert _report_folder_error(err, multirun=False) == 1
    line = capsys.readouterr().err
    assert line == (
        f"error: disk full (ENOSPC) writing {run / '.hydra' / 'config.yaml'} before the stage "
        "started; free space on that file system and run again -- nothing else is wrong\n"
    )
    assert not run.exists()


def test_a_full_disk_is_not_called_a_corrupt_store(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tmaze.tracking import store

    db = tmp_path / "mlflow.db"
    with sqlite3.connect(db) as con:  # a healthy database
        con.execute("CREATE TABLE experiments (x)")
        con.execute("CREATE TABLE runs (x)")
    store.check_sqlite(db, tmp_path / "artifacts")

    def full(*args, **kwargs):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(store.sqlite3, "connect", full)
    with pytest.raises(store.StoreError) as err:
        store.check_sqlite(db, tmp_path / "artifacts")
    message = str(err.value)
    assert "the disk is full" in message and "intact" in message
    assert "corrupt" not in message and "backup" not in message and "move it aside" not in message

    def io_error(*args, **kwargs):
        raise sqlite3.OperationalError("disk I/O error")

    monkeypatch.setattr(store.sqlite3, "connect", io_error)
    with pytest.raises(store.StoreError) as err:
        store.check_sqlite(db, tmp_path / "artifacts")
    assert "backup" not in str(err.value) and "cannot be read now" in str(err.value)


def test_a_full_disk_while_the_store_opens_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mlflow.exceptions import MlflowException

    from tmaze.tracking import store

    def full(*args):
        try:
            raise sqlite3.OperationalError("database or disk is full")
        except sqlite3.OperationalError as cause:
            raise MlflowException("(sqlite3.OperationalError) database or disk is full") from cause

    monkeypatch.setattr(store, "_ensure_experiment", full)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = compose_config("demonstrate", [f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"])
    with pytest.raises(store.StoreError, match="the disk is full") as err:
        store.configure(cfg.tracking)
    assert "backup" not in str(err.value) and "\n" not in str(err.value)


def test_a_full_disk_during_the_work_says_disk_full(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from tmaze.app import _report_fault

    err = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "demos.npz"))
    _report_fault(err, tmp_path, None)
    line = capsys.readouterr().err
    assert line.startswith("error: disk full (ENOSPC): [Errno 28] No space left on device")
    assert line.count("\n") == 1


# -- as stage processes (slow) ---------------------------------------------------------------


def stage(cwd: Path, *args: str, name: str = "demonstrate", code: str | None = None):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    env["TQDM_DISABLE"] = "1"
    env["PYTHONPATH"] = str(ROOT)
    command = ["-m", f"pipelines.{name}"] if code is None else ["-c", code]
    return subprocess.run(
        [sys.executable, *command, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=300,
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("tracking.uri=garbage://x", "config error: tracking.uri: got 'garbage://x': scheme"),
        ("tracking.uri=file:///tmp/x", "config error: tracking.uri: got 'file:///tmp/x': MLflow 3"),
        ("hydra.run.dir=/proc/nope", "config error: hydra.run.dir: cannot create or write"),
        (f"study={'s' * 5000}", "config error: study: got 'sss"),
        ("hydra.job.chdir=true", "config error: hydra.job.chdir: got true"),
        ("env.wall_hue=0.0", "config error: env.sign_hue: got 0 with env.wall_hue 0"),
        ("env.horizon=${nope}", "config error: env.horizon: cannot be resolved"),
        ("env.horizon=1000000", "config error: limits.max_"),
    ],
)
def test_the_audits_inputs_are_one_line_before_any_work(tmp_path: Path, override, expect):
    proc = stage(tmp_path, override, "tracking=default")
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(expect), lines
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no outputs/, no mlruns/


@pytest.mark.slow
def test_a_multirun_with_a_bad_job_is_refused_before_any_launch(tmp_path: Path):
    proc = stage(tmp_path, "-m", "debug=quick", "env.horizon=38,-1", "tracking=default")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines() == [
        "config error: job 1 (env.horizon=-1): env.horizon: got -1; allowed: an int >= 1",
        "config error: multirun refused: 1 of 2 jobs fail their checks (listed above); "
        "allowed: a sweep whose every job passes them -- no job was launched",
    ]
    # no multirun/ folder, no store, so no FAILED parent run
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_full_disk_at_hydras_config_write_is_the_documented_line(tmp_path: Path):
    code = (
        "import errno, sys, hydra.core.utils as u\n"
        "def full(cfg, filename, output_dir):\n"
        "    output_dir.mkdir(parents=True, exist_ok=True)\n"
        "    (output_dir / filename).write_text('sta')\n"
        "    raise OSError(errno.ENOSPC, 'No space left on device', str(output_dir / filename))\n"
        "u._save_config = full\n"
        "from pipelines.demonstrate import main\n"
        "sys.argv[0] = 'demonstrate'\n"
        "main()\n"
    )
    proc = stage(tmp_path, "tracking=default", code=code)
    assert proc.returncode == 1, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: disk full (ENOSPC) writing ")
    assert lines[0].endswith(
        "config.yaml before the stage started; free space on that file system and run again "
        "-- nothing else is wrong"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # Hydra's partial folder removed


@pytest.mark.parametrize(
    "args", [["--experimental-rerun=x/config.pickle"], ["--experimental-rerun", "x"]]
)
def test_hydras_pickle_rerun_is_refused(args) -> None:
    """``--experimental-rerun`` unpickles the job's ``config.pickle``: a planted one runs code."""
    from tmaze.app import check_hydra_flags

    with pytest.raises(ConfigError, match=r"^--experimental-rerun: it unpickles") as err:
        check_hydra_flags(args)
    assert "--config-dir <job folder>/.hydra --config-name config" in err.value.allowed


def test_a_missing_config_dir_is_one_line() -> None:
    from hydra.errors import SearchPathException

    from tmaze.app import as_config_error

    err = as_config_error(SearchPathException("Additional config directory '/nope' not found"))
    assert err is not None and err.key == "--config-dir" and "/nope" in err.problem


@pytest.mark.slow
def test_a_job_reruns_bit_for_bit_from_its_plain_yaml_config(tmp_path: Path) -> None:
    """The documented replacement for the pickle rerun."""
    first = stage(tmp_path, "tracking=off", "debug=quick", f"hydra.run.dir={tmp_path / 'a'}")
    assert first.returncode == 0, first.stderr[-2000:]
    again = stage(
        tmp_path,
        "--config-dir",
        str(tmp_path / "a" / ".hydra"),
        "--config-name",
        "config",
        f"hydra.run.dir={tmp_path / 'b'}",
    )
    assert again.returncode == 0, again.stderr[-2000:]
    a, b = (tmp_path / d / "demos" / "demos.npz" for d in "ab")
    assert a.read_bytes() == b.read_bytes()


def test_a_reused_run_without_its_objective_is_one_line(capsys) -> None:
    """A planted 'finished run of your config' that records no objective is not used."""
    from types import SimpleNamespace

    from tmaze.app import _reused_objective

    run = SimpleNamespace(run_id="0" * 32, metrics=lambda: {"other": 1.0})
    with pytest.raises(SystemExit) as exit_:
        _reused_objective(run, "success_overall_mean")
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"tracking error: reused run {'0' * 32} records no metric")
    ok = SimpleNamespace(run_id="1" * 32, metrics=lambda: {"m": 0.5})
    assert _reused_objective(ok, "m") == 0.5


def test_the_probe_refuses_a_world_solved_on_one_side_only() -> None:
    """Such a world passed the probe and failed the demonstrations after the run started."""
    err = rejected("evaluate", "robot.sensor_range=148.3", "env.arm_width=40.4", "debug=quick")
    assert "with the sign on the right in only 0 of 8 episodes" in err.problem


@pytest.mark.slow
def test_bad_input_found_only_by_the_work_is_one_line_and_a_failed_run(tmp_path: Path):
    """With the probe switched off, the demonstrations find the world unsolvable after the
    run opened: one line, exit 2, the run FAILED and its record the folder's only file."""
    code = (
        "import sys, tmaze.demonstrator as d\n"
        "d.check_expert_solves = lambda *a, **k: None\n"
        "from pipelines.demonstrate import main\n"
        "sys.argv[0] = 'demonstrate'\n"
        "main()\n"
    )
    proc = stage(
        tmp_path,
        "robot.sensor_range=148.3",
        "env.arm_width=40.4",
        "debug=quick",
        "tracking=sqlite",
        f"hydra.run.dir={tmp_path / 'run'}",
        code=code,
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1 and lines[0].startswith("config error: env: a maze in which")
    assert lines[0].endswith("ended FAILED)")
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".hydra", "mlflow_run.json"]
    record = json.loads((tmp_path / "run" / "mlflow_run.json").read_text())
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    assert client.get_run(record["run_id"]).info.status == "FAILED"
