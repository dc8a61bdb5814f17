"""Plant products and see every one refused with one line or used exactly as written
(issue 19, item 7: the planted-product kinds the config fuzzer never tried).

    python -m benchmarks.fuzz_products              # ~600 plants of every family
    python -m benchmarks.fuzz_products --quick      # a few of each family
    python -m benchmarks.fuzz_products --cases 2000 --seed 3

Whoever can write the store can write any file of a product *and* its manifest, so most
plants rewrite the digests too (``planted``); the rest leave them as they were (``stale``:
damage, or a hand edit without the manifest). Each plant starts from a real product -- a
trained 20-unit ESN's controllers and a demonstrations dataset, made once per run -- and
applies one random mutation of a family:

* ``sparse``: an index, indptr, data or shape part of a CSR weight set out of range, shuffled,
  truncated, extended, re-typed or re-shaped;
* ``dense``: the readout's ``Wout`` or ``bias`` transposed, re-shaped, re-typed, non-finite;
* ``keys``: an array dropped, added under a hostile or a plausible name, renamed;
* ``archive``: ``weights.npz`` truncated, bytes flipped, replaced by noise, a member that is
  not an array, a pickled object array, a header that declares a huge shape, a ``.npy``
  format numpy cannot read safely;
* ``manifest``: no files, one file missing or added, bad digests, not JSON, metadata
  (``n_controllers``, ``node_dims``, ``names``, ``output_scale``) out of range or mistyped;
* ``model_file``: ``model.yaml`` naming its own allowlist, a module outside the user's, a
  ``!!python`` tag, an interpolation, a tab, a duplicate key, a graph other than the weights';
* ``files``: a product file replaced by a directory, a FIFO, a symlink to ``/dev/zero`` or to
  a file outside the product, an empty file;
* ``dataset``: a demonstrations dataset's arrays re-typed, re-shaped, non-finite, out of
  range, dropped or added, its metadata contradicting its arrays.

Every plant is loaded by the consumer a stage uses (``load_controllers_input`` then a
reservoirpy run and a batched-engine step; ``load_demos_input`` then a training) in a worker
process, so a segfault or an abort is seen as one. Each ends as one of

* ``refused``: one line of :class:`~tmaze.products.ProductError`;
* ``used``: loaded, and every weight the controller runs is the array on disk (the trust
  model: a well-formed plant is used as written; signing, ``tracking.sign_key_env``, is what
  refuses it at look-up) -- for a ``stale`` plant only if its bytes did not change;
* ``unverified``: a ``stale`` plant whose files changed, loaded anyway;
* ``nonsense``: loaded, but what runs differs from what is on disk;
* ``traceback``: any other exception; ``crash``: the worker died (a signal, an abort);
  ``hang``: no answer within ``--timeout``.

Counts per family and kind are printed and written to
``benchmarks/fuzz_products_results.json`` with every case that is not ``refused`` or ``used``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FAMILIES = ("sparse", "dense", "keys", "archive", "manifest", "model_file", "files", "dataset")
KINDS = ("refused", "used", "unverified", "nonsense", "traceback", "crash", "hang")
CLEAN = ("refused", "used")

#: The products' config: a 20-unit ESN on the quick protocol (7 sensors, 14 inputs).
PRODUCT_OVERRIDES = ("debug=quick", "model.nodes.reservoir.units=20", "tracking=off")
W, WIN = "0/reservoir/W/csr_array", "0/reservoir/Win/csr_array"
WOUT, BIAS = "0/readout/Wout", "0/readout/bias"


@dataclass(frozen=True)
class Plant:
    """One planted product: its family, what was done, and whether the digests were
    rewritten to match (``planted``) or left as they were (``stale``)."""

    family: str
    mutation: str
    planted: bool
    directory: str
    kind: str  # "controllers" or "demonstrations"


@dataclass
class Outcome:
    family: str
    mutation: str
    planted: bool
    kind: str
    detail: str
    seconds: float


# --- the pristine products ------------------------------------------------------------------


def make_products(root: Path) -> dict[str, Path]:
    """A controllers product and a demonstrations dataset under ``root``, from the quick
    protocol's config (:data:`PRODUCT_OVERRIDES`)."""
    from tmaze.app import compose_config
    from tmaze.models.store import save_controllers
    from tmaze.protocol import train_one
    from tmaze.stages import save_dataset

    cfg = compose_config("train", list(PRODUCT_OVERRIDES))
    trained = train_one(cfg, 0)
    controllers, dataset = root / "controllers", root / "dataset"
    save_controllers([trained.controller], cfg.model, controllers, {"seed": 0})
    save_dataset(trained.demos, cfg, dataset)
    return {"controllers": controllers, "demonstrations": dataset}


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _rewrite_digests(directory: Path) -> None:
    """What a planter with write access does: the manifest's digests made to match."""
    from tmaze.products import MANIFEST, sha256_file

    path = directory / MANIFEST
    if not path.is_file():
        return  # the mutation replaced it (a FIFO or /dev/zero would never end a read)
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return  # the mutation broke the manifest itself
    if not isinstance(files, dict):
        return
    for name in files:
        file = directory / name
        if isinstance(name, str) and file.is_file() and not file.is_symlink():
            files[name] = sha256_file(file)
    path.write_text(json.dumps(manifest))


