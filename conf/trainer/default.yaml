# Readout training by ridge regression on the post-warm-up reservoir states.
batched: true              # collect states with the batched engine; false uses reservoirpy's Model.fit
