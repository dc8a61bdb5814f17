"""Trained controllers as MLflow models: one pyfunc model per controller set, data only.

The ``protocol.reservoirs`` controllers one (env, sensors) pair trains are one *logged model*
(MLflow 3's ``models:/m-...``) of the run that trained them, built from code: its code is
:mod:`tmaze.tracking.pyfunc_controller` (MLflow's models-from-code), its artifacts the set's
controllers product (arrays + YAML, see :mod:`tmaze.models.store`) -- nothing pickled.
Controller ``i`` of the set is reservoir ``i``. The model carries exactly its own record:

- name ``<env>-s<sensors>-<model>-<run id[:8]>``, unique and readable;
- params: the config that determines the set (seed, env, robot, demonstrator, model,
  trainer, ``protocol.reservoirs``);
- metrics: each reservoir's training NRMSE (``nrmse_turn``, ``nrmse_speed``, ``n_samples``)
  with the reservoir index as ``step``;
- tags ``tmaze.sha256.controller`` (the manifest digest our loaders verify),
  ``tmaze.reservoirs`` (how many) and ``tmaze.best_reservoir`` (the lowest training
  ``nrmse_turn``: what loading and ``predict`` choose unless told otherwise);
- a signature of named float64 columns, ``dist_0..dist_{n-1}``, ``colour_0..colour_{n-1}``
  (one a sensor's reading) -> ``turn_deg``, ``speed_du``, with the inference params
  ``reservoir`` (default: the best) and ``clip`` (default False: the commands as the readout
  computes them, which may exceed the robot's limits; True: clipped to them as the closed
  loop does), the limits and units in the MLmodel's ``metadata``; pinned requirements and the project's code (and that of
  custom nodes) as ``code_paths``, so it loads in a fresh environment.

The models are written with MLflow's public LoggedModel API (create, save the pyfunc flavor,
upload, finalize, link to the run) rather than ``mlflow.pyfunc.log_model``, which copies the
run's params over the model's own and its step's run metrics onto the model, and loads the
model back to check an input example. MLflow records a model's metrics on its run too; the
run's own value of a training metric is then written after them, one step past the last
reservoir (:meth:`tmaze.tracking.runs.StageRun.log_metrics`), so it stays the run's.

With ``tracking.register: true`` every set is also a version of the registered model
``<experiment>-<env>-s<sensors>-<model>`` (version tags ``reservoir``: its best reservoir,
``nrmse_turn`` and ``nrmse_speed``: that reservoir's), whose alias ``best`` follows the
version with the lowest ``nrmse_turn`` (training data only, never test episodes).
"""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tmaze.tracking.provenance import (
    CONTROLLERS,
    TAG_SHA256,
    flatten_config,
    user_code_metadata,
    user_code_tags,
)
from tmaze.tracking.store import NOTE_TAG

log = logging.getLogger(__name__)

