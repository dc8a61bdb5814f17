"""Hydra sweep callback: one MLflow parent run per multirun, whose status tells the truth.

The parent (tag ``tmaze.kind=sweep``) nests every job's stage run, logs the swept axes as
params (lists), and ends with the sweep's results (:mod:`tmaze.tracking.results`):
``sweep_summary.csv`` / ``.md`` beside ``multirun.yaml`` and on the parent (one row per job:
swept values, success with its 95 % interval, status, run id), ``sweep_summary.json`` (the
same rows with every metric, as an MLflow table), ``sweep_success.png`` (success against each
swept key) and ``sweep_heatmap.png`` (two keys), the best job tagged (``tmaze.best_job``,
``tmaze.best_run_id``, ``tmaze.best_value``) and printed with the next best, a saved view
with charts, and the metrics ``sweep_jobs``, ``sweep_jobs_failed``, ``sweep_jobs_reused``. It ends FINISHED only when every job the sweep
was to run reported success; otherwise FAILED with ``tmaze.failed_jobs`` giving each reason:
a job that raised, a job whose worker was killed after it started, or jobs that never
reported (a launcher that could not start them). Ctrl-C / SIGTERM end it KILLED.

A job's run id reaches the parent through the job's output folder (``mlflow_run.json``,
written by :func:`tmaze.tracking.runs.stage_run`), never through shared process state.
Launcher workers die with their launcher: a watchdog thread in each worker sends it SIGTERM
(its run then ends KILLED) as soon as the launching process is gone.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import re
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from tmaze.tracking import results
from tmaze.tracking.names import parse_override, run_name
from tmaze.tracking.provenance import (
    MAX_KEY,
    MAX_PARAM_VALUE,
    MAX_TAG_VALUE,
    TAG_KIND,
    TAG_OVERRIDES,
    base_tags,
    clip,
)
from tmaze.tracking.runs import (
    PARENT_RUN_ENV,
    TAG_KILLED_REASON,
    Terminated,
    _create_run,
    log_params,
    read_run_record,
    reap_dead_runs,
)
from tmaze.tracking.store import (
    CELL_COLUMNS,
    NOTE_TAG,
    SUCCESS_COLUMNS,
    UI_MODE_HINT,
    VIEW_TAG,
    StoreError,
    configure,
    redact_credentials,
    view_state,
)

if TYPE_CHECKING:
    from hydra.core.utils import JobReturn

log = logging.getLogger(__name__)

TAG_FAILED_JOBS = "tmaze.failed_jobs"
TAG_EXPECTED_JOBS = "tmaze.sweep_jobs_expected"
PRUNED = "PRUNED"
"""A job's status when an Optuna search pruned its trial: it ended early, by design."""
SUCCEEDED = ("COMPLETED", PRUNED)
BLAS_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
WATCHDOG_PERIOD_S = 0.5
"""[s] how often a launcher worker checks that its launcher is alive."""
WORKER_GRACE_S = 4.0
"""[s] a worker whose launcher died gets this long to end its run before it exits."""
_WATCHDOG_THREAD = "tmaze-launcher-watchdog"


def pin_blas_threads(n: int) -> None:
    """Limit BLAS/OpenMP pools of this process to ``n`` threads (env for children + runtime).

    Environment variables only act on libraries loaded later (the launcher's workers);
    threadpoolctl also limits the pools already loaded in this process.
    """
    for var in BLAS_ENV_VARS:
        os.environ[var] = str(n)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=n)
    except ImportError:
        pass


def die_with_parent() -> None:
    """Start (once per process) a thread that SIGTERMs this process when its parent exits.

    A SIGKILLed joblib launcher leaves its loky workers running (for minutes, holding the
    store open); the worker notices it was re-parented and ends its run KILLED.
    """
    if any(t.name == _WATCHDOG_THREAD for t in threading.enumerate()):
        return
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCHDOG_PERIOD_S)
        os.kill(os.getpid(), signal.SIGTERM)  # a running job's run ends KILLED
        # a loky worker survives the job's exception and would wait minutes for more work
        time.sleep(WORKER_GRACE_S)
        os._exit(128 + signal.SIGTERM)

    threading.Thread(target=watch, name=_WATCHDOG_THREAD, daemon=True).start()


