# Caches of work that never changes a result (docs/engine.md, "The spectrum cache").
# The spectral radius of every unscaled reservoir draw, keyed by what determines the draw
# (seed stream, units, rc_connectivity, versions): a rerun, or a sweep over sr, lr, ridge,
# inputs or demonstrations, rebuilds bit-identical reservoirs without ARPACK.
spectra: true
# null: cache/ beside the SQLite store (mlruns/cache); with a server or tracking=off
# $XDG_CACHE_HOME/tmaze (~/.cache/tmaze). Spectra go to <dir>/spectra/.
dir: null
