"""Run lifecycle: one MLflow run per stage execution, nested cell runs, reuse, faults.

:func:`stage_run` is the context manager every stage runs in. On enter it validates the
config, opens the store, marks runs of dead processes KILLED, resolves the products the stage
consumes, and either yields the FINISHED run it can reuse or verifies the inputs (before any
run exists, so a bad input leaves nothing behind) and starts a new run. On exit the run ends
FINISHED, FAILED (exception tags + ``error/traceback.txt``) or KILLED (Ctrl-C, SIGTERM).

Every run records the host, pid and pid start time of its process; a RUNNING run whose
process on this host is gone (SIGKILL, power loss) is ended KILLED by the next start in the
same experiment (:func:`reap_dead_runs`). The output folder gets ``mlflow_run.json`` saying
which run holds its results, so a reused run's folder points at (and holds copies of) the
reused outputs, and the sweep callback learns each job's run without shared state.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tmaze.tracking.names import run_name
from tmaze.tracking.provenance import (
    MAX_KEY,
    MAX_PARAM_VALUE,
    MAX_TAG_VALUE,
    PRODUCTS,
    TAG_CONFIG_HASH,
    TAG_EXPERIMENT,
    TAG_HMAC,
    TAG_INPUT,
    TAG_INPUT_RUN,
    TAG_KIND,
    TAG_OVERRIDES,
    TAG_PRODUCT,
    TAG_SHA256,
    TAG_STAGE,
    Upstream,
    base_tags,
    clip,
    config_hash,
    covered_params,
    current_user,
    download_artifact,
    fetch,
    find_runs,
    flatten_config,
    hydra_overrides,
    identity,
    lineage_dataset,
    metric_key,
    product_hash,
    product_signature,
    resolve_inputs,
    run_origin,
    signing_key,
    user_code_tags,
)
from tmaze.tracking.records import DETAIL_TABLE, detail_row, headline_params, split_metrics
from tmaze.tracking.store import NOTE_TAG, Store, StoreError, configure, redact_credentials

log = logging.getLogger(__name__)

PARENT_RUN_ENV = "TMAZE_MLFLOW_PARENT_RUN_ID"
"""Environment variable holding the sweep parent run id; inherited by launcher workers."""

RUN_RECORD = "mlflow_run.json"
"""File in a stage's output folder naming the MLflow run that holds its results."""

TAG_EXC_TYPE = "tmaze.exception.type"
TAG_EXC_MESSAGE = "tmaze.exception.message"
TAG_HOST = "tmaze.host"
TAG_PID = "tmaze.pid"
TAG_PID_START = "tmaze.pid_start"
TAG_KILLED_REASON = "tmaze.killed_reason"
TRACEBACK_ARTIFACT = "error/traceback.txt"

PARAMS_PER_BATCH = 100
METRICS_PER_BATCH = 1000

Loader = Callable[[Path, "str | None", DictConfig, str], Any]
"""``loader(folder, expected_sha256, cfg, source) -> value``: verifies and reads a product."""


# --------------------------------------------------------------------------------------------
# Processes