def _sweep_args(config: DictConfig) -> list[str]:
    """The sweep's overrides as the basic sweeper reads them (``${...}`` left as text)."""
    params = OmegaConf.select(config, "hydra.sweeper.params") or {}
    task = OmegaConf.to_container(config.hydra.overrides.task, resolve=False)
    return [f"{k}={v}" for k, v in params.items()] + [str(o) for o in task or []]


def sweep_jobs(config: DictConfig) -> list[list[str]] | None:
    """Every job's overrides, in the basic sweeper's order; None for another sweeper or a
    sweep syntax it cannot expand without the config loader."""
    if "BasicSweeper" not in str(OmegaConf.select(config, "hydra.sweeper._target_")):
        return None
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        overrides = OverridesParser.create().parse_overrides(_sweep_args(config))
        return [job for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]
    except Exception:
        return None


def sweep_plan(config: DictConfig) -> tuple[int | None, dict[str, list[str]]]:
    """Number of jobs the basic sweeper will launch, and the swept keys with their values.

    Returns ``(None, {...})`` when the number cannot be known (another sweeper, a sweep
    syntax that needs the config loader, such as ``glob``).
    """
    args = _sweep_args(config)
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        overrides = OverridesParser.create().parse_overrides(args)
        swept = {
            o.get_key_element(): list(o.sweep_string_iterator())
            for o in overrides
            if o.is_sweep_override() and o.is_discrete_sweep()
        }
        if "tmaze_optuna_sweeper" in str(OmegaConf.select(config, "hydra.sweeper._target_")):
            # a search's space as written: interval(0.5, 1.5), tag(log, ...), choice(...)
            swept = {
                o.get_key_element(): [str(o.input_line).partition("=")[2]]
                for o in overrides
                if o.is_sweep_override()
            }
        basic = "BasicSweeper" in str(OmegaConf.select(config, "hydra.sweeper._target_"))
        count = (
            sum(len(b) for b in BasicSweeper.split_arguments(overrides, None)) if basic else None
        )
    except Exception:  # an exotic override the basic parser cannot expand without the loader
        return None, {}
    return count, swept


def check_sweep_dir(config: DictConfig) -> None:
    """Exit with one line (before the parent run exists) when ``hydra.sweep.dir`` cannot be
    made and written: it is made and removed again here, as the sweeper makes it only after
    the parent run has opened."""
    from tmaze.app import _report_folder_error

    path = Path(str(OmegaConf.select(config, "hydra.sweep.dir") or "")).absolute()
    if not str(path) or path.is_dir():
        return
    made = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True)
        (path / ".tmaze-probe").write_text("")
    except OSError as err:
        code = _report_folder_error(err, multirun=True)
        _remove_made(made)
        sys.exit(code)
    (path / ".tmaze-probe").unlink()
    _remove_made(made)


def _remove_made(made: Sequence[Path]) -> None:
    for folder in made:  # deepest first
        with contextlib.suppress(OSError):
            folder.rmdir()


def refuse_bad_sweep(config: DictConfig) -> None:
    """Check every job of the multirun before any is launched; print one line per bad job and
    exit 2 if any fails (no sweep folder, no parent run, no job started).

    Runs in the launching process before the sweeper makes ``hydra.sweep.dir``.
    """
    from tmaze.app import check_sweep

    check_sweep_dir(config)
    if "tmaze_optuna_sweeper" in str(OmegaConf.select(config, "hydra.sweeper._target_")):
        from tmaze.search import search_problems  # the Optuna search: its own checks

        searched = search_problems(config)
        for line in searched:
            print(f"config error: {line}", file=sys.stderr, flush=True)
        if searched:
            sys.exit(2)
        return
    jobs = sweep_jobs(config)
    if not jobs:
        return
    problems = check_sweep(config, jobs)
    if not problems:
        return
    for line in problems:
        print(f"config error: {line}", file=sys.stderr)
    print(
        f"config error: multirun refused: {len(problems)} of {len(jobs)} jobs fail their checks "
        "(listed above); allowed: a sweep whose every job passes them -- no job was launched",
        file=sys.stderr,
        flush=True,
    )
    sys.exit(2)


