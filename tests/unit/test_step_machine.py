"""The step protocol on a fake clock: deadlines, late and vanished peers, solver timeout, hold → fault
action, conflicts and replays. No sockets, no sleeps; real solves (the structured bnb, milliseconds)."""
from __future__ import annotations

import numpy as np
import pytest

from companion import pipeline, schema
from companion.mission import MissionIn
from companion.safety import Mode
from companion.step.events import Adopt, Dropped, Joined, Left, Publish, Received, Solve, Solved, StepDone, Tick, Wake, WaitUntil
from companion.step.machine import Phase, StepConfig, StepMachine
from companion.step.team import InMemoryTeam

START = {1: [110.0, 70.0, 30.0, 0, 0, 0], 2: [80.0, 70.0, 30.0, 0, 0, 0], 3: [80.0, 100.0, 30.0, 0, 0, 0]}


def mission(**over: object) -> MissionIn:
    raw: dict[str, object] = {
        "mission": "unit", "target": {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [250.0, 250.0, 30.0]},
        "planner": {"horizon": 3, "backend": "bnb"}, "estimation": {"particles": 200},
        "safety": {"hold_timeout_s": 4.0, "fault_action": "land"},
    }
    raw.update(over)
    return MissionIn.model_validate(raw)


def machine(aid: int, lockstep: bool = True, m: MissionIn | None = None, peers: tuple[int, ...] = ()) -> StepMachine:
    sm = StepMachine(StepConfig(aid, lockstep=lockstep, peer_wait_s=2.0, fuse_window_s=0.3, per_solve_budget_s=0.2),
                     m or mission(), np.random.default_rng(aid))
    for p in peers:
        sm.handle(Joined(p, 0.0))
    return sm


def state(aid: int) -> np.ndarray:
    return np.asarray(START[aid], float)


def radar(aid: int, step: int) -> Received:
    return Received(schema.SimRadar(sender="bridge", time_pertaining=step, time_sent=step, agent_id=aid, step=step,
                                    detected=False), float(step))


def of(actions: list, kind: type) -> list:
    return [a for a in actions if isinstance(a, kind)]


def published(actions: list, topic: str) -> list:
    return [a.msg for a in actions if isinstance(a, Publish) and a.topic == topic]


def answer(sm: StepMachine, actions: list, now: float, only: type = object) -> list:
    """Run the Solves (of requests of type `only`) in `actions` inline, feeding the answers back (as the
    in-process shell does); returns every action, the answered Solves' included."""
    out = list(actions)
    todo = [a for a in of(actions, Solve) if isinstance(a.request, only)]
    while todo:
        s = todo.pop(0)
        more = sm.handle(Solved(s.request_id, now, result=pipeline.solve(s.request)))
        out += more
        todo += [a for a in of(more, Solve) if isinstance(a.request, only)]
    return out


def peer_estimate(aid: int, step: int, shift: float = 0.0) -> schema.Estimate:
    return schema.Estimate(sender=str(aid), time_pertaining=step, time_sent=step, step=step,
                           mean_enu=(95.0 + shift, 95.0, 30.0, 3.0, 3.0, 0.0),
                           covariance_enu=tuple(tuple(float(i == j) * 4.0 for j in range(6)) for i in range(6)),
                           detected=False)


def peer_plan(aid: int, step: int, x0: float = 110.0) -> schema.Plan:
    return schema.Plan(sender=str(aid), time_pertaining=step, time_sent=step, step=step,
                       positions_enu=tuple((x0 + k, 70.0, 30.0) for k in range(1, 4)),
                       velocities_enu=tuple((1.0, 0.0, 0.0) for _ in range(3)), solve_status="optimal", solve_time_s=0.01)


# ------------------------------------------------------------------ lock-step over the in-memory team
def test_team_plans_in_sequence_and_agrees_on_the_fusion() -> None:
    machines = {i: machine(i) for i in (1, 2, 3)}
    team = InMemoryTeam("unit", machines)
    team.join_all()
    for step in range(3):
        out = team.step(step, float(step), {i: state(i) for i in machines}, {i: radar(i, step).msg for i in machines})
        assert all(o.done is not None and o.done.record is not None for o in out.values())
        recs = {i: o.done.record for i, o in out.items()}  # type: ignore[union-attr]
        assert all(r["status"] in ("optimal", "time_limit") and r["fused"] == [1, 2, 3] for r in recs.values())
        assert recs[1]["late_peers"] == recs[2]["late_peers"] == recs[3]["late_peers"] == 0
        f = machines[1].fused
        assert all(np.array_equal(m.fused[0], f[0]) and np.array_equal(m.fused[1], f[1]) for m in machines.values())
    assert team.clock.now() == 0.0  # nobody waited for a deadline: everything was delivered


