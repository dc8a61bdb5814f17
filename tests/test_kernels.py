"""The batched engine's extension point (tmaze.models.kernels) and the adaptive reservoir.

A user's node with a kernel in a temporary module runs on the fast path bit for bit (the
worked example of docs/engine.md is the module), a kernel that disagrees with its node falls
back with one warning line naming it, a kernel that breaks its own declaration and a node
whose ``_step`` raises are one-line errors before any run; ``adaptive_esn`` runs on the fast
engine and its leak moves with the input as docs/adaptive.md says.
"""

from __future__ import annotations

import itertools
import logging
import re
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from reservoirpy.nodes import Reservoir

from tests.test_batched import ASSIGNMENT, SCALE, T, assert_agree, batched, demos, reference
from tests.test_models import N_IN, model_config
from tmaze.errors import ConfigError
from tmaze.models.batched import UnsupportedGraph, compile_batched, compile_sessions
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model, validate_model
from tmaze.models.kernels import Kernel, KernelError, register
from tmaze.models.nodes.adaptive import AdaptiveReservoir
from tmaze.rng import generator
from tmaze.train import fit_controller

DOCS = Path(__file__).resolve().parents[1] / "docs" / "engine.md"
_names = itertools.count()


def docs_example() -> str:
    """The ``mynodes.py`` block of docs/engine.md."""
    text = DOCS.read_text()
    found = re.search(r"<!-- example: mynodes.py -->\n```python\n(.*?)```", text, re.S)
    assert found, "docs/engine.md lost its worked example"
    return found.group(1)


@pytest.fixture
def module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Write source to a fresh importable module; return its name."""
    monkeypatch.syspath_prepend(str(tmp_path))

    def write(source: str) -> str:
        name = f"usernodes_{next(_names)}"
        (tmp_path / f"{name}.py").write_text(source)
        return name

    return write


def config(module_name: str, cls: str, **reservoir) -> OmegaConf:
    return OmegaConf.create(
        {
            "name": cls.lower(),
            "nodes": {
                "reservoir": {
                    "_target_": f"{module_name}.{cls}",
                    "units": 30,
                    "sr": 0.9,
                    **reservoir,
                },
                "readout": {"_target_": "reservoirpy.nodes.Ridge", "ridge": 1e-4},
            },
            "edges": [["input", "reservoir"], ["reservoir", "readout"]],
            "allowed_modules": [module_name],
        }
    )


def trained_from(cfg, k: int) -> Controller:
    x, y = demos(k)
    model = build_model(cfg, seed=0, key=("c", k))
    return fit_controller(model, x, y, warmup=5, output_scale=SCALE)[0]


def fast_and_exact(controllers: list[Controller], layout: str = "sparse") -> np.ndarray:
    """Run the batched engine against the per-robot reference; return the reference."""
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), N_IN))
    ref = reference(controllers, ASSIGNMENT, u)
    policy = compile_batched(controllers, layout=layout)
    assert policy is not None, "fell back to the reference engine"
    assert policy.layout == layout
    assert_agree(batched(policy, ASSIGNMENT, u), ref, layout)
    return ref


def warnings_of(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


# --- a user's kernel ------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_the_worked_example_of_the_docs_runs_on_the_fast_path(
    module, layout: str, caplog: pytest.LogCaptureFixture
) -> None:
    name = module(docs_example())
    cfg = config(name, "ClippedReservoir", clip=0.2, input_scaling=1.0)
    with caplog.at_level(logging.WARNING):
        controllers = [trained_from(cfg, k) for k in range(3)]
    assert warnings_of(caplog) == []  # training collected its states on the engine too
    fast_and_exact(controllers, layout)
    # the clip is really active, so a kernel without it would be caught
    node = controllers[0].model.named_nodes["reservoir"]
    assert np.abs(node.state["out"]).max() == pytest.approx(0.2)


def test_a_kernel_that_disagrees_falls_back_with_one_warning_naming_it(
    module, caplog: pytest.LogCaptureFixture
) -> None:
    forgetful = docs_example().replace(
        'return {"out": np.clip(out, -clip, clip)}', 'return {"out": out}  # forgot the clip'
    )
    assert forgetful != docs_example()
    cfg = config(module(forgetful), "ClippedReservoir", clip=0.2, input_scaling=1.0)
    with caplog.at_level(logging.WARNING):
        controllers = [trained_from(cfg, k) for k in range(2)]  # training falls back too
        caplog.clear()
        assert compile_batched(controllers) is None
    (line,) = warnings_of(caplog)
    assert "\n" not in line
    assert "reservoir (ClippedReservoir)" in line and "kernel ClippedKernel" in line
    err = float(re.search(r"differs from Model\.step by (\S+) on a probe", line).group(1))
    assert err > 1e-3


ELEMENTWISE = """
import numpy as np
from reservoirpy.nodes import Reservoir


