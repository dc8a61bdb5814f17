"""Provenance: what determines a result, and where every input of a run came from.

Vocabulary
----------
config hash
    :func:`config_hash` -- sha256 of the resolved composed config without the keys that do
    not change a result (:data:`VOLATILE_KEYS`), plus the identities of the upstream products
    the stage consumed.
user code
    :func:`tmaze.models.user_code.user_code` -- the sha256 of the source files of every module named in
    ``model.allowed_modules`` (custom node classes live outside the git checkout, so the
    code version does not cover them), found without importing them. It enters every hash
    that covers the ``model`` key (the config hash, the controllers' product hash) and is
    tagged ``tmaze.user_code.<module>`` on the run: an edited node recomputes. A config
    without ``allowed_modules`` hashes as before.
code version
    ``<git commit>`` when the result-affecting paths (:data:`CODE_PATHS`) are clean;
    ``<git commit>+dirty.<sha of their diff and untracked files>`` when not, so a dirty tree
    reuses runs only of the very same uncommitted code; ``nogit-<tmaze version>`` outside a
    git checkout (an installed wheel).
product
    A folder one stage writes for later ones (:data:`PRODUCTS`): the demonstrate stage's
    ``demos`` dataset, the train stage's ``controllers``. Its *product hash* covers every
    config key that determines it and the identity of every product it was made from; the
    producing run carries it as tag ``tmaze.product.<name>`` and the sha256 of the product's
    manifest as ``tmaze.sha256.<name>``.
identity
    How a consumed product is named in hashes and lineage: the producing run's id, or
    ``sha256:<manifest digest>`` for a local folder, or ``none`` when the stage made its own.
upstream lookup
    An input left at ``inputs.<name>=null`` is the latest FINISHED run *of the current
    experiment*, *written by the current user* (MLflow's ``mlflow.user`` tag), with the same
    product hash and code version; a run id from anywhere in the store is used only when
    named explicitly (``inputs.<name>=<run id>``). Either way the run used is printed (id,
    experiment, start time, user) and recorded on the consuming run as tag
    ``tmaze.input_run.<name>`` (:attr:`Upstream.origin`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import re
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from tmaze.models.user_code import model_user_code
from tmaze.products import ProductError, manifest_sha256
from tmaze.tracking.store import redact_credentials

VOLATILE_KEYS = ("force", "tracking", "hydra", "cache")
"""Top-level config keys left out of :func:`config_hash`: they do not change a result."""

CODE_PATHS = ("tmaze", "pipelines", "conf", "pyproject.toml")
"""Repository paths whose content defines the code version (tests and docs do not)."""

VERSIONED_PACKAGES = ("tmaze", "reservoirpy", "numpy", "scipy", "pymunk", "mlflow", "hydra-core")

# Tag keys. MLflow's own ``mlflow.*`` tags are left to MLflow.
TAG_KIND = "tmaze.kind"  # stage | cell | sweep
TAG_STAGE = "tmaze.stage"
TAG_CONFIG_HASH = "tmaze.config_hash"
TAG_CODE_VERSION = "tmaze.code_version"
TAG_GIT_COMMIT = "tmaze.git_commit"
TAG_GIT_DIRTY = "tmaze.git_dirty"
TAG_OVERRIDES = "tmaze.overrides"
TAG_EXPERIMENT = "tmaze.experiment"
TAG_PRODUCT = "tmaze.product."  # + product name: its product hash
TAG_SHA256 = "tmaze.sha256."  # + product name: sha256 of its manifest.json
TAG_INPUT = "tmaze.input."  # + product name: identity of the consumed product
TAG_INPUT_RUN = "tmaze.input_run."  # + product name: which run it was, whose, how chosen
TAG_USER = "mlflow.user"  # MLflow's: the user who wrote a run
TAG_HMAC = "tmaze.hmac."  # + product name: HMAC-SHA256 of it under tracking.sign_key_env
TAG_USER_CODE = "tmaze.user_code."  # + module of model.allowed_modules: sha256 of its source

# MLflow limits (mlflow/utils/validation.py, 3.x).
MAX_PARAM_VALUE = 6000
MAX_TAG_VALUE = 8000
MAX_KEY = 250


# --------------------------------------------------------------------------------------------
# Config hash and params


def _container(cfg: Any, drop: Sequence[str] = ()) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        data = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    else:
        data = dict(cfg)
    assert isinstance(data, dict)
    return {k: v for k, v in data.items() if k not in drop}


def _select(data: Mapping[str, Any], dotted: str) -> Any:
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, Mapping):
            return None
        node = node.get(part)
    return node


def config_hash(
    cfg: DictConfig, keys: Sequence[str] | None = None, extra: Mapping[str, Any] | None = None
) -> str:
    """Stable hash of the resolved composed config minus :data:`VOLATILE_KEYS`.

    Parameters
    ----------
    cfg : DictConfig
        The composed config a stage received.
    keys : sequence of str, optional
        Hash only these (dotted) keys, e.g. a product's determining keys; default all but
        the volatile ones.
    extra : mapping, optional
        Further values that determine the result, e.g. the identities of consumed products.

    Returns
    -------
    str
        16 hex digits of the sha256 of the canonical JSON (with :func:`model_user_code` when
        the hashed keys cover ``model`` and it names modules).

    Raises
    ------
    tmaze.config.ConfigError
        A module of ``model.allowed_modules`` that cannot be found or read.
    """
    data = _container(cfg, drop=VOLATILE_KEYS)
    covers_model = keys is None or any(k == "model" or k.startswith("model.") for k in keys)
    code = model_user_code(data) if covers_model else {}
    if keys is not None:
        data = {k: _select(data, k) for k in keys}
    if extra:
        data = {**data, "__inputs__": dict(extra)}
    if code:  # only then: a config without allowed_modules keeps its hash
        data = {**data, "__user_code__": code}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_BAD_KEY_CHARS = re.compile(r"[^/\w.\- ]")


def metric_key(key: str) -> str:
    """An MLflow-legal param/metric key (alphanumerics, ``_ . - / space``, ≤ 250 chars)."""
    return _BAD_KEY_CHARS.sub("_", key)[:MAX_KEY]


def clip(value: str, limit: int) -> str:
    """``value`` cut to MLflow's ``limit`` characters, marked when cut."""
    return value if len(value) <= limit else value[: limit - 15] + "...[truncated]"


