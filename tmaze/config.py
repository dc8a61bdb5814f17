"""Typed configuration schemas and their validation.

The values live in the YAML files under ``conf/`` only (every field here is ``MISSING``), so a
dimension or default is written once.

Every YAML file under ``conf/`` is merged onto one of these dataclasses (registered in Hydra's
``ConfigStore`` by :func:`register_configs`), so a mistyped value fails at composition time.
:func:`validate` then checks everything a type cannot express, before a stage does any work,
and raises :class:`ConfigError` (one line, naming the dotted key and what is allowed):

* every key is one of its schema's fields (a ``+``-added typo is rejected);
* every float, anywhere (model arguments included), is finite and of magnitude at most
  :data:`MAX_MAGNITUDE`;
* names that end up in paths or MLflow names (``study``, ``env.name``, ``protocol.envs``,
  ``experiment``, model and node names) match :data:`NAME_PATTERN`; ``stage`` is a stage;
  ``seed`` is an int >= 0;
* each group's ranges (its dataclass's ``validate``); protocol lists are non-empty, without
  repeats;
* the model graph (:func:`tmaze.models.graph.validate_model`: allowed node classes, checked
  arguments, structure), without drawing a weight;
* ``inputs.*`` name a product folder that verifies and fits the config, an MLflow run id
  or a ``runs:/<run id>/<product>`` URI;
* the work the stage will do fits ``limits.*`` (:mod:`tmaze.budget`).

Units are given in brackets: [d.u.] distance units of the paper's simulator, [deg] degrees,
[steps] simulation timesteps, [1] dimensionless.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from tmaze.errors import NAME_ALLOWED, ConfigError, is_safe_name, shown


def _require(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(key, f"got {shown(value)}", allowed)


#: The stages, each a primary config ``conf/<stage>.yaml`` and a ``pipelines.<stage>`` module.
STAGES = ("demonstrate", "train", "evaluate", "paper", "serve")

#: Largest magnitude of any float leaf. No quantity of this simulator (lengths [d.u.], angles
#: [deg], noise, hyperparameters) is meaningful beyond it, and squares of larger lengths
#: start to lose the precision the ray caster needs.
MAX_MAGNITUDE = 1e9

#: An MLflow run id, and the URI forms ``inputs.*`` accept besides a path and a run id.
RUN_ID_PATTERN = re.compile(r"[0-9a-f]{32}")
RUNS_URI_PATTERN = re.compile(r"runs:/([0-9a-f]{32})/(\S+)")
INPUT_SPEC_ALLOWED = (
    "null (the latest matching run), a product folder (or a file in it), a 32-hex MLflow "
    "run id, or runs:/<run id>/<product>"
)


#: A tracking URI names its scheme (MLflow 3 refuses a bare path as a file store).
TRACKING_URI_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*:\S+")

#: The tracking-store schemes MLflow 3 opens here (its tracking store registry without the
#: file store); a database scheme may name its driver (``postgresql+psycopg2://``).
TRACKING_SCHEMES = (
    "sqlite",
    "postgresql",
    "mysql",
    "mssql",
    "http",
    "https",
    "databricks",
    "databricks-uc",
    "uc",
)
TRACKING_URI_ALLOWED = (
    "a URI of scheme sqlite:///<path>, http(s)://host:port, postgresql://, mysql://, "
    "mssql://, databricks, databricks-uc or uc"
)


def check_tracking_uri(uri: Any, key: str = "tracking.uri") -> None:
    """``uri`` is a tracking URI of a scheme in :data:`TRACKING_SCHEMES`; ``file:`` and a bare
    path are explained (MLflow 3 no longer opens a file store)."""
    text = uri if isinstance(uri, str) else ""
    match = TRACKING_URI_PATTERN.fullmatch(text)
    scheme = match.group(0).split(":", 1)[0].lower() if match else ""
    if text.lower() in _PROFILE_SCHEMES:  # "databricks" alone: the default profile
        scheme, match = text.lower(), True
    if scheme == "file" or (text and match is None and "://" not in text):
        raise ConfigError(
            key,
            f"got {shown(uri)}: MLflow 3 no longer opens a file store (an mlruns/ folder); "
            "tracking=sqlite keeps runs in a file on disk",
            TRACKING_URI_ALLOWED,
        )
    if scheme.split("+", 1)[0] not in TRACKING_SCHEMES:
        why = f"scheme {scheme!r} is not one MLflow opens" if scheme else "no URI scheme"
        raise ConfigError(key, f"got {shown(uri)}: {why}", TRACKING_URI_ALLOWED)
    if scheme == "sqlite" and not text.lower().startswith("sqlite:///"):
        raise ConfigError(key, f"got {shown(uri)}: not sqlite:///<path>", TRACKING_URI_ALLOWED)
    if scheme == "sqlite" and text[len("sqlite:///") :].split("?", 1)[0] in ("", ":memory:"):
        raise ConfigError(
            key,
            f"got {shown(uri)}: an in-memory database keeps no run after the process ends",
            "sqlite:///<path> of a file",
        )
    if scheme.split("+", 1)[0] in _DATABASE_SCHEMES:
        _check_database_driver(uri, key)


#: Schemes that stand alone as a URI, naming a Databricks profile.
_PROFILE_SCHEMES = ("databricks", "databricks-uc", "uc")


#: Schemes MLflow opens through SQLAlchemy, each needing a database driver module.
_DATABASE_SCHEMES = ("postgresql", "mysql", "mssql")
#: The package that installs each driver module SQLAlchemy imports.
_DRIVER_PACKAGES = {
    "psycopg": "'psycopg[binary]'",
    "psycopg2": "psycopg2-binary",
    "MySQLdb": "mysqlclient",
    "pymysql": "PyMySQL",
    "pyodbc": "pyodbc",
    "pymssql": "pymssql",
}


def _check_database_driver(uri: str, key: str) -> None:
    """The SQLAlchemy dialect of a database URI and its driver module import here (a missing
    driver is otherwise a traceback from deep inside MLflow's store)."""
    import sqlalchemy.engine.url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        url = sqlalchemy.engine.url.make_url(uri)
        dialect = url.get_dialect()
        dialect.import_dbapi()
    except (ArgumentError, NoSuchModuleError, ValueError) as err:
        raise ConfigError(key, f"got {shown(uri)}: {err}", TRACKING_URI_ALLOWED) from None
    except ImportError as err:
        raise ConfigError(
            key,
            f"got {shown(uri)}: its driver module {err.name or ''} is not installed",
            f"a URI whose driver is installed (pip install {_DRIVER_PACKAGES.get(err.name or '', err.name or 'the driver')}), "
            "or tracking=sqlite",
        ) from None


#: A colour cue must differ from the walls by this many standard deviations of the largest
#: sensor noise (and by at least :data:`MIN_HUE_GAP`): a midpoint threshold then misreads
#: one reading in ~40 (Phi(-2)), and a cue closer than that is the walls' colour to the robot.
HUE_GAP_SIGMAS = 4.0
MIN_HUE_GAP = 0.01


#: When the light sign is on: with the first driving step (the paper's cue "received while
#: driving along the corridor") or from the first stand-still observation.
SIGN_LIT_FROM = ("drive", "start")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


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
    sign_lit_from: str = (
        MISSING  # "drive": the light sign comes on with the drive; "start": always on
    )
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
        _require(
            self.sign_lit_from in SIGN_LIT_FROM,
            f"{prefix}.sign_lit_from",
            self.sign_lit_from,
            ", ".join(SIGN_LIT_FROM),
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
    uri: str = MISSING  # relative paths resolve against the launch directory
    artifact_root: str = MISSING
    experiment: str = MISSING
    register: bool = MISSING  # also register every logged controller in the Model Registry
    # environment variable holding a secret key: products are signed with it (HMAC-SHA256)
    # and the implicit look-up takes only products whose signature verifies; null = off
    sign_key_env: str | None = MISSING

    def validate(self, prefix: str = "tracking") -> None:
        import os

        if self.enabled:
            check_tracking_uri(self.uri, f"{prefix}.uri")
        key_env = self.sign_key_env
        if key_env is not None:
            _require(
                re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key_env) is not None,
                f"{prefix}.sign_key_env",
                key_env,
                "null or the name of an environment variable (letters, digits, '_')",
            )
            _require(
                bool(os.environ.get(key_env)),
                f"{prefix}.sign_key_env",
                key_env,
                f"null, or set the environment variable {key_env} to the secret key",
            )
        _require(
            is_safe_name(self.experiment), f"{prefix}.experiment", self.experiment, NAME_ALLOWED
        )


@dataclass
class CacheConfig:
    """Caches of work that never changes a result (``conf/cache/*.yaml``, docs/engine.md)."""

    spectra: bool = MISSING  # keep reservoirs' spectral radii (tmaze.models.spectra)
    dir: str | None = MISSING  # null: cache/ beside a SQLite store, else ~/.cache/tmaze

    def validate(self, prefix: str = "cache") -> None:
        allowed = "null or a folder path (it is made when the first entry is written)"
        _require(self.dir is None or self.dir.strip() != "", f"{prefix}.dir", self.dir, allowed)
        if self.dir is not None:
            try:
                is_file = Path(self.dir).exists() and not Path(self.dir).is_dir()
            except OSError as err:  # e.g. a name longer than the file system allows
                _require(
                    False,
                    f"{prefix}.dir",
                    self.dir,
                    f"{allowed}; {(err.strerror or type(err).__name__).lower()}",
                )
            _require(not is_file, f"{prefix}.dir", self.dir, f"{allowed}; this one is a file")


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
    engine: str = MISSING  # batched | reference | remote (controllers behind a tmaze server)
    dtype: str = MISSING  # float64 | float32 (batched engine only)
    endpoint: str | None = MISSING  # tcp://host:port of `pipelines.serve` (remote engine)

    def validate(self, prefix: str = "evaluator") -> None:
        _require(self.sensor_noise >= 0, f"{prefix}.sensor_noise", self.sensor_noise, ">= 0")
        _require(
            self.engine in ("batched", "reference", "remote"),
            f"{prefix}.engine",
            self.engine,
            "batched, reference, remote",
        )
        if self.engine == "remote":
            _require(
                _is_endpoint(self.endpoint),
                f"{prefix}.endpoint",
                self.endpoint,
                "tcp://host:port of a running `python -m pipelines.serve` (engine=remote)",
            )
        _require(
            self.dtype in ("float64", "float32"), f"{prefix}.dtype", self.dtype, "float64, float32"
        )


def _is_endpoint(value: Any) -> bool:
    from tmaze.serve.wire import parse_endpoint

    try:
        parse_endpoint(value)
    except (ValueError, TypeError):
        return False
    return True


SERVE_RESERVOIR_CHOICES = ("all", "best")
"""``serve.reservoir`` as a word: every controller of the source, or its best one."""


@dataclass
class ServeConfig:
    """The controller server of ``pipelines.serve`` (the ``serve`` keys of ``conf/serve.yaml``).

    The token itself is never part of the config (configs are logged): ``token_env`` names
    the environment variable that holds it.
    """

    host: str = MISSING  # interface to listen on; 127.0.0.1 = this machine only
    port: int = MISSING  # TCP port; 0 = any free port (written to <output dir>/endpoint)
    engine: str = MISSING  # session engine: batched | reference (per-session Model.step)
    # which of the source's controllers: all | best (lowest training nrmse_turn) | an index
    reservoir: Any = MISSING
    max_sessions: int = MISSING  # [1] open sessions across all connections
    max_connections: int = MISSING  # [1] open client connections
    # [1] of those, at most this many before HELLO; a newcomer beyond it evicts the oldest
    max_pending_connections: int = MISSING
    hello_timeout_s: float = MISSING  # [s] a connection without a good HELLO this long is closed
    max_sessions_per_connection: int = MISSING  # [1] open sessions one connection may hold
    idle_timeout_s: float = MISSING  # [s] a session unused this long is closed
    max_message_bytes: int = MISSING  # [bytes] longest message accepted (longer: error reply)
    token_env: str = MISSING  # environment variable holding the token clients must send
    require_token: bool = MISSING  # refuse to start when that variable is unset or empty
    report_interval_s: float = MISSING  # [s] log the counters to MLflow this often; 0 = at stop
    busy_poll_s: float = MISSING  # [s] keep polling this long after a request before sleeping
    realtime_priority: int = MISSING  # 0 = the default scheduler; 1..99 = SCHED_FIFO priority

    def validate(self, prefix: str = "serve") -> None:
        import os

        from tmaze.serve.engine import ENGINES
        from tmaze.serve.priority import MAX_PRIORITY, realtime_permitted

        _require(bool(self.host), f"{prefix}.host", self.host, "a host name or IP address")
        _require(0 <= self.port <= 65535, f"{prefix}.port", self.port, "0..65535 (0 = any free)")
        _require(self.engine in ENGINES, f"{prefix}.engine", self.engine, ", ".join(ENGINES))
        index = isinstance(self.reservoir, int) and not isinstance(self.reservoir, bool)
        _require(
            (index and self.reservoir >= 0) or self.reservoir in SERVE_RESERVOIR_CHOICES,
            f"{prefix}.reservoir",
            self.reservoir,
            "all, best (the lowest training nrmse_turn) or a reservoir index >= 0",
        )
        _require(self.max_sessions >= 1, f"{prefix}.max_sessions", self.max_sessions, ">= 1")
        _require(
            self.max_connections >= 1, f"{prefix}.max_connections", self.max_connections, ">= 1"
        )
        _require(
            self.max_pending_connections >= 1,
            f"{prefix}.max_pending_connections",
            self.max_pending_connections,
            f">= 1 (at most {prefix}.max_connections take effect)",
        )
        _require(self.hello_timeout_s > 0, f"{prefix}.hello_timeout_s", self.hello_timeout_s, "> 0")
        _require(
            self.max_sessions_per_connection >= 1,
            f"{prefix}.max_sessions_per_connection",
            self.max_sessions_per_connection,
            ">= 1",
        )
        _require(self.idle_timeout_s > 0, f"{prefix}.idle_timeout_s", self.idle_timeout_s, "> 0")
        _require(
            1024 <= self.max_message_bytes < 2**32,
            f"{prefix}.max_message_bytes",
            self.max_message_bytes,
            "1024 .. 2**32 - 1",
        )
        _require(0 <= self.busy_poll_s <= 1, f"{prefix}.busy_poll_s", self.busy_poll_s, "[0, 1]")
        priority, key = self.realtime_priority, f"{prefix}.realtime_priority"
        _require(0 <= priority <= MAX_PRIORITY, key, priority, f"0..{MAX_PRIORITY} (0 = off)")
        _require(
            priority == 0 or realtime_permitted(priority),
            key,
            priority,
            "0: this process may not use SCHED_FIFO (it needs CAP_SYS_NICE or ulimit -r >= "
            f"{priority})",
        )
        _require(
            self.report_interval_s >= 0,
            f"{prefix}.report_interval_s",
            self.report_interval_s,
            ">= 0 (0 = only at stop)",
        )
        _require(
            re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.token_env) is not None,
            f"{prefix}.token_env",
            self.token_env,
            "the name of an environment variable (letters, digits, '_')",
        )
        _require(
            not self.require_token or bool(os.environ.get(self.token_env)),
            f"{prefix}.require_token",
            self.require_token,
            f"false, or set the environment variable {self.token_env}",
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
    workers: int = 0  # [1] processes for the (env, sensors) pairs; 0 = one per core

    def validate(self, prefix: str = "protocol") -> None:
        _require(
            self.split in ("test", "validation"), f"{prefix}.split", self.split, "test, validation"
        )
        for key, allowed in (
            ("envs", "a non-empty list of env names without repeats"),
            ("sensors", "a non-empty list of ints >= 1 without repeats"),
            ("noises", "a non-empty list of floats >= 0 without repeats"),
        ):
            values = list(getattr(self, key))
            _require(
                len(values) > 0 and len(set(values)) == len(values),
                f"{prefix}.{key}",
                values,
                allowed,
            )
        for i, name in enumerate(self.envs):
            _require(is_safe_name(name), f"{prefix}.envs[{i}]", name, NAME_ALLOWED)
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
        _require(
            self.workers >= 0, f"{prefix}.workers", self.workers, "an int >= 0 (0: one per core)"
        )


@dataclass
class LimitsConfig:
    """The work budget (``conf/limits/*.yaml``): a stage whose estimated work exceeds a limit
    is refused before it starts (:mod:`tmaze.budget`); raise a limit to run it anyway."""

    max_robot_steps: float = MISSING  # [robot-steps] simulated + network steps of the stage
    max_operations: float = MISSING  # [1] ray-segment tests + multiply-adds, all phases
    max_memory_gb: float = MISSING  # [GB] estimated peak of the largest arrays alive at once

    def validate(self, prefix: str = "limits") -> None:
        for key in ("max_robot_steps", "max_operations", "max_memory_gb"):
            value = getattr(self, key)
            _require(value > 0, f"{prefix}.{key}", value, "> 0")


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
    limits: LimitsConfig = MISSING
    cache: CacheConfig | None = None  # stages that draw reservoirs: train, evaluate, paper
    inputs: Any = None  # upstream run ids / paths for stages that chain (train, evaluate)
    serve: ServeConfig | None = None  # the controller server (stage serve only)
    experiment: Any = None
    sweep: Any = None
    debug: Any = None


#: Name of the OmegaConf resolver of :func:`corridor_horizon` (``${tmaze.horizon:...}``).
HORIZON_RESOLVER = "tmaze.horizon"


def corridor_horizon(
    base: float, scale: float, length: float, speed: float, slack: float = 1.0
) -> int:
    """The driving horizon of a stretched corridor: env A's horizon plus the time the extra
    corridor takes at cruise speed, with slack for a controller slower than the expert.

    ``ceil(base + slack * length * (scale - 1) / speed)``; ``conf/env/long.yaml`` sets
    ``env.horizon`` to it (``${tmaze.horizon:38,${.corridor_scale},...}``), so a sweep over
    ``env.corridor_scale`` gets a horizon that follows each corridor instead of one fixed
    horizon that leaves the short corridors tens of steps after the goal.

    Parameters
    ----------
    base : float
        [steps] horizon of the unstretched corridor (env A: 38, the paper's).
    scale : float
        [1] ``env.corridor_scale``, >= 1 (the junction at ``length * scale``).
    length : float
        [d.u.] ``env.corridor_length``, the unstretched corridor.
    speed : float
        [d.u. per step] cruise speed the extra corridor is driven at, > 0.
    slack : float
        [1] factor on the extra corridor's time, >= 1.

    Returns
    -------
    int
        [steps] the horizon.

    Raises
    ------
    ConfigError
        For a scale below 1, a speed <= 0 or a slack below 1 (one line, naming the key).
    """
    for value, key, ok, allowed in (
        (scale, "env.corridor_scale", scale >= 1, ">= 1 (a horizon that follows the corridor)"),
        (speed, "tmaze.horizon speed", speed > 0, "> 0 [d.u. per step]"),
        (slack, "tmaze.horizon slack", slack >= 1, ">= 1"),
        (base, "tmaze.horizon base", base >= 1, ">= 1 [steps]"),
    ):
        _require(ok, key, value, allowed)
    return math.ceil(float(base) + float(slack) * float(length) * (float(scale) - 1.0) / speed)


def register_resolvers() -> None:
    """Register the config resolvers (:data:`HORIZON_RESOLVER`); idempotent, never on import."""
    OmegaConf.register_new_resolver(HORIZON_RESOLVER, corridor_horizon, replace=True)


def register_configs() -> None:
    """Register the schemas in Hydra's ``ConfigStore`` and the config resolvers
    (:func:`register_resolvers`); called by the pipelines, never on import."""
    from hydra.core.config_store import ConfigStore

    register_resolvers()

    # Only the root schema: it types every group through its fields. Group schemas stored as
    # group options would be listed by --help as choices (env=env_schema crashes).
    ConfigStore.instance().store(name="config_schema", node=Config)


def to_object(cfg: Any, schema: type) -> Any:
    """Convert a config node (``DictConfig`` or dataclass) to an instance of ``schema``."""
    if isinstance(cfg, schema):
        return cfg
    if isinstance(cfg, DictConfig) and OmegaConf.get_type(cfg) is schema:
        return OmegaConf.to_object(cfg)  # composed onto the schema already: fields checked
    if isinstance(cfg, DictConfig):
        base = OmegaConf.structured(schema)
        # resolved in place first: an interpolation such as ${study} refers to the root
        merged = OmegaConf.merge(base, OmegaConf.to_container(cfg, resolve=True))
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
    "tracking": TrackingConfig,
    "limits": LimitsConfig,
    "cache": CacheConfig,
    "serve": ServeConfig,
}

