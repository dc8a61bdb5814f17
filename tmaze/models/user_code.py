"""The code of a model's own node modules: the sha256 of every module named in
``model.allowed_modules``, found and read without importing (running) it.

Custom node classes live outside the git checkout, so the code version does not cover them;
:mod:`tmaze.tracking.provenance` puts these digests into every hash that covers ``model``
(an edited node recomputes), and :func:`tmaze.config.validate` calls :func:`model_user_code`
so that a listed module that cannot be read is a one-line config error before any run.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

_USER_CODE_ALLOWED = (
    "modules found on sys.path (PYTHONPATH) whose files can be read: their source is part of "
    "a run's identity"
)


def _module_spec(name: str) -> Any:
    """The import spec of module ``name``, found without executing any module.

    ``importlib.util.find_spec("a.b")`` imports (runs) package ``a`` first; so only the
    top-level name goes to :func:`importlib.util.find_spec` (meta path finders, no module
    code) and each further part is looked up by :class:`importlib.machinery.PathFinder` in
    the ``submodule_search_locations`` of its parent's spec. What that implies: a package
    whose ``__init__`` rewrites its ``__path__`` or installs its own finder is resolved as its
    folders stand, not as importing it would; an already imported module is its loaded spec.
    """
    import importlib.machinery
    import importlib.util
    import sys

    loaded = sys.modules.get(name)
    if loaded is not None:
        return getattr(loaded, "__spec__", None)
    top, *rest = name.split(".")
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):  # ValueError: a loaded top-level module without a spec
        return None
    for i in range(1, len(rest) + 1):
        if spec is None or spec.submodule_search_locations is None:
            return None
        parts = ".".join(name.split(".")[: i + 1])
        spec = importlib.machinery.PathFinder.find_spec(
            parts, list(spec.submodule_search_locations)
        )
    return spec


def _module_files(spec: Any) -> list[tuple[str, Path]] | None:
    """``(relative path, path)`` of the files that make module ``spec``, sorted: a package's
    every source, bytecode or extension file under its folders (not ``__pycache__``); a
    single module's own file (``.py``, or a compiled extension's bytes). None: no files
    (a built-in or frozen module)."""
    import importlib.machinery

    if spec.submodule_search_locations is not None:  # a package, regular or namespace
        suffixes = tuple(importlib.machinery.all_suffixes())
        files = []
        for location in spec.submodule_search_locations:
            root = Path(location)
            for path in root.rglob("*"):
                rel = path.relative_to(root)
                if path.name.endswith(suffixes) and "__pycache__" not in rel.parts:
                    files.append((rel.as_posix(), path))
        return sorted(files)
    if spec.origin is None or not spec.has_location:
        return None
    origin = Path(spec.origin)
    return [(origin.name, origin)]


def user_code(modules: Sequence[str], key: str = "model.allowed_modules") -> dict[str, str]:
    """The sha256 of the source of each module, found and read without importing it.

    Parameters
    ----------
    modules : sequence of str
        Dotted module names (``model.allowed_modules``, checked by
        :func:`tmaze.models.graph.module_allowlist`).
    key : str
        Config key of the list (for the error message).

    Returns
    -------
    dict of str to str
        Module name -> 64 hex digits: sha256 over its files (:func:`_module_files`), each as
        its path relative to the module's folder, its length and its bytes. Where the module
        lives does not enter it: the same code in another checkout hashes the same.

    Raises
    ------
    tmaze.errors.ConfigError
        ``<key>[i]``: a module that cannot be found, has no files (built-in) or cannot be read.
    """
    from tmaze.errors import ConfigError, shown

    out = {}
    for i, name in enumerate(modules):
        spec = _module_spec(name)
        if spec is None:
            raise ConfigError(f"{key}[{i}]", f"{shown(name)} cannot be found", _USER_CODE_ALLOWED)
        files = _module_files(spec)
        if files is None:
            problem = f"{shown(name)} is {spec.origin or 'not a file'}: no source to hash"
            raise ConfigError(f"{key}[{i}]", problem, _USER_CODE_ALLOWED)
        digest = hashlib.sha256()
        for rel, path in files:
            try:
                data = path.read_bytes()
            except OSError as err:
                problem = f"{shown(name)}: cannot read {path} ({err.strerror or err})"
                raise ConfigError(f"{key}[{i}]", problem, _USER_CODE_ALLOWED) from None
            digest.update(f"{rel}\0{len(data)}\0".encode())
            digest.update(data)
        out[name] = digest.hexdigest()
    return out


def model_user_code(cfg: Mapping[str, Any]) -> dict[str, str]:
    """:func:`user_code` of a composed config's ``model.allowed_modules`` ({} without any).

    Read afresh at every call (a few small files): an edit made within one process counts.
    """
    model = cfg.get("model")  # a DictConfig is a Mapping too
    value = model.get("allowed_modules") if isinstance(model, Mapping) else None
    if not value:
        return {}
    from tmaze.models.graph import module_allowlist  # imports reservoirpy: only when needed

    return user_code(module_allowlist(value))
