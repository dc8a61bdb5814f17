"""Trained controllers as MLflow models: one pyfunc model per controller, data only.

Each controller is a *logged model* (MLflow 3's ``models:/m-...``) of the run that trained
it, built from code: its code is :mod:`tmaze.tracking.pyfunc_controller` (MLflow's
models-from-code), its artifacts the controller's product folder (arrays + YAML, see
:mod:`tmaze.models.store`) -- nothing pickled. The model carries exactly its own record:

- name ``<env>-s<sensors>-<model>-r<reservoir>-<run id[:8]>``, unique and readable;
- params: the config that determines the controller (seed, env, robot, demonstrator,
  model, trainer, ``protocol.reservoirs``) and its ``reservoir`` index;
- metrics: its own training NRMSE (``nrmse_turn``, ``nrmse_speed``, ``n_samples``);
- tag ``tmaze.sha256.controller``: the manifest digest our loaders verify;
- a tensor signature ``(-1, n_inputs) float64 -> (-1, 2) float64``, pinned requirements and
  the project's code (and that of custom nodes) as ``code_paths``, so it loads in a fresh
  environment.

The models are written with MLflow's public LoggedModel API (create, save the pyfunc flavor,
upload, finalize, link to the run) rather than ``mlflow.pyfunc.log_model``, which copies the
run's params over the model's own and its step's run metrics onto the model, and loads the
model back to check an input example. With ``tracking.register: true`` every controller is
also a version of the registered model ``<experiment>-<env>-s<sensors>-<model>``, whose alias
``best`` follows the lowest training ``nrmse_turn`` (training data only, never test episodes).
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tmaze.tracking.provenance import CONTROLLERS, TAG_SHA256, flatten_config
from tmaze.tracking.store import NOTE_TAG

log = logging.getLogger(__name__)

MODEL_TYPE = "tmaze-controller"
BEST_ALIAS = "best"
TAG_MODEL_SHA = TAG_SHA256 + "controller"
MODEL_ARTIFACT = (
    "controller"  # = tmaze.tracking.pyfunc_controller.ARTIFACT (that file imports mlflow)
)
REQUIREMENTS = (
    "mlflow",
    "reservoirpy",
    "numpy",
    "scipy",
    "pandas",
    "omegaconf",
    "hydra-core",
    "pyyaml",
)
"""Distributions a logged controller needs, pinned to the installed versions; the project's
own code travels with the model (``code_paths``), so no unresolvable ``tmaze`` line."""


METRICS_PER_BATCH = 1000
"""MLflow's limit of metrics in one ``log_batch`` call."""


@dataclass(frozen=True)
class LoggedController:
    """A controller logged as an MLflow model."""

    model_id: str
    name: str
    uri: str  # models:/<model_id>
    registered_version: str | None = None


def model_label(cfg: DictConfig, overrides: Sequence[str] | None = None) -> str:
    """The model part of logged and registered model names: the model's name and the
    overrides that change its controllers, e.g. ``esn`` or ``esn-sr0p9-lr0p3``.

    Parameters
    ----------
    cfg : DictConfig
        The composed config (``cfg.model.name``).
    overrides : sequence of str, optional
        The run's Hydra overrides; default those of the running Hydra job (none outside one).

    Returns
    -------
    str
        ``<model name>[-<choice>...][-<short key><value>...]``, at most
        :data:`~tmaze.tracking.names.LABEL_MAX` characters of letters, digits, ``_`` and
        ``-``: a choice of :data:`~tmaze.tracking.names.LABEL_GROUPS` by its option (``best``, ``quick``), a
        ``key=value`` under a key that determines the controllers
        (:data:`~tmaze.tracking.provenance.CONTROLLERS`) by its shortest distinct key and its
        value (``sr0p9``: MLflow refuses ``.`` in model names). The ``env``, ``robot`` and
        ``model`` choices are left out: the name says them already.
    """
    from tmaze.tracking.names import (
        LABEL_GROUPS,
        LABEL_MAX,
        clip_name,
        named_overrides,
        safe_part,
        short_keys,
    )
    from tmaze.tracking.provenance import hydra_overrides

    if overrides is None:
        overrides = hydra_overrides() or []
    choices, leaves = [], []
    for key, value in named_overrides(overrides):
        if key in LABEL_GROUPS:
            choices.append(safe_part(value))
        elif key not in ("env", "robot", "model") and any(
            key == k or key.startswith(k + ".") for k in CONTROLLERS.keys
        ):
            leaves.append((key, value))
    shorts = short_keys(k for k, _ in leaves)
    parts = [
        safe_part(str(cfg.model.get("name", "model"))),
        *choices,
        *(safe_part(shorts[k]) + safe_part(v) for k, v in leaves),
    ]
    return clip_name("-".join(p for p in parts if p), LABEL_MAX, mark="_")


