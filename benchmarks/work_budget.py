"""The work budget's estimates (``tmaze.budget``) for the shipped stages, and how close the
memory estimate comes to the measured peak.

    python -m benchmarks.work_budget

Prints, for every stage on its defaults and for the shipped experiments and sweeps, the
estimated robot-steps, operations and peak memory against ``limits.*``; then, for a few small
configs, the memory estimate beside the peak that ``tracemalloc`` measures while the
controllers are trained and tested (numpy and scipy arrays are traced).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported anywhere

import tracemalloc  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from omegaconf import DictConfig  # noqa: E402

SHIPPED = (
    ("demonstrate", ()),
    ("train", ()),
    ("evaluate", ()),
    ("paper", ()),
    ("paper", ("experiment=best",)),
    ("paper", ("model=deep_esn",)),
    ("evaluate", ("sweep=delay", "env.corridor_scale=5.0", "model.nodes.reservoir.lr=0.2")),
    ("evaluate", ("model.nodes.reservoir.units=500", "model.nodes.reservoir.sr=1.2")),
)

MEASURED = (
    ("protocol.reservoirs=2", "demonstrator.n_demos=10", "model.nodes.reservoir.units=200"),
    ("protocol.reservoirs=3", "demonstrator.n_demos=20", "model.nodes.reservoir.units=600"),
    ("protocol.reservoirs=2", "robot.n_sensors=201", "protocol.runs_per_reservoir=40"),
    ("protocol.reservoirs=1", "demonstrator.n_demos=60", "env.horizon=400"),
)


def main(argv: Sequence[str] | None = None) -> None:
    from tmaze.app import compose_config
    from tmaze.budget import estimate_work
    from tmaze.config import validate

    print("stage overrides: robot-steps, operations, memory [GB] (limits)")
    for stage, overrides in SHIPPED:
        cfg = compose_config(stage, overrides)
        validate(cfg)
        w, lim = estimate_work(cfg), cfg.limits
        print(
            f"  {stage} {' '.join(overrides) or '(defaults)'}: {w.robot_steps:.2g} "
            f"({lim.max_robot_steps:g}), {w.operations:.2g} ({lim.max_operations:g}), "
            f"{w.memory_bytes / 1e9:.2g} ({lim.max_memory_gb:g})"
        )
    print("evaluate, tracking off: memory estimate vs tracemalloc peak [MB]")
    for overrides in MEASURED:
        estimate, peak = estimate_and_peak(compose_config("evaluate", ["tracking=off", *overrides]))
        print(
            f"  {' '.join(overrides)}: {estimate / 1e6:.1f} vs {peak / 1e6:.1f} "
            f"(ratio {estimate / peak:.2f})"
        )


def estimate_and_peak(cfg: DictConfig) -> tuple[float, float]:
    """The memory estimate of a (validated) evaluate config and the ``tracemalloc`` peak
    [bytes] while its controllers are trained and tested."""
    from tmaze.budget import estimate_work
    from tmaze.config import validate
    from tmaze.protocol import evaluate_controllers, train_controllers

    validate(cfg)
    estimate = estimate_work(cfg).memory_bytes
    tracemalloc.start()
    try:
        trained = train_controllers(cfg, progress=False)
        evaluate_controllers(cfg, [t.controller for t in trained], progress=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return estimate, peak


if __name__ == "__main__":
    main()