MODEL_TYPE = "tmaze-controller"
BEST_ALIAS = "best"
TAG_MODEL_SHA = TAG_SHA256 + "controller"
# = tmaze.tracking.pyfunc_controller.ARTIFACT (that file imports mlflow); named when a model
# held one controller, kept so that those models still load (as sets of one)
MODEL_ARTIFACT = "controller"
TAG_RESERVOIRS = "tmaze.reservoirs"
TAG_BEST = "tmaze.best_reservoir"
RESERVOIR_PARAM = "reservoir"
"""The inference param of a logged set's ``predict`` (= pyfunc_controller.RESERVOIR_PARAM)."""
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
class LoggedControllers:
    """The controller set of one (env, sensors) pair, logged as one MLflow model.

    Attributes
    ----------
    model_id, name : str
    uri : str
        ``models:/<model_id>``.
    reservoirs : int
        How many controllers it holds (controller ``i`` is reservoir ``i``).
    best : int
        The reservoir with the lowest training ``nrmse_turn``.
    registered_version : str or None
        Its version of the registered model, with ``tracking.register: true``.
    """

    model_id: str
    name: str
    uri: str
    reservoirs: int
    best: int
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
        ``model`` choices are left out: the name says them already. A label longer than
        that ends in ``-h`` and a short hash of the whole label instead, so labels that share
        their first characters stay distinct.
    """
    from tmaze.tracking.names import (
        LABEL_GROUPS,
        LABEL_MAX,
        clip_distinct,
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
    return clip_distinct("-".join(p for p in parts if p), LABEL_MAX)


def model_name(cfg: DictConfig, run_id: str) -> str:
    """``<env>-s<sensors>-<model>-<run id[:8]>``, e.g. ``B-s3-esn-0f3a9c1e``."""
    return f"{cfg.env.name}-s{cfg.robot.n_sensors}-{model_label(cfg)}-{run_id[:8]}"


def controller_params(cfg: DictConfig) -> dict[str, str]:
    """The config that determines the controller set of ``cfg``, flattened."""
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
    return flatten_config(data)


def describe_controllers(
    cfg: DictConfig, training: Sequence[Mapping[str, float]], best: int, run_id: str
) -> str:
    """A logged set's description: its pair, seed, model, size and best training NRMSE."""
    metrics = training[best]
    return (
        f"The {len(training)} controllers of env {cfg.env.name}, {cfg.robot.n_sensors} "
        f"sensors: model {cfg.model.get('name')}, seed {cfg.seed}, "
        f"{cfg.demonstrator.n_demos} demonstrations each; best reservoir {best} (training "
        f"NRMSE turn {metrics.get('nrmse_turn', float('nan')):.3f}, speed "
        f"{metrics.get('nrmse_speed', float('nan')):.3f}); each reservoir's metrics at its "
        f"index as step. Trained by run {run_id}. Load one with "
        f'`tmaze.tracking.load_model_controller("models:/" + model_id, reservoir=i)` (runs no '
        f"code from the store; default the best) or `mlflow.pyfunc.load_model` and "
        f'`predict(u, params={{"reservoir": i}})`. Inputs dist_0..dist_{cfg.robot.n_sensors - 1}, '
        f"colour_0..colour_{cfg.robot.n_sensors - 1}; outputs turn_deg [deg per step], speed_du "
        f"[d.u. per step], not clipped to the robot's limits unless "
        f'`params={{"{CLIP_PARAM}": True}}` (as the closed loop clips them).'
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
    the files to copy, upload and delete for each model).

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


CLIP_PARAM = "clip"
"""The inference param of a logged set's ``predict`` that clips the commands to the robot's
limits (= pyfunc_controller.CLIP_PARAM); default False: the readout's own commands."""
OUTPUT_COLUMNS = ("turn_deg", "speed_du")
"""A logged set's output columns: turn [deg per step], speed [d.u. per step]."""


def sensor_columns(n_sensors: int) -> list[str]:
    """A logged set's input columns, in the simulator's order: the ``n_sensors`` distance
    readings, then their colour readings (:func:`tmaze.sim.sensors.read_sensors`).

    >>> sensor_columns(3)
    ['dist_0', 'dist_1', 'dist_2', 'colour_0', 'colour_1', 'colour_2']
    """
    return [f"dist_{i}" for i in range(n_sensors)] + [f"colour_{i}" for i in range(n_sensors)]


def command_limits(cfg: DictConfig) -> dict[str, list[float]]:
    """The actuator limits of ``cfg.robot`` the closed loop clips commands to
    (:func:`tmaze.sim.robot.sanitize_commands`): ``turn_deg`` [-max, max] [deg per step],
    ``speed_du`` [min, max] [d.u. per step]."""
    robot = cfg.robot
    return {
        "turn_deg": [-float(robot.max_turn_deg), float(robot.max_turn_deg)],
        "speed_du": [float(robot.min_speed), float(robot.max_speed)],
    }


def signature_notes(cfg: DictConfig) -> dict[str, Any]:
    """What a logged set's signature means, for its MLmodel ``metadata``: the columns' units,
    the limits and whether ``predict`` clips to them (it does only with ``clip=True``)."""
    n = int(cfg.robot.n_sensors)
    limits = command_limits(cfg)
    return {
        "inputs": f"one episode's sensor readings, (T, {2 * n}): dist_0..dist_{n - 1} "
        f"(distance, 0 = touching .. 1 = sensor range or farther) then colour_0..colour_{n - 1} "
        "(normalised hue of what each sensor sees), sensor 0 the leftmost",
        "outputs": "turn_deg [deg per step, counter-clockwise positive], speed_du [d.u. per step]",
        "clipped": f"not by default: the readout's commands as computed (they may exceed the "
        f"limits); params {{'{CLIP_PARAM}': true}} clips them to the limits as the closed "
        f"loop does (turn within ±{limits['turn_deg'][1]:g} deg, speed within "
        f"[{limits['speed_du'][0]:g}, {limits['speed_du'][1]:g}] d.u., NaN -> 0)",
        "limits": limits,
    }


