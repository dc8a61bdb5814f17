"""Products: the folders a stage writes for later stages, each with a checksummed manifest.

A product is a directory holding data files (``.npz`` arrays, ``.yaml``, ``.json``) and a
``manifest.json`` that names its kind and format and the sha256 of every file. Readers call
:func:`read_manifest`, which checks every listed file against its digest (and, when the caller
knows it from the producing run's record, the manifest's own digest) before anything is
loaded, so a truncated, swapped or tampered file is refused with one line instead of silently
feeding a later stage. A manifest lists exactly the files its kind has (:data:`PRODUCT_FILES`):
one that lists none verifies nothing, and is refused like one that lacks a file or adds one.

Whoever can write the store can rewrite a manifest too, so the digests only catch damage;
what a product's files *say* is checked by their owners as data from a stranger. Nothing here
deserialises code: manifests are JSON, arrays are read with ``allow_pickle=False``
(:func:`read_arrays`) and YAML with :func:`read_yaml` -- plain data, no tags, no aliases, no
duplicate keys, and interpolations such as ``${oc.env:HOME}`` refused, never resolved.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import yaml

MANIFEST = "manifest.json"

#: The data files each product kind has, exactly: a manifest of that kind must list these and
#: no others (kinds not named here must list at least one file).
PRODUCT_FILES: dict[str, tuple[str, ...]] = {
    "controllers": ("model.yaml", "weights.npz"),
    "demonstrations": ("demos.npz",),
}

#: [bytes] the largest YAML file :func:`read_yaml` reads (a model file is well under 1 kB).
MAX_YAML_BYTES = 1 << 20
#: [bytes] the largest ``manifest.json`` :func:`read_manifest` reads (one is about 1 kB).
MAX_MANIFEST_BYTES = 1 << 20
#: [bytes] the most an ``.npz`` file's arrays may hold uncompressed (:func:`read_arrays`): a
#: paper run's controllers are ~20 MB, 400 demonstrations ~10 MB.
MAX_ARRAY_BYTES = 1 << 32
#: The most arrays an ``.npz`` file may hold (a paper run's controllers hold ~100).
MAX_ARRAY_MEMBERS = 100_000

_CHUNK = 1 << 20  # [bytes] read size while hashing
_SHA256 = re.compile(r"[0-9a-f]{64}")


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
        _check_npz_members(Path(path))
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except ProductError:
        raise
    except (*_ARCHIVE_ERRORS, zipfile.BadZipFile, zipfile.LargeZipFile) as err:
        raise ProductError(f"{path}: not readable as arrays ({_one_line(err)})") from None
    missing = [name for name in names or () if name not in arrays]
    if missing:
        raise ProductError(f"{path}: lacks the arrays {', '.join(missing)}")
    return arrays


#: What a damaged or hostile archive raises while it is read (an unsupported compression
#: method is NotImplementedError, an encrypted member RuntimeError, a bad header struct.error).
_ARCHIVE_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    OSError,
    EOFError,
    KeyError,
    NotImplementedError,
    RuntimeError,
    OverflowError,
    MemoryError,
    UnicodeDecodeError,
)


def _check_npz_members(path: Path) -> None:
    """Before numpy allocates anything: every member of the archive is a ``.npy`` array,
    named once, of a format version numpy reads without ``allow_pickle``, whose header's
    dtype holds no objects and whose declared shape accounts for exactly its bytes, the
    whole at most :data:`MAX_ARRAY_BYTES` -- so a header that declares a huge shape, or a
    compressed member that inflates past the limit, is refused instead of allocated."""
    import struct
    import zipfile

    import numpy as np

    fmt = np.lib.format
    readers = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
    if not path.is_file():
        raise ProductError(f"{path}: not a regular file")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, *_ARCHIVE_ERRORS, struct.error) as err:
        raise ProductError(f"{path}: not readable as arrays ({_one_line(err)})") from None
    with archive:
        infos = archive.infolist()
        if len(infos) > MAX_ARRAY_MEMBERS:
            raise ProductError(
                f"{path}: {len(infos)} arrays; a product file holds at most {MAX_ARRAY_MEMBERS}"
            )
        names = [info.filename for info in infos]
        if len(set(names)) != len(names):
            raise ProductError(f"{path}: an archive member is named twice")
        total = sum(info.file_size for info in infos)
        if total > MAX_ARRAY_BYTES:
            raise ProductError(
                f"{path}: its arrays hold {total} bytes; a product file holds at most "
                f"{MAX_ARRAY_BYTES}"
            )
        for info in infos:
            name = info.filename
            if not name.endswith(".npy") or info.is_dir():
                raise ProductError(f"{path}: member {_clip(name)} is not a .npy array")
            try:
                with archive.open(info) as member:
                    version = fmt.read_magic(member)
                    if version not in readers:
                        raise ProductError(
                            f"{path}: {name} is .npy format {version}; this tmaze reads 1.0 and 2.0"
                        )
                    shape, _, dtype = readers[version](member)
                    header = member.tell()
            except ProductError:
                raise
            except (zipfile.BadZipFile, *_ARCHIVE_ERRORS, struct.error) as err:
                raise ProductError(
                    f"{path}: {name}: not a readable array ({_one_line(err)})"
                ) from None
            if dtype.hasobject:
                raise ProductError(
                    f"{path}: {name} holds Python objects; a product holds plain arrays"
                )
            size = dtype.itemsize * int(np.prod(shape, dtype=object))
            if header + size != info.file_size:
                raise ProductError(
                    f"{path}: {name} declares {dtype} of shape {_clip(shape)} ({size} bytes) but "
                    f"holds {info.file_size - header}"
                )


def read_manifest(
    directory: Path | str,
    kind: str,
    formats: Sequence[str],
    expected_sha256: str | None = None,
    files: Sequence[str] | None = None,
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
    files : sequence of str, optional
        The data files the product has, exactly; default :data:`PRODUCT_FILES` of ``kind``
        (or, for a kind not listed there, any non-empty list).

    Returns
    -------
    dict
        The manifest: ``kind``, ``format``, ``files`` (name -> sha256), ``metadata`` (a
        mapping, empty if the manifest has none).

    Raises
    ------
    ProductError
        Missing manifest or file, unknown kind or format, a file list other than the kind's,
        metadata that is not a mapping, or any digest mismatch.
    """
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ProductError(f"{directory}: no {MANIFEST}; not a product written by a tmaze stage")
    if expected_sha256 is not None and sha256_file(path) != expected_sha256:
        raise ProductError(
            f"{path}: sha256 differs from the one recorded when it was written; refusing to use it"
        )
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise ProductError(
            f"{path}: {path.stat().st_size} bytes; a manifest is at most {MAX_MANIFEST_BYTES}"
        )
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ProductError(f"{path}: not valid JSON ({_one_line(err)})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise ProductError(f"{path}: not a tmaze manifest")
    if manifest.get("kind") != kind:
        raise ProductError(f"{path}: a {_clip(manifest.get('kind'))} product, expected {kind!r}")
    if manifest.get("format") not in formats:
        raise ProductError(
            f"{path}: format {_clip(manifest.get('format'))}; this tmaze reads {', '.join(formats)}"
        )
    manifest.setdefault("metadata", {})
    if not isinstance(manifest["metadata"], dict):
        raise ProductError(f"{path}: metadata is not a mapping; a manifest's metadata is an object")
    required = tuple(files) if files is not None else PRODUCT_FILES.get(kind)
    listed = sorted(manifest["files"])
    if (required is not None and listed != sorted(required)) or not listed:
        exactly = ", ".join(sorted(required)) if required else "at least one file"
        raise ProductError(
            f"{path}: lists the files {_clip(listed)}; a {kind!r} product lists exactly {exactly}"
        )
    for name, digest in manifest["files"].items():
        file = directory / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise ProductError(f"{path}: file name {name!r} leaves the product folder")
        if not isinstance(digest, str) or not _SHA256.fullmatch(digest):
            raise ProductError(
                f"{path}: the sha256 of {name} is {_clip(digest)}, not a sha256 (64 hex digits)"
            )
        if not file.is_file():
            raise ProductError(f"{directory}: {name} is listed in {MANIFEST} but missing")
        if sha256_file(file) != digest:
            raise ProductError(
                f"{file}: sha256 does not match {MANIFEST} (truncated or replaced); refusing to use it"
            )
    return manifest


def _clip(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


#: ``context`` of the YAML errors plain data adds to YAML's own (an alias, a duplicate key)
_PLAIN = "plain data"


class _PlainLoader(yaml.SafeLoader):
    """YAML as plain data: mappings, lists, strings, numbers, booleans and null only.

    Refused, with the line: any tag beyond those (``!!python/...``, ``!custom``, timestamps,
    binary, sets), aliases, and a key given twice in one mapping.
    """

    yaml_constructors: ClassVar[dict] = {
        tag: constructor
        for tag, constructor in yaml.SafeLoader.yaml_constructors.items()
        if tag is None
        or tag.rpartition(":")[2] in ("null", "bool", "int", "float", "str", "seq", "map")
    }

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                _PLAIN, None, f"an alias (*{event.anchor}); product YAML has none", event.start_mark
            )
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:
                    continue  # an unhashable key: SafeLoader's own error follows
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        _PLAIN,
                        None,
                        f"duplicate key {_clip(key)} (first on line {first + 1})",
                        key_node.start_mark,
                    )
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _interpolation(value: Any, where: str = "") -> tuple[str, str] | None:
    """The first string (key or value) of ``value`` holding ``${``, with where it is."""
    if isinstance(value, str):
        return (where, value) if "${" in value else None
    if isinstance(value, Mapping):
        for k, v in value.items():
            found = _interpolation(k, where) or _interpolation(v, f"{where}.{k}".lstrip("."))
            if found:
                return found
    if isinstance(value, list):
        for i, v in enumerate(value):
            found = _interpolation(v, f"{where}[{i}]")
            if found:
                return found
    return None