def softsign(x):
    return x / (1 + np.abs(x))


def normalised(x):
    return x / np.abs(x).sum()


class Softsign(Reservoir):
    '''Only elementwise terms change: its own activation and a bias; reservoirpy's _step.'''

    def __init__(self, units=None, **kwargs):
        super().__init__(units=units, bias=0.1, **kwargs)
        self.activation = softsign


class Normalised(Reservoir):
    '''Not elementwise: divides by the sum over everything it is given.'''

    def __init__(self, units=None, **kwargs):
        super().__init__(units=units, **kwargs)
        self.activation = normalised


class PerInstance(Reservoir):
    def __init__(self, units=None, **kwargs):
        super().__init__(units=units, **kwargs)
        self.activation = lambda x: x / (1 + np.abs(x))  # a new function object per node


class OwnStep(Reservoir):
    def _step(self, state, x):
        return {"out": 0.5 * super()._step(state, x)["out"]}
"""


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_a_reservoir_subclass_changing_only_elementwise_terms_needs_no_code(
    module, layout: str
) -> None:
    cfg = config(module(ELEMENTWISE), "Softsign")
    fast_and_exact([trained_from(cfg, k) for k in range(3)], layout)


def test_the_probe_catches_an_activation_that_mixes_robots(
    module, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = config(module(ELEMENTWISE), "Normalised")
    with caplog.at_level(logging.WARNING):
        controllers = [trained_from(cfg, k) for k in range(2)]  # training falls back too
        caplog.clear()
        assert compile_batched(controllers, layout="sparse") is None
    (line,) = warnings_of(caplog)
    assert "reservoir (Normalised)" in line and "differs from Model.step" in line


def test_controllers_whose_activations_are_different_objects_are_named(module) -> None:
    cfg = config(module(ELEMENTWISE), "PerInstance")
    controllers = [trained_from(cfg, k) for k in range(2)]
    with pytest.raises(UnsupportedGraph, match=r"reservoir .*its activation is not model"):
        compile_sessions(controllers)
    assert compile_batched(controllers[:1]) is not None  # one controller alone is fine


def test_a_subclass_overriding_step_without_a_kernel_uses_the_reference_engine(module) -> None:
    cfg = config(module(ELEMENTWISE), "OwnStep")
    controller = trained_from(cfg, 0)
    with pytest.raises(UnsupportedGraph, match="OwnStep overrides _step and declares no kernel"):
        compile_sessions([controller])


LIAR = """
import numpy as np
from reservoirpy.nodes import Reservoir

from tmaze.models.kernels import register
from tmaze.models.kernels.reservoir import ReservoirKernel


class Halved(Reservoir):
    def _step(self, state, x):
        return {"out": 0.5 * super()._step(state, x)["out"]}


@register(Halved)
class HalvedKernel(ReservoirKernel):
    step = Halved._step

    def forward(self, layout, op, w, state, inputs):
        out = 0.5 * super().forward(layout, op, w, state, inputs)["out"]
        return {"out": RETURN}


class Exploding(Reservoir):
    def _step(self, state, x):
        return {"out": state["out"] / 0 if x.sum() > -1 else state["out"]}


@register(Exploding)
class ExplodingKernel(ReservoirKernel):
    step = Exploding._step