# --- mutations ------------------------------------------------------------------------------

Mutation = Callable[[np.random.Generator, Path], str]
_BAD_DTYPES = (
    np.float32,
    np.float16,
    np.int8,
    np.int32,
    np.int64,
    np.uint64,
    np.complex128,
    np.bool_,
    "<U3",
    "S4",
    ">f8",
    "datetime64[s]",
)


def _edit_npz(directory: Path, name: str, edit: Callable[[dict[str, np.ndarray]], str]) -> str:
    path = directory / name
    arrays = _arrays(path)
    what = edit(arrays)
    np.savez(path, **arrays)
    return what


def _retype(rng: np.random.Generator, a: np.ndarray) -> tuple[np.ndarray, str]:
    dtype = _BAD_DTYPES[int(rng.integers(len(_BAD_DTYPES)))]
    try:
        return a.astype(dtype), f"as {np.dtype(dtype)}"
    except (TypeError, ValueError):
        return np.zeros(a.shape, dtype=dtype), f"zeros {np.dtype(dtype)}"


def _mutate_part(rng: np.random.Generator, a: np.ndarray, bound: int) -> tuple[np.ndarray, str]:
    """One random change of a 1-D array whose values index ``[0, bound)``."""
    a = a.copy()
    op = int(rng.integers(10))
    if op == 0 and a.size:
        i = int(rng.integers(a.size))
        value = int(rng.choice([-1, bound, bound + 1, 2**31 - 1, -(2**31), 2**40]))
        a = a.astype(np.int64)
        a[i] = value
        return a, f"[{i}] = {value}"
    if op == 1 and a.size:
        i = int(rng.integers(a.size))
        value = int(rng.integers(0, max(bound, 1)))
        a[i] = value
        return a, f"[{i}] = {value} (in range)"
    if op == 2:
        return rng.permutation(a), "shuffled"
    if op == 3:
        return a[::-1].copy(), "reversed"
    if op == 4:
        k = int(rng.integers(1, 4))
        return a[:-k], f"last {k} dropped"
    if op == 5:
        return np.concatenate([a, a[: int(rng.integers(1, 4))]]), "extended"
    if op == 6:
        return _retype(rng, a)
    if op == 7:
        return a.reshape(1, -1), "2-D"
    if op == 8:
        return a[:0], "empty"
    return (a + int(rng.integers(1, 5))), "shifted"