def _signature(n_sensors: int, best: int) -> Any:
    """Named float64 columns :func:`sensor_columns` -> :data:`OUTPUT_COLUMNS`, with the
    inference params ``reservoir`` (an int, default ``best``) and ``clip`` (default False)."""
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, ParamSchema, ParamSpec, Schema

    return ModelSignature(
        inputs=Schema([ColSpec("double", name) for name in sensor_columns(n_sensors)]),
        outputs=Schema([ColSpec("double", name) for name in OUTPUT_COLUMNS]),
        params=ParamSchema(
            [ParamSpec(RESERVOIR_PARAM, "long", best), ParamSpec(CLIP_PARAM, "boolean", False)]
        ),
    )


def log_controllers(
    run_id: str,
    experiment_id: str,
    cfg: DictConfig,
    trained: Sequence[Any],
    register: bool = False,
    registry_prefix: str = "tmaze",
) -> LoggedControllers:
    """Log the trained controller set of ``cfg``'s (env, sensors) pair as one model.

    Parameters
    ----------
    run_id, experiment_id : str
        The run that trained them (the model's source run) and its experiment.
    cfg : DictConfig
        The composed config they were trained with (a cell's, for the paper stage).
    trained : sequence of tmaze.protocol.TrainedController
        In reservoir order (at least one); ``.controller`` and ``.metrics`` are used.
    register : bool
        Also register the set as a version of ``<registry_prefix>-<env>-s<sensors>-<model>``
        and move the alias ``best`` to it if its best reservoir has the lowest training
        ``nrmse_turn`` of all versions.

    Returns
    -------
    LoggedControllers
    """
    from mlflow.tracking import MlflowClient

    if len(trained) == 0:
        raise ValueError("log_controllers needs at least one trained controller")
    client = MlflowClient()
    # MLflow warns at every save that there is no input example (on purpose: it would load
    # the model back to check it)
    quiet = logging.getLogger("mlflow.pyfunc")
    previous = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*input example was not provided.*")
            logged = _log_set(client, run_id, experiment_id, cfg, trained)
    finally:
        quiet.setLevel(previous)
    if register:
        logged = _register(client, cfg, trained, logged, registry_prefix)
    return logged


