"""The code of a model's own nodes (``model.allowed_modules``) is part of a run's identity.

A node module lives outside the git checkout, so the code version does not cover it; its
source enters the config hash and the controllers' product hash instead
(:func:`tmaze.models.user_code.user_code`). Real runs against a temporary SQLite store.
"""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest
from omegaconf import DictConfig, OmegaConf

# the store fixtures (and the tiny train config) of the tracking tests
from tests.test_tracking import all_runs, client, empty_store, quick_cfg, store  # noqa: F401
from tmaze import tracking
from tmaze.config import ConfigError, validate
from tmaze.models.user_code import user_code
from tmaze.products import manifest_sha256

MODULE = "tmaze_usernodes"

NODE_SOURCE = textwrap.dedent(
    """
    import numpy as np
    from reservoirpy.node import Node


    class Gain(Node):
        \"\"\"Passes its input on scaled (the node a test edits).\"\"\"

        def __init__(self, name=None):
            self.name = name
            self.state = {}

        def initialize(self, x, y=None):
            self._set_input_dim(x)
            self.output_dim = self.input_dim
            self.state = {"out": np.zeros((self.output_dim,))}
            self.initialized = True

        def _step(self, state, x):
            return {"out": 1.0 * x}
    """
)


@pytest.fixture
def node_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``tmaze_usernodes.py`` with a ``Gain`` node in a folder on ``sys.path`` (no bytecode
    written: an edit made within the second must be what the next import reads)."""
    folder = tmp_path / "usercode"
    folder.mkdir()
    path = folder / f"{MODULE}.py"
    path.write_text(NODE_SOURCE)
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    monkeypatch.syspath_prepend(str(folder))
    sys.modules.pop(MODULE, None)
    yield path
    sys.modules.pop(MODULE, None)


def edit(path: Path, old: str, new: str) -> None:
    """Rewrite ``path``'s node code and forget the imported module, as a new process would."""
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    sys.modules.pop(MODULE, None)


def gain_cfg(*overrides: str, stage: str = "train") -> DictConfig:
    """The tiny train config of ``tests.test_tracking`` with the user's ``Gain`` node
    between the sensors and the reservoir."""
    cfg = quick_cfg(*overrides, stage=stage)
    OmegaConf.set_struct(cfg, False)
    cfg.model.nodes["gain"] = {"_target_": f"{MODULE}.Gain"}
    cfg.model.edges = [["input", "gain"], ["gain", "reservoir"], ["reservoir", "readout"]]
    cfg.model.allowed_modules = [MODULE]
    OmegaConf.set_struct(cfg, True)
    return cfg


def _train(cfg: DictConfig, out: Path) -> tracking.StageRun:
    """A real train stage run of ``cfg`` (or the finished one it reuses)."""
    from tmaze.stages import load_demos_input, train

    with tracking.stage_run(
        cfg, "train", out, consumes={"demos": load_demos_input}, produces="controllers"
    ) as run:
        if not run.reused:
            trained, metrics = train(cfg, run.inputs["demos"], out, progress=False)
            run.log_controllers(cfg, trained)
            folder = out / "controllers"
            run.log_product("controllers", folder, manifest_sha256(folder))
            run.log_metrics(metrics)
    return run


def test_an_edited_node_recomputes_and_the_unchanged_one_reuses(
    store: Path,  # noqa: F811 (the fixture)
    node_module: Path,
) -> None:
    cfg = gain_cfg()
    tag = f"tmaze.user_code.{MODULE}"
    first = _train(cfg, store / "first")
    assert not first.reused
    tags = client().get_run(first.run_id).data.tags
    assert tags[tag] == user_code([MODULE])[MODULE]
    # the controllers product and the logged model say which code made them
    manifest = json.loads((store / "first" / "controllers" / "manifest.json").read_text())
    assert manifest["metadata"]["user_code"] == {MODULE: tags[tag]}
    (model,) = client().search_logged_models([first.experiment_id])
    assert model.tags[tag] == tags[tag]

    again = _train(cfg, store / "again")
    assert again.reused and again.run_id == first.run_id

    edit(node_module, 'return {"out": 1.0 * x}', 'return {"out": 0.0 * x}')
    edited = _train(cfg, store / "edited")
    assert not edited.reused
    edited_tags = client().get_run(edited.run_id).data.tags
    assert edited_tags[tag] != tags[tag]
    assert edited_tags["tmaze.config_hash"] != tags["tmaze.config_hash"]
    assert edited_tags["tmaze.product.controllers"] != tags["tmaze.product.controllers"]
    assert (
        edited_tags["tmaze.code_version"] == tags["tmaze.code_version"]
    )  # not what tells them apart
    # the edited node ran: a reservoir fed zeros fits other readouts than the sensors give
    trained = [json.loads((store / d / "metrics.json").read_text()) for d in ("first", "edited")]
    assert trained[0]["mean"] != trained[1]["mean"]

    # an evaluate of this code tests the edited controllers; of the old code, the first's
    evaluate = gain_cfg(stage="evaluate")
    experiment = first.experiment_id
    found = tracking.resolve_inputs(evaluate, ["controllers"], experiment)["controllers"]
    assert found is not None and found.run_id == edited.run_id
    edit(node_module, 'return {"out": 0.0 * x}', 'return {"out": 1.0 * x}')
    found = tracking.resolve_inputs(evaluate, ["controllers"], experiment)["controllers"]
    assert found is not None and found.run_id == first.run_id
    restored = _train(cfg, store / "restored")
    assert restored.reused and restored.run_id == first.run_id
    assert len(all_runs(experiment)) == 2


