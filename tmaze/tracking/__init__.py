"""MLflow tracking: one run per stage execution, controllers as models, sweep parents.

This package is the only part of the project that imports :mod:`mlflow`, and it does so
inside the functions that need it, so ``import tmaze.tracking`` stays cheap (MLflow takes
seconds to import). One concern per module:

- :mod:`~tmaze.tracking.store` -- opening the store safely (:func:`configure`)
- :mod:`~tmaze.tracking.provenance` -- config hashes, code version, products, upstream lookup
- :mod:`~tmaze.tracking.runs` -- stage runs, cell runs, reuse, faults (:func:`stage_run`)
- :mod:`~tmaze.tracking.models` -- controller sets as pyfunc models built from code
- :mod:`~tmaze.tracking.sweep` -- the Hydra callback behind every multirun's parent run

The stages use it through :func:`tmaze.app.stage_main`; directly::

    with tracking.stage_run(cfg, "train", out, consumes={"demos": load}) as run:
        if run.reused:
            return run.metrics()["nrmse_turn"]
        ...
        run.log_controllers(cfg, trained)
        run.log_metrics({"nrmse_turn": 0.1})

Failure semantics: an exception inside ``stage_run`` ends the run FAILED with the exception
as tags and the traceback as ``error/traceback.txt``; ``KeyboardInterrupt`` and SIGTERM end it
KILLED; a run whose process died without ending it is ended KILLED by the next start.
"""

from tmaze.tracking.models import (
    LoggedControllers,
    load_model_controller,
    load_model_controllers,
    log_controllers,
    sensor_columns,
)
from tmaze.tracking.provenance import (
    CONTROLLERS,
    DEMOS,
    PRODUCTS,
    Product,
    Upstream,
    code_version,
    config_hash,
    covered_params,
    download_artifact,
    flatten_config,
    lineage_dataset,
    product_hash,
    resolve_inputs,
)
from tmaze.tracking.runs import (
    PARENT_RUN_ENV,
    RUN_RECORD,
    TRACEBACK_ARTIFACT,
    StageRun,
    read_run_record,
    reap_dead_runs,
    stage_run,
)
from tmaze.tracking.store import Store, StoreError, configure, redact_credentials, resolve_uri
from tmaze.tracking.sweep import MLflowSweepCallback, die_with_parent, pin_blas_threads

__all__ = [
    "CONTROLLERS",
    "DEMOS",
    "PARENT_RUN_ENV",
    "PRODUCTS",
    "RUN_RECORD",
    "TRACEBACK_ARTIFACT",
    "LoggedControllers",
    "MLflowSweepCallback",
    "Product",
    "StageRun",
    "Store",
    "StoreError",
    "Upstream",
    "code_version",
    "config_hash",
    "configure",
    "covered_params",
    "die_with_parent",
    "download_artifact",
    "flatten_config",
    "lineage_dataset",
    "load_model_controller",
    "load_model_controllers",
    "log_controllers",
    "pin_blas_threads",
    "product_hash",
    "read_run_record",
    "reap_dead_runs",
    "redact_credentials",
    "resolve_inputs",
    "resolve_uri",
    "sensor_columns",
    "stage_run",
]