"""


@pytest.mark.parametrize(
    ("returned", "what"),
    [
        ("out.astype(np.float32)", r"returned 'out' as float32\(1, 30, 2\), declared float64"),
        ("out[:, :-1]", r"returned 'out' as float64\(1, 29, 2\), declared float64\(1, 30, 2\)"),
    ],
)
def test_a_kernel_returning_other_than_it_declares_is_a_one_line_error(
    module, returned: str, what: str
) -> None:
    cfg = config(module(LIAR.replace("RETURN", returned)), "Halved")
    x, y = demos(0)
    model = build_model(cfg, seed=0, key=("c", 0))
    with pytest.raises(KernelError, match=what) as err:  # at training's compile, before fitting
        fit_controller(model, x, y, warmup=5, output_scale=SCALE)
    assert "\n" not in str(err.value) and "kernel HalvedKernel of node reservoir" in str(err.value)


def test_a_node_whose_step_raises_on_the_probe_is_a_one_line_error(module) -> None:
    cfg = config(module(LIAR.replace("RETURN", "out")), "Exploding")
    x, y = demos(0)
    model = build_model(cfg, seed=0, key=("c", 0))
    with np.errstate(divide="raise", invalid="raise"):
        with pytest.raises(KernelError) as err:
            fit_controller(model, x, y, warmup=5, output_scale=SCALE)
    line = str(err.value)
    assert "\n" not in line
    assert "node reservoir (Exploding)'s _step raised FloatingPointError on the probe" in line


def test_registration_refuses_a_second_kernel_and_a_step_it_does_not_mirror() -> None:
    with pytest.raises(ValueError, match="Reservoir already has kernel ReservoirKernel"):

        @register(Reservoir)
        class Again(Kernel):
            kind = "reservoir"
            step = Reservoir._step

    with pytest.raises(ValueError, match=r"its step is not AdaptiveReservoir\._step"):

        @register(AdaptiveReservoir)
        class Wrong(Kernel):
            kind = "reservoir"
            step = Reservoir._step


# --- adaptive_esn ------------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_adaptive_esn_runs_on_the_fast_engine_as_model_step_does(
    layout: str, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = model_config("adaptive_esn", units=30)
    assert cfg.nodes.reservoir._target_ == "tmaze.models.nodes.adaptive.AdaptiveReservoir"
    with caplog.at_level(logging.WARNING):
        controllers = [trained_from(cfg, k) for k in range(3)]
    assert warnings_of(caplog) == []
    ref = fast_and_exact(controllers, layout)  # bit for bit on sparse, 1e-9 on dense
    assert np.abs(ref[:, 1] - ref[:, 2]).max() > 1e-3


def leaks(node: AdaptiveReservoir, u: np.ndarray) -> np.ndarray:
    out = []
    for u_t in u:
        node.step(u_t)
        out.append(float(node.state["leak"][0]))
    return np.array(out)


def test_the_adaptive_leak_moves_with_the_input_as_documented() -> None:
    node = AdaptiveReservoir(units=20, lr_min=0.05, lr_max=1.0, scale_rate=0.05, seed=0)
    node.initialize(np.zeros((1, 3)))
    still = leaks(node, np.tile([0.3, 0.7, 0.1], (30, 1)))
    assert still[0] > 0.9  # the first input is a change from u(0) = 0: fast
    np.testing.assert_array_equal(still[1:], 0.05)  # constant input: lr_min exactly
    jump = leaks(node, np.tile([0.9, 0.1, 0.6], (5, 1)))
    assert jump[0] > 0.9 and np.all(jump[1:] == 0.05)  # a step change: fast, then slow again
    ramp = leaks(node, np.linspace(0, 1, 201)[1:, None] * [0.1, 0.2, 0.0] + [0.9, 0.1, 0.6])
    # a steady change settles at its own usual size (z -> 1 / sensitivity): half-way
    assert ramp[-1] == pytest.approx(0.05 + 0.95 / 2, abs=0.01)
    assert 0.05 < ramp.min() and ramp.max() < 1.0
    node.reset()  # a new episode starts from u(0) = 0, s(0) = 0 like the reservoir state
    assert all(np.all(v == 0) for v in node.state.values())


def test_adaptive_arguments_are_checked_before_anything_is_built() -> None:
    cfg = model_config("adaptive_esn", units=30)
    cfg.nodes.reservoir.lr_min = 1.5
    with pytest.raises(ConfigError, match="lr_min"):
        validate_model(cfg)


PLUGIN_NODES = """
from reservoirpy.nodes import Reservoir


class Doubled(Reservoir):
    def _step(self, state, x):
        return {"out": 2.0 * super()._step(state, x)["out"]}
"""

PLUGIN_KERNELS = """
from tmaze.models.kernels import register
from tmaze.models.kernels.reservoir import ReservoirKernel

from NODES import Doubled


@register(Doubled)
class DoubledKernel(ReservoirKernel):
    step = Doubled._step

    def forward(self, layout, op, w, state, inputs):
        return {"out": 2.0 * super().forward(layout, op, w, state, inputs)["out"]}