def flatten_config(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Every leaf of a config as ``{"dotted.key": "value"}``, within MLflow's limits.

    Mappings recurse; a list is one leaf, its JSON (a swept list reads better whole than as
    ``key.0``, ``key.1``); values are clipped to 6000 characters and stripped of credentials.

    Parameters
    ----------
    cfg : DictConfig or Mapping
        The composed config (the ``hydra`` node, if any, is skipped).
    prefix : str
        Prepended to every key.

    Returns
    -------
    dict of str to str
    """
    out: dict[str, str] = {}

    def walk(node: Any, path: str) -> None:
        if isinstance(node, Mapping):
            if not node and path:
                out[metric_key(path)] = "{}"
            for k, v in node.items():
                walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(node, (list, tuple)):
            text = json.dumps(node, default=str)
            out[metric_key(path)] = clip(redact_credentials(text), MAX_PARAM_VALUE)
        else:
            out[metric_key(path)] = clip(redact_credentials(str(node)), MAX_PARAM_VALUE)

    data = _container(cfg, drop=("hydra",)) if not isinstance(cfg, Mapping) or cfg else {}
    walk(data, prefix)
    return out


def covered_params(configs: Sequence[Any]) -> dict[str, str]:
    """The params of a run that covers several cells: each leaf's value where all cells
    agree, else the JSON list of the distinct values in cell order (``env.name: ["A", "B"]``).
    """
    flats = [flatten_config(c) for c in configs]
    out: dict[str, str] = {}
    for key in dict.fromkeys(k for flat in flats for k in flat):
        values = list(dict.fromkeys(flat[key] for flat in flats if key in flat))
        if len(values) == 1:
            out[key] = values[0]
        else:
            parsed = [_json_or_text(v) for v in values]
            out[key] = clip(json.dumps(parsed, default=str), MAX_PARAM_VALUE)
    return out


def _json_or_text(value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError:
        return value


# --------------------------------------------------------------------------------------------
# User code: the modules of model.allowed_modules


def user_code_metadata(cfg: DictConfig | Mapping[str, Any]) -> dict[str, dict[str, str]]:
    """``{"user_code": {module: sha256}}`` for a product's manifest or a logged model's
    metadata; {} without ``model.allowed_modules`` (the shipped models' records unchanged)."""
    code = model_user_code(cfg)
    return {"user_code": code} if code else {}


def user_code_tags(cfg: DictConfig | Mapping[str, Any]) -> dict[str, str]:
    """:func:`model_user_code` as the ``tmaze.user_code.<module>`` tags of a run."""
    return {metric_key(TAG_USER_CODE + m): sha for m, sha in model_user_code(cfg).items()}


# --------------------------------------------------------------------------------------------
# Code version


def _git(root: Path, *args: str) -> bytes:
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, check=True, timeout=30
    ).stdout


@functools.lru_cache(maxsize=1)
def code_version() -> tuple[str, bool, str]:
    """The git commit, dirty flag and code version of the checkout ``tmaze`` runs from.

    Returns
    -------
    commit : str
        ``git rev-parse HEAD``, or ``"unknown"`` outside a git checkout.
    dirty : bool
        Whether :data:`CODE_PATHS` differ from the commit (tracked changes or untracked files).
    version : str
        See the module docstring; equal versions mean the same code produced a run.
    """
    from importlib.metadata import version as pkg_version

    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():  # an installed package: site-packages is not our checkout
        return "unknown", False, f"nogit-{pkg_version('tmaze')}"
    try:
        commit = _git(root, "rev-parse", "HEAD").decode().strip()
        diff = _git(root, "diff", "HEAD", "--binary", "--", *CODE_PATHS)
        untracked = [
            p
            for p in _git(
                root, "ls-files", "--others", "--exclude-standard", "-z", "--", *CODE_PATHS
            ).split(b"\0")
            if p
        ]
    except (OSError, subprocess.SubprocessError):
        return "unknown", False, f"nogit-{pkg_version('tmaze')}"
    if not diff and not untracked:
        return commit, False, commit
    digest = hashlib.sha256(diff)
    for rel in sorted(untracked):
        digest.update(rel + b"\0")
        with contextlib.suppress(OSError):
            digest.update((root / rel.decode()).read_bytes())
    return commit, True, f"{commit}+dirty.{digest.hexdigest()[:12]}"


def package_versions() -> dict[str, str]:
    """Installed versions of the packages that change results, as ``tmaze.version.<pkg>`` tags."""
    return dict(_package_versions())


@functools.lru_cache(maxsize=1)
def _package_versions() -> dict[str, str]:
    # once a process: every run of a paper stage carries them, and each look-up scans
    # the installed distributions
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[f"tmaze.version.{name}"] = version(name)
        except PackageNotFoundError:
            out[f"tmaze.version.{name}"] = "missing"
    return out


def base_tags() -> dict[str, str]:
    """Code version and package versions: the tags every run of this process carries."""
    commit, dirty, version = code_version()
    return {
        TAG_GIT_COMMIT: commit,
        TAG_GIT_DIRTY: str(dirty).lower(),
        TAG_CODE_VERSION: version,
        **package_versions(),
    }


def hydra_overrides() -> list[str] | None:
    """The task overrides of the running Hydra job (credentials masked), None outside Hydra."""
    try:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return None
        return [redact_credentials(o) for o in HydraConfig.get().overrides.task]
    except Exception:  # a broken Hydra state must not stop tracking
        return None


# --------------------------------------------------------------------------------------------
# Products and upstream lookup


@dataclass(frozen=True)
class Product:
    """A folder one stage writes for later ones.

    Attributes
    ----------
    name : str
        The folder's name in the output directory and among the producing run's artifacts;
        also ``inputs.<name>`` in the config of the stages that consume it.
    stage : str
        The stage that writes it.
    keys : tuple of str
        (Dotted) config keys that determine it.
    inputs : tuple of str
        Products it is made from; their identities enter its hash.
    used_for : str
        How a consuming run uses it (the context of its input dataset).
    """

    name: str
    stage: str
    keys: tuple[str, ...]
    inputs: tuple[str, ...] = ()
    used_for: str = ""  # the MLflow dataset context of a consuming run


DEMOS = Product(
    "demos", "demonstrate", ("seed", "env", "robot", "demonstrator"), used_for="training"
)
CONTROLLERS = Product(
    "controllers",
    "train",
    ("seed", "env", "robot", "demonstrator", "model", "trainer", "protocol.reservoirs"),
    inputs=("demos",),
    used_for="evaluation",
)
PRODUCTS = {p.name: p for p in (DEMOS, CONTROLLERS)}
"""Every product, by name."""


@dataclass(frozen=True)
class Upstream:
    """A consumed product: where it comes from and what it must hash to.

    Attributes
    ----------
    product : str
        Product name (``demos``, ``controllers``).
    source : str
        The run id, or the local path as given.
    run_id : str or None
        The producing run (None for a local folder).
    expected_sha256 : str or None
        Manifest digest recorded on the producing run (None for a local folder, which is
        verified against its own manifest).
    path : Path or None
        The local folder (a local input, or after :func:`fetch`).
    explicit : bool
        Named by ``inputs.<product>`` rather than found by the lookup.
    origin : str
        One line saying which run (or folder, or model) it is, how it was chosen, its
        experiment, when it started and who wrote it (:func:`run_origin`): printed and
        recorded on the consuming run.
    """

    product: str
    source: str
    run_id: str | None
    expected_sha256: str | None
    path: Path | None = None
    explicit: bool = False
    origin: str = ""  # what it is and whose: "run <id> (how chosen) of experiment ..., by <user>"

    @property
    def identity(self) -> str:
        """The run id, or ``sha256:<manifest digest>`` of a local folder."""
        if self.run_id is not None:
            return self.run_id
        assert self.path is not None
        return f"sha256:{manifest_sha256(self.path)}"


def identity(upstream: Upstream | None) -> str:
    """:attr:`Upstream.identity`, or ``none`` when the stage makes the product itself."""
    return "none" if upstream is None else upstream.identity


def product_hash(cfg: DictConfig, product: Product, upstream: Mapping[str, Upstream | None]) -> str:
    """Hash of ``product`` as ``cfg`` and the consumed ``upstream`` products determine it."""
    extra = {name: identity(upstream.get(name)) for name in product.inputs}
    return config_hash(cfg, keys=product.keys, extra=extra)


def current_user() -> str:
    """The user MLflow records as ``mlflow.user`` on the runs this process writes."""
    from mlflow.tracking.context.default_context import _get_user

    return str(_get_user())


def run_user(run: Any) -> str:
    """Who wrote ``run``: its ``mlflow.user`` tag (else MLflow's ``user_id``, else unknown)."""
    return str(run.data.tags.get(TAG_USER) or getattr(run.info, "user_id", "") or "unknown")


@functools.lru_cache(maxsize=64)
def _experiment_name(uri: str, experiment_id: str) -> str:
    from mlflow.tracking import MlflowClient

    try:
        return str(MlflowClient().get_experiment(experiment_id).name)
    except Exception:
        return f"id {experiment_id}"


def _tracking_uri() -> str:
    import mlflow

    return str(mlflow.get_tracking_uri())


def run_origin(run: Any, how: str) -> str:
    """One line naming ``run``, how it was chosen, its experiment, start time and user."""
    import datetime

    started = datetime.datetime.fromtimestamp(run.info.start_time / 1000, datetime.timezone.utc)
    return (
        f"run {run.info.run_id} ({how}) of experiment "
        f"{_experiment_name(_tracking_uri(), run.info.experiment_id)}, started "
        f"{started:%Y-%m-%d %H:%M:%S} UTC by {run_user(run)}"
    )


def signing_key(env_name: str | None) -> bytes | None:
    """The secret in environment variable ``env_name`` (``tracking.sign_key_env``), or None."""
    import os

    value = os.environ.get(env_name) if env_name else None
    return value.encode() if value else None


def product_signature(key: bytes, product: str, product_hash: str, sha256: str) -> str:
    """HMAC-SHA256 binding a product's manifest digest to its name and product hash."""
    import hmac

    message = f"tmaze-product-v1\n{product}\n{product_hash}\n{sha256}".encode()
    return hmac.new(key, message, hashlib.sha256).hexdigest()


def signature_verifies(key: bytes, tags: Mapping[str, str], product: str) -> bool:
    """Whether a producing run's tags carry a valid signature of its ``product``."""
    import hmac

    sha = tags.get(TAG_SHA256 + product)
    product_tag = tags.get(TAG_PRODUCT + product)
    signature = tags.get(TAG_HMAC + product)
    if not (sha and product_tag and signature):
        return False
    return hmac.compare_digest(signature, product_signature(key, product, product_tag, sha))


def find_runs(
    experiment_ids: Sequence[str],
    tags: Mapping[str, str],
    max_results: int = 1,
    status: str = "FINISHED",
    user: str | None = None,
) -> list[Any]:
    """Runs of ``experiment_ids`` with ``status`` and these tag values, newest first; only
    those written by ``user`` (their ``mlflow.user`` tag) when it is given."""
    from mlflow.tracking import MlflowClient

    clauses = [f"attributes.status = '{status}'"]
    clauses += [f"tags.`{k}` = '{v}'" for k, v in tags.items()]
    quotable = user is not None and "'" not in user and "\\" not in user
    if quotable:
        clauses.append(f"tags.`{TAG_USER}` = '{user}'")
    runs = MlflowClient().search_runs(
        experiment_ids=list(experiment_ids),
        filter_string=" and ".join(clauses),
        order_by=["attributes.start_time DESC"],
        max_results=max_results if user is None or quotable else 1000,
    )
    if user is not None:  # also checked here: the filter is exact, never a pattern
        runs = [r for r in runs if r.data.tags.get(TAG_USER) == user][:max_results]
    return runs


def _explicit(spec: str, product: Product, tracking_on: bool, key: bytes | None = None) -> Upstream:
    """The upstream product ``inputs.<name>`` names: a logged model, a local folder, or a
    run of the store; with a signing ``key`` (``tracking.sign_key_env``) a run's product is
    taken only if its HMAC verifies -- a local folder is the user's own choice of trust."""
    if spec.startswith("models:/") and tracking_on:  # a logged controller set (the serve stage)
        import tempfile

        from tmaze.tracking.models import download_model_controllers

        folder, sha = download_model_controllers(
            spec, Path(tempfile.mkdtemp(prefix="tmaze-model-"))
        )
        origin = f"logged model {spec} (named by inputs.{product.name})"
        return Upstream(product.name, spec, None, sha, folder, explicit=True, origin=origin)
    path = Path(spec)
    if path.exists():
        folder = path if path.is_dir() else path.parent
        if not (folder / "manifest.json").is_file():
            raise ProductError(
                f"inputs.{product.name}: {spec} is not a {product.name} folder written by the "
                f"{product.stage} stage (no manifest.json)"
            )
        origin = f"local folder {folder} (named by inputs.{product.name})"
        return Upstream(product.name, spec, None, None, folder, explicit=True, origin=origin)
    if not tracking_on:
        raise ProductError(
            f"inputs.{product.name}: {spec!r} is not an existing path (and tracking is off, so "
            f"it cannot be a run id)"
        )
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from tmaze.config import RUNS_URI_PATTERN

    uri = RUNS_URI_PATTERN.fullmatch(spec)
    if uri is not None:  # runs:/<run id>/<product>: the product of that run
        if uri.group(2).strip("/") != product.name:
            raise ProductError(
                f"inputs.{product.name}: {spec!r} names artifact {uri.group(2)!r}; "
                f"expected runs:/<run id>/{product.name}"
            )
        spec = uri.group(1)
    try:
        run = MlflowClient().get_run(spec)
    except MlflowException:
        raise ProductError(
            f"inputs.{product.name}: {spec!r} is neither an existing path nor a run of the store"
        ) from None
    tags = run.data.tags
    if tags.get(TAG_STAGE) != product.stage or tags.get(TAG_KIND) != "stage":
        raise ProductError(
            f"inputs.{product.name}: run {spec} is a {tags.get(TAG_STAGE, 'non-stage')!r} run; "
            f"{product.name} come from a {product.stage!r} run"
        )
    if run.info.status != "FINISHED":
        raise ProductError(f"inputs.{product.name}: run {spec} is {run.info.status}, not FINISHED")
    sha = tags.get(TAG_SHA256 + product.name)
    if sha is None:
        raise ProductError(
            f"inputs.{product.name}: run {spec} records no sha256 of its {product.name}; "
            f"refusing to use it"
        )
    if key is not None and not signature_verifies(key, tags, product.name):
        raise ProductError(
            f"inputs.{product.name}: run {spec}'s {product.name} is not signed with the key of "
            f"tracking.sign_key_env; refusing to use it (name its downloaded folder to use it "
            f"unsigned)"
        )
    origin = run_origin(run, f"named by inputs.{product.name}")
    if key is not None:
        origin += ", signature verified"
    return Upstream(product.name, spec, spec, sha, None, explicit=True, origin=origin)


def resolve_inputs(
    cfg: DictConfig, names: Sequence[str], experiment_id: str | None
) -> dict[str, Upstream | None]:
    """Find the products ``names`` that a stage with config ``cfg`` consumes.

    ``inputs.<name>`` set: that local folder (or a file in it), or that run (anywhere in the
    store). Unset: the latest FINISHED ``<product stage>`` run of the experiment
    ``experiment_id`` whose product hash (resolved recursively over the product's own inputs)
    and code version match; None when there is none or tracking is off.

    Raises
    ------
    ProductError
        An explicit input that does not exist, is not of the right stage or not finished, or
        records no checksum.
    """
    resolved: dict[str, Upstream | None] = {}

    def resolve(name: str) -> Upstream | None:
        if name in resolved:
            return resolved[name]
        product = PRODUCTS[name]
        spec = OmegaConf.select(cfg, f"inputs.{name}", default=None)
        key = signing_key(OmegaConf.select(cfg, "tracking.sign_key_env", default=None))
        if spec is not None:
            found: Upstream | None = _explicit(str(spec), product, experiment_id is not None, key)
        elif experiment_id is None:
            found = None
        else:
            upstream = {n: resolve(n) for n in product.inputs}
            tags = {
                TAG_KIND: "stage",
                TAG_STAGE: product.stage,
                TAG_PRODUCT + name: product_hash(cfg, product, upstream),
                TAG_CODE_VERSION: code_version()[2],
            }
            # only the current user's runs: another writer's is used only when named
            runs = find_runs([experiment_id], tags, 1 if key is None else 50, user=current_user())
            how = "the latest matching run of yours"
            if key is not None:  # and only products signed with the key
                runs = [r for r in runs if signature_verifies(key, r.data.tags, name)][:1]
                how = "the latest matching run of yours, signature verified"
            found = None
            if runs:
                run = runs[0]
                sha = run.data.tags.get(TAG_SHA256 + name)
                origin = run_origin(run, how)
                found = (
                    None
                    if sha is None
                    else Upstream(name, run.info.run_id, run.info.run_id, sha, origin=origin)
                )
        resolved[name] = found
        return found

    return {name: resolve(name) for name in names}


def download_artifact(run_id: str, rel_path: str, dst: Path | str | None = None) -> Path:
    """Local path of artifact ``rel_path`` of ``run_id`` (copied into ``dst`` or a temp dir).

    Parameters
    ----------
    run_id : str
    rel_path : str
        Run-relative artifact path, e.g. ``"demos"``.
    dst : Path or str, optional
        Directory to download into; default a fresh temporary directory.
    """
    import tempfile

    import mlflow

    dst = Path(dst) if dst is not None else Path(tempfile.mkdtemp(prefix="tmaze-artifact-"))
    dst.mkdir(parents=True, exist_ok=True)
    local = mlflow.artifacts.download_artifacts(
        run_id=run_id, artifact_path=rel_path, dst_path=str(dst)
    )
    return Path(local)


def fetch(upstream: Upstream, dst: Path) -> Upstream:
    """``upstream`` with a local ``path`` (downloaded into ``dst`` when it is a run's)."""
    if upstream.path is not None:
        return upstream
    assert upstream.run_id is not None
    path = download_artifact(upstream.run_id, upstream.product, dst / upstream.run_id)
    return dataclasses.replace(upstream, path=path)


def lineage_dataset(product: str, folder: Path, run_id: str | None) -> Any:
    """An MLflow dataset naming a product folder, for the run's inputs (the Dataset column).

    Parameters
    ----------
    product : str
        Product name (``demos``, ``controllers``).
    folder : Path
        The product folder (its manifest gives the digest and the env / sensors facts).
    run_id : str or None
        The run whose artifact the product is (None: a local folder).

    Returns
    -------
    mlflow.data.meta_dataset.MetaDataset
        Named ``<product>-<env>-s<sensors>``, digest = the manifest's sha256 (16 digits),
        source = the producing run's artifact folder (or the local folder).
    """
    import warnings

    from mlflow.data.dataset_source_registry import resolve_dataset_source
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.data.sources import LocalArtifactDatasetSource

    meta = json.loads((folder / "manifest.json").read_text()).get("metadata", {})
    if run_id is not None:
        from mlflow.tracking import MlflowClient

        location = f"{MlflowClient().get_run(run_id).info.artifact_uri}/{product}"
    else:
        location = str(folder.resolve())
    try:
        with warnings.catch_warnings():  # "can be interpreted in multiple ways": all local
            warnings.simplefilter("ignore")
            source = resolve_dataset_source(location)
    except Exception:  # a scheme without a dataset source (mlflow-artifacts:/)
        source = LocalArtifactDatasetSource(location)
    name = f"{product}-{meta.get('env', '')}-s{meta.get('sensors', '')}"
    return MetaDataset(source=source, name=name, digest=manifest_sha256(folder)[:16])


def made_dataset(
    cfg: DictConfig, product: Product, run_id: str | None, models: Sequence[Any] = ()
) -> Any:
    """An MLflow dataset naming a product a run made for itself, in this process (the
    ``paper`` stage's demonstrations and controllers, an ``evaluate`` run that trained its
    own controllers): the Dataset column of a run that read no demonstrate or train run.

    Parameters
    ----------
    cfg : DictConfig
        The config the product was made with (a cell's).
    product : Product
        :data:`DEMOS` or :data:`CONTROLLERS`.
    run_id : str or None
        The run that made it.
    models : sequence of tmaze.tracking.models.LoggedControllers
        Where the controllers were logged (their source is then the first one's
        ``models:/`` URI); none: the run's.

    Returns
    -------
    mlflow.data.meta_dataset.MetaDataset
        Named ``<product>-<env>-s<sensors>`` like the chain's datasets; digest the product
        hash (:func:`product_hash`, 16 digits: what determines it, the made demonstrations
        counted as ``none`` upstream); source a code source naming the run, its stage
        function and (for controllers) the logged models.
    """
    from mlflow.data.code_dataset_source import CodeDatasetSource
    from mlflow.data.meta_dataset import MetaDataset

    upstream = dict.fromkeys(product.inputs)
    tags = {"mlflow.source.name": f"made in run {run_id}", "tmaze.product": product.name}
    if models:
        tags["tmaze.models"] = " ".join(f"models:/{m.model_id}" for m in models)
    name = f"{product.name}-{cfg.env.name}-s{cfg.robot.n_sensors}"
    digest = product_hash(cfg, product, upstream)[:16]
    return MetaDataset(source=CodeDatasetSource(tags), name=name, digest=digest)
