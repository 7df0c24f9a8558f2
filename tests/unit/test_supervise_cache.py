"""The supervisor's cheap pass decides exactly what the plain one does.

`StepMachine.supervise` keeps each peer's track until the peer's plan or status message changes,
`SafetySupervisor.constrain_peers` returns its last result again for bitwise-equal inputs, and
`PeerTrack.at` / `separate` run on plain floats where numpy ran on 3-vectors. The oracle below is
the supervisor as it was before (tracks rebuilt from the messages at every call, numpy
interpolation, two full passes of `separate` with `np.linalg.norm`); both are driven through the
same generated sequences (peers appearing, moving, vanishing, plans replaced by newer, older and
equal ones, statuses, faults, operator commands, limits replaced, repeated ticks with identical
inputs) and every decision must be the same to the bit."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest

from companion import schema
from companion.mission import MissionIn
from companion.safety import (Mode, PeerTrack, SafetyDecision, SafetyInputs, SafetySupervisor, _avoid_box, separate,
                              track_of_plan, track_of_state)
from companion.step.machine import StepConfig, StepMachine

Array = np.ndarray
CENTRE = np.array([150.0, 150.0, 30.0])
T = 5


# ------------------------------------------------------------------ the oracle: the supervisor before the caches
def reference_at(tr: PeerTrack, now: float) -> tuple[Array, Array]:
    t, p = np.asarray(tr.times_s, float), np.asarray(tr.positions_enu_m, float)
    if t.size == 1 or now <= t[0] or now >= t[-1]:
        return (p[0] if now <= t[0] else p[-1]).copy(), np.zeros(3)
    k = int(np.searchsorted(t, now, side="right")) - 1
    v = (p[k + 1] - p[k]) / (t[k + 1] - t[k])
    return p[k] + v * (now - t[k]), v


def reference_separate(p: Array, v: Array, peers: Sequence[tuple[int, Array, Array]], d_min: float, margin: float,
                       T: float, open_m_s: float, v_max: float) -> tuple[Array, dict[int, float]]:
    v = np.asarray(v, float).copy()
    limited: dict[int, float] = {}
    for _ in range(2):
        for i, q, w in peers:
            r = p - q
            dist = float(np.linalg.norm(r))
            rel = v - w
            rr = float(rel @ rel)
            tau = 0.0 if rr < 1e-12 else min(T, max(0.0, -float(r @ rel) / rr))
            if float(np.linalg.norm(r + rel * tau)) >= d_min + margin and dist >= d_min:
                continue
            n = r / dist if dist > 1e-6 else np.array([0.0, 0.0, 1.0])
            need = open_m_s if dist < d_min else 0.0
            rate = float(rel @ n)
            if rate >= need - 1e-9:
                continue
            v = np.clip(v + (need - rate) * n, -v_max, v_max)
            limited[i] = dist
    return v, limited


class ReferenceSupervisor(SafetySupervisor):
    """The mode logic is shared (`_select_mode`, `_transition`, `_peer_events`); the peer bookkeeping and the
    geometry are the pre-cache code."""

    def update(self, x: SafetyInputs) -> SafetyDecision:
        for store, tracks in ((self._peers, x.peers), (self._peer_states, x.peer_states)):
            for tr in tracks:
                held = store.get(tr.agent_id)
                if held is None or tr.times_s[0] >= held.times_s[0]:
                    store[tr.agent_id] = tr
        new_mode, reason = self._select_mode(x)
        events = self._transition(new_mode, reason, x.now)
        if new_mode not in (Mode.TRACKING, Mode.HOLD) or (new_mode is Mode.TRACKING and x.plan_velocity_enu_m_s is None):
            return SafetyDecision(new_mode, None, reason, events)
        want = np.asarray(x.plan_velocity_enu_m_s, float) if new_mode is Mode.TRACKING else np.zeros(3)
        sp, clamped, limited = self.constrain_peers(x.position_enu_m, want, x.now)
        events += self._peer_events(limited, x.now, x.position_enu_m)
        return SafetyDecision(new_mode, sp, reason, events, clamped, tuple(limited))

    def constrain_peers(self, position: Array, velocity: Array, now: float | None) -> tuple[Array, bool, dict[int, float]]:
        lim = self.limits
        p = np.asarray(position, float)
        raw = np.asarray(velocity, float)
        v = np.clip(np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0), -lim.v_max_m_s, lim.v_max_m_s)
        limited: dict[int, float] = {}
        if now is not None and lim.min_separation_m > 0:
            out = {i: tr for i, tr in self._peers.items() if now - float(tr.times_s[-1]) <= lim.peer_max_age_s}
            out.update({i: tr for i, tr in self._peer_states.items()
                        if now - float(tr.times_s[0]) <= lim.peer_state_max_age_s})
            peers = [(i, *reference_at(tr, now)) for i, tr in sorted(out.items())]
            v, limited = reference_separate(p, v, peers, lim.min_separation_m, lim.peer_margin_m, lim.lookahead_s,
                                            lim.peer_open_m_s, lim.v_max_m_s)
        lo = np.array(lim.geofence_min_enu_m, float) + lim.fence_margin_m
        hi = np.array(lim.geofence_max_enu_m, float) - lim.fence_margin_m
        lo[2] = max(lo[2], lim.min_altitude_m)
        T = lim.lookahead_s
        v = np.clip(v, (lo - p) / T, (hi - p) / T)
        v = np.clip(v, -lim.v_max_m_s, lim.v_max_m_s)
        for bmin, bmax in lim.keepouts:
            v = _avoid_box(p, v, np.array(bmin, float), np.array(bmax, float), T, lim.v_max_m_s)
        return v, not np.array_equal(v, raw), limited


def reference_supervise(sm: StepMachine, ref: SafetySupervisor, now: float, position: Array, heartbeat: float | None,
                        velocity: Array | None) -> SafetyDecision:
    """`StepMachine.supervise` before the caches: every peer's track rebuilt from its message at every call."""
    plan_v = None if sm.my_plan is None else np.asarray(sm.my_plan.velocities_enu[0])
    if plan_v is not None and velocity is not None:
        plan_v = np.asarray(velocity, float)
    return ref.update(SafetyInputs(
        now=now, position_enu_m=position, plan_velocity_enu_m_s=plan_v, plan_time=sm.my_plan_time,
        estimate_time=sm.fused_time, last_peer_message_time=sm.last_peer_time,
        expects_peers=bool(sm.live) or sm.last_peer_time is not None, last_heartbeat_time=heartbeat,
        solver_failed=sm.solver_failed,
        peers=tuple(track_of_plan(i, p.time_pertaining, sm.dt, p.positions_enu, p.velocities_enu)  # type: ignore[arg-type]
                    for i, p in sorted(sm.store.last_plan.items())),
        peer_states=tuple(track_of_state(i, st.time_pertaining, st.position_enu, st.velocity_enu,  # type: ignore[arg-type]
                                         ref.limits.lookahead_s)
                          for i, st in sorted(sm.peer_states.items()))))


