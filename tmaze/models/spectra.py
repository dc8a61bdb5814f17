"""A cache of reservoir spectra: the spectral radius of every unscaled reservoir draw.

reservoirpy 0.4 draws a ``Reservoir``'s recurrent weights in ``Reservoir.initialize``: the
node's generator ``default_rng(seed)`` is split by ``rng.spawn(3)`` into the streams of
``Win``, ``W`` and ``bias``; ``W`` is ``mat_gen.normal(units, units, sr=sr,
connectivity=rc_connectivity, dtype=dtype, seed=W_rng)``, which ``_scale_spectral_radius``
turns into

1. ``w = _normal(units, units, connectivity=..., dtype=..., seed=W_rng)``: a scipy
   ``random_array`` in CSR (dense when ``connectivity >= 1``) of standard normal values,
   about 8 ms for 500 units;
2. ``rho = spectral_radius(w)``: ARPACK's largest-magnitude eigenvalue (``eigs``, ``k=1``,
   ``v0`` all ones; LAPACK ``eigvals`` for a dense ``w``), about 100 ms for 500 units at
   connectivity 0.1 -- most of a controller's set-up. On ``ArpackNoConvergence`` it draws
   again from the same (advanced) ``W_rng`` and retries;
3. ``rho`` below 1e-8 in magnitude becomes 1e-8, then ``w *= sr / rho`` in place.

Only step 2 is expensive, and it does not depend on ``sr``, ``lr``, the input weights, the
readout or the data: a rerun, or any sweep that keeps the seed, the reservoir size and its
connectivity, solves the same eigenproblems again. :class:`SpectrumCache` keeps ``rho`` of
each unscaled draw under the sha256 of everything that determines that draw
(:func:`draw_determinants`: the shape, connectivity, dtype and initialiser, the exact state
of the ``W`` generator, the reservoirpy / numpy / scipy versions and the BLAS that computes
the eigenvalue) and replays steps 1-3 with the same objects in the same order, so ``W`` is
bit for bit what reservoirpy's own initialiser gives (tests/test_spectrum_cache.py proves it
against ``Reservoir(...).initialize(...)``); the draw itself is repeated, not stored.

An entry is a product folder (:mod:`tmaze.products`) named by its key::

    <cache dir>/spectra/<key>/manifest.json   kind "spectrum", format "tmaze.spectrum/1",
                                              metadata: the key and its determinants
    <cache dir>/spectra/<key>/spectrum.npz    spectral_radius (float64), draws (int64: how
                                              many draws ARPACK needed), unscaled_sha256

and is trusted only after every check passes: the manifest's digests, the arrays' dtypes and
shapes, the key re-derived from the stored determinants and equal to the requested one, the
sha256 of the matrix drawn now equal to the stored ``unscaled_sha256``, and ``rho`` within the
matrix's induced 1- and inf-norms. A failing entry is logged in one line, recomputed and
replaced. Entries are written to a temporary folder and renamed into place, so a reader sees
no entry or a whole one, and two sweep workers that compute the same key keep the first
(identical) one.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tmaze.products import ProductError, read_arrays, read_manifest, write_manifest

log = logging.getLogger(__name__)

KIND = "spectrum"
FORMAT = "tmaze.spectrum/1"
DATA_FILE = "spectrum.npz"
#: Folder of the spectra under the cache directory (``cache.dir``).
SPECTRA_FOLDER = "spectra"
#: The arrays of ``spectrum.npz``: name -> (dtype kind, dtype itemsize or 0 for any).
ARRAYS = {"spectral_radius": ("f", 8), "draws": ("i", 8), "unscaled_sha256": ("U", 0)}
#: The initialiser whose draws are cached: reservoirpy's default ``Reservoir`` ``W``.
INITIALIZER = "reservoirpy.mat_gen.normal"
#: Most draws an entry may claim (reservoirpy redraws only when ARPACK does not converge).
MAX_DRAWS = 100
#: Relative slack of the norm bound on a stored radius (an eigenvalue ARPACK computes is
#: within rounding of the true one, which no induced norm is below).
NORM_SLACK = 1e-9

_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class Spectrum:
    """What the cache keeps of one unscaled draw.

    Attributes
    ----------
    spectral_radius : numpy.float64
        [1] ``reservoirpy.observables.spectral_radius`` of the unscaled matrix, as computed.
    draws : int
        How many matrices were drawn from the generator until ARPACK converged (the last is
        the one kept; normally 1).
    unscaled_sha256 : str
        :func:`matrix_sha256` of the unscaled matrix.
    """

    spectral_radius: np.float64
    draws: int
    unscaled_sha256: str


def matrix_sha256(w: Any) -> str:
    """Hex sha256 of a weight matrix: its layout, shape, dtype and every stored number.

    Parameters
    ----------
    w : numpy.ndarray or scipy.sparse array, shape (m, n)

    Returns
    -------
    str
    """
    import scipy.sparse

    digest = hashlib.sha256()
    if scipy.sparse.issparse(w):
        if w.format not in ("csr", "csc"):
            w = w.tocsr()
        digest.update(f"{w.format}:{w.shape}:{w.dtype.str}:".encode())
        for part in (w.indptr, w.indices, w.data):
            digest.update(f"{part.dtype.str}:{part.size}:".encode())
            digest.update(np.ascontiguousarray(part).tobytes())
    else:
        w = np.asarray(w)
        digest.update(f"dense:{w.shape}:{w.dtype.str}:".encode())
        digest.update(np.ascontiguousarray(w).tobytes())
    return digest.hexdigest()


def _plain(value: Any) -> Any:
    """``value`` as JSON data: arrays and numpy scalars become lists and Python numbers."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """Everything a draw from ``rng`` depends on: its bit generator's state, and its seed
    sequence (what a spawn from it would give)."""
    bits = rng.bit_generator
    seq = getattr(bits, "seed_seq", None)
    sequence = None
    if isinstance(seq, np.random.SeedSequence):
        sequence = {
            "entropy": seq.entropy,
            "spawn_key": seq.spawn_key,
            "pool_size": seq.pool_size,
            "n_children_spawned": seq.n_children_spawned,
        }
    return _plain({"state": bits.state, "seed_seq": sequence})


def _blas() -> list[dict[str, Any]]:
    """The BLAS libraries numpy and scipy load (another library's, loaded by whatever was
    imported first, must not split the cache)."""
    import scipy
    import scipy.linalg
    import scipy.sparse.linalg  # loads scipy's BLAS before it is listed
    from threadpoolctl import threadpool_info

    blas = [lib for lib in threadpool_info() if lib.get("user_api") == "blas"]
    roots = tuple(str(Path(m.__file__).resolve().parent) for m in (np, scipy))
    own = [lib for lib in blas if str(lib.get("filepath", "")).startswith(roots)]
    return own or blas


@functools.lru_cache(maxsize=1)
def _versions() -> dict[str, Any]:
    import reservoirpy
    import scipy

    return {
        "reservoirpy": reservoirpy.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "blas": sorted(
            [str(lib.get(k)) for k in ("internal_api", "version", "architecture")]
            for lib in _blas()
        ),
    }


def numerics() -> dict[str, Any]:
    """The versions, the BLAS and its threads that decide the draw and its eigenvalue.

    Returns
    -------
    dict
        ``reservoirpy``, ``numpy``, ``scipy`` versions; ``blas``: the BLAS libraries numpy
        and scipy load, each ``[internal_api, version, architecture]`` (an OpenBLAS built for
        several CPUs picks its kernels, and so its rounding, by the CPU it runs on), read once
        a process; ``blas_threads``: their thread counts now (a threaded reduction may round
        differently, and worker pools limit the threads after import).
    """
    return _versions() | {"blas_threads": sorted(int(lib["num_threads"]) for lib in _blas())}


def draw_determinants(
    shape: tuple[int, int], connectivity: float, dtype: Any, rng: np.random.Generator
) -> dict[str, Any]:
    """Everything that determines an unscaled reservoir draw and its spectral radius.

    Parameters
    ----------
    shape : (int, int)
        ``(units, units)``.
    connectivity : float
        ``rc_connectivity`` in (0, 1].
    dtype : numpy dtype
    rng : numpy.random.Generator
        The ``W`` generator, *before* the draw.

    Returns
    -------
    dict
        Plain JSON data; :func:`spectrum_key` hashes it.
    """
    return {
        "format": FORMAT,
        "initializer": INITIALIZER,
        "shape": [int(s) for s in shape],
        "connectivity": float(connectivity),
        "dtype": np.dtype(dtype).str,
        "rng": _generator_state(rng),
        "numerics": numerics(),
    }


def spectrum_key(determinants: Mapping[str, Any]) -> str:
    """Hex sha256 of the canonical JSON of :func:`draw_determinants`."""
    text = json.dumps(determinants, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _draw(shape: tuple[int, int], connectivity: float, dtype: Any, rng: np.random.Generator):
    # without sr the Initializer returns its function's draw unscaled, exactly the matrix
    # _scale_spectral_radius draws before it rescales
    from reservoirpy import mat_gen

    return mat_gen.normal(*shape, connectivity=connectivity, dtype=dtype, seed=rng)


def _solve(
    shape: tuple[int, int], connectivity: float, dtype: Any, rng: np.random.Generator
) -> tuple[Any, np.float64, int]:
    """reservoirpy's loop: draw, and draw again from the same generator while ARPACK does
    not converge. Returns the unscaled matrix, its spectral radius and the draws made."""
    from reservoirpy import mat_gen
    from scipy.sparse.linalg import ArpackNoConvergence

    draws = 0
    while True:
        w = _draw(shape, connectivity, dtype, rng)
        draws += 1
        try:
            return w, mat_gen.spectral_radius(w), draws  # the name reservoirpy's rescaling calls
        except ArpackNoConvergence:
            if draws >= MAX_DRAWS:
                raise


def _rescale(w: Any, sr: Any, rho: np.float64) -> Any:
    """Step 3 of ``mat_gen._scale_spectral_radius``, the same operations in the same order."""
    from reservoirpy import mat_gen

    current_sr = rho
    if -mat_gen._epsilon < current_sr < mat_gen._epsilon:
        current_sr = mat_gen._epsilon  # reservoirpy's guard against a zero radius
    w *= sr / current_sr
    return w


def _norm_bound(w: Any) -> float:
    """The smaller of the induced 1- and inf-norms of ``w``: no eigenvalue exceeds it."""
    a = abs(w)
    return float(min(a.sum(axis=0).max(), a.sum(axis=1).max())) if w.shape[0] else 0.0


class SpectrumCache:
    """Spectral radii of unscaled reservoir draws, one verified product folder per draw.

    Parameters
    ----------
    directory : Path or str
        The cache folder (``cache.dir``); the spectra go to ``<directory>/spectra/``, made
        when the first entry is written.

    Attributes
    ----------
    folder : Path
        ``<directory>/spectra``.
    hits, misses, rejected : int
        Draws served from an entry, solved by ARPACK, and entries refused (then solved).
    """

    def __init__(self, directory: Path | str) -> None:
        self.folder = Path(directory) / SPECTRA_FOLDER
        self.hits = self.misses = self.rejected = 0
        self._write_failed = False

    def __repr__(self) -> str:
        return f"SpectrumCache({str(self.folder.parent)!r})"

    # ----------------------------------------------------------------------------------
    # the initialiser

    def attach(self, model: Any) -> int:
        """Let every plain reservoirpy ``Reservoir`` of ``model`` draw ``W`` through the cache.

        Only uninitialised ``Reservoir`` nodes (the class itself, not a subclass) whose ``W``
        is reservoirpy's default initialiser (``mat_gen.normal``) and whose ``sr`` is set;
        every other node draws as reservoirpy does.

        Parameters
        ----------
        model : reservoirpy.Model or reservoirpy.Node
            A graph, or one node.

        Returns
        -------
        int
            How many nodes now draw through the cache.
        """
        from reservoirpy import mat_gen
        from reservoirpy.nodes import Reservoir

        attached = 0
        for node in getattr(model, "nodes", [model]):
            plain = type(node) is Reservoir and not node.initialized
            if plain and node.W is mat_gen.normal and node.sr is not None:
                node.W = CachedRecurrentWeights(self)
                attached += 1
        return attached

    def recurrent_weights(
        self, shape: tuple[int, int], sr: Any, connectivity: float, dtype: Any, seed: Any
    ) -> Any:
        """``mat_gen.normal(*shape, sr=sr, connectivity=..., dtype=..., seed=seed)``, bit for
        bit, with the spectral radius from the cache when an entry verifies.

        Parameters
        ----------
        shape : (int, int)
        sr : float
            Target spectral radius [1].
        connectivity : float
        dtype : numpy dtype
        seed : numpy.random.Generator or int or None
            As reservoirpy takes it (``Reservoir.initialize`` passes its ``W`` generator).

        Returns
        -------
        scipy.sparse.csr_array or numpy.ndarray, shape ``shape``
            The scaled recurrent weights.
        """
        from reservoirpy.utils import rand_generator

        rng = rand_generator(seed)
        start = rng.bit_generator.state
        determinants = draw_determinants(shape, connectivity, dtype, rng)
        key = spectrum_key(determinants)
        spectrum, present = self._read(key, determinants)
        if spectrum is not None:
            for _ in range(spectrum.draws):
                w = _draw(shape, connectivity, dtype, rng)
            problem = self._mismatch(spectrum, w)
            if problem is None:
                self.hits += 1
                return _rescale(w, sr, spectrum.spectral_radius)
            self._reject(f"{self.folder / key}: {problem}")
            rng.bit_generator.state = start  # solve from the generator reservoirpy would use
        w, rho, draws = _solve(shape, connectivity, dtype, rng)
        self.misses += 1
        self._write(key, determinants, Spectrum(rho, draws, matrix_sha256(w)), replace=present)
        return _rescale(w, sr, rho)

    # ----------------------------------------------------------------------------------
    # entries

    def _reject(self, problem: str) -> None:
        self.rejected += 1
        log.warning("spectrum cache: entry rejected, recomputing it: %s", problem)

    def _read(self, key: str, determinants: Mapping[str, Any]) -> tuple[Spectrum | None, bool]:
        """The verified entry of ``key`` (or None) and whether something is at its path."""
        path = self.folder / key
        if not os.path.lexists(path):
            return None, False
        try:
            manifest = read_manifest(path, KIND, (FORMAT,), files=(DATA_FILE,))
            arrays = read_arrays(path / DATA_FILE, names=tuple(ARRAYS))
            return _checked(path, manifest["metadata"], arrays, key, determinants), True
        except ProductError as err:
            self._reject(str(err))
        except OSError as err:  # unreadable (permissions, a folder replaced meanwhile)
            self._reject(f"{path}: {err.strerror or err}")
        return None, True

    @staticmethod
    def _mismatch(spectrum: Spectrum, w: Any) -> str | None:
        """Why ``spectrum`` is not that of the matrix ``w`` drawn now (None: it is)."""
        if matrix_sha256(w) != spectrum.unscaled_sha256:
            return "unscaled_sha256 differs from the matrix the generator draws"
        bound = _norm_bound(w)
        if not spectrum.spectral_radius <= bound * (1 + NORM_SLACK) + np.finfo(float).tiny:
            return (
                f"spectral_radius {float(spectrum.spectral_radius)!r} exceeds the matrix's "
                f"norm bound {bound!r}"
            )
        return None

    def _write(
        self, key: str, determinants: Mapping[str, Any], spectrum: Spectrum, replace: bool
    ) -> None:
        """Write the entry of ``key`` atomically; never fails the caller (one log line)."""
        tmp: Path | None = None
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:16]}-", dir=self.folder))
            np.savez(
                tmp / DATA_FILE,
                spectral_radius=np.float64(spectrum.spectral_radius),
                draws=np.int64(spectrum.draws),
                unscaled_sha256=np.str_(spectrum.unscaled_sha256),
            )
            write_manifest(
                tmp, KIND, FORMAT, [DATA_FILE], {"key": key, "determinants": determinants}
            )
            _install(tmp, self.folder / key, replace)
        except OSError as err:
            if not self._write_failed:  # once per cache: the run goes on uncached
                self._write_failed = True
                log.warning(
                    "spectrum cache: cannot write %s (%s); going on without caching",
                    self.folder,
                    err.strerror or err,
                )
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)


def _install(tmp: Path, final: Path, replace: bool) -> None:
    """Rename the finished entry folder ``tmp`` to ``final``.

    A rename is atomic, so readers see no entry or a whole one. When ``final`` exists --
    another worker wrote the same key first -- its entry is kept (the same facts), unless
    ``replace`` (it was rejected): then it is moved aside first, since a folder cannot be
    renamed over a non-empty one.
    """
    try:
        os.rename(tmp, final)
        return
    except OSError as err:
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
            raise
    if not replace:
        return
    aside = final.with_name(f".rejected-{final.name[:16]}-{uuid.uuid4().hex}")
    try:
        os.rename(final, aside)
    except FileNotFoundError:
        pass  # another worker moved it already
    try:
        os.rename(tmp, final)
    except OSError as err:  # another worker installed its entry meanwhile: keep that one
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY):
            raise
    if aside.is_dir() and not aside.is_symlink():
        shutil.rmtree(aside, ignore_errors=True)
    elif os.path.lexists(aside):
        aside.unlink()


def _checked(
    path: Path,
    metadata: Mapping[str, Any],
    arrays: Mapping[str, np.ndarray],
    key: str,
    determinants: Mapping[str, Any],
) -> Spectrum:
    """The entry's facts after every check that needs no matrix (see the module docstring).

    Raises
    ------
    ProductError
        One line naming the entry and what is wrong.
    """
    if sorted(metadata) != ["determinants", "key"]:
        raise ProductError(
            f"{path}: metadata keys {sorted(metadata)}; an entry has determinants, key"
        )
    if metadata["key"] != key:
        raise ProductError(f"{path}: metadata key {metadata['key']!r:.80} is not its folder's")
    stored = metadata["determinants"]
    try:
        derived = spectrum_key(stored)
    except (TypeError, ValueError) as err:
        raise ProductError(f"{path}: determinants are not plain JSON data ({err})") from None
    if derived != key:
        raise ProductError(f"{path}: the key of its determinants is {derived}, not its own")
    if stored != determinants:  # the same sha256: only a collision gets here
        raise ProductError(f"{path}: determinants differ from the draw's")
    if sorted(arrays) != sorted(ARRAYS):
        raise ProductError(
            f"{path}/{DATA_FILE}: arrays {sorted(arrays)}; an entry has {list(ARRAYS)}"
        )
    for name, (kind, size) in ARRAYS.items():
        a = arrays[name]
        if a.dtype.kind != kind or (size and a.dtype.itemsize != size) or a.shape != ():
            want = f"{kind}{size or ''}"
            raise ProductError(
                f"{path}/{DATA_FILE}: {name} is {a.dtype} of shape {a.shape}; it is a {want} scalar"
            )
    rho = arrays["spectral_radius"][()].astype(np.float64)
    draws = int(arrays["draws"][()])
    digest = str(arrays["unscaled_sha256"][()])
    if not (np.isfinite(rho) and rho >= 0):
        raise ProductError(f"{path}/{DATA_FILE}: spectral_radius {float(rho)!r}; a radius is >= 0")
    if not 1 <= draws <= MAX_DRAWS:
        raise ProductError(f"{path}/{DATA_FILE}: draws {draws}; an entry made 1 to {MAX_DRAWS}")
    if not _SHA256.fullmatch(digest):
        raise ProductError(f"{path}/{DATA_FILE}: unscaled_sha256 {digest!r:.80} is not a sha256")
    return Spectrum(np.float64(rho), draws, digest)


class CachedRecurrentWeights:
    """A ``Reservoir.W`` initialiser: reservoirpy's default one, through a :class:`SpectrumCache`.

    ``Reservoir.initialize`` calls it as it calls ``mat_gen.normal``:
    ``W(units, units, sr=..., connectivity=..., dtype=..., seed=W_rng)``.
    """

    def __init__(self, cache: SpectrumCache) -> None:
        self.cache = cache

    def __repr__(self) -> str:
        return f"CachedRecurrentWeights({self.cache!r})"

    def __call__(self, *shape: int, **kwargs: Any) -> Any:
        from reservoirpy import mat_gen

        names = {"sr", "connectivity", "dtype", "seed"}
        if len(shape) != 2 or set(kwargs) != names or kwargs["sr"] is None:
            return mat_gen.normal(*shape, **kwargs)  # not the call the cache reproduces
        return self.cache.recurrent_weights(
            (shape[0], shape[1]),
            kwargs["sr"],
            kwargs["connectivity"],
            kwargs["dtype"],
            kwargs["seed"],
        )


def default_directory(tracking: Any) -> Path:
    """Where caches go when ``cache.dir`` is null.

    Parameters
    ----------
    tracking : DictConfig or TrackingConfig or None
        ``cfg.tracking``.

    Returns
    -------
    Path
        ``cache/`` beside the database of an enabled SQLite store (``mlruns/cache`` by
        default), else ``$XDG_CACHE_HOME/tmaze`` (``~/.cache/tmaze``) for a server or with
        tracking off.
    """
    from tmaze.tracking.store import resolve_uri, sqlite_path

    if tracking is not None and tracking.enabled:
        db = sqlite_path(resolve_uri(str(tracking.uri)))
        if db is not None:
            return db.parent / "cache"
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "tmaze"


def spectrum_cache(cfg: Any) -> SpectrumCache | None:
    """The spectrum cache a composed stage config asks for (None: ``cache.spectra`` false).

    Parameters
    ----------
    cfg : DictConfig
        Reads ``cache.spectra``, ``cache.dir`` (null: :func:`default_directory`) and
        ``tracking``. A config without ``cache`` caches in the default folder.

    Returns
    -------
    SpectrumCache or None
    """
    cache = cfg.get("cache")
    if cache is not None and not cache.spectra:
        return None
    folder = cache.dir if cache is not None else None
    return SpectrumCache(Path(folder) if folder else default_directory(cfg.get("tracking")))