"""


def test_a_kernel_is_found_through_a_package_entry_point(
    module, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tmaze.models.kernels.base as base

    nodes = module(PLUGIN_NODES)
    kernels = module(PLUGIN_KERNELS.replace("NODES", nodes))
    # an installed distribution (a real .dist-info on sys.path) naming the kernel module
    info = tmp_path / "tmaze_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tmaze-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{base.ENTRY_POINT_GROUP}]\nplugin = {kernels}\n")
    monkeypatch.setattr(base, "_entry_points_loaded", False)  # look again, as a new process
    cfg = config(nodes, "Doubled")
    controllers = [trained_from(cfg, k) for k in range(3)]  # only the node module imported
    fast_and_exact(controllers)
    assert type(base.kernel_for(controllers[0].model.named_nodes["reservoir"])).__name__ == (
        "DoubledKernel"
    )


REORDERED = """
from reservoirpy.nodes import Reservoir

from tmaze.models.kernels import Tolerance, register
from tmaze.models.kernels.reservoir import ReservoirKernel, activate


class Blend(Reservoir):
    '''reservoirpy's update, written as x + lr (f - x): the same value up to rounding.'''

    def _step(self, state, x):
        s = state["out"]
        f = self.activation(self.W @ s + self.Win @ x + self.bias)
        return {"out": s + self.lr * (f - s)}


class BlendKernel(ReservoirKernel):
    '''The shipped update order, (1 - lr) x + lr f: not Blend's bits.'''

    def forward(self, layout, op, w, state, inputs):
        prev = state["out"]
        pre = activate(op.activation, self.preactivation(layout, w, prev, inputs))
        f = pre.reshape(prev.shape)
        return {"out": (1 - self.LR) * prev + self.LR * f}


@register(Blend)
class Exact(BlendKernel):
    step = Blend._step
    LR = 0.3


class Loose(Reservoir):
    _step = Blend._step


@register(Loose)
class Declared(BlendKernel):
    step = Blend._step
    LR = 0.3
    tolerance = Tolerance(rtol=1e-12, atol=1e-12)
"""


def test_a_declared_tolerance_is_what_the_probe_allows(
    module, caplog: pytest.LogCaptureFixture
) -> None:
    name = module(REORDERED)
    exact = [trained_from(config(name, "Blend", lr=0.3), k) for k in range(2)]
    loose = [trained_from(config(name, "Loose", lr=0.3), k) for k in range(2)]
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        assert compile_batched(exact) is None  # claims bit-identity, is off by a rounding
    (line,) = warnings_of(caplog)
    assert "kernel Exact" in line
    err = float(re.search(r"differs from Model\.step by (\S+) on a probe", line).group(1))
    assert 0 < err < 1e-12
    policy = compile_batched(loose)  # declares 1e-12: within it
    assert policy is not None
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), N_IN))
    two = ASSIGNMENT % 2
    np.testing.assert_allclose(batched(policy, two, u), reference(loose, two, u), rtol=0, atol=1e-9)


MISDECLARED = """
from reservoirpy.nodes import Reservoir

from tmaze.models.kernels import register
from tmaze.models.kernels.reservoir import ReservoirKernel


class Plain(Reservoir):
    def _step(self, state, x):
        return super()._step(state, x)


@register(Plain)
class Misdeclared(ReservoirKernel):
    step = Plain._step

    def state_sizes(self, node):
        return {"out": node.output_dim, "memory": 3}
"""


def test_a_kernel_declaring_state_its_node_does_not_carry_is_a_one_line_error(module) -> None:
    cfg = config(module(MISDECLARED), "Plain")
    x, y = demos(0)
    model = build_model(cfg, seed=0, key=("c", 0))
    with pytest.raises(KernelError, match="kernel Misdeclared of node reservoir") as err:
        fit_controller(model, x, y, warmup=5, output_scale=SCALE)
    assert "\n" not in str(err.value) and "'memory': (3,)" in str(err.value)


def test_adaptive_esn_in_float32_agrees_to_its_precision() -> None:
    controllers = [trained_from(model_config("adaptive_esn", units=30), k) for k in range(2)]
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), N_IN))
    assignment = ASSIGNMENT % 2
    policy = compile_batched(controllers, dtype=np.float32)
    assert policy is not None and policy.dtype == np.float32
    out = batched(policy, assignment, u)
    ref = reference(controllers, assignment, u)
    np.testing.assert_allclose(out / SCALE, ref / SCALE, rtol=0, atol=1e-4)