def model_name(cfg: DictConfig, reservoir: int, run_id: str) -> str:
    """``<env>-s<sensors>-<model>-r<reservoir>-<run id[:8]>``, e.g. ``B-s3-esn-r4-0f3a9c1e``."""
    return f"{cfg.env.name}-s{cfg.robot.n_sensors}-{model_label(cfg)}-r{reservoir}-{run_id[:8]}"


def controller_params(cfg: DictConfig, reservoir: int) -> dict[str, str]:
    """The config that determines controller ``reservoir`` of ``cfg``, flattened."""
    data: dict[str, Any] = {}
    for key in CONTROLLERS.keys:
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        value = OmegaConf.select(cfg, key)
        node[leaf] = (
            OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
        )
    flat = flatten_config(data)
    flat["reservoir"] = str(reservoir)
    return flat


def describe_controller(
    cfg: DictConfig, reservoir: int, metrics: Mapping[str, float], run_id: str
) -> str:
    """A logged controller's description: its cell, seed, model and training NRMSE."""
    return (
        f"Controller {reservoir} of env {cfg.env.name}, {cfg.robot.n_sensors} sensors: model "
        f"{cfg.model.get('name')}, seed {cfg.seed}, {cfg.demonstrator.n_demos} demonstrations; "
        f"training NRMSE turn {metrics.get('nrmse_turn', float('nan')):.3f}, speed "
        f"{metrics.get('nrmse_speed', float('nan')):.3f}. Trained by run {run_id}. Load it with "
        f'`tmaze.tracking.load_model_controller("models:/" + model_id)` (runs no code from '
        f"the store) or `mlflow.pyfunc.load_model`."
    )


def pyfunc_code_path() -> str:
    """The models-from-code file of a logged controller (:mod:`.pyfunc_controller`)."""
    return str(Path(__file__).with_name("pyfunc_controller.py"))


def _pip_requirements() -> list[str]:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for name in REQUIREMENTS:
        try:
            out.append(f"{name}=={version(name)}")
        except PackageNotFoundError:
            continue
    return out


LOADER_MODULES = ("tmaze.models.store", "tmaze.models.graph")
"""What a logged controller's code needs of the project (and what those import)."""


def _module_file(root: Path, name: str) -> Path | None:
    """The source file of module ``name`` (``tmaze.x.y``) under the package folder ``root``."""
    parts = name.split(".")[1:]
    package = root.joinpath(*parts, "__init__.py")
    if package.is_file():
        return package
    module = root.joinpath(*parts).with_suffix(".py") if parts else None
    return module if module is not None and module.is_file() else None


def project_code(modules: Sequence[str] = LOADER_MODULES) -> Path:
    """A copy of the project's package pruned to ``modules`` and what they import (by their
    ``import`` statements, including those inside functions), made once per process.

    A logged controller carries this as its code instead of the whole package (a tenth of
    the files to copy, upload and delete for each of a paper run's forty models).

    Returns
    -------
    Path
        ``<temp>/tmaze``, to pass as a ``code_paths`` entry.
    """
    return _project_code(tuple(modules))


@functools.lru_cache(maxsize=4)
def _project_code(modules: tuple[str, ...]) -> Path:
    import ast
    import atexit
    import shutil

    import tmaze

    root = Path(tmaze.__file__).resolve().parent
    todo, seen = [*modules, "tmaze"], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1))
        path = _module_file(root, name)
        if path is None:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                todo.extend(a.name for a in node.names if a.name.split(".")[0] == "tmaze")
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "tmaze":
                todo.append(str(node.module))
                todo.extend(f"{node.module}.{a.name}" for a in node.names)  # submodules
    folder = Path(tempfile.mkdtemp(prefix="tmaze-model-code-")) / "tmaze"
    atexit.register(shutil.rmtree, folder.parent, True)
    for name in sorted(seen):
        path = _module_file(root, name)
        if path is not None:
            target = folder / path.relative_to(root)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
    return folder