def _pid_start(pid: int) -> str:
    """Start time of process ``pid`` [clock ticks since boot] ("" where /proc is missing)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rpartition(")")[2].split()[19]  # field 22; the command name may hold spaces


def process_tags() -> dict[str, str]:
    """Host, pid and pid start time of this process, as run tags."""
    pid = os.getpid()
    return {TAG_HOST: socket.gethostname(), TAG_PID: str(pid), TAG_PID_START: _pid_start(pid)}


def _alive(pid: int, start: str) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process of that pid exists
        pass
    return not start or _pid_start(pid) in ("", start)  # same pid, other process: gone


def reap_dead_runs(experiment_id: str) -> list[str]:
    """End KILLED every RUNNING run of the experiment whose process on this host is gone.

    Returns
    -------
    list of str
        The run ids ended.
    """
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    host = socket.gethostname()
    ended = []
    for run in find_runs([experiment_id], {TAG_HOST: host}, max_results=1000, status="RUNNING"):
        tags = run.data.tags
        try:
            pid = int(tags.get(TAG_PID, ""))
        except ValueError:
            continue
        if _alive(pid, tags.get(TAG_PID_START, "")):
            continue
        reason = f"process {pid} on {host} ended without closing the run (found at a later start)"
        with contextlib.suppress(Exception):
            client.set_tag(run.info.run_id, TAG_KILLED_REASON, reason)
            client.set_terminated(run.info.run_id, "KILLED")
            ended.append(run.info.run_id)
            log.warning("run %s was left RUNNING by a dead process: ended KILLED", run.info.run_id)
    return ended


# --------------------------------------------------------------------------------------------
# Run lifecycle helpers


class Terminated(SystemExit):
    """Raised by the SIGTERM handler so the run is ended KILLED on the way out."""


def exit_status(exc: BaseException | None) -> str:
    """MLflow run status for a block that ended with ``exc`` (None: normally)."""
    if exc is None:
        return "FINISHED"
    if isinstance(exc, (KeyboardInterrupt, Terminated)):
        return "KILLED"
    if type(exc).__name__ == "TrialPruned":  # an Optuna search stopped it early, by design
        return "KILLED"
    if isinstance(exc, SystemExit) and exc.code in (0, None):
        return "FINISHED"
    return "FAILED"


def _record_exception(run_id: str, exc: BaseException) -> None:
    """Tag the exception and log its traceback; never raises (the original error matters)."""
    from mlflow.tracking import MlflowClient

    try:
        client = MlflowClient()
        client.set_tag(run_id, TAG_EXC_TYPE, type(exc).__name__)
        client.set_tag(run_id, TAG_EXC_MESSAGE, clip(str(exc), MAX_TAG_VALUE))
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        client.log_text(run_id, text, TRACEBACK_ARTIFACT)
    except Exception:
        log.exception("could not record the exception on MLflow run %s", run_id)


def _end_run(run_id: str, status: str) -> None:
    from mlflow.tracking import MlflowClient

    try:
        MlflowClient().set_terminated(run_id, status)
    except Exception:
        log.exception("could not end MLflow run %s as %s", run_id, status)


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """While active, SIGTERM raises :class:`Terminated` so open runs end KILLED, then exit."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be installed from the main thread
        return

    def handler(signum: int, frame: Any) -> None:
        raise Terminated(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _run_scope(run_id: str, on_exit: Callable[[str], None] | None = None) -> Iterator[None]:
    """End ``run_id`` FINISHED / FAILED (exception recorded) / KILLED and re-raise."""
    try:
        yield
    except BaseException as exc:
        status = exit_status(exc)
        if status == "FAILED":
            _record_exception(run_id, exc)
        elif status == "KILLED":
            with contextlib.suppress(Exception):
                from mlflow.tracking import MlflowClient

                MlflowClient().set_tag(run_id, TAG_EXC_TYPE, type(exc).__name__)
        _end_run(run_id, status)
        if on_exit is not None:
            on_exit(status)
        raise
    else:
        _end_run(run_id, "FINISHED")
        if on_exit is not None:
            on_exit("FINISHED")


def log_params(run_id: str, params: Mapping[str, str]) -> None:
    """Log params in batches of 100 (MLflow's limit per call)."""
    from mlflow.entities import Param
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    items = [Param(k, v) for k, v in params.items()]
    for i in range(0, len(items), PARAMS_PER_BATCH):
        client.log_batch(run_id, params=items[i : i + PARAMS_PER_BATCH])


def _run_exists(run_id: str) -> bool:
    from mlflow.tracking import MlflowClient

    try:
        MlflowClient().get_run(run_id)
    except Exception:
        return False
    return True


def _create_run(experiment_id: str, name: str, tags: Mapping[str, str], parent: str | None) -> str:
    """A new RUNNING run with MLflow's context tags (user, source, git) and ours."""
    from mlflow.tracking import MlflowClient
    from mlflow.tracking.context.registry import resolve_tags

    all_tags = resolve_tags({**tags, **process_tags()})
    if parent is not None:
        all_tags["mlflow.parentRunId"] = parent
    run = MlflowClient().create_run(experiment_id, tags=all_tags, run_name=clip(name, MAX_KEY))
    return run.info.run_id


def _redacted_copy(folder: Path, dst: Path) -> Path:
    """Copy of a folder of text files (``.hydra/``) with credentials masked."""
    dst.mkdir(parents=True, exist_ok=True)
    for path in folder.iterdir():
        if path.is_file():
            (dst / path.name).write_text(redact_credentials(path.read_text()))
    return dst


# --------------------------------------------------------------------------------------------
# StageRun


@dataclass
class StageRun:
    """Handle on one stage's (or cell's) MLflow run, yielded by :func:`stage_run`.

    Attributes
    ----------
    run_id : str or None
        The MLflow run id; None when tracking is disabled.
    reused : bool
        True when a FINISHED run with the same config hash and code version was found: the
        stage should not recompute, and ``run_id`` is that earlier run (read with
        :meth:`metrics` / :meth:`artifact_path`; logging methods do nothing).
    store : Store or None
        Where the run is.
    inputs : dict
        The consumed products as their loaders returned them (None: none found), by name.
    upstream : dict
        Where each consumed product came from (:class:`~tmaze.tracking.provenance.Upstream`).
    cells : list of DictConfig or None
        The cell configs a multi-cell run covers (its params list their axes).
    origin : str
        For a reused run: which run it is, its experiment, start time and user
        (:func:`~tmaze.tracking.provenance.run_origin`).
    objective : str
        The metric the stage returns (``success_mean``), recorded in ``mlflow_run.json`` for
        the sweep summary; empty when not given.
    """

    run_id: str | None
    reused: bool = False
    store: Store | None = None
    inputs: dict[str, Any] = field(default_factory=dict)
    upstream: dict[str, Upstream | None] = field(default_factory=dict)
    cells: list[DictConfig] | None = None
    origin: str = ""
    objective: str = ""
    _live: bool = field(default=False, repr=False)
    # the last step a logged model's metrics took on this run, by key (log_controllers)
    _model_steps: dict[str, int] = field(default_factory=dict, repr=False)

    @property
    def experiment_id(self) -> str | None:
        return None if self.store is None else self.store.experiment_id

    def _writable(self, what: str) -> bool:
        if self._live:
            return True
        if self.reused:
            log.warning("%s ignored: run %s is reused, not recomputed", what, self.run_id)
        return False

    def log_metrics(
        self, metrics: Mapping[str, float], step: int | None = None, model_id: str | None = None
    ) -> None:
        """Log scalar metrics (keys sanitised to MLflow's rules; batched by 1000).

        Parameters
        ----------
        metrics : mapping of str to float
        step : int, optional
            Step of the metric history. Default 0, except for a key a logged controller set
            of this run has metrics of (one per reservoir, step = reservoir index, which
            MLflow records on the run too): one step past its last reservoir, because the
            run's value of a metric is the one of the highest step.
        model_id : str, optional
            Link the metrics to this logged model (they show on the model's page).
        """
        if not self._writable("log_metrics"):
            return
        from mlflow.entities import Metric
        from mlflow.tracking import MlflowClient

        now = int(time.time() * 1000)
        items = [
            Metric(
                metric_key(k),
                float(v),
                now,
                self._model_steps.get(metric_key(k), -1) + 1 if step is None else step,
                model_id=model_id,
                run_id=self.run_id,
            )
            for k, v in metrics.items()
        ]
        client = MlflowClient()
        for i in range(0, len(items), METRICS_PER_BATCH):
            client.log_batch(self.run_id, metrics=items[i : i + METRICS_PER_BATCH])

    def log_results(self, metrics: Mapping[str, float]) -> None:
        """Log a cell's (or a dataset's) numbers: the headline ones as metrics, every other
        one (per-side intervals, ``difficulty.*``, ``demos.*``) in the run's one table
        artifact ``difficulty.json`` under the same keys (:mod:`tmaze.tracking.records`).
        Call it once per run: a second call replaces the table."""
        if not self._writable("log_results"):
            return
        headline, detail = split_metrics(metrics)
        self.log_metrics(headline)
        rows = detail_row(detail)
        if rows:
            self.log_table(rows, DETAIL_TABLE)

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log extra params (nested mappings flattened to dotted keys)."""
        if self._writable("log_params"):
            log_params(self.run_id, flatten_config(dict(params)))  # type: ignore[arg-type]

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified, credentials masked, clipped to 8000 characters)."""
        if not self._writable("set_tags"):
            return
        from mlflow.entities import RunTag
        from mlflow.tracking import MlflowClient

        items = [
            RunTag(k, clip(redact_credentials(str(v)), MAX_TAG_VALUE)) for k, v in tags.items()
        ]
        for i in range(0, len(items), PARAMS_PER_BATCH):
            MlflowClient().log_batch(self.run_id, tags=items[i : i + PARAMS_PER_BATCH])

    def describe(self, text: str) -> None:
        """Set the run's description (shown on its page in the UI)."""
        self.set_tags({NOTE_TAG: text})

    def log_artifacts(self, path: Path | str, artifact_path: str | None = None) -> None:
        """Log a file or a directory's contents under ``artifact_path`` of the run."""
        if not self._writable("log_artifacts"):
            return
        from mlflow.tracking import MlflowClient

        path = Path(path)
        if path.is_dir():
            MlflowClient().log_artifacts(self.run_id, str(path), artifact_path)
        else:
            MlflowClient().log_artifact(self.run_id, str(path), artifact_path)

    def log_table(self, rows: Sequence[Mapping[str, Any]], artifact_file: str) -> None:
        """Log rows as an MLflow table (comparable across runs in the UI's Evaluation view).

        Parameters
        ----------
        rows : sequence of mapping
            One dict per row; keys become columns.
        artifact_file : str
            Run-relative ``.json`` path, e.g. ``"tables/success.json"``.
        """
        if not self._writable("log_table"):
            return
        import pandas as pd
        from mlflow.tracking import MlflowClient

        if not artifact_file.endswith(".json"):
            artifact_file += ".json"
        MlflowClient().log_table(self.run_id, pd.DataFrame(list(rows)), artifact_file)

    def log_product(self, name: str, folder: Path, sha256: str) -> None:
        """Log a product folder as artifact ``name`` with its manifest digest as tag
        ``tmaze.sha256.<name>`` (what consumers verify it against), and as a dataset of
        the run in context ``produced`` (the UI's Dataset column).

        Parameters
        ----------
        name : str
            A key of :data:`~tmaze.tracking.provenance.PRODUCTS`.
        folder : Path
        sha256 : str
            Digest of the folder's ``manifest.json`` (what the writer returned).
        """
        if not self._writable("log_product"):
            return
        tags = {TAG_SHA256 + name: sha256}
        key = signing_key(self.store.sign_key_env if self.store is not None else None)
        product_tag = self.tags().get(TAG_PRODUCT + name) if key is not None else None
        if key is not None and product_tag:
            tags[TAG_HMAC + name] = product_signature(key, name, product_tag, sha256)
        self.set_tags(tags)
        self.log_artifacts(folder, name)
        self.log_datasets([(lineage_dataset(name, Path(folder), self.run_id), "produced")])

    def log_datasets(self, datasets: Sequence[tuple[Any, str]]) -> None:
        """Record MLflow datasets as inputs of the run, each with its context tag."""
        if not self._writable("log_datasets"):
            return
        from mlflow.entities import DatasetInput, InputTag
        from mlflow.tracking import MlflowClient
        from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

        MlflowClient().log_inputs(
            self.run_id,
            datasets=[
                DatasetInput(ds._to_mlflow_entity(), [InputTag(MLFLOW_DATASET_CONTEXT, ctx)])
                for ds, ctx in datasets
            ],
        )

    def log_controllers(self, cfg: DictConfig, trained: Sequence[Any]) -> Any:
        """Log the trained controller set of ``cfg`` (one (env, sensors) pair) as one MLflow
        model of this run.

        See :mod:`tmaze.tracking.models`; with ``tracking.register: true`` it is also
        registered. Log it before the run's own training metrics: the model's metrics (step
        = reservoir index) are recorded on the run too, and :meth:`log_metrics` then writes
        the run's own one step further, so they stay the run's values.

        Returns
        -------
        tmaze.tracking.models.LoggedControllers or None
            None when nothing is logged (tracking off, a reused run).
        """
        if not self._writable("log_controllers"):
            return None
        from tmaze.tracking.models import log_controllers

        assert self.store is not None and self.run_id is not None
        register = bool(OmegaConf.select(cfg, "tracking.register", default=False))
        logged = log_controllers(
            self.run_id, self.store.experiment_id, cfg, trained, register, self.store.experiment
        )
        for key in trained[0].metrics:
            self._model_steps[key] = max(self._model_steps.get(key, 0), len(trained) - 1)
        return logged

    def log_made_inputs(
        self, cfg: DictConfig, models: Sequence[Any] = (), link_models: bool = True
    ) -> None:
        """Record what a run made for itself and used as its inputs (the UI's Dataset
        column): the demonstrations and controllers of ``cfg``'s (env, sensors) pair, made
        in this process rather than read from a demonstrate or train run, and the logged
        models that hold those controllers.

        Parameters
        ----------
        cfg : DictConfig
            The cell's composed config.
        models : sequence of tmaze.tracking.models.LoggedControllers
            The logged controller sets the run used (none: not logged, e.g. from the cache).
        link_models : bool, default True
            Also record ``models`` as the run's model inputs (False for the run that logged
            them as its outputs: the paper run; its cells test them).

        The datasets are :func:`~tmaze.tracking.provenance.made_dataset`s: named as the
        chain's (``demos-A-s7``, contexts ``training`` and ``evaluation``), with the product
        hash of what determines them as digest -- equal for equal configs, the identity a
        train or evaluate run looks products up by.
        """
        if not self._writable("log_made_inputs"):
            return
        from tmaze.tracking.provenance import CONTROLLERS, DEMOS, made_dataset

        datasets = [
            (made_dataset(cfg, DEMOS, self.run_id), DEMOS.used_for),
            (made_dataset(cfg, CONTROLLERS, self.run_id, models), CONTROLLERS.used_for),
        ]
        self.log_datasets(datasets)
        if link_models:
            self.log_model_inputs([m.model_id for m in models])

    def log_model_inputs(self, model_ids: Sequence[str]) -> None:
        """Record logged models as inputs of the run (e.g. the controllers a cell tested)."""
        if not self._writable("log_model_inputs") or not model_ids:
            return
        from mlflow.entities import LoggedModelInput
        from mlflow.tracking import MlflowClient

        MlflowClient().log_inputs(self.run_id, models=[LoggedModelInput(m) for m in model_ids])

    def metrics(self) -> dict[str, float]:
        """The run's latest metric values (also of a reused run)."""
        if self.run_id is None:
            return {}
        from mlflow.tracking import MlflowClient

        return dict(MlflowClient().get_run(self.run_id).data.metrics)

    def params(self) -> dict[str, str]:
        """The run's params."""
        if self.run_id is None:
            return {}
        from mlflow.tracking import MlflowClient

        return dict(MlflowClient().get_run(self.run_id).data.params)

    def tags(self) -> dict[str, str]:
        """The run's tags."""
        if self.run_id is None:
            return {}
        from mlflow.tracking import MlflowClient

        return dict(MlflowClient().get_run(self.run_id).data.tags)

    def artifact_path(self, rel: str, dst: Path | str | None = None) -> Path:
        """Local path of the run's artifact ``rel`` (downloaded into ``dst`` or a temp dir)."""
        if self.run_id is None:
            raise RuntimeError("tracking is disabled: this run has no artifacts")
        return download_artifact(self.run_id, rel, dst)

    @contextlib.contextmanager
    def nested(
        self, name: str, cfg: DictConfig | Mapping[str, Any], description: str = ""
    ) -> Iterator[StageRun]:
        """A child run of this run, e.g. one table cell of the ``paper`` stage.

        The child carries its headline params (:func:`~tmaze.tracking.records.headline_params`:
        what the cell is and every overridden key, under the same keys as an evaluate run of
        that cell, so the two compare column by column) and its whole config as
        ``config.yaml``. It ends FINISHED / FAILED / KILLED like the stage run and is never
        reused.

        Parameters
        ----------
        name : str
            Run name, e.g. ``"A sensors7 noise0.01"``.
        cfg : DictConfig or mapping
            The cell's composed config (or any params, nested mappings flattened).
        description : str
            The child's description.
        """
        if not self._live:
            yield StageRun(None, store=self.store)
            return
        parent = self.tags()
        tags = {
            TAG_KIND: "cell",
            "tmaze.parent_stage": parent.get(TAG_STAGE, ""),
            **base_tags(),
        }
        if isinstance(cfg, DictConfig):
            tags[TAG_CONFIG_HASH] = config_hash(cfg)
            tags.update(user_code_tags(cfg))
        if description:
            tags[NOTE_TAG] = description
        assert self.store is not None
        run_id = _create_run(self.store.experiment_id, name, tags, parent=self.run_id)
        child = StageRun(run_id, store=self.store, _live=True)
        with _run_scope(run_id):
            # the columns that say what the cell is; config.yaml holds the whole config
            overrides = hydra_overrides()
            params = headline_params(flatten_config(cfg), overrides)
            if overrides:
                params["hydra.overrides"] = clip(" ".join(overrides), MAX_PARAM_VALUE)
            log_params(run_id, params)
            if isinstance(cfg, DictConfig):
                from mlflow.tracking import MlflowClient

                text = redact_credentials(OmegaConf.to_yaml(cfg, resolve=True))
                MlflowClient().log_text(run_id, text, "config.yaml")
            yield child


# --------------------------------------------------------------------------------------------
# stage_run


def _hydra_dir(output_dir: Path | None) -> Path | None:
    if output_dir is None:
        return None
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized() and HydraConfig.get().output_subdir is not None:
            path = Path(output_dir) / str(HydraConfig.get().output_subdir)
            return path if path.is_dir() else None
    except Exception:
        pass
    path = Path(output_dir) / ".hydra"
    return path if path.is_dir() else None


def write_run_record(output_dir: Path | None, run: StageRun, stage: str, status: str) -> None:
    """Write ``mlflow_run.json`` into the output folder: which run holds its results."""
    if output_dir is None or run.run_id is None or run.store is None:
        return
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    record = {
        "stage": stage,
        "run_id": run.run_id,
        "status": status,
        "reused": run.reused,
        "experiment": run.store.experiment,
        "experiment_id": run.store.experiment_id,
        "tracking_uri": run.store.display_uri,
        "ui": run.store.ui_command(),
        "url": run.store.run_url(run.run_id),
    }
    if run.origin:
        record["origin"] = run.origin
    if run.objective:
        record["objective"] = run.objective
    inputs = {n: u.origin for n, u in run.upstream.items() if u is not None and u.origin}
    if inputs:
        record["inputs"] = inputs
    (output_dir / RUN_RECORD).write_text(json.dumps(record, indent=2) + "\n")


def read_run_record(output_dir: Path | str) -> dict[str, Any]:
    """The ``mlflow_run.json`` of an output folder ({} when there is none)."""
    path = Path(output_dir) / RUN_RECORD
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    return record if isinstance(record, dict) else {}


def _restore(run_id: str, names: Sequence[str], output_dir: Path | None) -> None:
    """Copy a reused run's result files into the new output folder."""
    if output_dir is None:
        return
    for name in names:
        try:
            download_artifact(run_id, name, output_dir)
        except Exception as err:  # an older run may lack a file; the record still points at it
            log.warning("reused run %s: could not copy %s (%s)", run_id, name, err)


@contextlib.contextmanager
def stage_run(
    cfg: DictConfig,
    stage: str,
    output_dir: Path | str | None,
    consumes: Mapping[str, Loader] | None = None,
    produces: str | None = None,
    covers: Sequence[DictConfig] | None = None,
    results: Sequence[str] = (),
    description: str = "",
    objective: str = "",
) -> Iterator[StageRun]:
    """One MLflow run for one stage execution, or the finished run it reuses.

    On enter: the config is validated and the store opened (a bad config or store fails
    before any run exists); RUNNING runs of dead processes are ended KILLED; the consumed
    products are resolved. Unless ``cfg.force``, a FINISHED stage run of the experiment with
    the same stage, config hash (including the consumed products' identities) and code
    version is yielded with ``reused=True`` and its ``results`` are copied into the output
    folder. Otherwise the consumed products are fetched and verified by their loaders (a
    truncated, swapped or mismatched product fails here, still before any run exists) and a
    run starts, nested under the sweep parent (:data:`PARENT_RUN_ENV`) or an active run of
    this process, with every config leaf as a param (for a run that ``covers`` several cells,
    each leaf where the cells differ as the list of their values), the Hydra overrides as
    param ``hydra.overrides``, the tags (stage, code version, config hash, product hash,
    input identities, package versions, host and pid) and the artifacts ``config.yaml`` and
    ``.hydra/`` (credentials masked), and the consumed products as its input datasets.

    On exit: FINISHED; on an exception FAILED with tags ``tmaze.exception.type`` /
    ``.message`` and the artifact ``error/traceback.txt``, then re-raised; on
    ``KeyboardInterrupt`` or SIGTERM KILLED (SIGTERM then exits with status 143).

    Parameters
    ----------
    cfg : DictConfig
        The composed config (``cfg.tracking`` says where; ``cfg.force`` disables reuse).
    stage : str
        Stage name (``demonstrate``, ``train``, ``evaluate``, ``paper``).
    output_dir : Path or str or None
        The Hydra job's output directory (``HydraConfig.get().runtime.output_dir``).
    consumes : mapping of product name to loader, optional
        Products the stage reads; each loader verifies and reads a fetched folder.
    produces : str, optional
        The product the stage writes (its hash is tagged for later look-ups).
    covers : sequence of DictConfig, optional
        The cells of a multi-cell run.
    results : sequence of str
        Artifacts a reused run copies into the new output folder.
    description : str
        The run's description at start (update it with :meth:`StageRun.describe`).
    objective : str
        The metric the stage returns, written to ``mlflow_run.json`` (the sweep summary's
        success column and its interval, ``<objective>_ci_low`` / ``_ci_high``).

    Yields
    ------
    StageRun
        With ``run_id=None`` when ``cfg.tracking.enabled`` is false.

    Raises
    ------
    tmaze.config.ConfigError, StoreError, tmaze.products.ProductError
        Before any run is created.
    """
    from tmaze.config import validate

    validate(cfg)
    consumes = dict(consumes or {})
    output = Path(output_dir) if output_dir is not None else None
    store = configure(cfg.tracking) if cfg.get("tracking") is not None else None
    if store is not None and not store.read_only:
        reap_dead_runs(store.experiment_id)
    upstream = resolve_inputs(cfg, list(consumes), store.experiment_id if store else None)
    for name, found_input in upstream.items():
        if found_input is not None and found_input.origin:
            log.info("inputs.%s: %s", name, found_input.origin)
    identities = {name: identity(u) for name, u in upstream.items()}
    digest = config_hash(cfg, extra=identities or None)
    tags_base = {**base_tags(), **user_code_tags(cfg)}  # the code of the model's own nodes
    cells = list(covers) if covers is not None else None

    if store is not None and not cfg.get("force", False):
        found = find_runs(
            [store.experiment_id],
            {
                TAG_KIND: "stage",
                TAG_STAGE: stage,
                TAG_CONFIG_HASH: digest,
                "tmaze.code_version": tags_base["tmaze.code_version"],
            },
            user=current_user(),  # only the current user's runs are reused unasked
        )
        if found:
            run_id = found[0].info.run_id
            origin = run_origin(found[0], "the finished run of this config, yours")
            log.info("stage %s: reusing %s (force=true recomputes)", stage, origin)
            handle = StageRun(
                run_id,
                reused=True,
                store=store,
                upstream=upstream,
                cells=cells,
                origin=origin,
                objective=objective,
            )
            _restore(run_id, results, output)
            write_run_record(output, handle, stage, "FINISHED")
            yield handle
            return
    if store is not None and store.read_only:
        raise StoreError(
            f"{store.display_uri} is read-only and holds no finished {stage} run of this config "
            f"to reuse; use a writable store or tracking=off"
        )

    with tempfile.TemporaryDirectory(prefix="tmaze-inputs-") as tmp:
        inputs: dict[str, Any] = {}
        for name, loader in consumes.items():
            found_input = upstream[name]
            if found_input is None:
                inputs[name] = None
                continue
            found_input = fetch(found_input, Path(tmp))
            upstream[name] = found_input
            inputs[name] = loader(
                found_input.path, found_input.expected_sha256, cfg, found_input.source
            )
        if store is None:
            yield StageRun(None, inputs=inputs, upstream=upstream, cells=cells)
            return
        yield from _started(
            cfg,
            stage,
            output,
            store,
            digest,
            tags_base,
            inputs,
            upstream,
            produces,
            cells,
            description,
            objective,
        )


def _started(
    cfg: DictConfig,
    stage: str,
    output: Path | None,
    store: Store,
    digest: str,
    tags_base: Mapping[str, str],
    inputs: dict[str, Any],
    upstream: dict[str, Upstream | None],
    produces: str | None,
    cells: list[DictConfig] | None,
    description: str,
    objective: str = "",
) -> Iterator[StageRun]:
    import mlflow
    from mlflow.tracking import MlflowClient

    overrides = hydra_overrides()
    experiment = cfg.get("experiment")
    tags: dict[str, str] = {
        TAG_KIND: "stage",
        TAG_STAGE: stage,
        TAG_CONFIG_HASH: digest,
        **tags_base,
        **{TAG_INPUT + name: identity(u) for name, u in upstream.items()},
        **{
            TAG_INPUT_RUN + name: clip(redact_credentials(u.origin), MAX_TAG_VALUE)
            for name, u in upstream.items()
            if u is not None and u.origin
        },
    }
    if produces is not None:
        product = PRODUCTS[produces]
        tags[TAG_PRODUCT + produces] = product_hash(cfg, product, upstream)
    if isinstance(experiment, str):
        tags[TAG_EXPERIMENT] = experiment
    if overrides:
        tags[TAG_OVERRIDES] = clip(" ".join(overrides), MAX_TAG_VALUE)
    if description:
        tags[NOTE_TAG] = description
    parent = None
    active = mlflow.active_run()
    if active is not None:
        parent = active.info.run_id
    elif os.environ.get(PARENT_RUN_ENV):
        parent = os.environ[PARENT_RUN_ENV]
        if not _run_exists(parent):
            log.warning("%s=%s is not a run of this store; not nesting", PARENT_RUN_ENV, parent)
            parent = None
    try:
        run_id = _create_run(store.experiment_id, run_name(stage, overrides), tags, parent)
    except Exception as err:  # e.g. a SQLite store locked beyond MLflow's busy timeout
        root: BaseException = err  # MLflow wraps SQLAlchemy wraps sqlite3: say the driver's
        while root.__cause__ is not None or root.__context__ is not None:
            root = root.__cause__ or root.__context__  # type: ignore[assignment]
        reason = (str(root).strip().splitlines() or [type(root).__name__])[0]
        raise StoreError(
            f"{store.display_uri}: cannot create the stage's run ({clip(reason, 200)}); "
            "nothing was started -- try again once the store is free, or use tracking=off"
        ) from err
    handle = StageRun(
        run_id,
        store=store,
        inputs=inputs,
        upstream=upstream,
        cells=cells,
        objective=objective,
        _live=True,
    )
    write_run_record(output, handle, stage, "RUNNING")

    def on_exit(status: str) -> None:
        write_run_record(output, replace(handle, _live=False), stage, status)

    with sigterm_raises(), _run_scope(run_id, on_exit):
        params = covered_params(cells) if cells else flatten_config(cfg)
        if overrides is not None:
            params["hydra.overrides"] = clip(" ".join(overrides), MAX_PARAM_VALUE)
        log_params(run_id, params)
        client = MlflowClient()
        client.log_text(
            run_id, redact_credentials(OmegaConf.to_yaml(cfg, resolve=True)), "config.yaml"
        )
        hydra_dir = _hydra_dir(output)
        if hydra_dir is not None:
            with tempfile.TemporaryDirectory(prefix="tmaze-hydra-") as tmp:
                handle.log_artifacts(_redacted_copy(hydra_dir, Path(tmp) / ".hydra"), ".hydra")
        consumed = [(name, u) for name, u in upstream.items() if u is not None and u.path]
        if consumed:
            handle.log_datasets(
                [
                    (lineage_dataset(name, u.path, u.run_id), PRODUCTS[name].used_for)
                    for name, u in consumed
                ]
            )
        yield handle
