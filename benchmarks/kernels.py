"""The two compiled kernels against the code they replace, on the paper cell's shapes.

    python -m benchmarks.kernels            # prints one JSON object

1. A reservoir step's ``W @ x + Win @ u + bias`` for ten 500-unit reservoirs (block-diagonal,
   reservoirpy's own initialisers, connectivity 0.1 / 0.2) over 30 robots each, 7 sensors:
   the compiled kernel (:func:`tmaze.models.sparse.sum_of_products`) against scipy's CSR
   products and numpy's adds, which is what the engine runs without the extension.
2. One sensor read's ray casts for 300 robots of env A with 7 sensors of 3 rays: the compiled
   loop against the numpy caster (``tmaze.sim.sensors``).

Each figure is the best of 7 timings of 200 calls (the least disturbed), in milliseconds per
call; both sides must give the same bits, which is checked first.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy is imported anywhere

import json
import time
from collections.abc import Callable

import numpy as np


def best_ms(fn: Callable[[], object], calls: int = 200, repeats: int = 7) -> float:
    """Best of ``repeats`` timings of ``calls`` calls of ``fn``, in ms per call."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls * 1e3)
    return min(times)


def reservoir_step() -> dict:
    from reservoirpy.nodes import Reservoir

    from tmaze.models.batched import _block_diag
    from tmaze.models.sparse import CsrOperator, kernel_isa, sum_of_products

    reservoirs = []
    for seed in range(10):
        node = Reservoir(
            units=500,
            sr=0.9,
            input_scaling=0.1,
            input_connectivity=0.2,
            rc_connectivity=0.1,
            seed=seed,
        )
        node.initialize(np.zeros((1, 14)))
        reservoirs.append(node)
    w = _block_diag([node.W.tocsr() for node in reservoirs])
    win = _block_diag([node.Win.tocsr() for node in reservoirs])
    rng = np.random.default_rng(0)
    x, u = rng.uniform(-1, 1, (5000, 30)), rng.uniform(0, 1, (140, 30))
    bias = np.zeros((5000, 1))
    ops = [(CsrOperator(w), x), (CsrOperator(win), u)]

    def with_scipy() -> np.ndarray:
        pre = w @ x
        pre += win @ u
        pre += bias
        return pre

    same = np.array_equal(sum_of_products(ops, bias).view(np.uint64), with_scipy().view(np.uint64))
    return {
        "case": "W @ x + Win @ u + bias, 10 x 500 units, 30 robots each, float64",
        "kernel_isa": kernel_isa(),
        "same_bits": bool(same),
        "compiled_ms": best_ms(lambda: sum_of_products(ops, bias)),
        "scipy_ms": best_ms(with_scipy),
    }


def ray_casts() -> dict:
    from tmaze.app import compose_config
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.sim import sensors
    from tmaze.sim.geometry import MazeGeometry

    cfg = compose_config("paper", ["env=A", "robot=sensors7"])
    geometry = MazeGeometry.from_config(to_object(cfg.env, EnvConfig))
    robot = to_object(cfg.robot, RobotConfig)
    rng = np.random.default_rng(0)
    origins = np.column_stack([rng.uniform(310, 390, 300), rng.uniform(10, 140, 300)])
    rays = sensors.ray_angles(robot)
    angles = np.deg2rad(rng.uniform(60, 120, 300) + rays.T.reshape(-1, 1)).reshape(-1, 300)
    length = robot.radius + robot.sensor_range
    out = {"case": f"{angles.size} ray casts (300 robots x 7 sensors x 3 rays), env A"}
    if sensors._rays is None:
        return {**out, "compiled": "not built"}

    def compiled() -> tuple:
        return sensors._nearest_hits_compiled(geometry, origins, angles, length)

    def numpy() -> tuple:
        return sensors._nearest_hits_numpy(geometry, origins, angles, length)

    (d1, s1), (d2, s2) = compiled(), numpy()
    same = np.array_equal(d1.view(np.uint64), d2.view(np.uint64)) and np.array_equal(s1, s2)
    return {
        **out,
        "same_bits": bool(same),
        "compiled_ms": best_ms(compiled),
        "numpy_ms": best_ms(numpy),
    }


def main() -> dict:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    result = {
        "command": "python -m benchmarks.kernels",
        "csr": reservoir_step(),
        "rays": ray_casts(),
    }
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
