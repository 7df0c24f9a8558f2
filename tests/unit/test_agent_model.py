"""The agents' point-mass model in both discretisations, and that every consumer uses the same Φ/Γ.

"zoh" is the exact discretisation of ṗ = v, v̇ = −c v + u/m with e^{−cΔt} = 1 − η; "euler" is
eq. PhiGamma as the paper writes it. The planner's condensed maps and reachable boxes, its
oracle (verify), its solutions, the tracker's reference and the mission's typed view must all
agree with `PointMassModel.step` at the knots.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning import verify
from companion.core.planning.condensed import position_maps
from companion.core.planning.disjunctions import reachable_position_box
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.tracking.reference import PlanProfile

ZOH = PointMassModel(1.0, 0.2, 3.25, "zoh")
EULER = PointMassModel(1.0, 0.2, 3.25)


def test_zoh_is_the_exact_discretisation_of_the_continuous_point_mass() -> None:
    for m in (ZOH, PointMassModel(0.5, 0.05, 2.0, "zoh"), PointMassModel(1.0, 1e-7, 3.0, "zoh")):
        c = m.drag_per_s
        A = np.zeros((3, 3))
        A[0, 1], A[1, 1], A[1, 2] = 1.0, -c, 1.0 / m.mass  # [p, v, u] with u held
        E = expm(A * m.dt)
        np.testing.assert_allclose([m.Phi[0, 3], m.Phi[3, 3], m.Gamma[0, 0], m.Gamma[3, 0]],
                                   [E[0, 1], E[1, 1], E[0, 2], E[1, 2]], rtol=1e-9, atol=1e-12)
        assert m.phi == pytest.approx(1.0 - m.eta)  # the paper's velocity decay, exactly
    no_drag = PointMassModel(1.0, 0.0, 2.0, "zoh")
    assert (no_drag.phi_pv, no_drag.gamma_p, no_drag.gamma) == (1.0, 0.25, 0.5)  # Δt, Δt²/2m, Δt/m
    # Euler is the paper's Φ, Γ of eq. PhiGamma
    np.testing.assert_array_equal(EULER.Phi[0:3, 3:6], np.eye(3))
    np.testing.assert_array_equal(EULER.Gamma[0:3], np.zeros((3, 3)))
    assert EULER.gamma == 1.0 / 3.25
    with pytest.raises(ValueError, match="discretisation"):
        PointMassModel(1.0, 0.2, 3.25, "rk4")  # type: ignore[arg-type]


@pytest.mark.parametrize("model", [ZOH, EULER], ids=["zoh", "euler"])
def test_condensed_maps_reachable_box_and_oracle_agree_with_the_model(model: PointMassModel) -> None:
    rng = np.random.default_rng(3)
    T = 6
    for _ in range(20):
        s0 = rng.normal(0, 5, 6)
        U = rng.uniform(-25, 25, (T, 3))
        states = model.rollout(s0, U)
        a, G, c, V = position_maps(model, s0, T)
        np.testing.assert_allclose(a + G @ U.ravel(), states[:, 0:3], atol=1e-9)
        np.testing.assert_allclose(c + V @ U.ravel(), states[:, 3:6], atol=1e-9)
        np.testing.assert_allclose(verify.rollout(model.Phi, model.Gamma, s0, U), states, atol=1e-9)
        p_lo, p_hi, _, _ = reachable_position_box(s0, T, model, 1e9, 25.0)
        assert np.all(states[:, 0:3] >= p_lo - 1e-9) and np.all(states[:, 0:3] <= p_hi + 1e-9)


def test_planners_solve_with_the_zoh_model_and_their_plans_are_its_rollouts() -> None:
    s0 = np.array([0.0, 0.0, 30.0, 3.0, -2.0, 0.0])
    p1 = solve_p1(P1Problem(ZOH, 5, 15.0, 10.0, 0.01, s0, np.array([120.0, 40.0, 30.0]),
                            [Cuboid((30, -20, 0), (40, 20, 60))]))
    target = np.array([[40.0 + 3 * k, 10.0, 30.0] for k in range(1, 6)])
    p3 = solve_p3(P3Problem(ZOH, 5, 20.0, 25.0, 20.0, Weights(1, 1, 1), s0, target[-1], target, {},
                            min_separation_m=0.0, obstacle_inflation_m=0.0))
    for res in (p1, p3):
        assert res.usable, res.status
        states = ZOH.rollout(s0, res.controls)
        np.testing.assert_allclose(res.positions, states[:, 0:3], atol=1e-5)
        np.testing.assert_allclose(res.velocities, states[:, 3:6], atol=1e-5)
        assert verify.check_trajectory(ZOH.Phi, ZOH.Gamma, s0, res.positions, res.velocities, res.controls,
                                       20.0, 25.0) == []
    # the same plan is wrong under the other model: the oracle tells them apart
    assert verify.check_trajectory(EULER.Phi, EULER.Gamma, s0, p3.positions, p3.velocities, p3.controls, 20.0, 25.0)


def test_tracker_reference_is_the_models_motion_and_meets_every_knot() -> None:
    rng = np.random.default_rng(5)
    s0 = rng.normal(0, 5, 6)
    U = rng.uniform(-25, 25, (5, 3))
    states = ZOH.rollout(s0, U)
    prof = PlanProfile.from_plan(7.0, 1.0, s0, states[:, 0:3], states[:, 3:6], ZOH)
    assert prof.exact
    np.testing.assert_allclose(prof.controls(), U, atol=1e-9)
    p, v, a = prof.sample_full(7.0 + np.arange(6))
    np.testing.assert_allclose(p, np.vstack([s0[0:3], states[:, 0:3]]), atol=1e-9)
    np.testing.assert_allclose(v, np.vstack([s0[3:6], states[:, 3:6]]), atol=1e-9)
    # inside a step: ṗ = v and v̇ = a = −c v + u/m (finite differences)
    t = np.linspace(7.05, 11.95, 40)
    (p0, v0, a0), (p1, v1, _) = prof.sample_full(t), prof.sample_full(t + 1e-6)
    assert a0 is not None
    np.testing.assert_allclose((p1 - p0) / 1e-6, v0, atol=1e-4)
    np.testing.assert_allclose((v1 - v0) / 1e-6, a0, atol=1e-4)
    # rebased: the rest of the plan's forces from the measured state, so the reference stays the model's
    x = rng.normal(0, 5, 6)
    rb = prof.rebased(2, x)
    np.testing.assert_allclose(np.hstack([rb.positions[1:], rb.velocities[1:]]), ZOH.rollout(x, U[2:]), atol=1e-9)
    with pytest.raises(ValueError, match="dt"):
        PlanProfile.from_plan(0.0, 0.5, s0, states[:, 0:3], states[:, 3:6], ZOH)


def test_mission_gives_every_consumer_the_configured_model() -> None:
    from companion.mission import MissionIn

    base = {"mission": "m", "target": {"mu0": [0.0, 0.0, 30.0, 0.0, 0.0, 0.0]}}
    m = MissionIn.model_validate(base)
    assert m.agent_model().discretisation == "zoh"  # the default (companion.defaults.AGENT_MODEL)
    assert m.planner_settings().model == m.agent_model()
    assert m.target_model().discretisation == "euler"  # the target's eq. target_dynamics stays the paper's
    e = MissionIn.model_validate({**base, "planner": {"agent_model": "euler"}})
    assert e.planner_settings().model == dataclasses.replace(m.agent_model(), discretisation="euler")
    with pytest.raises(ValueError, match="agent_model"):
        MissionIn.model_validate({**base, "planner": {"agent_model": "rk4"}})