#: Keys of ``inputs`` (upstream products of chained stages).
INPUT_KEYS = ("demos", "controllers")


def _join(prefix: str, key: Any) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _dataclass_fields(schema: type) -> dict[str, Any]:
    hints = typing.get_type_hints(schema)
    return {f.name: _optional_schema(hints[f.name]) for f in dataclasses.fields(schema)}


def _optional_schema(kind: Any) -> Any:
    # `serve: ServeConfig | None`: the keys under it are checked against ServeConfig too
    members = [a for a in typing.get_args(kind) if a is not type(None)]
    if len(members) == 1 and dataclasses.is_dataclass(members[0]):
        return members[0]
    return kind


#: Subtrees whose floats may exceed :data:`MAX_MAGNITUDE` (they count work, not the world).
UNBOUNDED_KEYS = ("limits",)


def check_leaves(
    node: Any, schema: type | None = None, prefix: str = "", bounded: bool = True
) -> None:
    """Generic checks of a config tree: keys against the dataclass ``schema`` (nested
    dataclass fields recursively), and every float leaf finite, with magnitude at most
    :data:`MAX_MAGNITUDE` unless under :data:`UNBOUNDED_KEYS` (or ``bounded`` is false).

    Raises
    ------
    ConfigError
        For an unknown key, a missing (``???``) or unresolvable value, or a bad float.
    """
    if isinstance(node, DictConfig):
        fields = _dataclass_fields(schema) if schema is not None else {}
        for key in node.keys():
            dotted = _join(prefix, key)
            if schema is not None and key not in fields:
                if key == "hydra" and not prefix:
                    continue
                raise ConfigError(dotted, "unknown key", f"one of {', '.join(fields)}")
            try:
                value = node[key]
            except OmegaConfBaseException as err:
                raise ConfigError(
                    dotted, f"cannot be resolved ({_first_line(err)})", "a value"
                ) from err
            sub = fields.get(key)
            sub = sub if dataclasses.is_dataclass(sub) else None
            check_leaves(value, sub, dotted, bounded and dotted not in UNBOUNDED_KEYS)
    elif isinstance(node, ListConfig):
        for i in range(len(node)):
            try:
                value = node[i]
            except OmegaConfBaseException as err:
                raise ConfigError(f"{prefix}[{i}]", _first_line(err), "a value") from err
            check_leaves(value, None, f"{prefix}[{i}]", bounded)
    elif isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(prefix, f"got {shown(node)}", "a finite number")
    elif isinstance(node, float) and bounded and abs(node) > MAX_MAGNITUDE:
        raise ConfigError(
            prefix, f"got {shown(node)}", f"a number of magnitude <= {MAX_MAGNITUDE:g}"
        )