def test_later_agent_plans_with_this_steps_plan_of_the_earlier_one() -> None:
    seen: dict[int, dict[int, np.ndarray]] = {}

    def spy(request: pipeline.SolveRequest):  # the real solve; records what P3 was given
        if isinstance(request, pipeline.P3Request):
            seen[request.own_state[0].__int__()] = {k: np.asarray(v) for k, v in request.peer_plans.items()}
        return pipeline.solve(request)

    machines = {i: machine(i) for i in (1, 2)}
    team = InMemoryTeam("unit", machines, solve=spy)
    team.join_all()
    out = team.step(0, 0.0, {i: state(i) for i in machines})
    plan1 = np.asarray(out[1].adopted.plan.positions_enu)  # type: ignore[union-attr]
    assert seen[110] == {}  # agent 1 at step 0: nobody planned before it, no plan of agent 2 yet
    assert np.array_equal(seen[80][1], plan1)


# ------------------------------------------------------------------ real time: deadlines
def test_silent_peer_costs_the_fuse_window_and_its_slot_then_is_planned_around() -> None:
    sm = machine(2, lockstep=False, peers=(1,))
    acts = sm.handle(radar(2, 10))
    acts = sm.handle(Tick(10, 10.0, 10.0, state(2)))
    assert sm.phase is Phase.ESTIMATES and published(acts, "estimate")
    (wait,) = of(acts, WaitUntil)
    assert wait.deadline == pytest.approx(10.0 + 0.3 / 2)  # the fuse window: half of it for estimates
    assert sm.handle(Wake(10.1)) == [WaitUntil(wait.deadline)]  # still inside the window: nothing happens
    acts = sm.handle(Wake(wait.deadline))
    (p1,) = of(acts, Solve)
    acts = answer(sm, acts, 10.16)
    assert sm.phase is Phase.PLANS
    slot_wait = of(acts, WaitUntil)[-1].deadline
    assert slot_wait == pytest.approx(10.0 + 0.3 + 0.2)  # agent 2's slot opens after agent 1's budget
    acts = answer(sm, sm.handle(Wake(slot_wait)), slot_wait)
    (done,) = of(acts, StepDone)
    assert done.record is not None and done.record["late_peers"] == 1 and done.record["fused"] == [2]
    assert done.record["status"] in ("optimal", "time_limit")


def test_peer_that_leaves_is_not_waited_for() -> None:
    sm = machine(2, lockstep=True, peers=(1, 3))
    sm.handle(radar(2, 0))
    sm.handle(Tick(0, 0.0, 100.0, state(2)))
    sm.handle(Received(peer_estimate(1, 0), 100.01))
    assert sm.phase is Phase.ESTIMATES  # agent 3's estimate missing
    acts = sm.handle(Left(3, 100.02))  # agent 3 vanished: no wait for its 2 s
    assert of(acts, Solve) and sm.phase is Phase.PREDICT
    assert any("left the team" in e.text for e in published(acts, "event"))
    acts = answer(sm, acts, 100.03)
    assert sm.phase is Phase.PLANS  # agent 1's plan of this step is awaited
    acts = sm.handle(Received(peer_plan(1, 0), 100.04))
    acts = answer(sm, acts, 100.05)
    (done,) = of(acts, StepDone)
    assert done.record is not None and done.record["late_peers"] == 0 and done.record["fused"] == [1, 2]
    assert done.duration_s == pytest.approx(0.05)


