"""Typed configuration schemas and their validation.

The values live in the YAML files under ``conf/`` only (every field here is ``MISSING``), so a
dimension or default is written once.

Every YAML file under ``conf/`` is merged onto one of these dataclasses (registered in Hydra's
``ConfigStore`` by :func:`register_configs`), so a mistyped value fails at composition time.
Range checks that types cannot express live in each dataclass's ``validate`` method and raise
:class:`ConfigError` with the dotted key and what is allowed; :func:`validate` runs them all
before a stage does any work.

Units are given in brackets: [d.u.] distance units of the paper's simulator, [deg] degrees,
[steps] simulation timesteps, [1] dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A configuration value outside what the framework accepts.

    The message is one line: ``<dotted.key>: <problem>; allowed: <what is allowed>``.
    """

    def __init__(self, key: str, problem: str, allowed: str) -> None:
        super().__init__(f"{key}: {problem}; allowed: {allowed}")
        self.key = key


def _require(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(key, f"got {value!r}", allowed)


@dataclass
class EnvConfig:
    """T-maze geometry and episode timing (``conf/env/*.yaml``).

    The main corridor runs along +y from the bottom wall ``y = 0`` between the walls
    ``x = corridor_left_x`` and ``x = corridor_right_x``; the arms span
    ``y ∈ [junction_y, junction_y + arm_width]`` and reach ``arm_left_end_x`` / ``arm_right_end_x``.
    ``junction_y = corridor_length * corridor_scale``.
    """

    name: str = MISSING
    corridor_left_x: float = MISSING  # [d.u.]
    corridor_right_x: float = MISSING  # [d.u.]
    corridor_length: float = MISSING  # [d.u.] bottom wall to junction, before scaling
    corridor_scale: float = MISSING  # [1] 2.0 gives the paper's env B
    arm_width: float = MISSING  # [d.u.]
    arm_left_end_x: float = MISSING  # [d.u.]
    arm_right_end_x: float = MISSING  # [d.u.]
    sign_y_min: float = MISSING  # [d.u.] sign extent along the corridor wall
    sign_y_max: float = MISSING  # [d.u.]
    wall_hue: float = MISSING  # [1] normalised HSV hue of the walls (blue)
    sign_hue: float = MISSING  # [1] normalised HSV hue of the sign (red)
    start_x: float = MISSING  # [d.u.]
    start_y: float = MISSING  # [d.u.]
    start_heading_deg: float = MISSING  # [deg] 0 = +x, counter-clockwise positive; 90 faces up
    start_jitter_xy: float = MISSING  # [d.u.] uniform ±, applied to x and y independently
    start_jitter_heading_deg: float = MISSING  # [deg] uniform ±
    warmup_steps: int = MISSING  # [steps] robot stands still, sensors read
    horizon: int = MISSING  # [steps] driving steps after the warm-up
    goal_depth: float = MISSING  # [d.u.] goal G1/G2 reached this far from an arm's end wall

    @property
    def junction_y(self) -> float:
        """[d.u.] y of the junction (bottom edge of the arms)."""
        return self.corridor_length * self.corridor_scale

    def validate(self, prefix: str = "env") -> None:
        _require(
            self.corridor_right_x > self.corridor_left_x,
            f"{prefix}.corridor_right_x",
            self.corridor_right_x,
            f"> {prefix}.corridor_left_x ({self.corridor_left_x})",
        )
        _require(self.corridor_length > 0, f"{prefix}.corridor_length", self.corridor_length, "> 0")
        _require(self.corridor_scale > 0, f"{prefix}.corridor_scale", self.corridor_scale, "> 0")
        _require(self.arm_width > 0, f"{prefix}.arm_width", self.arm_width, "> 0")
        _require(
            self.arm_left_end_x < self.corridor_left_x,
            f"{prefix}.arm_left_end_x",
            self.arm_left_end_x,
            f"< {prefix}.corridor_left_x",
        )
        _require(
            self.arm_right_end_x > self.corridor_right_x,
            f"{prefix}.arm_right_end_x",
            self.arm_right_end_x,
            f"> {prefix}.corridor_right_x",
        )
        _require(
            0 < self.sign_y_min < self.sign_y_max < self.junction_y,
            f"{prefix}.sign_y_min/sign_y_max",
            (self.sign_y_min, self.sign_y_max),
            f"0 < sign_y_min < sign_y_max < junction_y ({self.junction_y:g}): a stretch of the "
            "main corridor's wall",
        )
        for key in ("wall_hue", "sign_hue"):
            value = getattr(self, key)
            _require(0.0 <= value <= 1.0, f"{prefix}.{key}", value, "[0, 1]")
        _require(
            self.start_jitter_xy >= 0, f"{prefix}.start_jitter_xy", self.start_jitter_xy, ">= 0"
        )
        _require(
            self.start_jitter_heading_deg >= 0,
            f"{prefix}.start_jitter_heading_deg",
            self.start_jitter_heading_deg,
            ">= 0",
        )
        j = self.start_jitter_xy
        _require(
            self.corridor_left_x < self.start_x - j
            and self.start_x + j < self.corridor_right_x
            and 0 < self.start_y - j
            and self.start_y + j < self.junction_y,
            f"{prefix}.start_x/start_y",
            (self.start_x, self.start_y),
            f"a point whose ±start_jitter_xy ({j:g}) box lies inside the main corridor",
        )
        _require(
            self.arm_left_end_x + self.goal_depth < self.corridor_left_x
            and self.arm_right_end_x - self.goal_depth > self.corridor_right_x,
            f"{prefix}.goal_depth",
            self.goal_depth,
            "less than either arm's length beyond the corridor (the goal lies inside the arm)",
        )
        _require(self.warmup_steps >= 0, f"{prefix}.warmup_steps", self.warmup_steps, "an int >= 0")
        _require(self.horizon >= 1, f"{prefix}.horizon", self.horizon, "an int >= 1")
        _require(self.goal_depth >= 0, f"{prefix}.goal_depth", self.goal_depth, ">= 0")

    def validate_robot(self, robot: RobotConfig, prefix: str = "env") -> None:
        """Checks that need the robot's size: it fits the corridor and arms, and every start
        pose the jitter allows is free space for its body."""
        width = self.corridor_right_x - self.corridor_left_x
        _require(
            width > 2 * robot.radius,
            f"{prefix}.corridor_right_x",
            self.corridor_right_x,
            f"a main corridor wider than the robot (2 * robot.radius = {2 * robot.radius:g})",
        )
        _require(
            self.arm_width > 2 * robot.radius,
            f"{prefix}.arm_width",
            self.arm_width,
            f"> the robot's diameter (2 * robot.radius = {2 * robot.radius:g})",
        )
        j, r = self.start_jitter_xy, robot.radius
        _require(
            self.corridor_left_x + r <= self.start_x - j
            and self.start_x + j <= self.corridor_right_x - r
            and r <= self.start_y - j,
            f"{prefix}.start_x/start_y",
            (self.start_x, self.start_y),
            f"a start whose ±start_jitter_xy ({j:g}) box keeps the robot (radius {r:g}) off "
            "the walls",
        )


@dataclass
class RobotConfig:
    """Robot body, sensors and actuators (``conf/robot/*.yaml``).

    Sensor positions are spread evenly over ``[-fov_deg/2, +fov_deg/2]`` of the heading. Each
    position is a cone of ``aperture_deg`` sampled by ``rays_per_sensor`` rays; it reports the
    nearest hit in the cone (distance, and hue of the object hit).
    """

    n_sensors: int = MISSING  # [1] sensor positions
    fov_deg: float = MISSING  # [deg] angular spread of the sensor positions
    aperture_deg: float = MISSING  # [deg] cone width of each sensor position
    rays_per_sensor: int = MISSING  # [1] rays sampling each cone (1 = a single ray)
    radius: float = MISSING  # [d.u.] robot body radius; distances are measured from the body
    sensor_range: float = MISSING  # [d.u.] distance reading saturates to 1 at this range
    empty_hue: float = MISSING  # [1] colour reading when nothing is within range
    sensor_noise: float = MISSING  # [1] σ of Gaussian noise on every reading (training data)
    max_turn_deg: float = MISSING  # [deg per step] turn command clipped to ±max_turn_deg
    min_speed: float = MISSING  # [d.u. per step]
    max_speed: float = MISSING  # [d.u. per step]
    turn_noise_deg: float = MISSING  # [deg] σ of actuator noise on the executed turn
    speed_noise: float = MISSING  # [d.u.] σ of actuator noise on the executed speed
    collision_step_back: float = MISSING  # [d.u.] step back along the heading after a collision
    collision_turn_deg: float = MISSING  # [deg] heading change away from the wall after a collision

    @property
    def n_inputs(self) -> int:
        """[1] network inputs: one distance and one colour reading per sensor position."""
        return 2 * self.n_sensors

    def validate(self, prefix: str = "robot") -> None:
        _require(self.n_sensors >= 1, f"{prefix}.n_sensors", self.n_sensors, "an int >= 1")
        _require(0 < self.fov_deg <= 360, f"{prefix}.fov_deg", self.fov_deg, "(0, 360]")
        _require(
            0 <= self.aperture_deg < 180, f"{prefix}.aperture_deg", self.aperture_deg, "[0, 180)"
        )
        _require(
            self.rays_per_sensor >= 1,
            f"{prefix}.rays_per_sensor",
            self.rays_per_sensor,
            "an int >= 1",
        )
        _require(self.radius > 0, f"{prefix}.radius", self.radius, "> 0")
        _require(self.sensor_range > 0, f"{prefix}.sensor_range", self.sensor_range, "> 0")
        _require(0 <= self.empty_hue <= 1, f"{prefix}.empty_hue", self.empty_hue, "[0, 1]")
        _require(self.sensor_noise >= 0, f"{prefix}.sensor_noise", self.sensor_noise, ">= 0")
        _require(self.max_turn_deg >= 0, f"{prefix}.max_turn_deg", self.max_turn_deg, ">= 0")
        _require(
            self.max_speed >= self.min_speed,
            f"{prefix}.max_speed",
            self.max_speed,
            f">= {prefix}.min_speed ({self.min_speed})",
        )
        _require(self.turn_noise_deg >= 0, f"{prefix}.turn_noise_deg", self.turn_noise_deg, ">= 0")
        _require(self.speed_noise >= 0, f"{prefix}.speed_noise", self.speed_noise, ">= 0")
        _require(
            self.collision_step_back >= 0,
            f"{prefix}.collision_step_back",
            self.collision_step_back,
            ">= 0",
        )
        _require(
            self.collision_turn_deg >= 0,
            f"{prefix}.collision_turn_deg",
            self.collision_turn_deg,
            ">= 0",
        )


@dataclass
class DemonstratorConfig:
    """Scripted expert (``conf/demonstrator/*.yaml``).

    The expert steers to the corridor's centre line, turns towards the arm that the sign
    points to at the T-junction, and stops at the goal (within ``env.goal_depth`` of the arm's
    end wall). ``turn_cue`` says how it knows it is at the junction: its true pose (``pose``:
    the wall ahead within ``turn_distance``), its noisy front distance reading (``front``:
    the same, as the robot reads it) or its goal-side reading (``opening``: the side wall has
    ended, farther than ``opening_distance``); ``goal_cue`` likewise for the goal (``pose`` or
    ``front``). ``end_at_goal`` ends each demonstration there (later steps carry NaN targets,
    not trained on); ``only_correct`` replaces runs that miss the goal. ``perturb_*`` > 0
    executes extra Gaussian perturbation on top of the intended command while the recorded
    target stays the intended one (noise-injected demonstrations, DART).
    """

    n_demos: int = MISSING  # [1] balanced left/right
    cruise_speed: float = MISSING  # [d.u. per step]
    turn_speed: float = MISSING  # [d.u. per step] speed while turning at the junction
    turn_cue: str = MISSING  # pose | front | opening: what starts the turn
    turn_distance: float = MISSING  # [d.u.] pose / front: turn once the wall ahead is this close
    opening_distance: float = MISSING  # [d.u.] opening: turn once the goal side reads this far
    goal_cue: str = MISSING  # pose | front: what tells the expert it has arrived
    heading_gain: float = MISSING  # [1] turn per degree of heading error
    lateral_gain: float = MISSING  # [deg per d.u.] heading set-point per d.u. off the centre line
    end_at_goal: bool = MISSING  # a demonstration ends when the expert reaches its goal
    only_correct: bool = MISSING  # replace episodes in which the expert missed its goal
    perturb_turn_deg: float = MISSING  # [deg] σ of extra executed turn noise (DART), 0 = paper
    perturb_speed: float = MISSING  # [d.u.] σ of extra executed speed noise (DART), 0 = paper

    def validate(self, prefix: str = "demonstrator") -> None:
        _require(self.n_demos >= 2, f"{prefix}.n_demos", self.n_demos, "an int >= 2")
        _require(self.cruise_speed > 0, f"{prefix}.cruise_speed", self.cruise_speed, "> 0")
        _require(self.turn_speed > 0, f"{prefix}.turn_speed", self.turn_speed, "> 0")
        _require(self.turn_distance > 0, f"{prefix}.turn_distance", self.turn_distance, "> 0")
        _require(self.heading_gain > 0, f"{prefix}.heading_gain", self.heading_gain, "> 0")
        _require(self.lateral_gain >= 0, f"{prefix}.lateral_gain", self.lateral_gain, ">= 0")
        _require(
            self.turn_cue in ("pose", "front", "opening"),
            f"{prefix}.turn_cue",
            self.turn_cue,
            "pose, front, opening",
        )
        _require(
            self.opening_distance > 0, f"{prefix}.opening_distance", self.opening_distance, "> 0"
        )
        _require(
            self.goal_cue in ("pose", "front"), f"{prefix}.goal_cue", self.goal_cue, "pose, front"
        )
        _require(
            self.perturb_turn_deg >= 0, f"{prefix}.perturb_turn_deg", self.perturb_turn_deg, ">= 0"
        )
        _require(self.perturb_speed >= 0, f"{prefix}.perturb_speed", self.perturb_speed, ">= 0")

    def validate_robot(self, robot: RobotConfig, prefix: str = "demonstrator") -> None:
        """A front cue reads the sensor straight ahead, which only an odd count has."""
        for key in ("turn_cue", "goal_cue"):
            _require(
                getattr(self, key) != "front" or robot.n_sensors % 2 == 1,
                f"{prefix}.{key}",
                getattr(self, key),
                f"pose with robot.n_sensors={robot.n_sensors} (front needs a sensor at 0 deg: "
                "an odd n_sensors)",
            )


@dataclass
class TrackingConfig:
    """Where results go (``conf/tracking/*.yaml``); ``enabled: false`` turns MLflow off."""

    enabled: bool = MISSING
    uri: str = MISSING  # relative paths resolve against the project root
    artifact_root: str = MISSING
    experiment: str = MISSING


@dataclass
class TrainerConfig:
    """Readout training (``conf/trainer/*.yaml``)."""

    batched: bool = MISSING  # collect states with the batched engine (False: reservoirpy's fit)

    def validate(self, prefix: str = "trainer") -> None:
        pass


@dataclass
class EvaluatorConfig:
    """Closed-loop test (``conf/evaluator/*.yaml``)."""

    sensor_noise: float = MISSING  # [1] σ of sensor noise during the test
    engine: str = MISSING  # batched | reference
    dtype: str = MISSING  # float64 | float32 (batched engine only)

    def validate(self, prefix: str = "evaluator") -> None:
        _require(self.sensor_noise >= 0, f"{prefix}.sensor_noise", self.sensor_noise, ">= 0")
        _require(
            self.engine in ("batched", "reference"),
            f"{prefix}.engine",
            self.engine,
            "batched, reference",
        )
        _require(
            self.dtype in ("float64", "float32"), f"{prefix}.dtype", self.dtype, "float64, float32"
        )


@dataclass
class ProtocolConfig:
    """The paper's statistics protocol (``conf/protocol/*.yaml``)."""

    reservoirs: int = (
        MISSING  # [1] independently seeded, independently trained controllers per cell
    )
    runs_per_reservoir: int = MISSING  # [1] test episodes per controller, half per goal side
    envs: list[str] = MISSING
    sensors: list[int] = MISSING
    noises: list[float] = MISSING
    split: str = MISSING  # test | validation: which seed stream the closed-loop episodes use

    def validate(self, prefix: str = "protocol") -> None:
        _require(
            self.split in ("test", "validation"), f"{prefix}.split", self.split, "test, validation"
        )
        _require(self.reservoirs >= 1, f"{prefix}.reservoirs", self.reservoirs, "an int >= 1")
        _require(
            self.runs_per_reservoir >= 2 and self.runs_per_reservoir % 2 == 0,
            f"{prefix}.runs_per_reservoir",
            self.runs_per_reservoir,
            "an even int >= 2 (half per goal side)",
        )
        for i, n in enumerate(self.sensors):
            _require(n >= 1, f"{prefix}.sensors[{i}]", n, "ints >= 1")
        for i, s in enumerate(self.noises):
            _require(s >= 0, f"{prefix}.noises[{i}]", s, "floats >= 0")


@dataclass
class Config:
    """Root schema shared by every stage (``conf/<stage>.yaml``)."""

    stage: str = MISSING
    seed: int = 0
    study: str = "tmaze"
    force: bool = False
    env: EnvConfig = MISSING
    robot: RobotConfig = MISSING
    demonstrator: DemonstratorConfig = MISSING
    model: Any = None
    trainer: TrainerConfig = MISSING
    evaluator: EvaluatorConfig = MISSING
    protocol: ProtocolConfig = MISSING
    tracking: TrackingConfig = MISSING
    inputs: Any = None  # upstream run ids / paths for stages that chain (train, evaluate)
    experiment: Any = None
    sweep: Any = None
    debug: Any = None


def register_configs() -> None:
    """Register the schemas in Hydra's ``ConfigStore``; called by the pipelines, never on import."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=Config)
    cs.store(group="env", name="env_schema", node=EnvConfig)
    cs.store(group="robot", name="robot_schema", node=RobotConfig)
    cs.store(group="demonstrator", name="demonstrator_schema", node=DemonstratorConfig)
    cs.store(group="trainer", name="trainer_schema", node=TrainerConfig)
    cs.store(group="evaluator", name="evaluator_schema", node=EvaluatorConfig)
    cs.store(group="protocol", name="protocol_schema", node=ProtocolConfig)
    cs.store(group="tracking", name="tracking_schema", node=TrackingConfig)


def to_object(cfg: Any, schema: type) -> Any:
    """Convert a config node (``DictConfig`` or dataclass) to an instance of ``schema``."""
    if isinstance(cfg, schema):
        return cfg
    if isinstance(cfg, DictConfig):
        base = OmegaConf.structured(schema)
        merged = OmegaConf.merge(base, cfg)
        return OmegaConf.to_object(merged)
    if isinstance(cfg, dict):
        return to_object(OmegaConf.create(cfg), schema)
    raise TypeError(f"cannot convert {type(cfg).__name__} to {schema.__name__}")


_VALIDATED_GROUPS: dict[str, type] = {
    "env": EnvConfig,
    "robot": RobotConfig,
    "demonstrator": DemonstratorConfig,
    "trainer": TrainerConfig,
    "evaluator": EvaluatorConfig,
    "protocol": ProtocolConfig,
}


def validate(cfg: DictConfig) -> None:
    """Run every group's range checks on a composed config; raise :class:`ConfigError`."""
    for key, schema in _VALIDATED_GROUPS.items():
        node = cfg.get(key)
        if node is not None:
            to_object(node, schema).validate(key)
    if cfg.get("env") is not None and cfg.get("robot") is not None:
        robot = to_object(cfg.robot, RobotConfig)
        to_object(cfg.env, EnvConfig).validate_robot(robot, "env")
        if cfg.get("demonstrator") is not None:
            to_object(cfg.demonstrator, DemonstratorConfig).validate_robot(robot, "demonstrator")