def _check_run_keys(cfg: DictConfig) -> None:
    stage = cfg.get("stage")
    _require(stage in STAGES, "stage", stage, ", ".join(STAGES))
    seed = cfg.get("seed")
    _require(_is_int(seed) and seed >= 0, "seed", seed, "an int >= 0")
    _require(is_safe_name(cfg.get("study")), "study", cfg.get("study"), NAME_ALLOWED)
    env = cfg.get("env")
    if env is not None:  # cells, files and model names are keyed by it
        _require(is_safe_name(env.get("name")), "env.name", env.get("name"), NAME_ALLOWED)
    experiment = cfg.get("experiment")  # a tag on every run
    _require(
        experiment is None or is_safe_name(experiment),
        "experiment",
        experiment,
        f"null or {NAME_ALLOWED}",
    )


def check_input_spec(spec: Any, key: str) -> None:
    """``spec`` is None, an existing path, a 32-hex MLflow run id or ``runs:/<id>/<path>``."""
    if spec is None:
        return
    if not isinstance(spec, str) or not spec:
        raise ConfigError(key, f"got {shown(spec)}", INPUT_SPEC_ALLOWED)
    if RUN_ID_PATTERN.fullmatch(spec) or RUNS_URI_PATTERN.fullmatch(spec):
        return
    if spec.startswith("runs:/"):
        raise ConfigError(
            key, f"got {shown(spec)}: not runs:/<32-hex run id>/<path>", INPUT_SPEC_ALLOWED
        )
    if "://" in spec or spec.startswith("models:/"):
        raise ConfigError(key, f"got {shown(spec)}: URI scheme not supported", INPUT_SPEC_ALLOWED)
    if not Path(spec).exists():
        raise ConfigError(key, f"got {shown(spec)}: no such file or folder", INPUT_SPEC_ALLOWED)


