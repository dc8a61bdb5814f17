# No caches: every reservoir's spectral radius solved by ARPACK, as reservoirpy does it.
# The results are the same as with cache=default (docs/engine.md, "The spectrum cache").
spectra: false
dir: null