@dataclass(frozen=True)
class _ModelTemplate:
    """A pyfunc model folder that ``mlflow.pyfunc.save_model`` wrote for one controller set,
    reused for every other set logged by this process with the same code and requirements
    (any (env, sensors) pair, any input size, any number of reservoirs).

    Their folders differ only in the controllers artifact and in the MLmodel's identity
    (model id, artifact location, creation time, the artifact's source, the folder size)
    and signature (the input width, the default reservoir). ``save_model`` would check
    every pinned requirement against the installed packages and copy the project's code
    again for each of them (~0.15 s a model); the copy is made here from MLflow's own
    output, and the MLmodel is rewritten through MLflow's :class:`~mlflow.models.Model`.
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

    def write(self, local: Path, folder: Path, identity: Any, signature: Any) -> None:
        """The model folder of the controllers product ``folder`` at ``local``, with the
        identity (model id, run, artifact location, time) and ``metadata`` of the ``Model``
        ``identity`` and its own ``signature``."""
        import shutil

        from mlflow.models import Model
        from mlflow.utils.file_utils import get_total_file_size

        shutil.copytree(self.path, local)
        shutil.copytree(folder, local / self.artifact)
        model = Model.load(str(self.path / "MLmodel"))
        for key in (
            "artifact_path",
            "run_id",
            "model_uuid",
            "model_id",
            "utc_time_created",
            "metadata",
        ):
            setattr(model, key, getattr(identity, key))
        model.signature = signature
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


def _log_set(
    client: Any, run_id: str, experiment_id: str, cfg: DictConfig, trained: Sequence[Any]
) -> LoggedControllers:
    import mlflow.pyfunc
    from mlflow.entities import LoggedModelOutput, LoggedModelStatus, Metric
    from mlflow.models import Model

    from tmaze.models.controller import BEST_BY, best_index
    from tmaze.models.store import save_controllers

    requirements = _pip_requirements()
    paths = code_paths(cfg.model)
    user_code = user_code_metadata(cfg)
    # the template holds a copy of the custom nodes' code: an edited node needs a new one
    template_key = (tuple(paths), tuple(requirements), json.dumps(user_code, sort_keys=True))
    training = [dict(item.metrics) for item in trained]
    best = best_index([float(m[BEST_BY]) for m in training])
    n_inputs = trained[0].controller.n_inputs
    n_sensors = int(cfg.robot.n_sensors)
    if n_inputs != 2 * n_sensors:  # the columns name distance and colour of each sensor
        raise ValueError(
            f"controllers take {n_inputs} inputs; {n_sensors} sensors give {2 * n_sensors}"
        )
    name = model_name(cfg, run_id)
    with tempfile.TemporaryDirectory(prefix="tmaze-model-") as tmp:
        folder = Path(tmp) / MODEL_ARTIFACT
        sha = save_controllers(
            [item.controller for item in trained],
            cfg.model,
            folder,
            {
                "env": str(cfg.env.name),
                "sensors": int(cfg.robot.n_sensors),
                "seed": int(cfg.seed),
                "training": training,
                "limits": command_limits(cfg),
                **user_code,
            },
        )
        model = client.create_logged_model(
            experiment_id,
            name=name,
            source_run_id=run_id,
            params=controller_params(cfg),
            tags={
                TAG_MODEL_SHA: sha,
                TAG_RESERVOIRS: str(len(trained)),
                TAG_BEST: str(best),
                NOTE_TAG: describe_controllers(cfg, training, best, run_id),
                **user_code_tags(cfg),
            },
            model_type=MODEL_TYPE,
        )
        local = Path(tmp) / "model"
        mlflow_model = Model(
            artifact_path=model.artifact_location,
            run_id=run_id,
            model_uuid=model.model_id,
            model_id=model.model_id,
            metadata={**signature_notes(cfg), **user_code},
        )
        signature = _signature(n_sensors, best)
        template = _TEMPLATES.get(template_key)
        if template is not None:
            template.write(local, folder, mlflow_model, signature)
        else:
            mlflow.pyfunc.save_model(
                str(local),
                python_model=pyfunc_code_path(),
                artifacts={MODEL_ARTIFACT: str(folder)},
                signature=signature,
                pip_requirements=requirements,
                code_paths=paths,
                mlflow_model=mlflow_model,
            )
            _TEMPLATES[template_key] = _ModelTemplate.keep(
                local, _template_folder() / str(len(_TEMPLATES))
            )
        client.log_model_artifacts(model.model_id, str(local))
    client.finalize_logged_model(model.model_id, LoggedModelStatus.READY)
    client.log_outputs(run_id, [LoggedModelOutput(model.model_id, step=0)])
    now = int(time.time() * 1000)
    metrics = [
        Metric(k, float(v), now, reservoir, model_id=model.model_id, run_id=run_id)
        for reservoir, record in enumerate(training)
        for k, v in record.items()
    ]
    for start in range(0, len(metrics), METRICS_PER_BATCH):
        client.log_batch(run_id, metrics=metrics[start : start + METRICS_PER_BATCH])
    return LoggedControllers(model.model_id, name, f"models:/{model.model_id}", len(trained), best)


def _register(
    client: Any,
    cfg: DictConfig,
    trained: Sequence[Any],
    logged: LoggedControllers,
    prefix: str,
) -> LoggedControllers:
    import dataclasses

    from mlflow.exceptions import MlflowException

    registered = f"{prefix}-{cfg.env.name}-s{cfg.robot.n_sensors}-{model_label(cfg)}"
    try:
        client.create_registered_model(
            registered,
            description=f"tmaze controller sets for env {cfg.env.name}, "
            f"{cfg.robot.n_sensors} sensors, model {model_label(cfg)}: one version per "
            f"trained set (tag '{RESERVOIR_PARAM}': its best reservoir, with that "
            f"reservoir's training NRMSE); alias '{BEST_ALIAS}': the lowest nrmse_turn",
        )
    except MlflowException:
        pass  # exists
    metrics = trained[logged.best].metrics
    version = client.create_model_version(
        registered,
        source=logged.uri,
        model_id=logged.model_id,
        tags={
            RESERVOIR_PARAM: str(logged.best),
            "reservoirs": str(logged.reservoirs),
            **{k: str(v) for k, v in metrics.items()},
        },
    )
    candidate = float(metrics["nrmse_turn"])
    try:
        current = client.get_model_version_by_alias(registered, BEST_ALIAS)
        current_value = float(current.tags.get("nrmse_turn", "inf"))
    except MlflowException:
        current_value = float("inf")
    if candidate < current_value:
        client.set_registered_model_alias(registered, BEST_ALIAS, str(version.version))
    return dataclasses.replace(logged, registered_version=str(version.version))


def download_model_controllers(model_uri: str, dst: Path) -> tuple[Path, str]:
    """The ``controller/`` artifact (a controllers product: arrays + YAML) of a logged
    controller set, downloaded into ``dst`` without running any of the model's code, and
    the digest recorded on the model (tag ``tmaze.sha256.controller``) to verify it against.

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
    if version or "@" in ref:  # a registered model's version or alias: its logged model
        registered = (
            client.get_model_version(name, version)
            if version
            else client.get_model_version_by_alias(*ref.split("@", 1))
        )
        # a SQLite registry does not keep a version's model_id; its source is our models:/ URI
        source = str(registered.source or "")
        model_id = registered.model_id or (
            source.removeprefix("models:/") if source.startswith("models:/m-") else None
        )
        if not model_id:
            raise ProductError(
                f"{model_uri}: version {registered.version} is not a logged tmaze controller set "
                f"(source {source!r}); refusing to load it"
            )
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


