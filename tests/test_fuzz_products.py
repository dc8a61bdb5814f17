"""The planted-product fuzz (``benchmarks/fuzz_products.py``, issue 19 item 7): every kind of
plant -- malformed sparse arrays, wrong shapes and dtypes, hostile keys, damaged or hostile
archives, empty or lying manifests, foreign allowlists and model files, files that are not
files, demonstrations datasets -- is refused with one line or used exactly as written, in a
worker process that would show a segfault or an abort as one."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from benchmarks.fuzz_products import (
    CLEAN,
    FAMILIES,
    _npy_bytes,
    _verified,
    make_products,
    plant_cases,
    run_plants,
)
from tmaze.products import ProductError, read_arrays, sha256_file

PER_FAMILY = 6


@pytest.fixture(scope="module")
def products(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_products(tmp_path_factory.mktemp("pristine"))


@pytest.fixture(scope="module")
def outcomes(products, tmp_path_factory: pytest.TempPathFactory):
    """``PER_FAMILY`` plants of every family, consumed in one worker run."""
    root = tmp_path_factory.mktemp("plants")
    cases = plant_cases(products, root, PER_FAMILY * len(FAMILIES), seed=0)
    return run_plants(cases, timeout_s=60)


@pytest.mark.parametrize("family", FAMILIES)
def test_every_plant_of_a_family_is_refused_or_used_as_written(outcomes, family: str) -> None:
    mine = [o for o in outcomes if o.family == family]
    assert len(mine) == PER_FAMILY
    bad = [(o.mutation, o.kind, o.detail) for o in mine if o.kind not in CLEAN]
    assert not bad
    for o in mine:
        if o.kind == "refused":
            assert o.detail and "\n" not in o.detail
    # the controllers' families are all hostile: none of them is a usable controller
    if family != "dataset":
        assert all(o.kind == "refused" for o in mine), [o.mutation for o in mine]


def test_a_stale_plant_that_changed_its_files_would_be_unverified(products, tmp_path) -> None:
    """The oracle can fail: a plant whose digests were not rewritten, had it loaded."""
    (case,) = plant_cases(products, tmp_path, 1, seed=0, stale_share=1.0, families=("dense",))
    assert not case.planted
    assert _verified(case, "used") == "unverified"
    assert _verified(case, "refused") == "refused"


#: A stand-in worker: case 1 aborts (``crash``) or sleeps (``hang``), the others refused.
FAKE_WORKER = """
import json, os, sys, time
from pathlib import Path
tmp, start = Path(sys.argv[1]), int(sys.argv[2])
n = len(json.loads((tmp / "cases.json").read_text()))
with (tmp / "results.jsonl").open("a") as out:
    for i in range(start, n):
        if i == 1:
            os.abort() if os.environ["FAKE_FAULT"] == "crash" else time.sleep(600)
        out.write(json.dumps({"index": i, "kind": "refused", "detail": "x", "seconds": 0}) + "\\n")
        out.flush()