def test_late_plan_of_earlier_agent_replaced_by_its_predicted_plan() -> None:
    sm = machine(2, lockstep=True, peers=(1,))
    seen = {}
    for step in (0, 1):
        now = 10.0 * step
        sm.handle(radar(2, step))
        acts = sm.handle(Tick(step, float(step), now, state(2)))
        acts += sm.handle(Received(peer_estimate(1, step), now))
        acts = answer(sm, acts, now)
        if step == 0:
            acts = answer(sm, sm.handle(Received(peer_plan(1, 0), now)), now)
        else:  # agent 1's plan of step 1 never comes: at the deadline its step-0 plan shifted is used
            deadline = of(acts, WaitUntil)[-1].deadline
            assert deadline == pytest.approx(now + 2.0 * 2)  # lock-step, slot index 1: peer_wait_s * (1 + 1)
            solve_acts = sm.handle(Wake(deadline))
            (s,) = of(solve_acts, Solve)
            seen = dict(s.request.peer_plans)
            acts = answer(sm, solve_acts, deadline)
    (done,) = of(acts, StepDone)
    assert done.record["late_peers"] == 1  # type: ignore[index]
    np.testing.assert_array_equal(seen[1], [[112.0, 70, 30], [113.0, 70, 30], [114.0, 70, 30]])


# ------------------------------------------------------------------ solver: timeout, fallbacks, hold → fault action
def _to_p3(sm: StepMachine, step: int, now: float) -> Solve:
    sm.handle(radar(sm.id, step))
    acts = answer(sm, sm.handle(Tick(step, float(step), now, state(sm.id))), now, only=pipeline.P1Request)
    (s,) = [a for a in of(acts, Solve) if isinstance(a.request, pipeline.P3Request)]
    return s


def test_solver_timeout_holds_then_fault_action_and_late_answer_dropped() -> None:
    sm = machine(1, lockstep=False)
    sm.command(schema.Command(sender="gcs", time_pertaining=0, time_sent=0, request_id="e", command="engage"), 0.0)
    s = _to_p3(sm, 5, 5.0)
    assert s.deadline == pytest.approx(5.0 + 0.3 + 0.2 + 0.5)  # slot deadline + grace
    acts = sm.handle(Wake(s.deadline))
    (done,) = of(acts, StepDone)
    assert done.record is not None and done.record["status"] == "hold" and sm.solver_failed
    assert of(acts, Adopt)[0].plan.solve_status == "hold"
    assert any(d.reason.startswith("solver timeout") for d in of(acts, Dropped))
    late = sm.handle(Solved(s.request_id, s.deadline + 1, result=pipeline.solve(s.request)))
    assert [d.reason.split(":")[0] for d in of(late, Dropped)] == ["late solve"]
    pos = state(1)[0:3]
    d = sm.supervise(6.0, pos, heartbeat_time=6.0)
    assert d.mode is Mode.HOLD and np.allclose(d.setpoint_enu_m_s, 0.0)
    d = sm.supervise(6.0 + 4.0 + 0.1, pos, heartbeat_time=10.0)  # hold_timeout_s = 4: the fault action
    assert d.mode is Mode.LAND


def test_solver_error_flies_the_shifted_previous_plan() -> None:
    sm = machine(1)
    s = _to_p3(sm, 0, 0.0)
    first = of(sm.handle(Solved(s.request_id, 0.0, result=pipeline.solve(s.request))), Adopt)[0].plan
    s = _to_p3(sm, 1, 1.0)
    acts = sm.handle(Solved(s.request_id, 1.0, error="WorkerError: solver process ended"))
    plan = of(acts, Adopt)[0].plan
    assert plan.solve_status == "shifted" and plan.predicted and not sm.solver_failed
    assert plan.positions_enu[:2] == first.positions_enu[1:]


# ------------------------------------------------------------------ admission: conflicts, replays, spoofing, windows
def test_conflicting_estimates_are_an_event_and_neither_is_fused() -> None:
    sm = machine(1, peers=(2, 3))
    sm.handle(radar(1, 0))
    sm.handle(Tick(0, 0.0, 0.0, state(1)))
    sm.handle(Received(peer_estimate(2, 0), 0.0))
    replay = sm.handle(Received(peer_estimate(2, 0).model_copy(update={"time_sent": 0.5}), 0.0))
    assert [d.reason.split(":")[0] for d in of(replay, Dropped)] == ["replayed step"]
    acts = sm.handle(Received(peer_estimate(2, 0, shift=3.0), 0.0))
    assert [d.reason.split(":")[0] for d in of(acts, Dropped)] == ["conflict"]
    assert any("conflict" in e.text for e in published(acts, "event"))
    again = sm.handle(Received(peer_estimate(2, 0), 0.0))  # the first version once more: still not believed
    assert of(again, Dropped)[0].reason.startswith("conflict") and sm.phase is Phase.ESTIMATES
    acts = answer(sm, sm.handle(Received(peer_estimate(3, 0), 0.0)), 0.0)
    (done,) = of(acts, StepDone)
    assert done.record is not None and done.record["fused"] == [1, 3]
    assert sm.dropped == {"replayed step": 1, "conflict": 2}


