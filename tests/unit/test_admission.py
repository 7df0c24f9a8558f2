"""Admission's step window against a forger that pre-empts future steps (issue 16.2, insecure mode).

Without TLS a forger can publish under any agent's key. It must not be able to claim agent 3's
future steps in advance: only the step in progress (and the next, whose tick may come first) is
held, so for every later step agent 3's genuine message is the first and is believed; where the
forger did get in first, the genuine one makes a conflict (neither believed), never a silent drop.
"""
from __future__ import annotations

from companion import plausibility
from companion.step.admission import PEER_STEPS_AHEAD, PeerStore
from tests.unit.test_step_machine import mission, peer_estimate, peer_plan


def store() -> PeerStore:
    m = mission()
    return PeerStore(own_id=1, bounds=plausibility.Bounds(tuple(m.area.min), tuple(m.area.max), 20.0))


def test_forged_future_steps_are_refused_and_the_genuine_ones_believed() -> None:
    ps, k = store(), 20
    forged = [ps.admit(peer_estimate(3, s, shift=100.0), k) for s in range(k + 1, k + 11)]
    assert [v.accepted for v in forged] == [True] * PEER_STEPS_AHEAD + [False] * (10 - PEER_STEPS_AHEAD)
    assert all(v.reason.startswith("future step") for v in forged[PEER_STEPS_AHEAD:])
    conflicts = genuine_ok = 0
    for s in range(k + 1, k + 11):  # the team moves on; agent 3's real estimate of each step arrives at its step
        v = ps.admit(peer_estimate(3, s), s)
        conflicts += v.conflict
        genuine_ok += v.accepted
        held = ps.estimate(s, 3)
        assert held is None or held.mean_enu[0] == 95.0  # a forged mean is never what the fusion gets
    assert conflicts == PEER_STEPS_AHEAD and genuine_ok == 10 - PEER_STEPS_AHEAD


def test_a_forged_plan_for_the_current_step_is_a_conflict_not_a_replay() -> None:
    ps = store()
    assert ps.admit(peer_plan(2, 7, x0=150.0), 7).accepted  # the forger was first
    v = ps.admit(peer_plan(2, 7), 7)
    assert v.conflict and not v.accepted and ps.plan(7, 2) is None and 2 not in ps.last_plan
    assert ps.admit(peer_plan(2, 8), 8).accepted  # the next step is agent 2's own again


def test_a_plan_claimed_for_the_next_step_does_not_drop_the_genuine_current_one() -> None:
    ps = store()
    assert ps.admit(peer_plan(2, 10, x0=150.0), 9).accepted  # forged, one step ahead
    v = ps.admit(peer_plan(2, 9), 9)  # agent 2's real plan of the step in progress
    assert v.accepted and ps.plan(9, 2) is not None and ps.last_plan[2].step == 10
    assert ps.admit(peer_plan(2, 10), 10).conflict  # and the forged step becomes a conflict, not a belief
