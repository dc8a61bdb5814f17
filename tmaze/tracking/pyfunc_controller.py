"""MLflow models-from-code definition of one tmaze controller set.

``mlflow.pyfunc.load_model`` runs this file (it is the model's code, copied into every logged
set); the model's artifacts hold only data: the controllers product ``controller/``
(``manifest.json``, ``model.yaml``, ``weights.npz``), checked completely against its manifest
and rebuilt by the graph builder -- nothing is unpickled. Controller ``i`` of the set is
reservoir ``i``.

``predict`` takes one sensor sequence (T, n_inputs) -- a float array or a DataFrame with
n_inputs columns -- and returns the (T, 2) commands [turn deg, speed d.u.] of one reservoir:
``params={"reservoir": i}``, by default the set's best (the lowest training ``nrmse_turn``,
recorded in the product and as the default of the signature's ``reservoir`` param). The
reservoir is reset at the start of every call, so each call is one episode from x(0) = 0.

Custom node classes load only from the modules the *user* lists in the environment variable
``TMAZE_ALLOWED_MODULES`` (comma-separated, as ``model.allowed_modules``): the logged model
cannot name its own.

The project's own loaders never go through this file: they download the artifacts and call
:func:`tmaze.models.store.load_controller_set` (see
:func:`tmaze.tracking.models.load_model_controller`).
"""

import os

import mlflow
import numpy as np
from mlflow.pyfunc import PythonModel

ARTIFACT = "controller"
RESERVOIR_PARAM = "reservoir"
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
        self.controllers = load_controller_set(
            context.artifacts[ARTIFACT], allowed_modules=[m for m in allowed if m]
        )

    def predict(self, context, model_input, params=None):  # MLflow's signature
        reservoir = (params or {}).get(RESERVOIR_PARAM)
        controller = self.controllers.controllers[self.controllers.select(reservoir)]
        if hasattr(model_input, "to_numpy"):
            model_input = model_input.to_numpy(dtype=np.float64)
        u = np.asarray(model_input, dtype=np.float64)
        if u.ndim == 1:
            u = u[None, :]
        return np.asarray(controller.run(u), dtype=np.float64)


mlflow.models.set_model(ControllerModel())