class MLflowSweepCallback(Callback):
    """Hydra callback: one MLflow parent run per multirun, each job's stage run nested in it.

    ``on_multirun_start`` (launching process, before any worker) opens the store, ends runs
    of dead processes KILLED, opens the parent run and exports its id in
    :data:`~tmaze.tracking.runs.PARENT_RUN_ENV`. ``on_job_start`` (in the job's process)
    re-exports that id (launchers that do not inherit the environment get it through the
    pickled callback), records the job as started, and in a worker process pins BLAS threads
    and starts the launcher watchdog. ``on_job_end`` records the job's status, error and run.
    The parent is finalised by ``on_multirun_end`` or, because Hydra skips that hook when a
    job or the launcher fails, by an ``atexit`` hook; finalising is idempotent. It ends
    with the sweep's results (:mod:`tmaze.tracking.results`), each job's success being the
    metric its stage returns.

    Parameters
    ----------
    blas_threads : int or None
        Threads per worker for BLAS/OpenMP; None leaves them alone.
    """

    def __init__(self, blas_threads: int | None = 1) -> None:
        self.blas_threads = blas_threads
        self.parent_run_id: str | None = None
        self.tracking_uri: str | None = None
        self.expected_jobs: int | None = None
        self.swept: list[str] = []
        self.sweep_dir: str | None = None
        self.direction = "maximize"
        self._store: Any = None
        self._launcher_pid: int | None = None
        self._finalised = False
        self._best_text = ""
        self._interrupted = False
        self._previous_handlers: dict[int, Any] = {}

    # -- launching process ------------------------------------------------------------------

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        refuse_bad_sweep(config)
        tracking_cfg = config.get("tracking")
        if tracking_cfg is None or not tracking_cfg.enabled:
            return
        import mlflow

        if self.blas_threads:
            # Before the launcher starts workers, so they inherit the limits from the start.
            for var in BLAS_ENV_VARS:
                os.environ.setdefault(var, str(self.blas_threads))
        try:
            store = configure(tracking_cfg)
        except StoreError as err:
            print(f"tracking error: {err}", file=sys.stderr)
            sys.exit(2)
        assert store is not None
        if store.read_only:
            print(
                f"tracking error: {store.display_uri} is read-only; a sweep needs a writable store",
                file=sys.stderr,
            )
            sys.exit(2)
        reap_dead_runs(store.experiment_id)
        self._store = store
        self.tracking_uri = mlflow.get_tracking_uri()
        stage = str(config.get("stage", ""))
        overrides = [redact_credentials(o) for o in config.hydra.overrides.task]
        self.expected_jobs, swept = sweep_plan(config)
        self.swept = list(swept)
        self.sweep_dir = str(config.hydra.sweep.dir)
        self.direction = str(OmegaConf.select(config, "hydra.sweeper.direction") or "maximize")
        axes = ", ".join(f"{k} = {', '.join(v)}" for k, v in swept.items()) or "no swept keys"
        jobs = "an unknown number of" if self.expected_jobs is None else str(self.expected_jobs)
        note = f"sweep of the {stage} stage: {jobs} jobs over {axes}."
        if "tmaze_optuna_sweeper" in str(OmegaConf.select(config, "hydra.sweeper._target_")):
            n_trials = OmegaConf.select(config, "hydra.sweeper.n_trials")
            note = (
                f"Optuna search of the {stage} stage ({n_trials} trials in its study) over {axes}."
            )
        self.parent_run_id = _create_run(
            store.experiment_id,
            run_name(f"sweep {stage}", overrides),
            {
                TAG_KIND: "sweep",
                "tmaze.sweep_stage": stage,
                "tmaze.sweep_dir": str(config.hydra.sweep.dir),
                TAG_OVERRIDES: clip(" ".join(overrides), MAX_TAG_VALUE),
                TAG_EXPECTED_JOBS: "" if self.expected_jobs is None else str(self.expected_jobs),
                "tmaze.launcher": str(config.hydra.launcher.get("_target_", "")),
                NOTE_TAG: note,
                **base_tags(),
            },
            parent=None,
        )
        self._launcher_pid = os.getpid()
        params = {"hydra.overrides": clip(" ".join(overrides), MAX_PARAM_VALUE)}
        for override in overrides:
            parsed = parse_override(override)
            if parsed is not None and parsed[0] not in swept:
                params[parsed[0]] = clip(parsed[1], MAX_PARAM_VALUE)
        for key, values in swept.items():
            params[key] = clip(json.dumps(values), MAX_PARAM_VALUE)
        log_params(self.parent_run_id, {k[:MAX_KEY]: v for k, v in params.items()})
        os.environ[PARENT_RUN_ENV] = self.parent_run_id
        atexit.register(self._finalise)
        self._install_signal_handlers()
        log.info("MLflow sweep parent run %s (experiment %s)", self.parent_run_id, store.experiment)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        self._finalise()

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def on_sigint(signum: int, frame: Any) -> None:
            self._interrupted = True
            raise KeyboardInterrupt

        def on_sigterm(signum: int, frame: Any) -> None:
            self._interrupted = True
            raise Terminated(128 + signum)

        for sig, handler in ((signal.SIGINT, on_sigint), (signal.SIGTERM, on_sigterm)):
            self._previous_handlers[sig] = signal.signal(sig, handler)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, handler in self._previous_handlers.items():
            with contextlib.suppress(Exception):
                signal.signal(sig, handler)
        self._previous_handlers.clear()

    # -- job process ------------------------------------------------------------------------

    def _in_worker(self) -> bool:
        return self._launcher_pid is not None and os.getpid() != self._launcher_pid

    def _tag_parent(self, tags: Mapping[str, str]) -> None:
        import mlflow
        from mlflow.entities import RunTag
        from mlflow.tracking import MlflowClient

        if self.tracking_uri:
            mlflow.set_tracking_uri(self.tracking_uri)
        MlflowClient().log_batch(
            self.parent_run_id,  # type: ignore[arg-type]
            tags=[RunTag(k, clip(redact_credentials(v), MAX_TAG_VALUE)) for k, v in tags.items()],
        )

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        if self.parent_run_id is None:
            return
        os.environ[PARENT_RUN_ENV] = self.parent_run_id
        if self._in_worker():
            die_with_parent()
            if self.blas_threads:
                pin_blas_threads(self.blas_threads)
        num = OmegaConf.select(config, "hydra.job.num", default=0)
        overrides = " ".join(OmegaConf.select(config, "hydra.overrides.task", default=[]) or [])
        with contextlib.suppress(Exception):  # bookkeeping must not fail the job
            self._tag_parent({f"job.{num}.started": overrides})

    def on_job_end(self, config: DictConfig, job_return: JobReturn, **kwargs: Any) -> None:
        if self.parent_run_id is None:
            return
        from hydra.core.utils import JobStatus

        num = OmegaConf.select(config, "hydra.job.num", default=0)
        output_dir = OmegaConf.select(config, "hydra.runtime.output_dir", default=None)
        record = read_run_record(output_dir) if output_dir else {}
        tags = {
            "status": job_return.status.name,
            "overrides": " ".join(job_return.overrides or []),
            "run_id": str(record.get("run_id", "")),
            "reused": str(bool(record.get("reused", False))).lower(),
            "objective_metric": str(record.get("objective", "")),
        }
        value = job_return._return_value
        if job_return.status == JobStatus.FAILED and type(value).__name__ == "TrialPruned":
            tags["status"] = PRUNED  # an Optuna search stopped the trial early (tmaze.search)
            tags["error"] = str(value)
        elif job_return.status == JobStatus.FAILED:
            tags["error"] = f"{type(value).__name__}: {value}"
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            tags["return_value"] = repr(float(value))
        self._tag_parent({f"job.{num}.{k}": v for k, v in tags.items()})

    # -- finalising (launching process) ------------------------------------------------------

    def _finalise(self) -> None:
        if self._finalised or self.parent_run_id is None or os.getpid() != self._launcher_pid:
            return
        self._finalised = True
        self._restore_signal_handlers()
        with contextlib.suppress(ValueError):  # atexit: unregister is harmless when absent
            atexit.unregister(self._finalise)
        import mlflow
        from mlflow.tracking import MlflowClient

        if self.tracking_uri:
            mlflow.set_tracking_uri(self.tracking_uri)
        client = MlflowClient()
        parent = self.parent_run_id
        status = "KILLED" if self._interrupted else "FINISHED"
        jobs: list[dict[str, str]] = []
        reasons: list[str] = []
        try:
            run = client.get_run(parent)
            jobs = jobs_from_tags(run.data.tags)
            for child in client.search_runs(
                [run.info.experiment_id],
                filter_string=f"tags.`mlflow.parentRunId` = '{parent}' "
                "and attributes.status = 'RUNNING'",
            ):
                # a worker that died mid-job (its watchdog could not end the run)
                client.set_tag(child.info.run_id, TAG_KILLED_REASON, "its sweep ended first")
                client.set_terminated(child.info.run_id, "KILLED")
            expected = self.expected_jobs
            tagged = run.data.tags.get(TAG_EXPECTED_JOBS, "")
            if expected is None and tagged.isdigit():  # a sweeper that knows its count tags it
                expected = int(tagged)
            reasons = failure_reasons(jobs, expected)
            if reasons:
                client.set_tag(parent, TAG_FAILED_JOBS, clip("\n".join(reasons), MAX_TAG_VALUE))
                if status == "FINISHED":
                    status = "FAILED"
            rows = results.job_rows(client, jobs, self.swept)
            if rows:
                self._log_results(client, rows, run.data.tags)
                # the summary holds what the job.<n>.* tags said: 3+ tags a job would flood
                # the parent's tags (81 for 27 jobs)
                for key in run.data.tags:
                    if re.fullmatch(r"job\.\d+\.\w+", key):
                        client.delete_tag(parent, key)
            client.log_batch(parent, metrics=_count_metrics(jobs))
            self._save_view(client, run.info.experiment_id, rows)
            client.set_tag(
                parent, NOTE_TAG, _describe(run.data.tags.get(NOTE_TAG, ""), jobs, status, reasons)
            )
        except Exception:
            log.exception("could not summarise MLflow sweep run %s", parent)
            if status == "FINISHED":
                status = "FAILED"
        client.set_terminated(parent, status)
        os.environ.pop(PARENT_RUN_ENV, None)
        self._report(jobs, status, reasons)

    def _log_results(
        self, client: Any, rows: Sequence[Mapping[str, Any]], tags: Mapping[str, str]
    ) -> None:
        """The summary files and figures, in the sweep folder and on the parent run; the
        best job tagged (a search has tagged its study's best trial already: left as is)."""
        import pandas as pd

        parent = str(self.parent_run_id)
        table = [{**{k: v for k, v in r.items() if k != "metrics"}, **r["metrics"]} for r in rows]
        client.log_table(parent, pd.DataFrame(table), results.SUMMARY_JSON)
        with tempfile.TemporaryDirectory(prefix="tmaze-sweep-") as tmp:
            folder = Path(self.sweep_dir or tmp)
            if not folder.is_dir():  # the sweeper made no folder (no job was launched)
                folder = Path(tmp)
            files = results.write_summary(rows, folder)
            for name, plot in (
                (results.SUCCESS_PNG, results.success_plot),
                (results.HEATMAP_PNG, results.heatmap_plot),
            ):
                if plot(rows, folder / name):
                    files.append(folder / name)
            for path in files:
                client.log_artifact(parent, str(path))
        if "tmaze.best_trial" not in tags:
            best = results.best_tags(rows, self.direction)
            if best:
                self._tag_parent(best)
        self._best_text = results.best_text(rows, self.direction)
        if files:
            self._best_text += f"\nsummary: {files[0].parent / results.SUMMARY_MD}"

    def _save_view(
        self, client: Any, experiment_id: str, rows: Sequence[Mapping[str, Any]]
    ) -> None:
        """A runs-table view of the jobs' runs (reused ones too), swept keys beside success."""
        ids = [str(r["run_id"]) for r in rows if r.get("run_id")]
        if not ids or self.parent_run_id is None:
            return
        params: set[str] = set()
        with contextlib.suppress(Exception):  # group choices (env=A,B) are not params
            params = set(client.get_run(ids[0]).data.params)
        leaves = [f"params.`{k}`" for k in results.swept_keys(rows) if k in params]
        objectives = [f"metrics.`{r['objective']}`" for r in rows if r["objective"] in r["metrics"]]
        columns = [*dict.fromkeys([*CELL_COLUMNS, *leaves, *objectives[:1]]), *SUCCESS_COLUMNS]
        quoted = ", ".join(f"'{i}'" for i in ids)
        state = view_state(columns, f"attributes.run_id IN ({quoted})", "params.`hydra.overrides`")
        state = results.view_with_charts(state, rows, params)
        client.set_experiment_tag(experiment_id, VIEW_TAG + self.view_name, state)

    @property
    def view_name(self) -> str:
        """The saved view of this sweep's jobs in the UI (``viewStateShareKey``)."""
        return f"sweep-{(self.parent_run_id or '')[:8]}"

    def _report(
        self, jobs: Sequence[Mapping[str, str]], status: str, reasons: Sequence[str]
    ) -> None:
        store = self._store
        lines = [
            f"sweep: {len(jobs)} jobs reported, "
            f"{sum(j.get('status') not in SUCCEEDED for j in jobs)} failed, "
            f"{sum(j.get('reused') == 'true' for j in jobs)} reused; parent run "
            f"{self.parent_run_id} ended {status}",
            *(f"  {r}" for r in reasons),
        ]
        if self._best_text:
            lines.append(self._best_text)
        if store is not None:
            lines.append(f"MLflow store: {store.display_uri} (experiment {store.experiment})")
            lines.append(f"open: {store.ui_command()}  ->  {store.view_url(self.view_name)}")
            # the saved view's charts (parallel coordinates, scatters) open in chart mode
            lines.append(f"charts: {store.view_url(self.view_name)}&compareRunsMode=CHART")
            lines.append(f"UI mode: {UI_MODE_HINT}")
        print("\n".join(lines), flush=True)


