"""reservoirpy nodes shipped by tmaze, each with its batched-engine kernel in the same module
(model configs may name them like ``reservoirpy.nodes``: :data:`tmaze.models.graph.NODE_MODULES`)."""
