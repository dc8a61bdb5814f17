"""The Optuna search (``hydra/sweeper=optuna``, tmaze.search): its checks before any trial
(fast, in-process and one real refusal) and real searches of the paper stage (slow).

The slow tests run ``python -m pipelines.paper -m search=esn hydra/sweeper=optuna ...`` in a
fresh directory on one cell of ``debug=quick`` (a trial takes seconds), then read the MLflow
store and the Optuna study there with their own clients.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_sweeps import stage_env as stage_env_for
from tests.test_sweeps import store_client, sweep_runs, sweep_summary
from tmaze.search import Dim, parse_space, search_problems, storage_url, study_name

SEARCH = (
    "search=esn",
    "hydra/sweeper=optuna",
    "debug=quick",
    "protocol.envs=[A]",
    "protocol.sensors=[7]",
    "protocol.noises=[0.01]",
)
TEST_RULE = (
    "protocol.split: got 'test' in a search; allowed: 'validation' "
    "(or hydra.sweeper.allow_test=true, logged)"
)


# -- fast: the checks ------------------------------------------------------------------------


def problems(*overrides: str) -> list[str]:
    """``search_problems`` of a search composed as the launching process composes it."""
    from hydra import compose, initialize_config_dir

    from tmaze.app import CONF_DIR
    from tmaze.config import register_configs

    register_configs()
    args = [*SEARCH, *overrides]
    fixed = [a for a in args if not any(f in a for f in ("interval(", "choice(", "range("))]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("paper", overrides=fixed, return_hydra_config=True)
        return search_problems(cfg, args)


def test_esn_search_passes_its_checks() -> None:
    assert problems() == []
    assert problems("model.nodes.reservoir.units=int(interval(50,100))") == []


@pytest.mark.parametrize(
    ("overrides", "line"),
    [
        (("protocol.split=test",), TEST_RULE),
        (
            ("model.nodes.reservoir.sr=interval(1.5,0.5)",),
            "model.nodes.reservoir.sr: empty or inverted interval(1.5, 0.5); "
            "allowed: interval(a, b) with a < b",
        ),
        (
            ("model.nodes.reservoir.sr=interval(1,1)",),
            "model.nodes.reservoir.sr: empty or inverted interval(1.0, 1.0); "
            "allowed: interval(a, b) with a < b",
        ),
        (
            ("model.nodes.readout.ridge=tag(log,interval(0,1))",),
            "model.nodes.readout.ridge: log interval(0.0, 1.0) reaches 0 or below; "
            "allowed: 0 < a < b",
        ),
        (("hydra.sweeper.sampler=foo",), "hydra.sweeper.sampler: got 'foo'; allowed: tpe, random"),
        (
            ("hydra.sweeper.pruner=bar",),
            "hydra.sweeper.pruner: got 'bar'; allowed: none, median, successive_halving",
        ),
        (
            ("model.nodes.reservoir.nope=interval(0,1)",),
            "hydra.sweeper.params.model.nodes.reservoir.nope: no such key in the composed "
            "config; allowed: a key of the composed config (model.nodes.reservoir: _target_,",
        ),
        (
            ("hydra.sweeper.study_name=a/b",),
            "hydra.sweeper.study_name: got 'a/b'; allowed: a name of at most 100 letters",
        ),
        (
            (f"hydra.sweeper.study_name={'s' * 101}",),
            "hydra.sweeper.study_name: got 'sss",
        ),
        (("hydra.sweeper.n_trials=0",), "hydra.sweeper.n_trials: got 0; allowed: an int >= 1"),
        (("hydra.sweeper.n_jobs=0",), "hydra.sweeper.n_jobs: got 0; allowed: an int >= 1"),
        (
            ("hydra.sweeper.sampler=grid",),
            "hydra.sweeper.params.model.nodes.reservoir.sr: an interval under sampler=grid",
        ),
    ],
)
def test_bad_search_input_is_one_line(overrides: tuple[str, ...], line: str) -> None:
    found = problems(*overrides)
    assert len(found) == 1, found
    assert found[0].startswith(line), found[0]
    assert "\n" not in found[0] and "; allowed: " in found[0]


def test_command_line_space_without_a_search_config() -> None:
    from hydra import compose, initialize_config_dir

    from tmaze.app import CONF_DIR
    from tmaze.config import register_configs

    register_configs()
    fixed = ["hydra/sweeper=optuna", "debug=quick", "protocol.split=validation"]
    args = [*fixed, "model.nodes.reservoir.sr=interval(0.5,1.5)", "seed=choice(1,2)"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("paper", overrides=fixed, return_hydra_config=True)
        assert search_problems(cfg, args) == []
        assert study_name(cfg) == "tmaze-search"
        assert search_problems(cfg, fixed)[0].startswith("hydra.sweeper.params: no searched key")


def test_allow_test_lets_a_search_use_test_episodes() -> None:
    assert problems("protocol.split=test", "hydra.sweeper.allow_test=true") == []


def test_parse_space_kinds_and_command_line_wins() -> None:
    space, fixed = parse_space(
        {"a": "interval(0.5, 1.5)", "b": "tag(log, interval(1e-6, 1e-2))"},
        ["b=choice(1,2)", "c=int(interval(10,20))", "d=range(1,4)", "seed=3", "+e=1,2"],
    )
    assert space["a"] == Dim("a", "float", 0.5, 1.5)
    assert space["b"].choices == (1, 2)  # the command line replaced the config's
    assert (space["c"].kind, space["c"].low, space["c"].high) == ("int", 10, 20)
    assert space["d"].choices == (1, 2, 3)
    assert space["e"].add and space["e"].override(2) == "+e=2"
    assert fixed == ["seed=3"]


def test_study_and_storage_defaults(tmp_path: Path) -> None:
    from omegaconf import OmegaConf

    db = tmp_path / "store" / "mlflow.db"
    cfg = OmegaConf.create(
        {
            "study": "tmaze",
            "tracking": {"enabled": True, "uri": f"sqlite:///{db}"},
            "hydra": {"sweeper": {"storage": None}, "runtime": {"choices": {"search": "esn"}}},
        }
    )
    assert study_name(cfg) == "tmaze-esn"
    assert storage_url(cfg) == f"sqlite:///{tmp_path / 'store' / 'optuna.db'}"
    cfg.hydra.sweeper.storage = "postgresql://host/db"
    assert storage_url(cfg) == "postgresql://host/db"


# -- real searches ---------------------------------------------------------------------------


def stage_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    env["TQDM_DISABLE"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    return env


def command(*overrides: str) -> list[str]:
    return [sys.executable, "-m", "pipelines.paper", "-m", *SEARCH, *overrides]


def search(cwd: Path, *overrides: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        command(*overrides), cwd=cwd, env=stage_env(), capture_output=True, text=True, timeout=900
    )
    if check and proc.returncode != 0:
        pytest.fail(f"search failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc


def load_study(cwd: Path, name: str = "tmaze-esn"):
    import optuna

    from tmaze.search import open_storage

    url = f"sqlite:///{cwd / 'mlruns' / 'optuna.db'}"
    return optuna.load_study(study_name=name, storage=open_storage(url))


def finished(study) -> list:
    from optuna.trial import TrialState

    return [
        t
        for t in study.trials
        if t.state != TrialState.RUNNING and not t.user_attrs.get("tmaze.interrupted")
    ]


@pytest.mark.slow
def test_search_nests_trials_summarises_and_resumes(tmp_path: Path) -> None:
    first = search(tmp_path, "hydra.sweeper.n_trials=3")
    assert "running 3 more" in first.stdout and "best trial" in first.stdout
    # the second tops the same study up to 6, two trials at a time through joblib
    second = search(
        tmp_path,
        "hydra.sweeper.n_trials=6",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        "hydra.sweeper.n_jobs=2",
    )
    assert "study tmaze-esn in" in second.stdout and "3 finished trials" in second.stdout
    assert "running 3 more" in second.stdout

    study = load_study(tmp_path)
    trials = finished(study)
    assert sorted(t.number for t in trials) == list(range(6))
    assert all(t.state.name == "COMPLETE" for t in trials)
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 6  # none repeated

    third = search(tmp_path, "hydra.sweeper.n_trials=6")  # nothing left to run: not a failure
    assert "the study already holds 6 finished trials" in third.stdout

    parents, children = sweep_runs(tmp_path)
    assert [p.info.status for p in parents] == ["FINISHED"] * 3
    assert [p.data.tags["tmaze.sweep_jobs_expected"] for p in parents] == ["3", "3", "0"]
    assert children[parents[2].info.run_id] == []
    parents = parents[:2]
    for parent, numbers in zip(parents, ([0, 1, 2], [3, 4, 5]), strict=True):
        kids = children[parent.info.run_id]
        assert sorted(int(k.data.tags["tmaze.trial"]) for k in kids) == numbers
        for kid in kids:
            trial = study.trials[int(kid.data.tags["tmaze.trial"])]
            assert kid.data.tags["tmaze.trial_state"] == "COMPLETE"
            assert float(kid.data.tags["tmaze.objective"]) == trial.value
            assert kid.data.params["protocol.split"] == "validation"
            assert trial.user_attrs["tmaze.run_id"] == kid.info.run_id
        tags = parent.data.tags
        assert (
            tags["tmaze.study_name"] == "tmaze-esn" and tags["tmaze.search_split"] == "validation"
        )
    last = parents[-1].data.tags
    assert last["tmaze.best_trial"] == str(study.best_trial.number)
    assert float(last["tmaze.best_value"]) == study.best_value
    assert last["tmaze.best.model.nodes.readout.ridge"] == repr(
        study.best_params["model.nodes.readout.ridge"]
    )

    sweep_dir = Path(last["tmaze.sweep_dir"])
    sweep_dir = sweep_dir if sweep_dir.is_absolute() else tmp_path / sweep_dir
    assert (sweep_dir / "multirun.yaml").is_file()
    with (sweep_dir / "search_summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["trial"]) for r in rows] == list(range(6))
    assert {r["state"] for r in rows} == {"COMPLETE"}
    assert {"model.nodes.reservoir.sr", "objective", "run_id"} <= set(rows[0])
    assert (sweep_dir / "search_summary.md").read_text().count("| COMPLETE |") == 6
    assert (sweep_dir / "optimization_history.png").stat().st_size > 0


@pytest.mark.slow
def test_a_six_trial_search_ends_with_its_summary_best_and_figures(tmp_path: Path) -> None:
    proc = search(tmp_path, "hydra.sweeper.n_trials=6")
    (parent,), children = sweep_runs(tmp_path)
    kids = children[parent.info.run_id]
    assert len(kids) == 6
    rows = sweep_summary(tmp_path, parent, kids)  # 6 rows, each as its MLflow run says
    study = load_study(tmp_path)
    assert sorted(int(r["trial"]) for r in rows) == list(range(6))
    for row in rows:
        trial = study.trials[int(row["trial"])]
        assert float(row["success"]) == trial.value
        assert trial.user_attrs["tmaze.run_id"] == row["run_id"]
        for key, value in trial.params.items():
            assert float(row[key]) == value
    assert parent.data.tags["tmaze.best_trial"] == str(study.best_trial.number)
    assert parent.data.tags["tmaze.best_run_id"] == study.best_trial.user_attrs["tmaze.run_id"]
    assert "best 5 of 6 jobs by success_mean:" in proc.stdout
    names = {a.path for a in store_client(tmp_path).list_artifacts(parent.info.run_id, "search")}
    assert {"search/optimization_history.png", "search/param_importances.png"} <= names
    # each trial's run is named after its sampled values, not all "paper search=esn ..."
    assert len({k.info.run_name for k in kids}) == 6
    assert all(" sr=" in k.info.run_name and " ridge=" in k.info.run_name for k in kids)


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("TMAZE_RAY_PYTHON"),
    reason="set TMAZE_RAY_PYTHON to the python of a venv with the `ray` extra (docs/tracking.md)",
)
def test_ray_launcher_search(tmp_path: Path) -> None:
    """Two trials at a time as Ray tasks (``make test-ray``): each job tells its trial through
    the study storage it shares with the sweeper, and nests under the parent as with joblib."""
    python = os.environ["TMAZE_RAY_PYTHON"]
    env = {**stage_env_for(python), "OMP_NUM_THREADS": "1"}
    args = ["hydra/launcher=ray_local", "hydra.launcher.ray.init.num_cpus=2"]
    args += ["hydra.sweeper.n_trials=2", "hydra.sweeper.n_jobs=2"]
    proc = subprocess.run(
        [python, *command(*args)[1:]],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    trials = finished(load_study(tmp_path))
    assert sorted(t.number for t in trials) == [0, 1]
    assert {t.state.name for t in trials} == {"COMPLETE"}
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    kids = children[parents[0].info.run_id]
    assert sorted(k.info.run_id for k in kids) == sorted(
        t.user_attrs["tmaze.run_id"] for t in trials
    )
    assert {k.info.status for k in kids} == {"FINISHED"}


@pytest.mark.slow
def test_search_killed_by_sigkill_resumes_without_loss_or_repeat(tmp_path: Path) -> None:
    import optuna
    from optuna.trial import TrialState

    proc = subprocess.Popen(
        command("hydra.sweeper.n_trials=4"),
        cwd=tmp_path,
        env=stage_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    db = tmp_path / "mlruns" / "optuna.db"
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:  # one done, one running
            time.sleep(0.5)
            if not db.exists():
                continue
            try:
                states = [t.state for t in load_study(tmp_path).trials]
            except (KeyError, optuna.exceptions.StorageInternalError):
                continue
            if TrialState.COMPLETE in states and TrialState.RUNNING in states:
                time.sleep(1.0)  # the running trial's job is under way
                break
        assert proc.poll() is None, "the search ended before it could be killed"
    finally:
        with __import__("contextlib").suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    killed = load_study(tmp_path)
    done_before = {t.number for t in finished(killed)}
    running = [t for t in killed.trials if t.state == TrialState.RUNNING]
    assert done_before and len(running) == 1

    again = search(tmp_path, "hydra.sweeper.n_trials=4")
    assert "1 interrupted trials asked again" in again.stdout
    study = load_study(tmp_path)
    interrupted = study.trials[running[0].number]
    assert interrupted.state == TrialState.FAIL and interrupted.user_attrs["tmaze.interrupted"]
    trials = finished(study)
    assert len(trials) == 4 and done_before <= {t.number for t in trials}
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 4  # none repeated
    retried = [t for t in trials if t.user_attrs.get("tmaze.retry_of") == interrupted._trial_id]
    assert len(retried) == 1 and retried[0].params == interrupted.params  # asked again


@pytest.mark.slow
def test_search_on_test_episodes_refused_before_any_trial(tmp_path: Path) -> None:
    proc = search(tmp_path, "protocol.split=test", check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"config error: {TEST_RULE}"
    assert list(tmp_path.iterdir()) == []  # no store, no study, no sweep folder

    bad = search(tmp_path, "model.nodes.reservoir.sr=interval(1.5,0.5)", check=False)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("model.nodes.reservoir.sr=interval(1,1)", "model.nodes.reservoir.sr"),
        ("hydra.sweeper.sampler=foo", "hydra.sweeper.sampler"),
        ("hydra.sweeper.pruner=bar", "hydra.sweeper.pruner"),
        ("model.nodes.reservoir.nope=interval(0,1)", "hydra.sweeper.params.model.nodes.reservoir"),
        ("hydra.sweeper.study_name=../x", "hydra.sweeper.study_name"),
        ("hydra.sweeper.n_trials=0", "hydra.sweeper.n_trials"),
        ("model.nodes.reservoir.units=choice(0,20)", "model.nodes.reservoir.units"),
    ],
    ids=lambda v: v.split("=")[0],
)
def test_bad_search_refused_by_the_real_command(tmp_path: Path, override: str, key: str) -> None:
    proc = search(tmp_path, override, check=False)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("config error: "), lines
    assert key in lines[0] and "; allowed: " in lines[0]
    assert list(tmp_path.iterdir()) == []  # no store, no study, no multirun/ folder


@pytest.mark.slow
def test_allowed_test_search_is_tagged_on_the_parent(tmp_path: Path) -> None:
    search(
        tmp_path, "protocol.split=test", "hydra.sweeper.allow_test=true", "hydra.sweeper.n_trials=1"
    )
    parents, children = sweep_runs(tmp_path)
    assert parents[0].data.tags["tmaze.search_allow_test"] == "true"
    assert parents[0].data.tags["tmaze.search_split"] == "test"
    (kid,) = children[parents[0].info.run_id]
    assert kid.data.params["protocol.split"] == "test"


def test_failed_trials_are_fail_and_the_search_goes_on(tmp_path: Path) -> None:
    """run_search's loop with a launcher whose jobs fail when sr > 1: those trials are FAIL
    (with their error), the others COMPLETE, and the study reaches n_trials."""
    from hydra import compose, initialize_config_dir
    from hydra.core.utils import JobReturn, JobStatus

    from tmaze.app import CONF_DIR
    from tmaze.config import register_configs
    from tmaze.search import run_search

    class Launcher:
        batches: list[int] = []  # noqa: RUF012

        def launch(self, batch, initial_job_idx):
            self.batches.append(len(batch))
            results = []
            for overrides in batch:
                sr = float(dict(o.split("=", 1) for o in overrides)["model.nodes.reservoir.sr"])
                result = JobReturn(overrides=list(overrides))
                result.status = JobStatus.FAILED if sr > 1.0 else JobStatus.COMPLETED
                result._return_value = RuntimeError("diverged") if sr > 1.0 else 1.0 - sr
                results.append(result)
            return results

    register_configs()
    args = [
        *SEARCH,
        f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        "hydra.sweeper.n_trials=6",
        "hydra.sweeper.n_jobs=4",
        "hydra.sweeper.sampler=random",
    ]
    launcher = Launcher()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("paper", overrides=args, return_hydra_config=True)
        best = run_search(cfg, launcher, args)
    assert launcher.batches == [4, 2]
    import optuna

    study = optuna.load_study(study_name="tmaze-esn", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    states = {t.number: t.state.name for t in study.trials}
    failed = [t for t in study.trials if t.params["model.nodes.reservoir.sr"] > 1.0]
    assert failed and {states[t.number] for t in failed} == {"FAIL"}
    assert all(t.user_attrs["tmaze.error"] == "RuntimeError: diverged" for t in failed)
    assert len(study.trials) == 6 and best.value == max(
        1.0 - t.params["model.nodes.reservoir.sr"] for t in study.trials if t not in failed
    )
    rows = list(csv.DictReader((tmp_path / "sweep" / "search_summary.csv").open()))
    assert sorted(r["state"] for r in rows) == sorted(states.values())


@pytest.mark.slow
def test_median_pruner_stops_trials_after_their_first_cells(tmp_path: Path) -> None:
    proc = search(
        tmp_path,
        "protocol.sensors=[3,7]",  # two (env, sensors) pairs: the trial reports after each
        "hydra.sweeper.n_trials=5",
        "hydra.sweeper.sampler=random",
        "hydra.sweeper.pruner=median",
        "hydra.sweeper.pruner_startup_trials=1",
    )
    study = load_study(tmp_path)
    pruned = [t for t in finished(study) if t.state.name == "PRUNED"]
    assert pruned and all(t.last_step == 1 for t in pruned)
    assert len(finished(study)) == 5
    parents, children = sweep_runs(tmp_path)
    assert parents[0].info.status == "FINISHED" and "0 failed" in proc.stdout
    states = {
        k.data.tags["tmaze.trial"]: k.data.tags["tmaze.trial_state"]
        for k in children[parents[0].info.run_id]
    }
    assert {states[str(t.number)] for t in pruned} == {"PRUNED"}
    ended = {k.data.tags["tmaze.trial"]: k.info.status for k in children[parents[0].info.run_id]}
    assert {ended[str(t.number)] for t in pruned} == {"KILLED"}  # stopped, not failed


def test_recover_interrupted_fails_and_requeues_only_dead_trials(tmp_path: Path) -> None:
    import socket

    import optuna
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState

    from tmaze.search import recover_interrupted

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    study = optuna.create_study(storage=f"sqlite:///{tmp_path / 'o.db'}", study_name="s")
    space = {"x": FloatDistribution(0, 1)}
    owners = [(dead.pid, socket.gethostname()), (os.getppid(), socket.gethostname()), (1, "other")]
    trials = []
    for pid, host in owners:
        trial = study.ask(space)
        trial.set_user_attr("tmaze.pid", pid)
        trial.set_user_attr("tmaze.host", host)
        trials.append(trial)
    assert recover_interrupted(study) == 1
    states = [study.trials[t.number].state for t in trials]
    assert states == [TrialState.FAIL, TrialState.RUNNING, TrialState.RUNNING]
    assert study.trials[trials[0].number].user_attrs["tmaze.interrupted"] is True
    again = study.ask(space)  # the enqueued retry comes first, with the same value
    assert again.params == trials[0].params


def test_processes_opening_a_new_study_database_together_all_get_it(tmp_path: Path) -> None:
    """A search and its trials' reporters may create the same new database at one moment."""
    import threading

    from tmaze.search import open_storage

    url = f"sqlite:///{tmp_path / 'optuna.db'}"
    start, errors = threading.Barrier(8), []

    def open_it() -> None:
        start.wait()
        try:
            open_storage(url).get_all_studies()
        except Exception as err:  # any failure is the finding
            errors.append(repr(err))

    threads = [threading.Thread(target=open_it) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert errors == []