def _sparse(rng: np.random.Generator, directory: Path) -> str:
    def edit(arrays: dict[str, np.ndarray]) -> str:
        key = [W, WIN][int(rng.integers(2))]
        part = ["indices", "indptr", "data", "shape"][int(rng.integers(4))]
        full = f"{key}/{part}"
        n_cols = int(arrays[f"{key}/shape"][1])
        a = arrays[full]
        if part == "data" and rng.random() < 0.4:
            a = a.copy()
            value = float(rng.choice([np.nan, np.inf, -np.inf, 1e308, 5e-324]))
            a[int(rng.integers(a.size))] = value
            what = f"an entry = {value}"
        else:
            a, what = _mutate_part(rng, a, n_cols if part == "indices" else a.size)
        arrays[full] = a
        return f"{full} {what}"

    return _edit_npz(directory, "weights.npz", edit)


def _dense(rng: np.random.Generator, directory: Path) -> str:
    def edit(arrays: dict[str, np.ndarray]) -> str:
        key = [WOUT, BIAS][int(rng.integers(2))]
        a = arrays[key].copy()
        op = int(rng.integers(7))
        if op == 0:
            a, what = a.T.copy(), "transposed"
        elif op == 1:
            a, what = a.reshape(-1), "flattened"
        elif op == 2:
            a, what = a[..., :1], "one output"
        elif op == 3:
            a, what = np.concatenate([a, a], axis=0), "doubled"
        elif op == 4:
            a, what = _retype(rng, a)
        elif op == 5:
            value = float(rng.choice([np.nan, np.inf, -np.inf, 1e308]))
            a.flat[int(rng.integers(a.size))] = value
            what = f"an entry = {value}"
        else:
            a, what = np.float64(rng.normal()), "a scalar"
        arrays[key] = a
        return f"{key} {what}"

    return _edit_npz(directory, "weights.npz", edit)


_HOSTILE_KEYS = (
    "0/reservoir/W",
    "1/readout/Wout",
    "0/evil/x",
    "../x",
    "0/reservoir/W/csr_array/evil",
    "0/reservoir/W/csc_array/data",
    "-1/readout/Wout",
    "0/readout/Wout/extra",
    "00/readout/Wout",
    "0//Wout",
    "0/readout/state",
)


def _keys(rng: np.random.Generator, directory: Path) -> str:
    def edit(arrays: dict[str, np.ndarray]) -> str:
        names = sorted(arrays)
        op = int(rng.integers(3))
        if op == 0:
            name = names[int(rng.integers(len(names)))]
            del arrays[name]
            return f"{name} dropped"
        source = arrays[names[int(rng.integers(len(names)))]]
        new = _HOSTILE_KEYS[int(rng.integers(len(_HOSTILE_KEYS)))]
        if op == 1:
            arrays[new] = source
            return f"{new} added"
        name = names[int(rng.integers(len(names)))]
        arrays[new] = arrays.pop(name)
        return f"{name} renamed {new}"

    return _edit_npz(directory, "weights.npz", edit)


def _npy_bytes(header: dict[str, Any], body: bytes, version: tuple[int, int] = (1, 0)) -> bytes:
    import io

    buffer = io.BytesIO()
    fmt = np.lib.format
    if version == (1, 0):
        fmt.write_array_header_1_0(buffer, header)
    else:
        fmt.write_array_header_2_0(buffer, header)
    if version not in ((1, 0), (2, 0)):
        raw = bytearray(buffer.getvalue())
        raw[6:8] = bytes(version)
        return bytes(raw) + body
    return buffer.getvalue() + body


