"""The experiment measures the code the drones fly: plans bit for bit through the wire and in memory.

The in-process run passes the step machines' messages as objects; the wire run encodes every
message to its Zenoh payload and decodes and validates it on receipt with the companion
service's functions (`companion.step.wire`), as between companions. Same scenario and seed ⇒
the same plans at every step, and every agent computes the same fused estimate.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_bridge.experiment.runner import run_experiment
from sim_bridge.experiment.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent / "data" / "short_scenario.toml"


@pytest.mark.parametrize("seed", [11, 12])
def test_wire_and_memory_runs_plan_bit_for_bit(seed: int) -> None:
    sc = load_scenario(SCENARIO).model_copy(update={"seed": seed, "duration_steps": 6})
    sc = sc.model_copy(update={"planner": sc.planner.model_copy(update={"backend": "bnb"})})
    mem = run_experiment(sc, transport="memory")
    wire = run_experiment(sc, transport="wire")
    assert mem.agent_plans.shape == (6, 3, 3, 3)
    assert np.array_equal(mem.agent_plans, wire.agent_plans)  # bit for bit, every step, every agent
    assert np.array_equal(mem.target_estimate, wire.target_estimate)
    assert mem.plan_status == wire.plan_status
    assert mem.meta["fused_disagreements"] == 0 and wire.meta["fused_disagreements"] == 0
    assert wire.meta["messages"] == mem.meta["messages"] == 6 * 2 * 3 * 2  # estimate + plan to 2 peers each
    # the run is a real closed loop: the team moves and plans change from step to step
    assert not np.allclose(mem.agent_plans[0], mem.agent_plans[-1])


def test_the_imm_estimator_is_bit_identical_through_the_wire() -> None:
    """`[estimation] motion_models` with more than p1: the model probabilities ride on the estimates and are fused
    by every agent from the broadcast values, so memory and wire runs still agree bit for bit."""
    sc = load_scenario(SCENARIO).model_copy(update={"seed": 11, "duration_steps": 5})
    sc = sc.model_copy(update={
        "planner": sc.planner.model_copy(update={"backend": "bnb"}),
        "estimation": sc.estimation.model_copy(update={"motion_models": ["p1", "cv", "manoeuvre", "land"]})})
    mem = run_experiment(sc, transport="memory")
    wire = run_experiment(sc, transport="wire")
    assert np.array_equal(mem.agent_plans, wire.agent_plans)
    assert np.array_equal(mem.target_estimate, wire.target_estimate)
    assert np.array_equal(mem.target_prediction, wire.target_prediction)
    assert mem.meta["fused_disagreements"] == 0 and wire.meta["fused_disagreements"] == 0