def code_paths(model_cfg: DictConfig | Mapping[str, Any]) -> list[str]:
    """The project's loader code (:func:`project_code`) and the top-level package (or module)
    of every custom node.

    A node whose ``_target_`` lives outside reservoirpy and tmaze (``mynodes.Doubler``) only
    loads where its module is importable; its source travels with the model.
    """
    paths = [str(project_code())]
    nodes = model_cfg.get("nodes") or {}
    for node in nodes.values():
        target = str(node.get("_target_", "")) if isinstance(node, Mapping) else ""
        top = target.split(".")[0]
        if not top or top in ("reservoirpy", "tmaze"):
            continue
        spec = importlib.util.find_spec(top)
        if spec is None or spec.origin in (None, "built-in", "frozen"):
            continue
        origin = Path(spec.origin)
        path = str(origin.parent if origin.name == "__init__.py" else origin)
        if "site-packages" not in path and path not in paths:
            paths.append(path)
    return paths


def _signature(n_inputs: int) -> Any:
    import numpy as np
    from mlflow.models import ModelSignature
    from mlflow.types import Schema, TensorSpec

    return ModelSignature(
        inputs=Schema([TensorSpec(np.dtype(np.float64), (-1, n_inputs))]),
        outputs=Schema([TensorSpec(np.dtype(np.float64), (-1, 2))]),
    )


def log_controllers(
    run_id: str,
    experiment_id: str,
    cfg: DictConfig,
    trained: Sequence[Any],
    register: bool = False,
    registry_prefix: str = "tmaze",
) -> list[LoggedController]:
    """Log each trained controller of ``cfg``'s (env, sensors) pair as its own model.

    Parameters
    ----------
    run_id, experiment_id : str
        The run that trained them (the models' source run) and its experiment.
    cfg : DictConfig
        The composed config they were trained with (a cell's, for the paper stage).
    trained : sequence of tmaze.protocol.TrainedController
        In reservoir order; ``.controller`` and ``.metrics`` are used.
    register : bool
        Also register each as a version of ``<registry_prefix>-<env>-s<sensors>-<model>``
        and move the alias ``best`` to the lowest training ``nrmse_turn``.

    Returns
    -------
    list of LoggedController
    """
    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    # MLflow warns at every save that there is no input example (on purpose: it would load
    # each model back to check it); forty controllers would bury the console
    quiet = logging.getLogger("mlflow.pyfunc")
    previous = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*input example was not provided.*")
            logged = _log_each(client, run_id, experiment_id, cfg, trained)
    finally:
        quiet.setLevel(previous)
    if register:
        logged = _register(client, cfg, trained, logged, registry_prefix)
    return logged


@dataclass(frozen=True)
class _ModelTemplate:
    """A pyfunc model folder that ``mlflow.pyfunc.save_model`` wrote for one controller,
    reused for every other controller logged by this process with the same code and
    requirements (any (env, sensors) pair, any input size).

    Their folders differ only in the controller artifact and in the MLmodel's identity
    (model id, artifact location, creation time, the artifact's source, the folder size)
    and signature (the input width). ``save_model`` would check every pinned requirement
    against the installed packages and copy the project's code again for each of them
    (~0.15 s a model, most of the logging of forty controllers); the copy is made here from
    MLflow's own output, and the MLmodel is rewritten through MLflow's
    :class:`~mlflow.models.Model`.
    """

    path: Path  # the saved folder without the controller artifact
    artifact: str  # where the artifact sits inside a model folder (``artifacts/controller``)
    base_size: int  # MLflow's ``model_size_bytes`` less the artifact's size

    @classmethod
    def keep(cls, saved: Path, path: Path) -> _ModelTemplate:
        """Keep the model folder ``saved`` (just written by ``save_model``) at ``path``."""
        import shutil

        from mlflow.models import Model
        from mlflow.utils.file_utils import get_total_file_size

        model = Model.load(str(saved / "MLmodel"))
        artifact = model.flavors["python_function"]["artifacts"][MODEL_ARTIFACT]["path"]
        shutil.copytree(saved, path)
        shutil.rmtree(path / artifact)
        size = (model.model_size_bytes or 0) - (get_total_file_size(saved / artifact) or 0)
        return cls(path, artifact, size)

    def write(self, local: Path, folder: Path, identity: Any, n_inputs: int) -> None:
        """The model folder of the controller product ``folder`` (``n_inputs`` inputs) at
        ``local``, with the identity (model id, run, artifact location, time) of the
        ``Model`` ``identity``."""
        import shutil

        from mlflow.models import Model
        from mlflow.utils.file_utils import get_total_file_size

        shutil.copytree(self.path, local)
        shutil.copytree(folder, local / self.artifact)
        model = Model.load(str(self.path / "MLmodel"))
        for key in ("artifact_path", "run_id", "model_uuid", "model_id", "utc_time_created"):
            setattr(model, key, getattr(identity, key))
        model.signature = _signature(n_inputs)
        model.flavors["python_function"]["artifacts"][MODEL_ARTIFACT]["uri"] = str(folder)
        model.model_size_bytes = self.base_size + (get_total_file_size(folder) or 0)
        model.save(str(local / "MLmodel"))