def _write_zip(path: Path, members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> None:
    with zipfile.ZipFile(path, "w", method) as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _archive(rng: np.random.Generator, directory: Path) -> str:
    path = directory / "weights.npz"
    raw = path.read_bytes()
    op = int(rng.integers(11))
    if op == 0:
        cut = int(rng.integers(len(raw)))
        path.write_bytes(raw[:cut])
        return f"truncated at byte {cut}"
    if op == 1:
        data = bytearray(raw)
        for i in rng.integers(0, len(raw), size=int(rng.integers(1, 8))):
            data[int(i)] ^= 1 << int(rng.integers(8))
        path.write_bytes(bytes(data))
        return "bits flipped"
    if op == 2:
        path.write_bytes(rng.bytes(int(rng.integers(1, 4096))))
        return "random bytes"
    members = {}
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            members[info.filename] = archive.read(info)
    victim = sorted(members)[int(rng.integers(len(members)))]
    if op == 3:
        members["evil.txt"] = b"not an array"
        what = "a member that is not an array"
    elif op == 4:
        header = {"descr": "|O", "fortran_order": False, "shape": (2,)}
        members[victim] = _npy_bytes(header, b"\x80\x04N.")
        what = f"{victim}: an object (pickled) array"
    elif op == 5:
        shape = (int(rng.choice([10**9, 10**12, 2**62])),)
        members[victim] = _npy_bytes({"descr": "<f8", "fortran_order": False, "shape": shape}, b"")
        what = f"{victim}: declares shape {shape}"
    elif op == 6:
        version = (int(rng.choice([3, 9])), 0)
        header = {"descr": "<f8", "fortran_order": False, "shape": (1,)}
        members[victim] = _npy_bytes(header, b"\0" * 8, version)
        what = f"{victim}: .npy format {version}"
    elif op == 7:
        members[victim] = members[victim][: int(rng.integers(len(members[victim])))]
        what = f"{victim}: member truncated"
    elif op == 8:
        members[victim.replace(".npy", "")] = members.pop(victim)
        what = f"{victim}: member without .npy"
    elif op == 9:
        header = {"descr": "<f8", "fortran_order": True, "shape": (3, 2)}
        members[victim] = _npy_bytes(header, np.zeros(6).tobytes())
        what = f"{victim}: a Fortran-ordered (3, 2) array"
    else:
        _write_zip(path, members, zipfile.ZIP_DEFLATED)
        members["bomb.npy"] = _npy_bytes(
            {"descr": "<f8", "fortran_order": False, "shape": (2**26,)}, bytes(8 * 2**26)
        )
        what = "a deflated 512 MiB member of zeros"
        _write_zip(path, members, zipfile.ZIP_DEFLATED)
        return what
    _write_zip(path, members)
    return what


def _manifest(rng: np.random.Generator, directory: Path) -> str:
    path = directory / "manifest.json"
    manifest = json.loads(path.read_text())
    meta = manifest["metadata"]
    op = int(rng.integers(16))
    if op == 0:
        manifest["files"] = {}
        what = "files {}"
    elif op == 1:
        name = sorted(manifest["files"])[int(rng.integers(len(manifest["files"])))]
        del manifest["files"][name]
        what = f"{name} not listed"
    elif op == 2:
        extra = str(rng.choice(["extra.txt", "../outside", "/etc/passwd", "manifest.json"]))
        manifest["files"][extra] = "0" * 64
        what = f"{extra} listed"
    elif op == 3:
        name = sorted(manifest["files"])[0]
        manifest["files"][name] = str(rng.choice(["", "abc", "0" * 63, 5, None]))
        what = f"digest of {name} not a sha256"
    elif op == 4:
        path.write_text(str(rng.choice(["{", "[]", "null", '"x"', "{'a': 1}", "\xff"])))
        return "not a manifest"
    elif op == 5:
        path.write_text("[" * 100_000 + "]" * 100_000)
        return "nested 100 000 deep"
    elif op == 6:
        path.write_text(json.dumps({**manifest, "pad": "x" * (2 << 20)}))
        return "2 MiB"
    elif op == 7:
        value = [0, -1, 2, 10**9, "1", None, 1.5, True][int(rng.integers(8))]
        meta["n_controllers"] = value
        what = f"n_controllers = {value!r}"
    elif op == 8:
        node = sorted(meta["node_dims"])[int(rng.integers(len(meta["node_dims"])))]
        value = [[14, 21], [None, 2], [-1, 20], ["a", 1], [10**12, 1], [1]][int(rng.integers(6))]
        meta["node_dims"][node] = value
        what = f"node_dims.{node} = {value!r}"
    elif op == 9:
        meta["node_dims"]["evil"] = [1, 1]
        what = "node_dims names a node the graph lacks"
    elif op == 10:
        value = [[], ["a", "b"], [5], ["x" * 5000], None][int(rng.integers(5))]
        meta["names"] = value
        what = f"names = {str(value)[:40]}"
    elif op == 11:
        value = [[[np.nan, 1.0]], [[1.0]], [["a", "b"]], [[1e309, 1]], [[0.0, 0.0]], "x"][
            int(rng.integers(6))
        ]
        meta["output_scale"] = value
        what = f"output_scale = {str(value)[:40]}"
    elif op == 12:
        manifest["kind"] = str(rng.choice(["demonstrations", "", "controllers "]))
        what = f"kind = {manifest['kind']!r}"
    elif op == 13:
        manifest["format"] = str(rng.choice(["tmaze.controllers/2", "", "tmaze.controllers/0"]))
        what = f"format = {manifest['format']!r}"
    elif op == 14:
        manifest["metadata"] = [1, 2]
        what = "metadata a list"
    else:
        del manifest["metadata"][str(rng.choice(sorted(meta)))]
        what = "a metadata key dropped"
    path.write_text(json.dumps(manifest))
    return what


_MODEL_EDITS: tuple[tuple[str, Callable[[str], str]], ...] = (
    ("own allowlist", lambda t: t + "allowed_modules:\n- os\n"),
    ("foreign target", lambda t: t.replace("reservoirpy.nodes.Reservoir", "os.system", 1)),
    ("user module target", lambda t: t.replace("reservoirpy.nodes.Ridge", "tmaze_evil.Node", 1)),
    ("python tag", lambda t: t.replace("name:", "name: !!python/object/apply:os.getcwd []\nx:", 1)),
    ("interpolation", lambda t: t.replace("name: esn", "name: ${oc.env:HOME}", 1)),
    ("tab", lambda t: t.replace("  ", "\t", 1)),
    ("duplicate key", lambda t: t + "name: other\n"),
    ("units changed", lambda t: t.replace("units: 20", "units: 21", 1)),
    ("units huge", lambda t: t.replace("units: 20", "units: 1000000000", 1)),
    ("edge dropped", lambda t: t.replace("- - reservoir\n  - readout\n", "", 1)),
    ("node renamed", lambda t: t.replace("readout", "readout2")),
    ("not a mapping", lambda t: "- 1\n- 2\n"),
    ("empty", lambda t: ""),
    ("not UTF-8", lambda t: t + "\udcff"),
    ("an alias", lambda t: t + "a: &x [1]\nb: *x\n"),
    ("nested deep", lambda t: "[" * 5000 + "]" * 5000),
    ("sr non-finite", lambda t: t.replace("sr: ", "sr: .nan #", 1)),
)


def _model_file(rng: np.random.Generator, directory: Path) -> str:
    path = directory / "model.yaml"
    name, edit = _MODEL_EDITS[int(rng.integers(len(_MODEL_EDITS)))]
    text = edit(path.read_text())
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    return name


def _files(rng: np.random.Generator, directory: Path) -> str:
    name = str(rng.choice(["weights.npz", "model.yaml", "manifest.json"]))
    path = directory / name
    path.unlink()
    op = int(rng.integers(5))
    if op == 0:
        path.mkdir()
        return f"{name} a directory"
    if op == 1:
        os.mkfifo(path)
        return f"{name} a FIFO"
    if op == 2:
        path.symlink_to("/dev/zero")
        return f"{name} -> /dev/zero"
    if op == 3:
        path.symlink_to("/etc/passwd")
        return f"{name} -> /etc/passwd"
    path.write_bytes(b"")
    return f"{name} empty"


_DATASET_FIELDS = (
    "inputs",
    "targets",
    "poses",
    "final_poses",
    "sign_side",
    "steps_to_goal",
    "collisions",
    "sees_sign",
    "config",
)


def _dataset(rng: np.random.Generator, directory: Path) -> str:
    if rng.random() < 0.15:
        path = directory / "manifest.json"
        manifest = json.loads(path.read_text())
        key = str(rng.choice(["n_demos", "steps", "n_inputs"]))
        manifest["metadata"][key] = int(manifest["metadata"][key]) + int(rng.choice([-1, 1]))
        path.write_text(json.dumps(manifest))
        return f"metadata {key} off by one"

    def edit(arrays: dict[str, np.ndarray]) -> str:
        name = _DATASET_FIELDS[int(rng.integers(len(_DATASET_FIELDS)))]
        a = arrays[name]
        op = int(rng.integers(7))
        if op == 0:
            del arrays[name]
            return f"{name} dropped"
        if op == 1:
            arrays["extra"] = a
            return "an extra array"
        if op == 2:
            arrays[name], what = _retype(rng, a)
            return f"{name} {what}"
        if op == 3 and a.ndim:
            arrays[name] = a[:-1]
            return f"{name} one episode short"
        if op == 4 and a.ndim:
            arrays[name] = a.reshape(-1)
            return f"{name} flattened"
        if op == 5 and a.dtype.kind == "f":
            a = a.copy()
            value = float(rng.choice([np.nan, np.inf, -np.inf, -5.0]))
            a.flat[int(rng.integers(a.size))] = value
            arrays[name] = a
            return f"{name} an entry = {value}"
        if name == "sign_side":
            arrays[name] = a + int(rng.choice([2, -1]))
            return "sign_side out of {0, 1}"
        arrays[name] = np.asarray(rng.random())
        return f"{name} a scalar"

    return _edit_npz(directory, "demos.npz", edit)


MUTATIONS: dict[str, Mutation] = {
    "sparse": _sparse,
    "dense": _dense,
    "keys": _keys,
    "archive": _archive,
    "manifest": _manifest,
    "model_file": _model_file,
    "files": _files,
    "dataset": _dataset,
}


def plant_cases(
    products: dict[str, Path],
    root: Path,
    n: int,
    seed: int = 0,
    stale_share: float = 0.2,
    families: Sequence[str] = FAMILIES,
) -> list[Plant]:
    """``n`` plants under ``root``, ``families`` in turn, each from its own random stream
    (plant ``i`` of family ``f`` is the same whichever other families are drawn)."""
    from tmaze.rng import generator

    cases = []
    for i in range(n):
        family = families[i % len(families)]
        index = FAMILIES.index(family) + len(FAMILIES) * (i // len(families))
        rng = generator(seed, "fuzz_products", index)
        kind = "demonstrations" if family == "dataset" else "controllers"
        directory = root / f"plant{index:05d}"
        shutil.copytree(products[kind], directory)
        mutation = MUTATIONS[family](rng, directory)
        planted = family in ("manifest", "files") or rng.random() >= stale_share
        if planted:
            _rewrite_digests(directory)
        cases.append(Plant(family, mutation, bool(planted), str(directory), kind))
    return cases


# --- the consumer, in a worker process ------------------------------------------------------


def _flat_weights(controllers: Sequence[Any]) -> dict[str, np.ndarray]:
    """What the loaded controllers run, flattened as :func:`save_controllers` writes it."""
    from tmaze.models.store import _flatten, _weights_of

    arrays: dict[str, np.ndarray] = {}
    for i, controller in enumerate(controllers):
        for node in controller.model.nodes:
            for attr, value in _weights_of(node).items():
                _flatten(i, node.name, attr, value, arrays)
    return arrays


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype.kind in "iu" and b.dtype.kind in "iu":
        return a.shape == b.shape and bool(np.all(a == b))
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def consume(case: Plant, cfg: Any) -> tuple[str, str]:
    """Load ``case`` as a stage would and run what it gives; ``(kind, detail)`` without the
    ``crash`` and ``hang`` kinds, which only the parent sees."""
    from tmaze.products import ProductError
    from tmaze.stages import load_controllers_input, load_demos_input

    directory = Path(case.directory)
    try:
        if case.kind == "controllers":
            controllers = load_controllers_input(directory, None, cfg, "plant")
        else:
            demos = load_demos_input(directory / "demos.npz", None, cfg, "plant")
    except ProductError as err:
        text = str(err)
        return ("refused", text) if text and "\n" not in text else ("traceback", text)
    except Exception as err:
        return "traceback", f"{type(err).__name__}: {err}"[:500]
    try:
        if case.kind == "controllers":
            from tmaze.models.batched import compile_batched

            u = np.random.default_rng(0).random((5, controllers[0].n_inputs))
            controllers[0].run(u)
            compile_batched(controllers * 8).step(np.repeat(u[:1], 8, axis=0))
            on_disk = _arrays(directory / "weights.npz")
            running = _flat_weights(controllers)
            if sorted(on_disk) != sorted(running) or not all(
                _same(on_disk[k], running[k]) for k in on_disk
            ):
                return "nonsense", "the loaded weights are not the arrays on disk"
        else:
            from tmaze.protocol import train_one

            train_one(cfg, 0, demos)
    except Exception as err:
        return "traceback", f"after loading: {type(err).__name__}: {err}"[:500]
    return "used", ""


def _worker(cases_file: Path, results_file: Path, start: int) -> None:
    from tmaze.app import compose_config

    cfg = compose_config("train", list(PRODUCT_OVERRIDES))
    cases = [Plant(**c) for c in json.loads(cases_file.read_text())]
    with results_file.open("a") as out:
        for i in range(start, len(cases)):
            began = time.perf_counter()
            kind, detail = consume(cases[i], cfg)
            record = {"index": i, "kind": kind, "detail": detail}
            record["seconds"] = time.perf_counter() - began
            out.write(json.dumps(record) + "\n")
            out.flush()


def run_plants(
    cases: Sequence[Plant],
    timeout_s: float = 60.0,
    worker: Sequence[str] = ("-m", "benchmarks.fuzz_products", "--worker"),
    startup_s: float = 30.0,
) -> list[Outcome]:
    """Consume every plant in worker processes; a worker that dies or stalls marks the case
    it was on (``crash`` / ``hang``) and a new one goes on from the next.

    ``worker`` is the worker's command after the interpreter (it gets the folder of
    ``cases.json`` / ``results.jsonl`` and the first case's index); ``startup_s`` [s] is
    the grace for its imports on top of ``timeout_s`` per case."""
    with tempfile.TemporaryDirectory(prefix="tmaze-plants-") as tmp:
        cases_file, results_file = Path(tmp) / "cases.json", Path(tmp) / "results.jsonl"
        cases_file.write_text(json.dumps([asdict(c) for c in cases]))
        results_file.touch()
        done: dict[int, dict[str, Any]] = {}
        env = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1"}
        while len(done) < len(cases):
            start = len(done)
            proc = subprocess.Popen(
                [sys.executable, *worker, tmp, str(start)],
                cwd=REPO,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            last, seen = time.monotonic(), start
            while True:
                rc = proc.poll()
                for line in results_file.read_text().splitlines()[len(done) :]:
                    record = json.loads(line)
                    done[record["index"]] = record
                if len(done) > seen:
                    last, seen = time.monotonic(), len(done)
                if rc is not None or len(done) == len(cases):
                    break
                if time.monotonic() - last > timeout_s + startup_s:
                    proc.kill()
                    proc.wait()
                    rc = "hang"
                    break
                time.sleep(0.05)
            stderr = proc.stderr.read() if proc.stderr else ""
            if len(done) < len(cases) and rc is not None:
                i = len(done)
                kind = "hang" if rc == "hang" else "crash"
                detail = f"rc {rc}: {stderr.strip()[-300:]}"
                done[i] = {"index": i, "kind": kind, "detail": detail, "seconds": float("nan")}
                results_file.write_text("".join(json.dumps(done[k]) + "\n" for k in sorted(done)))
    return [
        Outcome(
            c.family,
            c.mutation,
            c.planted,
            _verified(c, done[i]["kind"]),
            done[i]["detail"],
            done[i]["seconds"],
        )
        for i, c in enumerate(cases)
    ]


def _verified(case: Plant, kind: str) -> str:
    """A stale plant (digests as they were) is ``used`` only if its files did not change."""
    if kind != "used" or case.planted:
        return kind
    from tmaze.products import MANIFEST, sha256_file

    directory = Path(case.directory)
    manifest = json.loads((directory / MANIFEST).read_text())
    changed = any(sha256_file(directory / n) != d for n, d in manifest["files"].items())
    return "unverified" if changed else "used"


def counts(outcomes: Sequence[Outcome]) -> dict[str, int]:
    """Outcomes per kind, every kind present."""
    found = Counter(o.kind for o in outcomes)
    return {k: found.get(k, 0) for k in KINDS}


def fuzz(n: int, seed: int = 0, timeout_s: float = 60.0) -> list[Outcome]:
    """Make the products, plant ``n`` cases and consume them (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="tmaze-fuzz-products-") as tmp:
        root = Path(tmp)
        products = make_products(root / "pristine")
        cases = plant_cases(products, root, n, seed)
        return run_plants(cases, timeout_s)


def report(outcomes: Sequence[Outcome]) -> dict[str, Any]:
    """Print counts per family and kind and every case that is not clean; the record."""
    total = counts(outcomes)
    print(f"{len(outcomes)} plants: " + ", ".join(f"{k} {v}" for k, v in total.items()))
    by_family = {}
    for family in FAMILIES:
        mine = [o for o in outcomes if o.family == family]
        by_family[family] = counts(mine)
        shown = ", ".join(f"{k} {v}" for k, v in by_family[family].items() if v)
        print(f"  {family:10s} {len(mine):4d}: {shown}")
    for o in outcomes:
        if o.kind not in CLEAN:
            print(f"  {o.kind:10s} {o.family} {o.mutation}: {o.detail[:200]}")
    return {
        "cases": len(outcomes),
        "counts": total,
        "by_family": by_family,
        "not_clean": [asdict(o) for o in outcomes if o.kind not in CLEAN],
        "used": sorted({f"{o.family}: {o.mutation}" for o in outcomes if o.kind == "used"}),
    }


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the plants")
    parser.add_argument("--cases", type=int, default=640, help="plants, the families in turn")
    parser.add_argument("--quick", action="store_true", help="3 plants of each family")
    parser.add_argument("--timeout", type=float, default=60.0, help="[s] per plant")
    parser.add_argument(
        "--output", type=Path, default=REPO / "benchmarks" / "fuzz_products_results.json"
    )
    parser.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        tmp, start = args.worker
        _worker(Path(tmp) / "cases.json", Path(tmp) / "results.jsonl", int(start))
        return {}
    n = 3 * len(FAMILIES) if args.quick else args.cases
    began = time.perf_counter()
    outcomes = fuzz(n, args.seed, args.timeout)
    command = "python -m benchmarks.fuzz_products " + " ".join(argv or sys.argv[1:])
    results = {"command": command.strip(), "seed": args.seed, **report(outcomes)}
    results["seconds"] = round(time.perf_counter() - began, 1)
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    print(f"{results['seconds']:.0f} s; written {args.output}")
    return results


if __name__ == "__main__":
    main()