def _is_served_model(cfg: DictConfig, name: str, spec: Any) -> bool:
    """``inputs.controllers`` of the serve stage may also be a logged model (``models:/``)."""
    return (
        cfg.get("stage") == "serve"
        and name == "controllers"
        and isinstance(spec, str)
        and spec.startswith("models:/")
    )


def _check_output_scale(cfg: DictConfig) -> None:
    # the readout is fitted to commands / [max_turn_deg, max_speed] (tmaze.protocol)
    if cfg.get("stage") in ("train", "evaluate", "paper") and cfg.get("robot") is not None:
        for key in ("max_turn_deg", "max_speed"):
            value = cfg.robot[key]
            _require(value > 0, f"robot.{key}", value, "> 0 (it scales the readout's targets)")


def sensor_noises(cfg: DictConfig) -> list[float]:
    """Every sensor-noise sigma the stage's robots read with: the training data's
    (``robot.sensor_noise``), the test's (``evaluator.sensor_noise``) and, in the paper
    stage, each of ``protocol.noises``."""
    noises = [float(cfg.robot.sensor_noise)]
    if cfg.get("evaluator") is not None:
        noises.append(float(cfg.evaluator.sensor_noise))
    if cfg.get("stage") == "paper" and cfg.get("protocol") is not None:
        noises += [float(n) for n in cfg.protocol.noises]
    return noises