def load_model_controllers(model_uri: str, allowed_modules: Sequence[str] = ()) -> Any:
    """The controller set of a logged model, without running any of the model's code.

    Downloads the model's ``controller/`` artifact (arrays + YAML), verifies every file
    against the digest recorded on the model (tag ``tmaze.sha256.controller``) and checks it
    completely (:func:`tmaze.models.store.load_controller_set`) before rebuilding the
    controllers with the graph builder; ``mlflow.pyfunc.load_model`` would execute the
    model's code file instead.

    Parameters
    ----------
    model_uri : str
        ``models:/<model_id>`` (or a registered ``models:/<name>/<version>``, ``@<alias>``).
    allowed_modules : sequence of str, default ()
        The modules of custom node classes you trust (your ``model.allowed_modules``); the
        model's own ``model.yaml`` never extends them.

    Returns
    -------
    tmaze.models.controller.ControllerSet
        Controller ``i`` is reservoir ``i``, each reset (x = 0); ``.best`` is the lowest
        training ``nrmse_turn`` (of a model that holds one controller, as older tmaze logged
        them: that one).
    """
    from tmaze.models.store import load_controller_set

    with tempfile.TemporaryDirectory(prefix="tmaze-model-") as tmp:
        local, sha = download_model_controllers(model_uri, Path(tmp))
        return load_controller_set(local, sha, allowed_modules=allowed_modules)


def load_model_controller(
    model_uri: str, allowed_modules: Sequence[str] = (), reservoir: int | str | None = None
) -> Any:
    """One controller of a logged set (:func:`load_model_controllers`, same checks).

    Parameters
    ----------
    model_uri : str
        ``models:/<model_id>`` (or a registered ``models:/<name>/<version>``, ``@<alias>``).
    allowed_modules : sequence of str, default ()
        As for :func:`load_model_controllers`.
    reservoir : int, "best" or None, default None
        Which controller: an index ``0..n-1``; None or ``"best"``: the lowest training
        ``nrmse_turn`` (tag ``tmaze.best_reservoir``; a registered version's ``reservoir``).

    Returns
    -------
    tmaze.models.controller.Controller
        Reset (x = 0), ready to drive the simulator.

    Raises
    ------
    tmaze.errors.ConfigError
        ``reservoir`` is not an index of the set nor ``best``.
    """
    controllers = load_model_controllers(model_uri, allowed_modules)
    return controllers.controllers[controllers.select(reservoir)]
