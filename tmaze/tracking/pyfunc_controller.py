"""MLflow models-from-code definition of one tmaze controller set.

``mlflow.pyfunc.load_model`` runs this file (it is the model's code, copied into every logged
set); the model's artifacts hold only data: the controllers product ``controller/``
(``manifest.json``, ``model.yaml``, ``weights.npz``), checked completely against its manifest
and rebuilt by the graph builder -- nothing is unpickled. Controller ``i`` of the set is
reservoir ``i``.

``predict`` takes one sensor sequence (T, 2n) -- a DataFrame with the signature's columns
``dist_0..dist_{n-1}``, ``colour_0..colour_{n-1}`` or a float array in that order -- and
returns the (T, 2) commands of one reservoir as columns ``turn_deg`` [deg per step] and
``speed_du`` [d.u. per step]: ``params={"reservoir": i}``, by default the set's best (the
lowest training ``nrmse_turn``, recorded in the product and as the default of the
signature's ``reservoir`` param). The reservoir is reset at the start of every call, so each
call is one episode from x(0) = 0.

The commands are **not clipped** by default: they are the readout's, as
``Controller.run`` returns them, and may exceed the actuator limits (a turn of 20 deg where
the robot turns at most 15). ``params={"clip": True}`` clips them to the limits recorded
with the set (metadata ``limits`` of its manifest), as the closed loop does
(:func:`tmaze.sim.robot.sanitize_commands`: NaN -> 0, then each command into its range).

Custom node classes load only from the modules the *user* lists in the environment variable
``TMAZE_ALLOWED_MODULES`` (comma-separated, as ``model.allowed_modules``): the logged model
cannot name its own.

The project's own loaders never go through this file: they download the artifacts and call
:func:`tmaze.models.store.load_controller_set` (see
:func:`tmaze.tracking.models.load_model_controller`).
"""

import json
import os

import mlflow
import numpy as np
from mlflow.pyfunc import PythonModel

ARTIFACT = "controller"
RESERVOIR_PARAM = "reservoir"
CLIP_PARAM = "clip"
OUTPUT_COLUMNS = ("turn_deg", "speed_du")
#: The user's allowlist of custom node modules for this loader (comma-separated).
ALLOWED_MODULES_ENV = "TMAZE_ALLOWED_MODULES"


class ControllerModel(PythonModel):
    """pyfunc wrapper of a :class:`tmaze.models.controller.ControllerSet`."""

    # predict is typed by the tensor signature logged with every set; MLflow's type-hint
    # validation would only warn
    _skip_type_hint_validation = True

    def load_context(self, context):
        from tmaze.models.store import load_controller_set

        allowed = [m.strip() for m in os.environ.get(ALLOWED_MODULES_ENV, "").split(",")]
        folder = context.artifacts[ARTIFACT]
        self.controllers = load_controller_set(folder, allowed_modules=[m for m in allowed if m])
        # the manifest was verified by load_controller_set; a set logged before limits were
        # recorded has none (and cannot clip)
        with open(os.path.join(folder, "manifest.json")) as handle:
            limits = json.load(handle).get("metadata", {}).get("limits")
        self.limits = None
        if isinstance(limits, dict) and all(
            isinstance(limits.get(k), list) and len(limits[k]) == 2 for k in OUTPUT_COLUMNS
        ):
            self.limits = np.array([limits[k] for k in OUTPUT_COLUMNS], dtype=np.float64).T

    def predict(self, context, model_input, params=None):  # MLflow's signature
        import pandas as pd

        params = params or {}
        reservoir = params.get(RESERVOIR_PARAM)
        controller = self.controllers.controllers[self.controllers.select(reservoir)]
        if hasattr(model_input, "to_numpy"):
            model_input = model_input.to_numpy(dtype=np.float64)
        u = np.asarray(model_input, dtype=np.float64)
        if u.ndim == 1:
            u = u[None, :]
        commands = np.asarray(controller.run(u), dtype=np.float64)
        if params.get(CLIP_PARAM, False):
            if self.limits is None:
                raise ValueError(
                    f"{CLIP_PARAM}: this controller set records no actuator limits (logged "
                    "by an older tmaze); clip its commands with tmaze.sim.robot.sanitize_commands"
                )
            # = tmaze.sim.robot.sanitize_commands (this file runs without the simulator)
            commands = np.clip(np.where(np.isnan(commands), 0.0, commands), *self.limits)
        return pd.DataFrame(commands, columns=list(OUTPUT_COLUMNS))


mlflow.models.set_model(ControllerModel())
