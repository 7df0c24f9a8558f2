"""The robust_* scenarios and the simulated target's behaviours they use (issue 21, part 4)."""
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from sim_bridge import target_behaviour as tb
from sim_bridge.experiment.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
GOAL = np.array([250.0, 250.0, 30.0])


@pytest.mark.parametrize("name, kind", [("robust_failsafe_landing", "p1"), ("robust_goal_switch", "goal_switch"),
                                        ("robust_evasive", "evasive"), ("robust_unknown_goal", "p1"),
                                        ("robust_loiter", "loiter")])
def test_robust_scenarios_load_with_their_behaviour(name, kind):
    sc = load_scenario(ROOT / "config" / "scenarios" / f"{name}.toml")
    assert sc.target_behaviour.kind == kind
    if name == "robust_failsafe_landing":
        assert sc.target.failsafe_jammed_steps == 5
    if name == "robust_unknown_goal":
        assert sc.target.goal_m is None  # the agents' mission has no goal, only candidates
        assert sc.target_behaviour.goal_m in sc.target.goal_candidates_m
        assert sc.mission_in().target.goal_candidates_m == sc.target.goal_candidates_m  # SITL companions get them


def test_the_paper_target_is_untouched_and_draws_nothing():
    b = tb.TargetBehaviourIn()
    rng = np.random.default_rng(0)
    state = np.random.default_rng(1).random(6)
    assert np.array_equal(tb.goal_at(b, 7, state, GOAL), GOAL)
    u = np.array([1.0, -2.0, 3.0])
    assert np.array_equal(tb.perturb_control(b, 7, u, 10.0, rng), u)
    assert rng.random() == np.random.default_rng(0).random()  # the stream was not consumed


def test_goal_switch_changes_the_goal_at_its_step():
    b = tb.TargetBehaviourIn(kind="goal_switch", switch_step=6, switch_goal_m=[270.0, 80.0, 30.0])
    x = np.zeros(6)
    assert np.array_equal(tb.goal_at(b, 5, x, GOAL), GOAL)
    assert np.array_equal(tb.goal_at(b, 6, x, GOAL), [270.0, 80.0, 30.0])


def test_loiter_aims_at_the_circle_ahead_counter_clockwise():
    b = tb.TargetBehaviourIn(kind="loiter", start_step=2, loiter_centre_m=[150.0, 150.0, 30.0], loiter_radius_m=30.0)
    x = np.array([180.0, 150.0, 30.0, 0.0, 0.0, 0.0])  # on the circle, east of the centre
    g = tb.goal_at(b, 2, x, GOAL)
    assert np.linalg.norm(g[0:2] - [150.0, 150.0]) == pytest.approx(30.0)
    assert np.arctan2(g[1] - 150.0, g[0] - 150.0) == pytest.approx(b.loiter_lead_rad)
    assert np.array_equal(tb.goal_at(b, 1, x, GOAL), GOAL)


def test_evasive_jinks_stay_within_u_max_and_spread_over_the_box():
    b = tb.TargetBehaviourIn(kind="evasive", start_step=3)
    rng = np.random.default_rng(4)
    u = np.array([6.0, 6.0, 0.0])
    out = np.array([tb.perturb_control(b, 5, u, 10.0, rng) for _ in range(4000)])
    assert np.all(np.abs(out) <= 10.0)
    assert out[:, 2].std() == pytest.approx(20.0 / np.sqrt(12), rel=0.05)  # uniform on [-10, 10], unclipped axis
    assert np.array_equal(tb.perturb_control(b, 2, u, 10.0, rng), u)  # before its start step


def test_behaviour_tables_are_checked():
    with pytest.raises(ValidationError, match="switch_goal_m"):
        tb.TargetBehaviourIn(kind="goal_switch")
    with pytest.raises(ValidationError, match="loiter_centre_m"):
        tb.TargetBehaviourIn(kind="loiter")
    with pytest.raises(ValidationError):
        tb.TargetBehaviourIn(kind="teleport")
    with pytest.raises(ValidationError):
        tb.TargetBehaviourIn(jink=True)


def test_landing_brakes_within_u_max_descends_and_stays_on_the_floor():
    from companion.core.models import PointMassModel

    model = PointMassModel(1.0, 0.2, 3.25)
    x = np.array([100.0, 100.0, 8.0, 13.0, 9.0, 0.0])
    speeds, heights = [], []
    for _ in range(12):
        u = tb.landing_control(model, x, 10.0)
        assert np.all(np.abs(u) <= 10.0 + 1e-12)
        x = tb.on_ground(x, model.step(x, u), 0.0)
        speeds.append(np.linalg.norm(x[3:5]))
        heights.append(x[2])
    assert all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:]))  # braking, never faster
    assert speeds[0] > 5.0  # a point mass with the force bound cannot stop at once
    assert heights[-1] == 0.0 and np.all(x[3:6] == 0.0)
    assert np.array_equal(tb.on_ground(x, x + 1.0, 0.0), x)  # landed: noise no longer moves it


def test_true_goal_is_the_behaviour_goal_else_the_told_one():
    assert np.array_equal(tb.true_goal(tb.TargetBehaviourIn(), GOAL), GOAL)
    assert np.array_equal(tb.true_goal(tb.TargetBehaviourIn(goal_m=[1.0, 2.0, 3.0]), None), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="target_behaviour.goal_m"):
        tb.true_goal(tb.TargetBehaviourIn(), None)


def test_the_bridge_flies_the_behaviour_and_lands_like_the_runner():
    """SITL's target (sim_bridge.bridge / world) takes the goal of `goal_at` and the jinks of `perturb_control`, and
    its fail-safe flies `landing_control` to the floor, as the in-process runner's target does."""
    from sim_bridge.bridge import Bridge
    from sim_bridge.world import Target, plan_control

    sc = load_scenario(ROOT / "config" / "scenarios" / "robust_evasive.toml")
    b = Bridge(sc, use_zenoh=False)
    b.step = sc.target_behaviour.start_step
    u = np.array([3.0, 3.0, 0.0])
    got = b._target_control((u, ""))
    ref = tb.perturb_control(sc.target_behaviour, b.step, u, sc.target.vehicle.u_max_n, np.random.default_rng(
        np.random.SeedSequence(sc.seed).spawn(2 + len(sc.agents))[-1]))
    assert np.array_equal(got, ref) and not np.array_equal(got, u)

    sw = load_scenario(ROOT / "config" / "scenarios" / "robust_goal_switch.toml")
    spec = sw.target_spec()
    x = np.array([150.0, 150.0, 30.0, 10.0, 10.0, 0.0])
    g = tb.goal_at(sw.target_behaviour, sw.target_behaviour.switch_step, x, spec.goal)
    assert np.array_equal(g, sw.target_behaviour.switch_goal_m)
    assert not np.allclose(plan_control(spec, x, g)[0], plan_control(spec, x)[0])  # the goal reaches P1

    fs = load_scenario(ROOT / "config" / "scenarios" / "robust_failsafe_landing.toml").target_spec()
    target = Target(fs, np.random.default_rng(0))
    target.state = np.array([150.0, 150.0, 6.0, 13.0, 0.0, 0.0])
    for _ in range(fs.failsafe_jammed_s.__int__() + 8):
        target.advance(np.zeros(3), jammed=True)
    assert target.landed and target.state[2] == fs.area_lo[2] and np.all(target.state[3:6] == 0.0)
