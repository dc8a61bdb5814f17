"""Run names and model labels that follow the overrides (tmaze.tracking.names, model_label)."""

from __future__ import annotations

import pytest
from mlflow.utils.validation import _validate_logged_model_name
from omegaconf import OmegaConf

from tmaze.tracking.models import model_label
from tmaze.tracking.names import (
    LABEL_MAX,
    RUN_NAME_MAX,
    run_name,
    safe_part,
    short_keys,
    short_value,
)

CFG = OmegaConf.create({"model": {"name": "esn"}})


def test_short_keys_grow_only_where_two_keys_would_meet() -> None:
    keys = ["model.nodes.reservoir.units", "model.nodes.readout.units", "model.nodes.reservoir.sr"]
    assert short_keys(keys) == {
        "model.nodes.reservoir.units": "reservoir.units",
        "model.nodes.readout.units": "readout.units",
        "model.nodes.reservoir.sr": "sr",
    }
    assert short_keys(["a.b", "a.b"]) == {"a.b": "b"}  # the same key twice is one key


@pytest.mark.parametrize(
    ("text", "shown"),
    [("0.9236547993389047", "0.924"), ("1e-05", "1e-05"), ("500", "500"), ("0.3", "0.3")],
)
def test_short_value_rounds_long_floats_only(text: str, shown: str) -> None:
    assert short_value(text) == shown


def test_run_name_says_what_was_overridden() -> None:
    name = run_name(
        "paper",
        [
            "model.nodes.reservoir.lr=0.3",
            "model.nodes.readout.ridge=1e-05",
            "tracking.uri=sqlite:///x.db",  # where it is recorded: not part of the name
            "hydra.job.chdir=false",
            "force=true",
            "~seed",
        ],
    )
    assert name == "paper lr=0.3 ridge=1e-05"
    assert run_name("paper", None) == "paper"
    long = run_name("paper", [f"model.nodes.reservoir.k{i}=0.{i}23456789" for i in range(40)])
    assert len(long) == RUN_NAME_MAX and long.endswith("~")


def test_model_label_names_the_controller_overrides() -> None:
    overrides = [
        "model.nodes.reservoir.lr=0.3",
        "model.nodes.readout.ridge=1e-05",
        "evaluator.sensor_noise=0.05",  # the test protocol does not change a controller
        "protocol.runs_per_reservoir=3",
        "env=B",  # in the model name already
        "debug=quick",
    ]
    assert model_label(CFG, overrides) == "esn-quick-lr0p3-ridge1e-05"
    assert model_label(CFG, []) == "esn"
    assert model_label(CFG, ["seed=-2", "model.nodes.reservoir.sr=0.9236547993389047"]) == (
        "esn-seedm2-sr0p924"
    )


@pytest.mark.parametrize(
    "overrides",
    [
        ["model.nodes.reservoir.lr=0.3", "model.nodes.readout.ridge=1e-05"],
        ["model.nodes.reservoir.input_connectivity='a/b:c'", "experiment=best"],
        ['model.nodes.reservoir.name="x%y.z"', "model.nodes.reservoir.sr=-1.5e+3"],
        [f"model.nodes.reservoir.k{i}={i}.5" for i in range(30)],
    ],
)
def test_model_labels_are_names_mlflow_accepts(overrides: list[str]) -> None:
    label = model_label(CFG, overrides)
    assert len(label) <= LABEL_MAX
    assert set(label) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")
    _validate_logged_model_name(f"B-s7-{label}-r0-0123abcd")  # raises on a name it refuses


def test_safe_part_keeps_numbers_readable() -> None:
    assert [safe_part(v) for v in ("0.3", "-2", "1e-05", "+4", "a b/c")] == [
        "0p3",
        "m2",
        "1e-05",
        "4",
        "ab_c",  # spaces dropped, other runs of characters one _
    ]


def sweep_jobs(name: str) -> list[list[str]]:
    """The task overrides of every job of ``conf/sweep/<name>.yaml``'s grid, as Hydra's
    basic sweeper hands them to its jobs (``sweep=<name>`` first, then one value a key)."""
    import itertools
    from pathlib import Path

    import yaml

    import tmaze

    path = Path(tmaze.__file__).parent / "conf" / "sweep" / f"{name}.yaml"
    params = yaml.safe_load(path.read_text())["hydra"]["sweeper"]["params"]
    axes = [
        [f"{key}={v.strip()}" for v in str(values).split(",")] for key, values in params.items()
    ]
    return [[f"sweep={name}", *combo] for combo in itertools.product(*axes)]


def test_the_reservoir_sweep_names_27_models_and_runs_apart() -> None:
    """``sweep=reservoir`` keeps ``model.name: esn`` for all 27 jobs: their models and runs
    are told apart by the swept values, read from the sweep's own YAML."""
    jobs = sweep_jobs("reservoir")
    assert len(jobs) == 27
    labels = [model_label(CFG, job) for job in jobs]
    assert len(set(labels)) == 27
    assert labels[0] == "esn-units100-sr0p5-lr0p1"
    assert "esn-units300-sr0p9-lr0p5" in labels
    names = [run_name("evaluate", job) for job in jobs]
    assert len(set(names)) == 27
    assert "evaluate sweep=reservoir units=300 sr=0.9 lr=0.5" in names


def test_long_labels_end_in_a_hash_that_keeps_them_apart() -> None:
    """Two labels that share their first 60 characters differ by the hash of the whole."""
    common = [f"model.nodes.reservoir.k{i}=0.5" for i in range(12)]
    first = model_label(CFG, [*common, "model.nodes.reservoir.sr=0.9"])
    second = model_label(CFG, [*common, "model.nodes.reservoir.sr=1.2"])
    assert first != second and max(len(first), len(second)) <= LABEL_MAX
    assert first.startswith("esn-k00p5-k10p5") and first[-8:-6] == "-h"