def read_yaml(path: Path | str) -> Any:
    """A product's YAML file as plain data, read as data from a stranger.

    Parameters
    ----------
    path : Path or str
        The file (its checksum already verified by :func:`read_manifest`).

    Returns
    -------
    dict, list, str, int, float, bool or None
        Nothing is resolved: a product's YAML was written resolved, so a ``${...}``
        interpolation in it was planted and is refused rather than evaluated.

    Raises
    ------
    ProductError
        One line naming the file (and the line where the parser knows it): larger than
        :data:`MAX_YAML_BYTES`, not UTF-8, a tab character, a syntax error, a tag other than
        plain data's (``!!python/...``), an alias, a duplicate key, nesting too deep for the
        parser, or an interpolation.
    """
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_YAML_BYTES:
        raise ProductError(
            f"{path}: {size} bytes; a product's YAML file is at most {MAX_YAML_BYTES}"
        )
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ProductError(f"{path}: not UTF-8 ({_one_line(err)})") from None
    if "\t" in text:
        line = text[: text.index("\t")].count("\n") + 1
        raise ProductError(f"{path} line {line}: a tab character; product YAML indents with spaces")
    try:
        data = yaml.load(text, Loader=_PlainLoader)
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"{path} line {mark.line + 1}" if mark is not None else str(path)
        problem = " ".join(str(err.problem or err.context or type(err).__name__).split())
        ours = err.context == _PLAIN
        raise ProductError(
            f"{where}: {problem}" if ours else f"{where}: not valid YAML ({problem})"
        ) from None
    except yaml.YAMLError as err:
        raise ProductError(f"{path}: not valid YAML ({_one_line(err)})") from None
    except RecursionError:
        raise ProductError(f"{path}: nested too deeply for plain data") from None
    try:
        found = _interpolation(data)
    except RecursionError:
        raise ProductError(f"{path}: nested too deeply for plain data") from None
    if found:
        key, value = found
        first = value.splitlines()[0] if value.strip() else value
        lines = text.splitlines()
        line = next((i + 1 for i, ln in enumerate(lines) if first in ln and "${" in ln), 1)
        raise ProductError(
            f"{path} line {line}: {key or 'a key'} holds the interpolation {_clip(value)}; "
            "product YAML is plain data and is never resolved"
        )
    return data
