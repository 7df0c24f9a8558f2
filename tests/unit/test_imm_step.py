"""The IMM in the step machine (`[estimation] motion_models`, docs/tracking.md): configuration, wire, fusion."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from companion import pipeline, schema
from companion.mission import MissionIn
from companion.step.admission import PeerStore
from companion.step.events import Publish, Received, Solve, Solved, Tick
from companion.step.machine import StepConfig, StepMachine
from companion.step.wire import decode_sample, publication
from companion.strict import ConfigError, validate

BASE = {"mission": "imm", "target": {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [250.0, 250.0, 30.0]},
        "estimation": {"particles": 200}}
ALL = ["p1", "cv", "manoeuvre", "land"]


def mission(**estimation: object) -> MissionIn:
    data = {**BASE, "estimation": {**BASE["estimation"], **estimation}}  # type: ignore[dict-item]
    return MissionIn.model_validate(data)


def unknown_goal(k: int, **estimation: object) -> MissionIn:
    candidates = [[250.0, 250.0, 30.0], [280.0, 150.0, 30.0], [150.0, 280.0, 30.0]][:k]
    t = {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_candidates_m": candidates}
    return MissionIn.model_validate({**BASE, "target": t, "estimation": {**BASE["estimation"], **estimation}})


def test_the_paper_model_is_the_single_filter_and_more_models_the_imm():
    assert StepMachine(StepConfig(1), mission(), np.random.default_rng(0)).imm is None
    m = StepMachine(StepConfig(1), mission(motion_models=ALL), np.random.default_rng(0))
    assert m.imm is not None and m.imm.names == tuple(ALL)
    assert StepMachine(StepConfig(1), mission(motion_models=["land", "p1"]), np.random.default_rng(0)).imm.names \
        == ("p1", "land")  # the filter's own order
    # an unknown goal with candidates: one p1 hypothesis per candidate, even for the paper's ["p1"]
    assert StepMachine(StepConfig(1), unknown_goal(3), np.random.default_rng(0)).imm.names == ("p1:0", "p1:1", "p1:2")
    one = StepMachine(StepConfig(1), unknown_goal(1, motion_models=ALL), np.random.default_rng(0))
    assert [g.tolist() for g in pipeline.branch_goals(one.tm, one.hypotheses)] == [[250.0, 250.0, 30.0]]
    # no goal, no candidates: p1 has nothing to fly to and is dropped
    names = StepMachine(StepConfig(1), unknown_goal(0, motion_models=ALL), np.random.default_rng(0)).imm.names
    assert names == ("cv", "manoeuvre", "land")


def test_bad_estimation_keys_are_named():
    with pytest.raises(ConfigError, match="motion_models"):
        validate(MissionIn, {**BASE, "estimation": {"motion_models": ["p1", "p1"]}}, "m")
    with pytest.raises(ConfigError, match="motion_models"):
        validate(MissionIn, {**BASE, "estimation": {"motion_models": ["p2"]}}, "m")
    with pytest.raises(ConfigError, match="goal_candidates_m"):
        validate(MissionIn, {**BASE, "target": {**BASE["target"], "goal_candidates_m": [[1.0, 2.0, 3.0]]}}, "m")


def _step0(m: StepMachine, detected: bool) -> list:
    m.handle(Tick(0, 0.0, 0.0, np.array([100.0, 100.0, 30.0, 0.0, 0.0, 0.0])))
    radar = schema.SimRadar(sender="bridge", time_pertaining=0.0, time_sent=0.0, agent_id=1, step=0,
                            detected=detected, measurement=(7.0, 0.8, 1.2) if detected else None)
    return m.handle(Received(radar, 0.0, "sim/radar/1"))


def test_estimates_carry_the_model_probabilities_and_a_resend_is_a_replay_not_a_conflict():
    m = StepMachine(StepConfig(1), mission(motion_models=ALL), np.random.default_rng(3))
    est = next(a.msg for a in _step0(m, True) if isinstance(a, Publish) and a.topic == "estimate")
    p = est.model_probabilities
    assert p is not None and set(p) == set(ALL) and sum(p.values()) == pytest.approx(1.0, abs=1e-9)
    key, payload = publication("imm", 1, Publish("estimate", est))
    wire = decode_sample(key, payload)
    assert wire == est  # the floats survive the payload exactly
    store = PeerStore(2, m.bounds)
    assert store.admit(est, 0).accepted
    again = store.admit(wire.model_copy(update={"time_sent": 0.5}), 0)
    assert not again.conflict
    other = dict(p)
    other["land"], other["p1"] = p["p1"], p["land"]
    clash = store.admit(est.model_copy(update={"model_probabilities": other, "time_sent": 0.7}), 0)
    assert clash.conflict  # a different re-send is an equivocation


def test_the_prediction_is_the_mixture_and_p1_is_solved_toward_each_candidate():
    m = StepMachine(StepConfig(1), unknown_goal(3, motion_models=ALL), np.random.default_rng(5))
    solve = next(a for a in _step0(m, False) if isinstance(a, Solve))
    req = solve.request
    assert isinstance(req, pipeline.P1GoalsRequest) and len(req.goals) == 3
    answer = pipeline.solve(req)
    again = pipeline.solve(pickle.loads(pickle.dumps(req)))  # what the companion's solver process gets
    assert np.array_equal(again[0], answer[0])
    assert answer[0].shape == (3, m.ps.horizon, 3) and answer[1] == ("p1",) * 3
    fused, probabilities = m.fused, m.model_probabilities
    out = m.handle(Solved(solve.request_id, 0.1, answer))
    mix, first = pipeline.mixture_prediction(m.hypotheses, *fused, probabilities, answer[0])
    assert np.array_equal(m.prediction, mix.means[:, 0:3])
    assert np.array_equal(m.model_controls, first) and np.array_equal(first[0:3], answer[0][:, 0, :])
    assert isinstance(next(a for a in out if isinstance(a, Solve)).request, pipeline.P3Request)


def test_probabilities_of_a_peer_with_fewer_models_are_floored_not_vetoed():
    v = pipeline.probabilities_of(("p1", "cv", "land"), {"p1": 0.7, "cv": 0.3}, np.full(3, 1 / 3))
    assert v.sum() == pytest.approx(1.0) and v[2] > 0
    assert np.array_equal(pipeline.probabilities_of(("p1",), None, np.ones(1)), np.ones(1))