_TEMPLATES: dict[tuple[tuple[str, ...], tuple[str, ...]], _ModelTemplate] = {}
"""This process's model templates by (code paths, pinned requirements)."""


@functools.lru_cache(maxsize=1)
def _template_folder() -> Path:
    """Where this process keeps its model templates (removed at exit)."""
    import atexit
    import shutil

    folder = Path(tempfile.mkdtemp(prefix="tmaze-model-template-"))
    atexit.register(shutil.rmtree, folder, True)
    return folder


def _log_each(
    client: Any, run_id: str, experiment_id: str, cfg: DictConfig, trained: Sequence[Any]
) -> list[LoggedController]:
    import mlflow.pyfunc
    from mlflow.entities import LoggedModelOutput, LoggedModelStatus, Metric
    from mlflow.models import Model

    from tmaze.models.store import save_controllers

    requirements = _pip_requirements()
    paths = code_paths(cfg.model)
    logged, outputs, metrics = [], [], []
    template_key = (tuple(paths), tuple(requirements))
    for reservoir, item in enumerate(trained):
        controller = item.controller
        name = model_name(cfg, reservoir, run_id)
        with tempfile.TemporaryDirectory(prefix="tmaze-model-") as tmp:
            folder = Path(tmp) / MODEL_ARTIFACT
            sha = save_controllers(
                [controller],
                cfg.model,
                folder,
                {
                    "env": str(cfg.env.name),
                    "sensors": int(cfg.robot.n_sensors),
                    "seed": int(cfg.seed),
                    "reservoir": reservoir,
                },
            )
            model = client.create_logged_model(
                experiment_id,
                name=name,
                source_run_id=run_id,
                params=controller_params(cfg, reservoir),
                tags={
                    TAG_MODEL_SHA: sha,
                    "tmaze.reservoir": str(reservoir),
                    NOTE_TAG: describe_controller(cfg, reservoir, item.metrics, run_id),
                },
                model_type=MODEL_TYPE,
            )
            local = Path(tmp) / "model"
            mlflow_model = Model(
                artifact_path=model.artifact_location,
                run_id=run_id,
                model_uuid=model.model_id,
                model_id=model.model_id,
            )
            template = _TEMPLATES.get(template_key)
            if template is not None:
                template.write(local, folder, mlflow_model, controller.n_inputs)
            else:
                mlflow.pyfunc.save_model(
                    str(local),
                    python_model=pyfunc_code_path(),
                    artifacts={MODEL_ARTIFACT: str(folder)},
                    signature=_signature(controller.n_inputs),
                    pip_requirements=requirements,
                    code_paths=paths,
                    mlflow_model=mlflow_model,
                )
                _TEMPLATES[template_key] = _ModelTemplate.keep(
                    local, _template_folder() / str(len(_TEMPLATES))
                )
            client.log_model_artifacts(model.model_id, str(local))
        client.finalize_logged_model(model.model_id, LoggedModelStatus.READY)
        outputs.append(LoggedModelOutput(model.model_id, step=reservoir))
        now = int(time.time() * 1000)
        metrics += [
            Metric(k, float(v), now, 0, model_id=model.model_id, run_id=run_id)
            for k, v in item.metrics.items()
        ]
        logged.append(LoggedController(model.model_id, name, f"models:/{model.model_id}"))
    # one write each for every model's link to the run and metrics (each still carries its
    # model id), not one per model
    client.log_outputs(run_id, outputs)
    for start in range(0, len(metrics), METRICS_PER_BATCH):
        client.log_batch(run_id, metrics=metrics[start : start + METRICS_PER_BATCH])
    return logged


