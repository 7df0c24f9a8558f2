"""Sans-I/O pieces of issue 7: the chaos plan, the plausibility checks, signing-key files."""
from __future__ import annotations

import numpy as np
import pytest

from companion import plausibility as pl
from companion.signing import SigningKeyError, load_signing_key, write_signing_key
from sim_bridge.sitl.chaos import ChaosPlan, ChaosSpecError, parse_chaos
from tests.fuzz_payloads import valid_estimate, valid_plan

B = pl.Bounds((0.0, 0.0, 0.0), (300.0, 300.0, 100.0), 20.0)


def test_chaos_kill_and_restart_fire_once_on_the_mission_clock() -> None:
    plan = ChaosPlan(parse_chaos("kill:agent=2,at=10,restart=5"))
    assert plan.due(9) == []
    assert [d.kind for d in plan.due(10)] == ["kill"] and plan.killed() == {2}
    assert plan.due(11) == [] and plan.due(14) == []
    assert [d.kind for d in plan.due(15)] == ["start"] and plan.killed() == set()
    assert plan.due(40) == []


def test_chaos_faults_switch_on_and_off() -> None:
    plan = ChaosPlan(parse_chaos("heartbeat:agent=1,at=3,for=2; deny:agent=1,at=4,for=1"))
    on = plan.due(3)
    assert len(on) == 1 and not on[0].heartbeat and not on[0].deny_commands
    deny = plan.due(4)
    assert len(deny) == 1 and deny[0].deny_commands
    off = plan.due(5)
    assert len(off) == 2 and all(d.heartbeat and not d.deny_commands for d in off)


@pytest.mark.parametrize("spec", ["explode:agent=1,at=2", "kill:agent=1", "kill:agent=x,at=1", "kill:agent=0,at=1",
                                  "kill:agent=1,at=2,when=3", "deny:agent=1,at=2,for=0"])
def test_bad_chaos_specs_are_refused(spec: str) -> None:
    with pytest.raises(ChaosSpecError):
        parse_chaos(spec)


def test_plausibility_refuses_absurd_but_schema_valid_input() -> None:
    assert pl.plan_problem(valid_plan("2", 3), B) is None
    far = valid_plan("2", 3).model_copy(update={"positions_enu": ((1e6, 0.0, 30.0),) * 3})
    assert "outside" in pl.plan_problem(far, B)
    fast = valid_plan("2", 3).model_copy(update={"velocities_enu": ((500.0, 0.0, 0.0),) * 3})
    assert "speed" in pl.plan_problem(fast, B)
    assert pl.estimate_problem(valid_estimate("2", 3), B) is None
    cov = np.full((6, 6), 5.0) + np.eye(6) * -4.0  # symmetric, diagonal 1, not positive definite
    bad = valid_estimate("2", 3).model_copy(update={"covariance_enu": tuple(map(tuple, cov))})
    assert "positive definite" in pl.estimate_problem(bad, B)
    assert pl.step_window(20, 5) is not None and pl.step_window(15, 5) is None and pl.step_window(10**6, None) is None
    assert pl.goal_problem((150.0, 150.0, 30.0), B) is None and pl.goal_problem((-1.0, 0.0, 0.0), B) is not None


def test_signing_key_files(tmp_path) -> None:
    p = write_signing_key(tmp_path / "k")
    assert p.stat().st_mode & 0o077 == 0 and len(load_signing_key(p)) == 32
    (tmp_path / "raw").write_bytes(bytes(range(32)))
    assert load_signing_key(tmp_path / "raw") == bytes(range(32))
    (tmp_path / "short").write_text("abcd")
    with pytest.raises(SigningKeyError) as err:
        load_signing_key(tmp_path / "short")
    assert "abcd" not in str(err.value)  # the key's content is never in a message
    with pytest.raises(SigningKeyError):
        load_signing_key(tmp_path / "missing")


def _inside_numpy(b: pl.Bounds, points: np.ndarray, slack: float) -> bool:
    """The checks as numpy writes them: the plain-float loops must give the same answer on every input."""
    lo, hi = np.asarray(b.area_min_enu_m) - slack, np.asarray(b.area_max_enu_m) + slack
    return bool(np.all(points >= lo) and np.all(points <= hi))


def _speed_ok_numpy(b: pl.Bounds, v: np.ndarray) -> bool:
    return bool(np.all(np.linalg.norm(v, axis=-1) <= pl.SPEED_SLACK * b.v_max_m_s))


def test_plausibility_checks_agree_with_numpy_at_and_around_the_limits() -> None:
    rng = np.random.default_rng(3)
    lim = pl.SPEED_SLACK * B.v_max_m_s
    edges = [-pl.AREA_SLACK_M, 300.0 + pl.AREA_SLACK_M, 100.0 + pl.AREA_SLACK_M, 0.0]
    for _ in range(3000):
        pts = rng.uniform(-1500, 1500, (int(rng.integers(1, 6)), 3))
        if rng.random() < 0.5:  # coordinates exactly on (or one ulp beside) the slackened box
            i, j = rng.integers(pts.shape[0]), rng.integers(3)
            pts[i, j] = np.nextafter(edges[rng.integers(4)], rng.choice([-np.inf, np.inf])) if rng.random() < 0.5 \
                else edges[rng.integers(4)]
        assert B._inside(pts, pl.AREA_SLACK_M) == _inside_numpy(B, pts, pl.AREA_SLACK_M)
        assert B._inside(tuple(map(tuple, pts)), pl.AREA_SLACK_M) == _inside_numpy(B, pts, pl.AREA_SLACK_M)
        v = rng.normal(0, 1, (int(rng.integers(1, 6)), 3))
        v *= (lim * rng.choice([1.0, 1 - 1e-16, 1 + 1e-16, rng.uniform(0.5, 1.5)])) / np.linalg.norm(v, axis=-1)[:, None]
        assert B._speed_ok(v) == _speed_ok_numpy(B, v) and B._speed_ok(tuple(map(tuple, v))) == _speed_ok_numpy(B, v)
        assert B._speed_ok(v[0]) == _speed_ok_numpy(B, v[0])
    assert B._inside(np.zeros((0, 3)), 0.0) and B._speed_ok(np.zeros((0, 3)))