def same(a: SafetyDecision, b: SafetyDecision) -> bool:
    """Equal decisions, the setpoint to the bit (-0.0 is not 0.0)."""
    sp = (a.setpoint_enu_m_s is None and b.setpoint_enu_m_s is None) or (
        a.setpoint_enu_m_s is not None and b.setpoint_enu_m_s is not None
        and a.setpoint_enu_m_s.dtype == b.setpoint_enu_m_s.dtype
        and a.setpoint_enu_m_s.tobytes() == b.setpoint_enu_m_s.tobytes())
    return sp and (a.mode, a.reason, a.events, a.clamped, a.limited_by) == (b.mode, b.reason, b.events, b.clamped,
                                                                          b.limited_by)


# ------------------------------------------------------------------ generated sequences
def mission() -> MissionIn:
    return MissionIn.model_validate({
        "mission": "cache", "target": {"mu0": [150.0, 150.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [250.0, 250.0, 30.0]},
        "planner": {"horizon": T, "backend": "bnb", "min_separation_m": 5.0},
        "obstacles": [{"min": [160.0, 140.0, 0.0], "max": [166.0, 146.0, 60.0]}]})


def plan_msg(aid: int, step: int, t: float, start: Array, vel: Array) -> schema.Plan:
    pos = tuple(tuple(float(x) for x in start + vel * (k + 1)) for k in range(T))
    return schema.Plan(sender=str(aid), time_pertaining=t, time_sent=t, step=step, positions_enu=pos,
                       velocities_enu=tuple(tuple(float(x) for x in vel) for _ in range(T)), solve_status="optimal",
                       solve_time_s=0.01)


def status_msg(aid: int, t: float, pos: Array, vel: Array) -> schema.Status:
    return schema.Status(sender=str(aid), time_pertaining=t, time_sent=t, mode="tracking", armed=True,
                         autopilot_link_ok=True, position_enu=tuple(float(x) for x in pos),
                         velocity_enu=tuple(float(x) for x in vel))


def run_sequence(seed: int, steps: int = 25) -> tuple[int, int, int]:
    """Drive the machine (cached) and the oracle through one generated sequence; (calls, limited, rebuilt plans)."""
    rng = np.random.default_rng(seed)
    sm = StepMachine(StepConfig(1), mission(), np.random.default_rng(seed))
    ref = ReferenceSupervisor(sm.safety.limits, sm.safety.timeouts)
    for sup in (sm.safety, ref):
        sup.command("engage", 0.0)
    me = CENTRE + rng.uniform(-6, 6, 3) * [1, 1, 0.3]
    peers = {i: CENTRE + rng.uniform(-12, 12, 3) * [1, 1, 0.3] for i in range(2, 10)}
    calls = limited = replaced = 0

    def check(now: float, pos: Array, hb: float | None, vel: Array | None) -> None:
        nonlocal calls, limited
        a = sm.supervise(now, pos.copy(), hb, None if vel is None else vel.copy())
        b = reference_supervise(sm, ref, now, pos.copy(), hb, None if vel is None else vel.copy())
        assert same(a, b), (seed, calls, a, b)
        calls += 1
        limited += bool(b.limited_by)

    def geometry_limits() -> None:
        """Replace on both only what the geometry uses (the tracks stay)."""
        new = replace(sm.safety.limits, peer_margin_m=float(rng.choice([0.5, 1.5, 4.0])),
                      min_altitude_m=float(rng.choice([10.0, 31.0])), v_max_m_s=float(rng.choice([4.0, 20.0])),
                      keepouts=() if rng.uniform() < 0.5 else mission().safety_limits().keepouts)
        sm.safety.limits = ref.limits = new

    for step in range(1, steps + 1):
        t = float(step)
        for i in list(peers):
            u = rng.uniform()
            if u < 0.05:  # vanishes: its plan dropped (a conflict) and its status no longer sent
                del peers[i]
                sm.store.last_plan.pop(i, None)
                continue
            peers[i] = peers[i] + rng.normal(0, 2.0, 3) * [1, 1, 0.2]
            vel = rng.uniform(-3, 3, 3) * [1, 1, 0.2]
            held = sm.store.last_plan.get(i)
            if u < 0.75:  # a new plan
                sm.store.last_plan[i] = plan_msg(i, step, t, peers[i], vel)
                replaced += 1
            elif u < 0.82 and held is not None:  # the same plan again as a new message
                sm.store.last_plan[i] = held.model_copy()
            elif u < 0.86 and held is not None:  # an older plan (the supervisor keeps the newer track)
                sm.store.last_plan[i] = plan_msg(i, max(0, step - 2), t - 2.0, peers[i], vel)
            if rng.uniform() < 0.6:
                sm.peer_states[i] = status_msg(i, t + 0.1, peers[i], vel)
            elif rng.uniform() < 0.1:
                sm.peer_states.pop(i, None)
        if rng.uniform() < 0.15 and len(peers) < 8:  # a peer joins
            j = min(set(range(2, 10)) - set(peers))
            peers[j] = me + rng.normal(0, 4.0, 3) * [1, 1, 0.2]
            sm.store.last_plan[j] = plan_msg(j, step, t, peers[j], rng.uniform(-3, 3, 3) * [1, 1, 0.2])
        if rng.uniform() < 0.1:  # the limits replaced on both: separation and look-ahead (the tracks change) ...
            new = replace(sm.safety.limits, min_separation_m=float(rng.choice([4.0, 5.0, 6.0])),
                          lookahead_s=float(rng.choice([1.5, 2.0, 3.0])))
            sm.safety.limits = ref.limits = new
        elif rng.uniform() < 0.1:
            geometry_limits()
        if rng.uniform() < 0.1:
            cmd = str(rng.choice(["hold", "engage"]))
            assert sm.safety.command(cmd, t) == ref.command(cmd, t)
        want = (CENTRE - me) / 5.0 + rng.normal(0, 2.0, 3)
        if rng.uniform() < 0.9:
            sm.my_plan = plan_msg(1, step, t, me, want)
            sm.my_plan_time = sm.fused_time = sm.last_peer_time = t
        sm.solver_failed = bool(rng.uniform() < 0.05)
        hb: float | None = t if rng.uniform() > 0.05 else t - 10.0
        # the bridge's substeps: simulated time and the vehicle move
        for k in range(9):
            now = t + k / 9
            v = None if rng.uniform() < 0.1 else want + rng.normal(0, 0.5, 3)
            check(now, me, None if hb is None else hb + k / 9, v)
            me = me + (want if v is None else v) / 9
        # the team works: ticks with the same time, position and velocity (and one bit different)
        v = want.copy()
        for _ in range(int(rng.integers(2, 8))):
            check(t + 8 / 9, me, hb, v)
        check(t + 8 / 9, np.nextafter(me, np.inf), hb, v)
        check(t + 8 / 9 + 0.05, me, hb, v)  # real time: the clock moves between two position reports
        check(t + 8 / 9, me, hb, -v)
        check(t + 8 / 9, me, hb, v)
        if rng.uniform() < 0.3:  # the limits replaced between two ticks with the same inputs
            geometry_limits()
            check(t + 8 / 9, me, hb, v)
    return calls, limited, replaced


@pytest.mark.parametrize("seed", range(6))
def test_cached_pass_decides_as_the_uncached_one(seed: int) -> None:
    calls, limited, replaced = run_sequence(seed)
    assert calls > 300 and replaced > 50
    assert limited > calls // 10, "the sequence should make the peers limit the setpoints often"


def test_a_replaced_plan_reaches_the_next_tick() -> None:
    """Peer 2's plan moves from 3 m ahead of us to 40 m away: the very next tick is no longer limited by it."""
    sm = StepMachine(StepConfig(1), mission(), np.random.default_rng(0))
    sm.safety.command("engage", 0.0)
    me, fly = np.array([140.0, 150.0, 30.0]), np.array([2.0, 0.0, 0.0])
    sm.my_plan, sm.my_plan_time = plan_msg(1, 1, 1.0, me, fly), 1.0
    sm.fused_time = sm.last_peer_time = 1.0
    sm.store.last_plan[2] = plan_msg(2, 1, 1.0, me + [3.0, 0, 0], np.zeros(3))
    d = sm.supervise(1.0, me, 1.0)
    assert d.limited_by == (2,) and d.setpoint_enu_m_s[0] <= 1e-9
    sm.store.last_plan[2] = plan_msg(2, 1, 1.0, me + [40.0, 0, 0], np.zeros(3))  # same step and time, new place
    d = sm.supervise(1.0, me, 1.0)
    assert d.limited_by == () and d.setpoint_enu_m_s[0] == 2.0


def test_the_held_result_is_not_shared_with_the_caller() -> None:
    sm = StepMachine(StepConfig(1), mission(), np.random.default_rng(0))
    s = sm.safety
    v1, c1, l1 = s.constrain_peers(np.array([150.0, 150.0, 30.0]), np.array([30.0, 0.0, 0.0]), 1.0)
    v1[:] = 99.0
    l1[7] = 1.0
    v2, c2, l2 = s.constrain_peers(np.array([150.0, 150.0, 30.0]), np.array([30.0, 0.0, 0.0]), 1.0)
    assert v2.tolist() == [20.0, 0.0, 0.0] and c2 and l2 == {}


# ------------------------------------------------------------------ the plain-float numerics against numpy's
def test_track_interpolation_is_numpys_to_the_bit() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        K = int(rng.integers(1, 8))
        t = np.cumsum(rng.uniform(0.01, 3.0, K)) + rng.uniform(-50, 50)
        tr = PeerTrack(int(rng.integers(2, 9)), t, rng.uniform(-500, 500, (K, 3)))
        for now in [*t, *rng.uniform(t[0] - 1, t[-1] + 1, 10), t[0] - 1e-12, t[-1] + 1e-12]:
            a, b = tr.at(float(now)), reference_at(tr, float(now))
            assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()


def test_separation_is_numpys_to_the_bit() -> None:
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(2000):
        p = rng.uniform(-20, 20, 3)
        peers = [(i, p + rng.normal(0, rng.choice([0.5, 4.0, 15.0]), 3), rng.normal(0, 5, 3))
                 for i in range(int(rng.integers(0, 6)))]
        v = np.clip(rng.normal(0, 10, 3), -20, 20)
        args = (5.0, 1.5, float(rng.choice([1.0, 2.0])), 1.0, 20.0)
        a, b = separate(p, v, peers, *args), reference_separate(p, v, peers, *args)
        assert a[0].tobytes() == b[0].tobytes() and a[1] == b[1]
        hits += bool(b[1])
    assert hits > 200


def test_constrain_is_the_plain_ones_for_any_setpoint() -> None:
    """Non-finite, oversized and ordinary setpoints, near the fence, the floor, a keep-out and the peers."""
    rng = np.random.default_rng(3)
    limits = mission().safety_limits()
    s, ref = SafetySupervisor(limits), ReferenceSupervisor(limits)
    tracks = tuple(PeerTrack(i, np.array([0.0, 4.0]), CENTRE + rng.uniform(-8, 8, (2, 3))) for i in range(2, 7))
    for sup in (s, ref):
        sup.update(SafetyInputs(now=0.0, position_enu_m=CENTRE, plan_velocity_enu_m_s=None, plan_time=None,
                                estimate_time=None, last_peer_message_time=None, expects_peers=False,
                                last_heartbeat_time=None, peers=tracks))
    limited = clamped = 0
    for k in range(1500):
        p = np.array(rng.choice([CENTRE + rng.uniform(-10, 10, 3), rng.uniform(-5, 305, 3),
                                 np.array([158.0, 143.0, 30.0]) + rng.normal(0, 3, 3)]))
        v = rng.normal(0, 15, 3)
        v[rng.uniform(size=3) < 0.1] = rng.choice([np.nan, np.inf, -np.inf])
        now = None if k % 10 == 0 else float(rng.uniform(-1, 6))
        for _ in range(2):  # the second call is answered from the memo
            a, b = s.constrain_peers(p, v, now), ref.constrain_peers(p, v, now)
            assert a[0].tobytes() == b[0].tobytes() and a[1:] == b[1:], (k, p, v, now)
        limited += bool(b[2])
        clamped += b[1]
    assert limited > 100 and clamped > 1000


def test_a_track_is_read_only_and_validated_as_before() -> None:
    tr = track_of_plan(2, 4.0, 1.0, np.zeros((3, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError):
        tr.times_s[0] = 0.0
    for times, pos in (([1.0, 1.0], np.zeros((2, 3))), ([2.0, 1.0], np.zeros((2, 3))), ([], np.zeros((0, 3))),
                       ([1.0, 2.0], np.zeros((2, 2))), ([1.0, np.nan], np.zeros((2, 3))),
                       ([1.0, 2.0], [[0, 0, 0], [0, np.inf, 0]]), ([[1.0, 2.0]], np.zeros((2, 3)))):
        with pytest.raises(ValueError):
            PeerTrack(2, np.array(times, float), np.array(pos, float))


# ------------------------------------------------------------------ the micro-benchmark (docs/planner.md)
def bench(calls: int, moving: bool, seed: int = 0) -> Array:
    """µs of thread CPU per `supervise` call: agent 1 among 8 peers (plans T = 5 and statuses, one of them 5 m
    away, so every setpoint is limited), new plans and statuses every 20 calls (a step of 1 s at 20 Hz); moving:
    time and position advance at each call (the substeps), else they stand (a lock-step team at work)."""
    import time

    rng = np.random.default_rng(seed)
    sm = StepMachine(StepConfig(1), mission(), np.random.default_rng(1))
    sm.safety.command("engage", 0.0)
    centres = {p: CENTRE + 25 * np.array([np.cos(p), np.sin(p), 0]) for p in range(2, 10)}
    me = CENTRE + 25 * np.array([np.cos(6.2), np.sin(6.2), 0])
    cpu, step = [], 0
    for k in range(calls):
        if k % 20 == 0:
            step += 1
            for p, c in centres.items():
                sm.store.last_plan[p] = plan_msg(p, step, float(step), c + rng.normal(0, 0.3, 3), np.array([1.0, 0.5, 0]))
                sm.peer_states[p] = status_msg(p, float(step), c, np.array([1.0, 0.5, 0]))
            sm.my_plan = plan_msg(1, step, float(step), me, np.array([1.0, 0.5, 0]))
            sm.my_plan_time = sm.fused_time = sm.last_peer_time = float(step)
        now = step + (0.05 * (k % 20) if moving else 0.0)
        pos = me + (np.array([0.05, 0.0, 0.0]) * (k % 20) if moving else 0.0)
        t0 = time.thread_time()
        d = sm.supervise(now, pos, now, np.array([1.0, 0.5, 0.0]))
        cpu.append(time.thread_time() - t0)
        assert d.mode is Mode.TRACKING and d.limited_by
    return np.asarray(cpu) * 1e6


if __name__ == "__main__":  # python tests/unit/test_supervise_cache.py (PYTHONPATH: the tree to measure)
    import logging

    import companion.safety

    logging.disable(logging.INFO)
    print("tree:", companion.safety.__file__)
    bench(200, True)
    for moving in (True, False):
        for rep in range(3):
            c = bench(1000, moving, rep)
            print(f"{'moving' if moving else 'standing'} {rep}: mean {c.mean():.1f} µs/call, p50 {np.median(c):.1f}, "
                  f"p99 {np.percentile(c, 99):.1f}")