def test_a_module_that_cannot_be_found_is_one_line_before_any_run(
    store: Path,  # noqa: F811 (the fixture)
) -> None:
    cfg = quick_cfg("+model.allowed_modules=[reservoirpy.nodes,tmaze_no_such_module]")
    message = r"^model\.allowed_modules\[1\]: 'tmaze_no_such_module' cannot be found; allowed: "
    with pytest.raises(ConfigError, match=message) as raised:
        validate(cfg)
    assert "\n" not in str(raised.value)
    with pytest.raises(ConfigError, match=message):
        _train(cfg, store / "out")
    experiment = tracking.configure(cfg.tracking).experiment_id
    assert all_runs(experiment) == []
    with pytest.raises(ConfigError, match=r"^model\.allowed_modules\[0\]: 'sys' is built-in"):
        validate(quick_cfg("+model.allowed_modules=[sys]"))


def test_the_source_is_hashed_without_importing_it(tmp_path: Path) -> None:
    marker = tmp_path / "imported"
    package = tmp_path / "tmaze_userpkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "nodes.py").write_text("X = 1\n")
    sys.path.insert(0, str(tmp_path))
    try:
        names = ["tmaze_userpkg", "tmaze_userpkg.sub.nodes"]
        before = user_code(names)
        assert not marker.exists() and "tmaze_userpkg" not in sys.modules
        (package / "__pycache__").mkdir()
        (package / "__pycache__" / "x.pyc").write_bytes(b"cache")
        (package / "notes.txt").write_text("not code")
        assert user_code(names) == before  # neither bytecode caches nor other files count
        (package / "sub" / "nodes.py").write_text("X = 2\n")
        after = user_code(names)
        assert after["tmaze_userpkg"] != before["tmaze_userpkg"]  # every file of the package
        assert after["tmaze_userpkg.sub.nodes"] != before["tmaze_userpkg.sub.nodes"]
        assert not marker.exists() and "tmaze_userpkg" not in sys.modules
    finally:
        sys.path.remove(str(tmp_path))


@pytest.mark.slow
def test_an_edited_node_reruns_the_evaluate_stage(tmp_path: Path) -> None:
    """The issue's measurement: the same ``pipelines.evaluate`` of a model with a node of
    one's own, rerun after editing that node, recomputes (it printed "reused" before)."""
    import os
    import subprocess

    (tmp_path / "mynodes.py").write_text(NODE_SOURCE)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    env |= {
        "TQDM_DISABLE": "1",
        "PYTHONPATH": str(tmp_path),
        "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}",
    }

    def evaluate(out: str) -> str:
        proc = subprocess.run(
            [sys.executable, "-m", "pipelines.evaluate", "debug=quick", "robot=sensors3",
             "+model.nodes.gain._target_=mynodes.Gain",
             "model.edges=[[input,gain],[gain,reservoir],[reservoir,readout]]",
             "+model.allowed_modules=[mynodes]", f"hydra.run.dir={tmp_path / out}"],
            cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        return next(line for line in proc.stdout.splitlines() if line.startswith("MLflow run:"))

    first = evaluate("first")
    assert "(new)" in first
    again = evaluate("again")
    assert again.split()[2] == first.split()[2] and "reused" in again
    path = tmp_path / "mynodes.py"
    path.write_text(path.read_text().replace("1.0 * x", "0.0 * x"))
    edited = evaluate("edited")
    assert "(new)" in edited and edited.split()[2] != first.split()[2]