def _check_cue_visible(cfg: DictConfig) -> None:
    """The sign's hue differs from the walls' by more than the sensors' noise can blur."""
    wall, sign = float(cfg.env.wall_hue), float(cfg.env.sign_hue)
    sigma = max(sensor_noises(cfg))
    gap = max(HUE_GAP_SIGMAS * sigma, MIN_HUE_GAP)
    if abs(wall - sign) < gap:
        raise ConfigError(
            "env.sign_hue",
            f"got {sign:g} with env.wall_hue {wall:g}: a cue the sensors cannot tell from the "
            f"walls (sensor noise sigma up to {sigma:g})",
            f"a hue at least {gap:g} from env.wall_hue ({HUE_GAP_SIGMAS:g} x the largest "
            f"sensor noise, >= {MIN_HUE_GAP:g})",
        )


def _check_inputs(cfg: DictConfig) -> None:
    inputs = cfg.get("inputs")
    if inputs is None:
        return
    if not isinstance(inputs, Mapping):
        raise ConfigError(
            "inputs", f"got {shown(inputs)}", f"a mapping with keys {', '.join(INPUT_KEYS)}"
        )
    tracking = cfg.get("tracking")
    for name, spec in inputs.items():
        key = f"inputs.{name}"
        if name not in INPUT_KEYS:
            raise ConfigError(key, "unknown key", f"one of {', '.join(INPUT_KEYS)}")
        if _is_served_model(cfg, name, spec):
            _require(
                tracking is not None and tracking.get("enabled", False),
                key,
                spec,
                "a models:/ URI with tracking=sqlite|server (it is read from MLflow)",
            )
            continue
        check_input_spec(spec, key)
        if spec is None:
            continue
        if Path(spec).exists():
            continue  # what it holds is verified by the stage's input loaders
        if tracking is None or not tracking.get("enabled", False):
            raise ConfigError(
                key,
                f"run {shown(spec)} named while tracking is off",
                "a local path, or a run id with tracking=sqlite|server",
            )
        uri = RUNS_URI_PATTERN.fullmatch(spec)
        if uri is not None:
            # inputs.<product> names the product folder a run holds (demos, controllers)
            _require(uri.group(2) == name, key, spec, f"runs:/<run id>/{name}")


