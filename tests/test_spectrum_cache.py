"""The spectrum cache (tmaze.models.spectra): reservoirs bit for bit reservoirpy's own, ARPACK
skipped on a hit, and every kind of bad entry refused in one line, recomputed and replaced."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
from hydra import initialize_config_dir
from reservoirpy import mat_gen
from reservoirpy.nodes import Reservoir

from tests.conftest import CONF_DIR, compose_config
from tests.test_validation import rejected
from tmaze.models.spectra import (
    DATA_FILE,
    FORMAT,
    KIND,
    SpectrumCache,
    default_directory,
    spectrum_cache,
)
from tmaze.products import read_manifest, write_manifest
from tmaze.stages import run_protocol

# (units, rc_connectivity, seed): sparse ones of several sizes, the paper's, and dense
DRAWS = [(30, 0.2, 0), (120, 0.05, 3), (200, 0.1, 7), (500, 0.1, 11), (40, 1.0, 1)]


@pytest.fixture
def arpack(monkeypatch) -> list[int]:
    """Counts calls of reservoirpy's real ``spectral_radius`` (the ARPACK / LAPACK solve its
    spectral-radius rescaling makes), wrapped where ``mat_gen`` looks it up."""
    calls: list[int] = []
    real = mat_gen.spectral_radius

    def counted(w, *args, **kwargs):
        calls.append(w.shape[0])
        return real(w, *args, **kwargs)

    monkeypatch.setattr(mat_gen, "spectral_radius", counted)
    return calls


def reservoir(units: int, connectivity: float, seed: int, sr: float = 0.9) -> Reservoir:
    return Reservoir(
        units,
        sr=sr,
        lr=0.7,
        input_scaling=0.1,
        input_connectivity=0.2,
        rc_connectivity=connectivity,
        bias=mat_gen.bernoulli,  # drawn after W: its stream must be where reservoirpy leaves it
        seed=seed,
    )


def drawn(node: Reservoir, n_in: int = 5) -> Reservoir:
    node.initialize(np.zeros((1, n_in)))
    return node


def cached_draw(cache: SpectrumCache, units: int, connectivity: float, seed: int, **kw):
    node = reservoir(units, connectivity, seed, **kw)
    assert cache.attach(node) == 1
    return drawn(node)


def assert_same_weights(a: Reservoir, b: Reservoir) -> None:
    for attr in ("W", "Win", "bias"):
        x, y = getattr(a, attr), getattr(b, attr)
        assert type(x) is type(y), attr
        assert scipy.sparse.issparse(x) == scipy.sparse.issparse(y), attr
        if scipy.sparse.issparse(x):
            assert x.format == y.format, attr
            x, y = x.toarray(), y.toarray()  # stored values and zeros alike
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, attr
        assert x.tobytes() == y.tobytes(), attr


def entries(cache: SpectrumCache) -> list[Path]:
    return sorted(p for p in cache.folder.iterdir() if not p.name.startswith("."))


@pytest.mark.parametrize(("units", "connectivity", "seed"), DRAWS)
def test_weights_are_bit_for_bit_reservoirpys_cold_and_warm(
    tmp_path, arpack, units, connectivity, seed
):
    expected = drawn(reservoir(units, connectivity, seed))
    assert arpack == [units]
    cache = SpectrumCache(tmp_path)
    cold = cached_draw(cache, units, connectivity, seed)
    assert arpack == [units] * 2 and (cache.misses, cache.hits) == (1, 0)
    assert_same_weights(cold, expected)
    warm = cached_draw(SpectrumCache(tmp_path), units, connectivity, seed)
    assert arpack == [units] * 2  # the hit solved nothing
    assert_same_weights(warm, expected)
    # and the reservoirs run alike
    x = np.random.default_rng(seed).normal(size=(6, 5))
    assert expected.run(x).tobytes() == warm.run(x).tobytes()


def test_a_sweep_over_sr_hits_and_another_draw_misses(tmp_path, arpack):
    cache = SpectrumCache(tmp_path)
    cached_draw(cache, 100, 0.1, 0)
    for sr in (0.5, 1.2):  # a sweep over sr draws the same unscaled matrix
        expected = drawn(reservoir(100, 0.1, 0, sr=sr))
        calls = len(arpack)
        assert_same_weights(cached_draw(cache, 100, 0.1, 0, sr=sr), expected)
        assert len(arpack) == calls
    assert cache.hits == 2
    for units, connectivity, seed in [(100, 0.1, 1), (101, 0.1, 0), (100, 0.2, 0)]:
        calls = len(arpack)
        cached_draw(cache, units, connectivity, seed)
        assert len(arpack) == calls + 1
    assert cache.misses == 4 and len(entries(cache)) == 4


def test_an_entry_is_a_verified_product_folder(tmp_path):
    cache = SpectrumCache(tmp_path)
    cached_draw(cache, 60, 0.1, 0)
    [entry] = entries(cache)
    manifest = read_manifest(entry, KIND, (FORMAT,), files=(DATA_FILE,))
    assert manifest["metadata"]["key"] == entry.name
    determinants = manifest["metadata"]["determinants"]
    assert determinants["shape"] == [60, 60] and determinants["connectivity"] == 0.1
    assert determinants["numerics"]["reservoirpy"]
    with np.load(entry / DATA_FILE, allow_pickle=False) as data:
        assert data["spectral_radius"].dtype == np.float64 and data["draws"][()] == 1


def _rewrite(entry: Path, **arrays) -> None:
    """Rewrite the entry's data with ``arrays`` changed, and its manifest to match (what
    someone who can write the cache can do: the digests then agree)."""
    with np.load(entry / DATA_FILE, allow_pickle=False) as data:
        stored = {k: data[k] for k in data.files}
    np.savez(entry / DATA_FILE, **(stored | arrays))
    metadata = json.loads((entry / "manifest.json").read_text())["metadata"]
    write_manifest(entry, KIND, FORMAT, [DATA_FILE], metadata)


def _other_entry(tmp_path: Path) -> Path:
    other = SpectrumCache(tmp_path / "other")
    cached_draw(other, 60, 0.1, 99)
    return entries(other)[0]


def _set_metadata(entry: Path, change) -> None:
    manifest = json.loads((entry / "manifest.json").read_text())
    change(manifest["metadata"])
    write_manifest(entry, KIND, FORMAT, [DATA_FILE], manifest["metadata"])


TAMPERS = {
    "bad digest": lambda e, t: np.savez(
        e / DATA_FILE, spectral_radius=np.float64(1.0), draws=np.int64(1), unscaled_sha256="0"
    ),
    "truncated file": lambda e, t: (e / DATA_FILE).write_bytes((e / DATA_FILE).read_bytes()[:100]),
    "no manifest": lambda e, t: (e / "manifest.json").unlink(),
    "wrong dtype": lambda e, t: _rewrite(e, spectral_radius=np.float32(7.0)),
    "wrong shape": lambda e, t: _rewrite(e, spectral_radius=np.array([7.0, 7.0])),
    "wrong rho": lambda e, t: _rewrite(e, spectral_radius=np.float64(1e6)),
    "negative rho": lambda e, t: _rewrite(e, spectral_radius=np.float64(-7.0)),
    "no draws": lambda e, t: _rewrite(e, draws=np.int64(0)),
    "another matrix": lambda e, t: _rewrite(e, unscaled_sha256=np.str_("ab" * 32)),
    "pickled array": lambda e, t: _rewrite(e, draws=np.array([{"a": 1}], dtype=object)),
    "key mismatch": lambda e, t: _set_metadata(e, lambda m: m.update(key="0" * 64)),
    "determinants changed": lambda e, t: _set_metadata(
        e, lambda m: m["determinants"].update(connectivity=0.5)
    ),
    "another draw's entry": lambda e, t: (
        shutil.rmtree(e),
        shutil.copytree(_other_entry(t), e),
    ),
    "a file, not a folder": lambda e, t: (shutil.rmtree(e), e.write_text("{}")),
}


@pytest.mark.parametrize("tamper", sorted(TAMPERS))
def test_a_tampered_entry_is_rejected_in_one_line_recomputed_and_replaced(
    tmp_path, arpack, caplog, tamper
):
    expected = drawn(reservoir(60, 0.1, 0))
    cache = SpectrumCache(tmp_path / "cache")
    cached_draw(cache, 60, 0.1, 0)
    [entry] = entries(cache)
    TAMPERS[tamper](entry, tmp_path)
    calls = len(arpack)
    cache = SpectrumCache(tmp_path / "cache")
    with caplog.at_level(logging.WARNING, logger="tmaze.models.spectra"):
        again = cached_draw(cache, 60, 0.1, 0)
    [record] = [r for r in caplog.records if r.name == "tmaze.models.spectra"]
    message = record.getMessage()
    assert "rejected" in message and entry.name in message and "\n" not in message
    assert len(arpack) == calls + 1 and cache.rejected == 1  # recomputed
    assert_same_weights(again, expected)
    # replaced: the next draw hits the new entry, which verifies
    assert entries(cache) == [entry] and entry.is_dir()
    read_manifest(entry, KIND, (FORMAT,), files=(DATA_FILE,))
    caplog.clear()
    fresh = SpectrumCache(tmp_path / "cache")
    assert_same_weights(cached_draw(fresh, 60, 0.1, 0), expected)
    assert (fresh.hits, fresh.rejected, len(arpack)) == (1, 0, calls + 1)
    assert not [r for r in caplog.records if r.name == "tmaze.models.spectra"]


def test_an_unwritable_cache_warns_once_and_the_draw_is_unchanged(tmp_path, caplog):
    blocker = tmp_path / "cache"
    blocker.mkdir()
    (blocker / "spectra").write_text("not a folder")
    cache = SpectrumCache(blocker)
    with caplog.at_level(logging.WARNING, logger="tmaze.models.spectra"):
        for seed in (0, 1):
            assert_same_weights(cached_draw(cache, 40, 0.1, seed), drawn(reservoir(40, 0.1, seed)))
    assert len([r for r in caplog.records if r.name == "tmaze.models.spectra"]) == 1


def test_the_config_chooses_the_folder_or_no_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    tracked = compose_config("paper", ["tracking=sqlite"])
    assert spectrum_cache(tracked).folder == tmp_path / "mlruns" / "cache" / "spectra"
    off = compose_config("paper", ["tracking=off"])
    assert default_directory(off.tracking) == tmp_path / "xdg" / "tmaze"
    chosen = compose_config("paper", [f"cache.dir={tmp_path / 'mine'}"])
    assert spectrum_cache(chosen).folder == tmp_path / "mine" / "spectra"
    assert spectrum_cache(compose_config("paper", ["cache=off"])) is None


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("cache.dir=' '", "cache.dir"),
        (None, "cache.dir"),
        ("cache.dir=" + "x" * 300, "cache.dir"),  # longer than a file name may be
    ],
)
def test_bad_cache_settings_are_one_line_config_errors(tmp_path, override, key):
    if override is None:  # a folder path that is a file
        (tmp_path / "file").write_text("")
        override = f"cache.dir={tmp_path / 'file'}"
    for stage in ("train", "evaluate", "paper"):
        assert key in rejected(stage, "tracking=off", override)


@pytest.mark.parametrize(
    ("pair", "pairs"),
    [
        pytest.param(["env=A", "robot=sensors3"], 1, id="one pair"),
        pytest.param([], 4, id="debug=quick", marks=pytest.mark.slow),
    ],
)
def test_paper_tables_are_identical_with_the_cache_cold_warm_and_off(tmp_path, arpack, pair, pairs):
    base = ["debug=quick", "tracking=off", "protocol.workers=1", *pair]
    folder = tmp_path / "cache"

    def tables(name: str, *overrides: str) -> bytes:
        args = [*base, *overrides]
        cfg = compose_config("paper", args)
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            run_protocol(cfg, args, tmp_path / name, progress=False)
        return (tmp_path / name / "tables.json").read_bytes()

    off = tables("off", "cache=off")
    solved = len(arpack)
    assert solved == 2 * pairs  # 2 reservoirs per (env, sensors) pair
    cold = tables("cold", f"cache.dir={folder}")
    assert len(arpack) == 2 * solved and len(list((folder / "spectra").iterdir())) == solved
    warm = tables("warm", f"cache.dir={folder}")
    assert len(arpack) == 2 * solved  # the warm run solved nothing
    assert cold == off and warm == off
    # a sweep over what the draw does not depend on skips ARPACK too
    tables("ridge", f"cache.dir={folder}", "model.nodes.readout.ridge=1e-3")
    assert len(arpack) == 2 * solved