def _describe(
    header: str, jobs: Sequence[Mapping[str, str]], status: str, reasons: Sequence[str]
) -> str:
    ok = sum(j.get("status") == "COMPLETED" for j in jobs)
    text = f"{header} {ok} of {len(jobs)} reported jobs succeeded; ended {status}."
    if reasons:
        text += " " + "; ".join(reasons[:5])
    return text


def jobs_from_tags(tags: Mapping[str, str]) -> list[dict[str, str]]:
    """The ``job.<n>.<field>`` tags of a sweep parent as one dict per job, by job number."""
    jobs: dict[int, dict[str, str]] = {}
    for key, value in tags.items():
        match = re.fullmatch(r"job\.(\d+)\.(\w+)", key)
        if match:
            num = int(match.group(1))
            jobs.setdefault(num, {"num": str(num)})[match.group(2)] = value
    return [jobs[n] for n in sorted(jobs)]


def failure_reasons(jobs: Sequence[Mapping[str, str]], expected: int | None) -> list[str]:
    """Why a sweep did not succeed, one line per failed, killed or missing job ([] if it did)."""
    reasons = []
    for job in jobs:
        if "status" not in job:
            reasons.append(
                f"{job['num']}: {job.get('started', '')} -> killed: its process ended without "
                f"reporting"
            )
        elif job["status"] not in SUCCEEDED:
            reasons.append(f"{job['num']}: {job.get('overrides', '')} -> {job.get('error', '')}")
    if expected is not None and len(jobs) < expected:
        reasons.append(
            f"{expected - len(jobs)} of {expected} jobs never started (the launcher failed or "
            f"was killed)"
        )
    elif expected is None and not jobs:
        reasons.append("no job reported (the launcher failed or was killed)")
    return reasons


def _count_metrics(jobs: Sequence[Mapping[str, str]]) -> list[Any]:
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    counts = {
        "sweep_jobs": len(jobs),
        "sweep_jobs_failed": sum(j.get("status") not in SUCCEEDED for j in jobs),
        "sweep_jobs_reused": sum(j.get("reused") == "true" for j in jobs),
    }
    return [Metric(k, float(v), now, 0) for k, v in counts.items()]