def _register(
    client: Any,
    cfg: DictConfig,
    trained: Sequence[Any],
    logged: list[LoggedController],
    prefix: str,
) -> list[LoggedController]:
    from mlflow.exceptions import MlflowException

    registered = f"{prefix}-{cfg.env.name}-s{cfg.robot.n_sensors}-{model_label(cfg)}"
    try:
        client.create_registered_model(
            registered,
            description=f"tmaze controllers for env {cfg.env.name}, {cfg.robot.n_sensors} "
            f"sensors, model {cfg.model.get('name')}; alias '{BEST_ALIAS}': lowest training "
            f"nrmse_turn",
        )
    except MlflowException:
        pass  # exists
    out = []
    for item, entry in zip(trained, logged, strict=True):
        version = client.create_model_version(
            registered,
            source=entry.uri,
            model_id=entry.model_id,
            tags={k: str(v) for k, v in item.metrics.items()},
        )
        out.append(LoggedController(entry.model_id, entry.name, entry.uri, str(version.version)))
    best = min(range(len(out)), key=lambda i: trained[i].metrics["nrmse_turn"])
    candidate = trained[best].metrics["nrmse_turn"]
    try:
        current = client.get_model_version_by_alias(registered, BEST_ALIAS)
        current_value = float(current.tags.get("nrmse_turn", "inf"))
    except MlflowException:
        current_value = float("inf")
    if candidate < current_value:
        client.set_registered_model_alias(registered, BEST_ALIAS, out[best].registered_version)
    return out


def download_model_controller(model_uri: str, dst: Path) -> tuple[Path, str]:
    """The ``controller/`` artifact (a controllers product: arrays + YAML) of a logged
    model, downloaded into ``dst`` without running any of the model's code, and the digest
    recorded on the model (tag ``tmaze.sha256.controller``) to verify it against.

    Parameters
    ----------
    model_uri : str
        ``models:/<model_id>``, ``models:/<name>/<version>`` or ``models:/<name>@<alias>``.

    Raises
    ------
    tmaze.products.ProductError
        The model records no digest (e.g. a model logged by an older tmaze as a pickle).
    """
    import mlflow
    from mlflow.tracking import MlflowClient

    from tmaze.products import ProductError

    client = MlflowClient()
    ref = model_uri.removeprefix("models:/")
    name, _, version = ref.partition("/")
    if version:  # a registered model's version or alias: its logged model
        model_id = client.get_model_version(name, version).model_id
    elif "@" in ref:
        model_id = client.get_model_version_by_alias(*ref.split("@", 1)).model_id
    else:
        model_id = ref
    model = client.get_logged_model(model_id)
    sha = model.tags.get(TAG_MODEL_SHA)
    if sha is None:
        raise ProductError(f"{model_uri}: records no sha256 of its controller; refusing to load it")
    local = mlflow.artifacts.download_artifacts(
        artifact_uri=f"{model.artifact_location}/artifacts/{MODEL_ARTIFACT}", dst_path=str(dst)
    )
    return Path(local), sha


def load_model_controller(model_uri: str, allowed_modules: Sequence[str] = ()) -> Any:
    """The Controller of a logged model, without running any of the model's code.

    Downloads the model's ``controller/`` artifact (arrays + YAML), verifies it against the
    digest recorded on the model (tag ``tmaze.sha256.controller``) and rebuilds it with the
    graph builder; ``mlflow.pyfunc.load_model`` would execute the model's code file instead.

    Parameters
    ----------
    model_uri : str
        ``models:/<model_id>`` (or a registered ``models:/<name>/<version>``, ``@<alias>``).
    allowed_modules : sequence of str, default ()
        The modules of custom node classes you trust (your ``model.allowed_modules``); the
        model's own ``model.yaml`` never extends them.

    Returns
    -------
    tmaze.models.controller.Controller
        Reset (x = 0), ready to drive the simulator.
    """
    from tmaze.models.store import load_controllers

    with tempfile.TemporaryDirectory(prefix="tmaze-model-") as tmp:
        local, sha = download_model_controller(model_uri, Path(tmp))
        (controller,) = load_controllers(local, sha, allowed_modules=allowed_modules)
    return controller
