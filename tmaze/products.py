"""Products: the folders a stage writes for later stages, each with a checksummed manifest.

A product is a directory holding data files (``.npz`` arrays, ``.yaml``, ``.json``) and a
``manifest.json`` that names its kind and format and the sha256 of every file. Readers call
:func:`read_manifest`, which checks every listed file against its digest (and, when the caller
knows it from the producing run's record, the manifest's own digest) before anything is
loaded, so a truncated, swapped or tampered file is refused with one line instead of silently
feeding a later stage. Nothing here deserialises code: manifests are JSON and data files are
read by their owners with ``allow_pickle=False`` or a safe YAML loader.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"

_CHUNK = 1 << 20  # [bytes] read size while hashing


class ProductError(ValueError):
    """A product is missing, incomplete, of the wrong kind, or fails its checksum.

    The message is one line naming the product and what is wrong; the exception pickles
    (launcher workers send exceptions back to the parent process).
    """


def sha256_file(path: Path | str) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(
    directory: Path | str,
    kind: str,
    format_version: str,
    files: Sequence[str],
    metadata: Mapping[str, Any] | None = None,
) -> str:
    """Write ``directory/manifest.json`` listing ``files`` with their sha256.

    Parameters
    ----------
    directory : Path or str
        The product folder; every name in ``files`` is relative to it and already written.
    kind : str
        What the product is, e.g. ``"controllers"`` or ``"demonstrations"``.
    format_version : str
        e.g. ``"tmaze.controllers/1"``; readers refuse formats they do not know.
    files : sequence of str
        Data files of the product (not the manifest itself).
    metadata : mapping, optional
        JSON-serialisable facts about the product (config keys, counts, seeds).

    Returns
    -------
    str
        sha256 of the manifest file, to record on the producing run.
    """
    directory = Path(directory)
    manifest = {
        "kind": kind,
        "format": format_version,
        "files": {name: sha256_file(directory / name) for name in files},
        "metadata": dict(metadata or {}),
    }
    path = directory / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str) + "\n")
    return sha256_file(path)


def manifest_sha256(directory: Path | str) -> str:
    """sha256 of a product's ``manifest.json`` (what the producing run records)."""
    return sha256_file(Path(directory) / MANIFEST)


def read_arrays(path: Path | str, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Every array of an ``.npz`` data file, read without unpickling anything.

    Parameters
    ----------
    path : Path or str
        The ``.npz`` file (its checksum already verified by :func:`read_manifest`).
    names : sequence of str, optional
        Arrays the file must hold; a missing one is refused.

    Returns
    -------
    dict of str to numpy.ndarray

    Raises
    ------
    ProductError
        A file that is not an ``.npz`` archive of plain arrays (pickled objects, a damaged
        zip, a truncated member) or lacks one of ``names``.
    """
    import zipfile

    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ProductError(f"{path}: not readable as arrays ({err})") from None
    missing = [name for name in names or () if name not in arrays]
    if missing:
        raise ProductError(f"{path}: lacks the arrays {', '.join(missing)}")
    return arrays


def read_manifest(
    directory: Path | str,
    kind: str,
    formats: Sequence[str],
    expected_sha256: str | None = None,
) -> dict[str, Any]:
    """Read and verify a product's manifest and every file it lists.

    Parameters
    ----------
    directory : Path or str
        The product folder.
    kind : str
        The kind the caller expects.
    formats : sequence of str
        Formats the caller can read.
    expected_sha256 : str, optional
        Digest of ``manifest.json`` recorded when the product was written (e.g. an MLflow
        run tag); when given, a manifest rewritten after the fact is refused too.

    Returns
    -------
    dict
        The manifest: ``kind``, ``format``, ``files`` (name -> sha256), ``metadata``.

    Raises
    ------
    ProductError
        Missing manifest or file, unknown kind or format, or any digest mismatch.
    """
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ProductError(f"{directory}: no {MANIFEST}; not a product written by a tmaze stage")
    if expected_sha256 is not None and sha256_file(path) != expected_sha256:
        raise ProductError(
            f"{path}: sha256 differs from the one recorded when it was written; refusing to use it"
        )
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProductError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise ProductError(f"{path}: not a tmaze manifest")
    if manifest.get("kind") != kind:
        raise ProductError(f"{path}: a {manifest.get('kind')!r} product, expected {kind!r}")
    if manifest.get("format") not in formats:
        raise ProductError(
            f"{path}: format {manifest.get('format')!r}; this tmaze reads {', '.join(formats)}"
        )
    for name, digest in manifest["files"].items():
        file = directory / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise ProductError(f"{path}: file name {name!r} leaves the product folder")
        if not file.is_file():
            raise ProductError(f"{directory}: {name} is listed in {MANIFEST} but missing")
        if sha256_file(file) != digest:
            raise ProductError(
                f"{file}: sha256 does not match {MANIFEST} (truncated or replaced); refusing to use it"
            )
    return manifest
