"""The work budget: what a stage will cost, estimated from its config before it starts.

A typo of a few zeros (``env.horizon=1000000``, ``protocol.reservoirs=100000``,
``robot.n_sensors=10000``, ``model.nodes.reservoir.units=10000000``) should cost one line, not
an hour or a MemoryError. :func:`estimate_work` counts, from the config alone:

* **robot-steps**: simulated steps of the demonstrations, network steps of the readout
  training (state collection) and closed-loop steps of the tests;
* **operations**: ray-segment tests of the sensors, multiply-adds of the networks (sparse
  weights count their non-zeros), the ridge solves and the spectral-radius scaling of every
  reservoir (ARPACK on sparse ``W``, a dense eigen-decomposition on dense ``W``);
* **memory**: the peak of the largest arrays alive at once: what the stage keeps (every
  controller's weights and demonstrations, every cell's episodes) plus the larger of the
  training transient (dataset, ray-casting workspace ``segments x rays x robots``, readout
  features) and the test transient (episode arrays, workspace, the batched engine's states
  and weight copies).

Estimates are upper bounds to within a small factor (an ``evaluate`` run counts the training
it does when no train run can be reused; a ``paper`` run counts every cell of the protocol
with the config's own env and robot, each pair's ``n_sensors`` the larger of its
``protocol.sensors`` entry and ``robot.n_sensors``, which an override may pin).
:func:`check_budget` compares them with ``limits.*`` (``conf/limits/default.yaml``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig

from tmaze.config import ConfigError, EnvConfig, RobotConfig, to_object

_FLOAT = 8  # [bytes] float64
_CSR_ENTRY = 12  # [bytes] float64 value + int32 column index of a sparse weight
_RAY_WORKSPACE = 4 * _FLOAT + 2  # [bytes] per (segment, ray, robot): 4 float + 2 bool arrays
_ARPACK_MATVECS = 300  # matrix-vector products ARPACK takes for the largest eigenvalue
_COMMAND_DIM = 2  # turn, speed
_POSE_DIM = 3  # x, y, heading


@dataclass(frozen=True)
class _Network:
    """Per-controller costs of one model graph for a given input size."""

    ops_per_step: float  # multiply-adds per robot-step
    state_size: float  # floats of state per robot
    features: float  # readout features (plus the bias)
    weight_bytes: float
    init_ops: float  # spectral-radius scaling of every reservoir


def _network(model_cfg: Any, n_inputs: int) -> _Network:
    from tmaze.models.graph import INPUT, graph_spec, unsupervised

    spec = graph_spec(model_cfg)
    # an unsupervised node (IPReservoir) is trained, but costs what a reservoir does
    readout = {n: spec.trainable[n] and not unsupervised(c) for n, c in spec.classes.items()}
    sources: dict[str, list[str]] = {n: [] for n in spec.settings}
    for src, _, dst in spec.edges:
        sources[dst].append(src)
    dims = {INPUT: float(n_inputs), **{n: 0.0 for n in spec.settings}}
    for _ in range(len(spec.settings) + 1):  # fixed point; delayed cycles settle in N passes
        for n, args in spec.settings.items():
            if isinstance(args.get("units"), int):
                dims[n] = float(args["units"])
            elif readout[n]:
                dims[n] = float(_COMMAND_DIM)
            else:  # activation-like nodes keep their input's size
                dims[n] = sum(dims[s] for s in sources[n])
    ops = state = weight_bytes = init_ops = features = 0.0
    for n, args in spec.settings.items():
        fan_in = sum(dims[s] for s in sources[n])
        if readout[n]:
            features = fan_in + 1
            ops += features * dims[n]
            weight_bytes += features * dims[n] * _FLOAT
            continue
        state += dims[n]
        units = args.get("units")
        if not isinstance(units, int):
            ops += fan_in
            continue
        rc = float(args.get("rc_connectivity", 1.0))
        conn_in = float(args.get("input_connectivity", 1.0))
        w_in = units * fan_in * conn_in
        if rc >= 1.0:  # reservoirpy draws a dense W: eigvals of a dense matrix
            w_nnz, w_bytes, sr_ops = units * units, units * units * _FLOAT, 10.0 * units**3
        else:
            w_nnz = units * units * rc
            w_bytes, sr_ops = w_nnz * _CSR_ENTRY, _ARPACK_MATVECS * w_nnz
        ops += w_nnz + w_in + units
        weight_bytes += w_bytes + w_in * _CSR_ENTRY
        init_ops += sr_ops
    return _Network(ops, state, features, weight_bytes, init_ops)


@dataclass
class WorkEstimate:
    """What a stage will cost. ``parts`` splits each total by phase, for messages.

    Attributes
    ----------
    robot_steps : float
        [robot-steps] simulated + network steps.
    operations : float
        [1] ray-segment tests + multiply-adds.
    memory_bytes : float
        [bytes] estimated peak of the largest arrays.
    """

    robot_steps: float = 0.0
    operations: float = 0.0
    memory_bytes: float = 0.0
    parts: dict[str, dict[str, float]] = field(default_factory=dict)

    def add(self, quantity: str, part: str, amount: float) -> None:
        setattr(self, quantity, getattr(self, quantity) + amount)
        bucket = self.parts.setdefault(quantity, {})
        bucket[part] = bucket.get(part, 0.0) + amount


def _stage_plan(cfg: DictConfig) -> tuple[list[int], int, int, bool]:
    """Sensor counts of the (env, sensors) pairs, cells per pair, test cells, whether the
    stage trains controllers."""
    stage = cfg.stage
    p = cfg.protocol
    if stage == "demonstrate":
        return [int(cfg.robot.n_sensors)], 0, 0, False
    if stage == "train":
        return [int(cfg.robot.n_sensors)], 0, 0, True
    if stage == "evaluate":
        remote = cfg.evaluator.get("engine") == "remote"  # a server holds the controllers
        trains = not remote and (cfg.get("inputs") or {}).get("controllers") is None
        return [int(cfg.robot.n_sensors)], 1, 1, trains
    if stage == "serve":  # its work comes from its clients; serve.max_sessions bounds memory
        return [], 0, 0, False
    # robot.n_sensors=... pins the sensors axis (tmaze.stages.cell_configs); without the
    # overrides, the larger of the two bounds each pair
    pinned = int(cfg.robot.n_sensors)
    sensors = [max(int(n), pinned) for _ in p.envs for n in p.sensors]
    return sensors, len(p.noises), len(sensors) * len(p.noises), True


def estimate_work(cfg: DictConfig) -> WorkEstimate:
    """Estimate the robot-steps, operations and peak memory of ``cfg``'s stage.

    ``cfg`` must have passed the value checks of :func:`tmaze.config.validate` (ranges, the
    model graph); this only does arithmetic on it.
    """
    from tmaze.sim.geometry import MazeGeometry

    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    segments = MazeGeometry.from_config(env).n_segments
    steps = env.warmup_steps + env.horizon
    n_demos = int(cfg.demonstrator.n_demos)
    reservoirs = int(cfg.protocol.reservoirs)
    episodes = reservoirs * int(cfg.protocol.runs_per_reservoir)
    sensors, cells_per_pair, _, trains = _stage_plan(cfg)
    datasets = reservoirs if trains else (1 if cfg.stage == "demonstrate" else 0)

    work = WorkEstimate()
    kept = 0.0
    transient = 0.0
    for n in sensors:
        n_in, rays = 2 * n, n * robot.rays_per_sensor
        sim_ops = segments * rays + 4 * segments  # sensor rays + the move's wall tests
        dataset_bytes = n_demos * steps * (2 * n_in + _POSE_DIM + 2 * _COMMAND_DIM + 1) * _FLOAT
        demo_steps = datasets * n_demos * steps
        work.add("robot_steps", "demonstrations", demo_steps)
        work.add("operations", "sensors", demo_steps * sim_ops)
        train_transient = dataset_bytes + segments * rays * n_demos * _RAY_WORKSPACE
        net = None
        if trains or cells_per_pair:
            net = _network(cfg.model, n_in)
        if trains:
            assert net is not None
            samples = n_demos * env.horizon
            work.add("robot_steps", "readout training", reservoirs * n_demos * steps)
            work.add("operations", "networks", reservoirs * n_demos * steps * net.ops_per_step)
            work.add("operations", "ridge solves", reservoirs * (samples * net.features**2))
            work.add("operations", "ridge solves", reservoirs * net.features**3)
            work.add("operations", "spectral radius", reservoirs * net.init_ops)
            features = n_demos * steps * net.features * _FLOAT
            train_transient += 2 * features + 2 * net.features**2 * _FLOAT
            train_transient += 3 * net.weight_bytes  # reservoirpy's draw and rescale
            kept += reservoirs * (net.weight_bytes + dataset_bytes)
        elif datasets:
            kept += dataset_bytes
        transient = max(transient, train_transient)
        for _ in range(cells_per_pair):
            assert net is not None
            test_steps = episodes * steps
            work.add("robot_steps", "closed-loop tests", test_steps)
            work.add("operations", "sensors", test_steps * sim_ops)
            work.add("operations", "networks", test_steps * net.ops_per_step)
            results = episodes * (steps + 1) * (2 * n_in + _POSE_DIM + _COMMAND_DIM) * _FLOAT
            kept += results
            test_transient = segments * rays * episodes * _RAY_WORKSPACE
            test_transient += reservoirs * net.weight_bytes + 3 * episodes * net.state_size * _FLOAT
            transient = max(transient, test_transient)
    work.add("memory_bytes", "kept (controllers, datasets, episodes)", kept)
    work.add("memory_bytes", "largest transient (workspace, features, states)", transient)
    return work


_LIMITS = (
    ("robot_steps", "max_robot_steps", "robot-steps", 1.0),
    ("operations", "max_operations", "operations", 1.0),
    ("memory_bytes", "max_memory_gb", "GB of memory", 1e9),
)


PROBE_SHARE = 0.01
"""Share of ``limits.max_robot_steps`` the up-front expert probe may take: validation runs it
before every stage (the serve stage too, whose own work is its clients'), so it must stay a
check of seconds, whatever the stage's budget lets the stage itself do."""


def probe_steps(cfg: DictConfig) -> float:
    """[robot-steps] of the expert probe that validation drives before any work
    (:func:`tmaze.demonstrator.check_expert_solves`: every episode to the full horizon)."""
    from tmaze.demonstrator import _PROBE_EPISODES

    env = cfg.env
    return float(_PROBE_EPISODES * (int(env.warmup_steps) + int(env.horizon)))


def check_probe(cfg: DictConfig) -> None:
    """Refuse a config whose expert probe exceeds :data:`PROBE_SHARE` of
    ``limits.max_robot_steps`` (``env.horizon=1000000``: minutes before the first line)."""
    if any(cfg.get(k) is None for k in ("env", "robot", "demonstrator")):
        return
    limit = PROBE_SHARE * float(cfg.limits.max_robot_steps)
    need = probe_steps(cfg)
    if need > limit:
        episodes = int(need) // (int(cfg.env.warmup_steps) + int(cfg.env.horizon))
        raise ConfigError(
            "limits.max_robot_steps",
            f"the expert probe that checks this {cfg.stage} run's world needs ~{need:.2g} "
            f"robot-steps ({episodes} episodes of env.warmup_steps + env.horizon = "
            f"{int(cfg.env.warmup_steps) + int(cfg.env.horizon)} steps)",
            f"<= {limit:.2g} ({PROBE_SHARE:.0%} of limits.max_robot_steps; raise it to run "
            "it anyway)",
        )


def check_budget(cfg: DictConfig) -> WorkEstimate:
    """Refuse a stage whose :func:`estimate_work` exceeds ``cfg.limits``.

    Returns
    -------
    WorkEstimate

    Raises
    ------
    ConfigError
        Naming the limit, the estimate and its largest parts.
    """
    work = estimate_work(cfg)
    for quantity, limit_key, unit, scale in _LIMITS:
        limit = float(cfg.limits[limit_key])
        need = getattr(work, quantity) / scale
        if need > limit:
            parts = sorted(work.parts[quantity].items(), key=lambda kv: -kv[1])
            split = ", ".join(f"{name} {amount / scale:.2g}" for name, amount in parts)
            raise ConfigError(
                f"limits.{limit_key}",
                f"this {cfg.stage} run needs ~{need:.2g} {unit} ({split})",
                f"<= {limit:g} (raise limits.{limit_key} to run it anyway)",
            )
    check_probe(cfg)
    return work