def validate(cfg: DictConfig) -> None:
    """Check every value of a composed stage config before any work; raise :class:`ConfigError`.

    In order: :func:`check_leaves` (unknown keys, finite floats), the run keys (``stage``,
    ``seed``, ``study``, ``env.name``, ``experiment``), each group's ``validate``, the model
    graph (:func:`tmaze.models.graph.validate_model`), the readout's target scale, the
    ``inputs`` (a local product is verified against its manifest and must fit the config) and
    the work budget (:func:`tmaze.budget.check_budget`), then a probe of the scripted expert
    (:func:`tmaze.demonstrator.check_expert_solves`: a few episodes, ~20 ms). Imports
    reservoirpy (for the model's node classes) but draws no weight; the only data it reads is a
    local ``inputs.*`` product.
    """
    check_leaves(cfg, Config)
    _check_run_keys(cfg)
    for key, schema in _VALIDATED_GROUPS.items():
        node = cfg.get(key)
        if node is not None:
            to_object(node, schema).validate(key)
    evaluator = cfg.get("evaluator")
    if (
        evaluator is not None
        and evaluator.get("engine") == "remote"
        and cfg.get("stage") == "paper"
    ):
        # the paper stage trains its own controllers; a server holds someone else's
        raise ConfigError(
            "evaluator.engine",
            "got 'remote' in the paper stage",
            "batched, reference (remote tests a server's controllers: pipelines.evaluate)",
        )
    if cfg.get("env") is not None and cfg.get("robot") is not None:
        robot = to_object(cfg.robot, RobotConfig)
        to_object(cfg.env, EnvConfig).validate_robot(robot, "env")
        _check_cue_visible(cfg)
        if cfg.get("demonstrator") is not None:
            to_object(cfg.demonstrator, DemonstratorConfig).validate_robot(robot, "demonstrator")
    if cfg.get("model") is not None:
        from tmaze.models.graph import validate_model
        from tmaze.models.user_code import model_user_code

        model_user_code(cfg)  # a module of model.allowed_modules it cannot read fails here
        validate_model(cfg.model)
    _check_output_scale(cfg)
    _check_inputs(cfg)
    if cfg.get("limits") is not None:
        from tmaze.budget import check_budget

        check_budget(cfg)
    if all(cfg.get(k) is not None for k in ("env", "robot", "demonstrator", "seed")):
        # last: the only check that simulates (a few expert episodes, within the budget)
        from tmaze.demonstrator import check_expert_solves

        check_expert_solves(
            to_object(cfg.env, EnvConfig),
            to_object(cfg.robot, RobotConfig),
            to_object(cfg.demonstrator, DemonstratorConfig),
            int(cfg.seed),
        )


def validate_choices(cfg: DictConfig, choices: Mapping[str, Any]) -> None:
    """Checks that need Hydra's runtime group choices (``HydraConfig.get().runtime.choices``).

    The paper stage composes each cell as ``env=<env.name>`` and keys its controllers by
    ``env.name``, so there ``env.name`` must be the name of the env config it came from: an
    ``env.name=X`` override would give every env the name X and let env-B cells reuse the
    env-A controllers.
    """
    if cfg.get("stage") == "paper":
        choice = choices.get("env")
        name = cfg.env.name
        _require(
            choice is None or name == choice,
            "env.name",
            name,
            f"{shown(choice)} in a paper run, the name of env={choice} (cells are keyed by it); "
            "choose another env config instead",
        )