def test_conflicting_plans_leave_the_agent_predicted_from_neither() -> None:
    sm = machine(2, peers=(1,))
    sm.handle(radar(2, 0))
    sm.handle(Tick(0, 0.0, 0.0, state(2)))
    sm.handle(Received(peer_estimate(1, 0), 0.0))
    sm.handle(Received(peer_plan(1, 0), 0.0))
    acts = sm.handle(Received(peer_plan(1, 0, x0=150.0), 0.0))
    assert of(acts, Dropped)[0].reason.startswith("conflict")
    assert 1 not in sm.store.last_plan


def test_spoofed_stale_future_and_replayed_inputs_are_dropped() -> None:
    sm = machine(1, peers=(2,))
    sm.handle(Tick(5, 5.0, 5.0, state(1)))
    reasons = []
    for msg in (peer_estimate(1, 5),  # our own id from another session
                peer_estimate(2, 2),  # stale
                peer_estimate(2, 40),  # far in the future
                peer_plan(2, 5).model_copy(update={"positions_enu": ((1e7, 0.0, 0.0),) * 3})):  # implausible
        reasons += [d.reason.split(":")[0] for d in of(sm.handle(Received(msg, 5.0)), Dropped)]
    reasons += [d.reason.split(":")[0] for d in of(sm.handle(Tick(4, 4.0, 5.0, state(1))), Dropped)]
    assert reasons[0] == "spoofed sender" and reasons[-1] == "replayed step"
    assert "stale step" in reasons[1] and "future step" in reasons[2] and reasons[3] == "implausible plan"


def test_tick_during_a_step_waits_and_only_the_newest_runs() -> None:
    sm = machine(1, lockstep=False, peers=(2,))
    sm.handle(Tick(1, 1.0, 1.0, state(1)))
    assert sm.busy
    sm.handle(Tick(2, 2.0, 2.0, state(1)))
    sm.handle(Tick(3, 3.0, 3.05, state(1)))
    now, steps = 1.0, []
    for _ in range(40):  # no peer answers: every phase ends at its deadline
        acts = answer(sm, sm.handle(Wake(now)), now)
        steps += [d.step for d in of(acts, StepDone)]
        waits = of(acts, WaitUntil)
        if not waits:
            break
        now = max(now, waits[-1].deadline)
    assert steps == [1, 3] and sm.last_step == 3


def test_before_the_start_time_the_team_holds_where_it_is() -> None:
    sm = machine(1, m=mission(start_s=3.0))
    acts = sm.handle(Tick(0, 0.0, 0.0, state(1)))
    (plan,) = published(acts, "plan")
    assert plan.solve_status == "hold" and np.allclose(plan.positions_enu, [state(1)[0:3]] * 3)
    assert of(acts, StepDone)[0].record is None and not of(acts, Solve)
    acts = sm.handle(Tick(3, 3.0, 3.0, None))  # no position yet: the step is skipped, said so
    assert of(acts, StepDone) and any("no position" in e.text for e in published(acts, "event"))


# ------------------------------------------------------------------ commands
def test_set_goal_and_weights_reach_the_next_solves_and_bad_ones_are_refused() -> None:
    sm = machine(1)
    cmd = schema.Command(sender="gcs", time_pertaining=0, time_sent=0, request_id="g", command="set_goal",
                         goal_enu=(100.0, 200.0, 40.0))
    ok, _, acts = sm.command(cmd, 0.0)
    assert ok and published(acts, "event")
    bad = cmd.model_copy(update={"goal_enu": (1e4, 0.0, 0.0)})
    ok, reason, _ = sm.command(bad, 0.0)
    assert not ok and "outside" in reason
    ok, _, _ = sm.command(schema.Command(sender="gcs", time_pertaining=0, time_sent=0, request_id="w",
                                         command="set_weights", weights=schema.WeightsMsg(w1=1, w2=0, w3=2)), 0.0)
    assert ok
    sm.handle(radar(1, 0))
    (p1,) = of(sm.handle(Tick(0, 0.0, 0.0, state(1))), Solve)
    assert np.array_equal(p1.request.tm.goal, [100.0, 200.0, 40.0])
    p3 = [a for a in answer(sm, [p1], 0.0) if isinstance(a, Solve) and isinstance(a.request, pipeline.P3Request)]
    assert p3[0].request.ps.weights.w2 == 0 and p3[0].request.ps.weights.w3 == 2