"""


@pytest.mark.parametrize("fault", ["crash", "hang"])
def test_a_worker_that_dies_or_stalls_marks_its_case_and_the_rest_go_on(
    products, tmp_path, monkeypatch, fault: str
) -> None:
    monkeypatch.setenv("FAKE_FAULT", fault)
    cases = plant_cases(products, tmp_path, 3, seed=0, families=("sparse",))
    outcomes = run_plants(cases, timeout_s=1, worker=("-c", FAKE_WORKER), startup_s=2)
    assert [o.kind for o in outcomes] == ["refused", fault, "refused"]


# --- the archive checks the fuzz found missing ----------------------------------------------


def _npz(path: Path, members: dict[str, bytes], method: int = zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", method) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _header(descr: str, shape: tuple) -> dict:
    return {"descr": descr, "fortran_order": False, "shape": shape}


@pytest.mark.parametrize(
    ("members", "match"),
    [
        ({"a.npy": _npy_bytes(_header("<f8", (10**12,)), b"")}, r"declares float64 of shape"),
        ({"a.npy": _npy_bytes(_header("<f8", (2,)), b"\0" * 24)}, r"\(16 bytes\) but holds 24"),
        ({"a.npy": _npy_bytes(_header("|O", (1,)), b"\x80\x04N.")}, r"holds Python objects"),
        ({"a.npy": _npy_bytes(_header("<f8", (1,)), b"\0" * 8, (3, 0))}, r"format \(3, 0\)"),
        ({"a.txt": b"hello"}, r"member 'a.txt' is not a .npy array"),
        ({"a.npy": b"\x93NUMPY"}, r"a.npy: not a readable array"),
    ],
)
def test_an_archive_member_is_checked_before_numpy_allocates(tmp_path, members, match) -> None:
    path = _npz(tmp_path / "w.npz", members)
    with pytest.raises(ProductError, match=match) as err:
        read_arrays(path)
    assert "\n" not in str(err.value)


def test_a_member_that_inflates_past_the_limit_is_refused_unread(tmp_path, monkeypatch) -> None:
    import tmaze.products

    monkeypatch.setattr(tmaze.products, "MAX_ARRAY_BYTES", 1 << 20)
    body = bytes(8 * (1 << 18))  # 2 MiB of zeros, a few kB deflated
    members = {"a.npy": _npy_bytes(_header("<f8", (1 << 18,)), body)}
    path = _npz(tmp_path / "w.npz", members, zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 1 << 16
    with pytest.raises(ProductError, match=r"hold \d+ bytes; a product file holds at most"):
        read_arrays(path)


def test_an_archive_of_too_many_members_is_refused_unread(tmp_path, monkeypatch) -> None:
    import tmaze.products

    monkeypatch.setattr(tmaze.products, "MAX_ARRAY_MEMBERS", 10)
    body = _npy_bytes(_header("<f8", (1,)), b"\0" * 8)
    path = _npz(tmp_path / "w.npz", {f"a{i}.npy": body for i in range(11)})
    with pytest.raises(ProductError, match=r"11 arrays; a product file holds at most 10"):
        read_arrays(path)


def test_a_plain_archive_still_reads_bit_for_bit(tmp_path) -> None:
    a = np.random.default_rng(0).random((3, 4))
    buffer = io.BytesIO()
    np.savez(buffer, a=a, b=np.arange(5), s=np.array("text"))
    path = tmp_path / "ok.npz"
    path.write_bytes(buffer.getvalue())
    got = read_arrays(path)
    assert np.array_equal(got["a"], a) and got["a"].dtype == a.dtype
    assert got["s"].item() == "text"


# --- the dataset checks ---------------------------------------------------------------------


def _replant(products, tmp_path: Path, edit) -> Path:
    import shutil

    d = tmp_path / "dataset"
    shutil.copytree(products["demonstrations"], d)
    with np.load(d / "demos.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    edit(arrays)
    np.savez(d / "demos.npz", **arrays)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["files"]["demos.npz"] = sha256_file(d / "demos.npz")
    (d / "manifest.json").write_text(json.dumps(manifest))
    return d


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda a: a.update(targets=a["targets"][..., :1]), r"targets is float64 of shape"),
        (lambda a: a.update(sign_side=a["sign_side"] + 2), r"sign_side holds values other"),
        (lambda a: a.update(collisions=a["collisions"].astype(float)), r"collisions is float64"),
        (lambda a: a.update(extra=a["inputs"]), r"holds arrays \['extra'\]"),
        (lambda a: a.update(config=np.arange(3)), r"config is int64; a dataset's is a string"),
        (lambda a: a["poses"].__setitem__((0, 0, 0), np.inf), r"poses holds non-finite"),
        (lambda a: a["steps_to_goal"].__setitem__(0, -3.0), r"steps_to_goal holds inf or negative"),
        (lambda a: a.update(inputs=a["inputs"][:-1]), r"is float64 of shape"),
    ],
)
def test_a_planted_dataset_is_refused_before_training(products, tmp_path, edit, match) -> None:
    from tmaze.stages import load_dataset

    d = _replant(products, tmp_path, edit)
    with pytest.raises(ProductError, match=match) as err:
        load_dataset(d)
    assert "\n" not in str(err.value)


def test_a_datasets_metadata_must_agree_with_its_arrays(products, tmp_path) -> None:
    from tmaze.stages import load_dataset

    d = _replant(products, tmp_path, lambda a: None)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["metadata"]["n_demos"] += 1
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ProductError, match=r"metadata n_demos is \d+; demos.npz holds"):
        load_dataset(d)
