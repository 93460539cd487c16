"""The order a cluster starts an experiment's steps in: the longest chain first
(`experiments.steps.critical_path_costs`), which changes no result."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.profiles import PROFILES
from experiments.steps import Step, critical_path_costs, plan
from experiments.workspace import Workspace


def test_a_step_is_worth_its_cost_and_the_costliest_chain_after_it() -> None:
    steps = [
        Step("record:a", "record", (), cost=1.0),
        Step("record:b", "record", (), cost=3.0),
        Step("train:a", "train", (), ("record:a",), cost=10.0),
        Step("train:b", "train", (), ("record:b",), cost=2.0),
        Step("eval:a", "eval", (), ("train:a",), cost=1.0),
        Step("eval:both", "eval", (), ("train:a", "train:b"), cost=4.0),
    ]
    costs = critical_path_costs(steps)
    assert costs["eval:both"] == 4.0 and costs["train:b"] == 6.0 and costs["train:a"] == 14.0
    assert costs["record:a"] == 15.0 and costs["record:b"] == 9.0
    # The cheaper recording comes first: what waits on it is longer.
    assert sorted(["record:b", "record:a"], key=lambda name: -costs[name]) == [
        "record:a",
        "record:b",
    ]


def test_the_standard_profile_starts_the_plus_one_layer_network_first(tmp_path: Path) -> None:
    profile = PROFILES["standard"]
    steps = plan(profile, Workspace(tmp_path))
    costs = critical_path_costs(steps)
    by_cost = sorted(steps, key=lambda step: -step.cost)
    assert by_cost[0].name == "train:cnn3d_res_plus"
    ready = [step for step in steps if not step.needs]  # what a run can start at once
    first = sorted(ready, key=lambda step: -costs[step.name])[: len(profile.recordings) * 2]
    assert all(step.name.endswith("_96x128") for step in first)
    assert all(step.cost > 0 for step in steps)


GOOD_MARKER = {
    "format": 1,
    "step": "train:rnn_gru",
    "seconds": 120.0,
    "cpus": 2,
    "summary": {"earlier_seconds": 60.0},
}


@pytest.mark.parametrize(
    "change",
    [
        {"seconds": "120"},
        {"seconds": -1.0},
        {"seconds": float("inf")},
        {"seconds": True},
        {"cpus": 0},
        {"cpus": "2"},
        {"summary": ["not", "a", "dict"]},
        {"summary": {"earlier_seconds": "60"}},
        {"summary": {"earlier_seconds": -5.0}},
        {"summary": {"earlier_seconds": 500.0}},  # more than the whole step cost
        {"summary": {"earlier_seconds": None}},
    ],
)
def test_a_marker_with_damaged_fields_counts_as_not_run(tmp_path: Path, change: dict) -> None:
    """The report reads a marker's costs: one with the wrong types runs its step again,
    as an unreadable one does, instead of failing the report with a traceback."""
    workspace = Workspace(tmp_path)
    path = workspace.marker("train:rnn_gru")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(GOOD_MARKER))
    assert workspace.load_marker("train:rnn_gru") == GOOD_MARKER
    path.write_text(json.dumps({**GOOD_MARKER, **change}))
    assert workspace.load_marker("train:rnn_gru") is None