def test_zero_input_ablation_keeps_the_drag_and_the_cv_fallback_drops_it() -> None:
    tm = mission().target_knowledge()
    mean, cov = np.array([0, 0, 30, 10.0, 0, 0]), np.eye(6)
    zero, _ = pipeline.predict_target(tm, mean, cov, np.zeros((3, 3)), "zero_input")
    cv, cv_cov = pipeline.predict_target(tm, mean, cov, np.zeros((3, 3)), "cv")
    assert zero[-1, 3] < 10.0 * 0.9 and cv[-1, 3] == pytest.approx(10.0)
    _, z_cov = pipeline.predict_target(tm, mean, cov, np.zeros((3, 3)), "zero_input")
    assert np.trace(cv_cov[-1]) > np.trace(z_cov[-1])


def test_team_goes_on_without_a_vanished_member_at_no_cost_in_time() -> None:
    machines = {i: machine(i) for i in (1, 2, 3)}
    team = InMemoryTeam("unit", machines)
    team.join_all()
    team.step(0, 0.0, {i: state(i) for i in (1, 2, 3)}, {i: radar(i, 0).msg for i in (1, 2, 3)})
    team.leave(2)
    out = team.step(1, 1.0, {i: state(i) for i in (1, 3)}, {i: radar(i, 1).msg for i in (1, 3)})
    assert sorted(out) == [1, 3]
    assert all(o.done.record["fused"] == [1, 3] and o.done.record["peers"] == [i for i in (1, 3) if i != a]  # type: ignore[union-attr,index]
               for a, o in out.items())
    assert team.clock.now() == 0.0


def test_recovery_plan_is_flown_and_raises_an_event() -> None:
    """A peer's plan already within d_min of where this agent can get: no feasible plan, the recovery one is flown.
    The paper's Euler step fixes the first position (p + Δt v), so nothing can move it out; the exact model's
    first position can move by Γ_p u_max (3.6 m here), so that premise needs the Euler model."""
    sm = machine(1, peers=(2,), m=mission(planner={"horizon": 3, "backend": "bnb", "agent_model": "euler"}))
    sm.handle(Received(peer_plan(2, 0, x0=109.0), 0.5))  # agent 2 about to sit on agent 1's position (110, 70, 30)
    sm.handle(radar(1, 1))
    acts = sm.handle(Tick(1, 1.0, 1.0, state(1)))
    acts += sm.handle(Received(peer_estimate(2, 1), 1.0))
    acts = answer(sm, acts, 1.0)
    (adopt,) = of(acts, Adopt)
    assert adopt.plan.solve_status == "recovery"
    (done,) = of(acts, StepDone)
    assert done.record is not None and done.record["status"] == "recovery" and "recovery" in done.record
    assert any(e.category == "safety" and "recovery plan" in e.text for e in published(acts, "event"))
    assert not sm.solver_failed


def test_peer_status_positions_reach_the_supervisor_and_bad_ones_are_refused() -> None:
    sm = machine(1, m=mission(planner={"horizon": 3, "backend": "bnb", "min_separation_m": 5.0}), peers=(2,))
    sm.command(schema.Command(sender="gcs", time_pertaining=0, time_sent=0, request_id="e", command="engage"), 0.0)

    def status(sender: str, pos: tuple[float, float, float], t: float = 0.0) -> schema.Status:
        return schema.Status(sender=sender, time_pertaining=t, time_sent=t, mode="tracking", armed=True,
                             autopilot_link_ok=True, position_enu=pos, velocity_enu=(0.0, 0.0, 0.0))

    assert sm.observe_status(status("1", (50.0, 50.0, 30.0))) is not None  # our own id
    assert sm.observe_status(status("2", (5000.0, 50.0, 30.0))) is not None  # far outside the area
    assert sm.observe_status(status("2", (60.0, 50.0, 30.0))) is None
    sm.my_plan = peer_plan(1, 0)  # a plan flying +x at 1 m/s
    sm.my_plan_time = sm.fused_time = sm.last_peer_time = 0.0
    d = sm.supervise(0.2, np.array([57.0, 50.0, 30.0]), heartbeat_time=0.2)
    assert d.limited_by == (2,) and d.setpoint_enu_m_s[0] <= 1e-9
