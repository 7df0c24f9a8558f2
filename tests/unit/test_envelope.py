"""The airframe's envelope in every agent plan (docs/planner.md "The airframe's envelope").

Plans are checked with plain norms of the continuous point mass (the closed form of ṗ = v,
v̇ = −c v + u/m with u held, written here from the model's η, Δt and m), never with the planner's
rows; the rows' two forms (condensed for `bnb`, MIQP for SCIP) must give the same optimum.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from companion.core.models import PointMassModel
from companion.core.planning import verify
from companion.core.planning.envelope import DEFAULT_ENVELOPE, Envelope
from companion.core.planning.p2 import P2Problem, solve_p2
from companion.core.planning.p3 import P3Problem, Weights, solve_p3
from companion.mission import ConfigError, load_mission

HAVE_SCIP = importlib.util.find_spec("pyscipopt") is not None
ZOH = PointMassModel(1.0, 0.2, 3.25, "zoh")
EULER = PointMassModel(1.0, 0.2, 3.25, "euler")
TOL = 1e-5
BASE = 'mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n'


def _problem(rng: np.random.Generator, model: PointMassModel, T: int = 5, envelope: Envelope | None = DEFAULT_ENVELOPE,
             peers: int = 1) -> P3Problem:
    """A pursuit that the paper's boxes fly beyond the airframe: target 20-40 m off, moving at up to 14 m/s."""
    s0 = np.concatenate([rng.uniform(80, 120, 3) * [1, 1, 0.3], rng.uniform(-14, 14, 3) * [1, 1, 0.2]])
    tv = rng.uniform(-14, 14, 3) * [1, 1, 0.3]
    t0 = s0[0:3] + rng.uniform(20, 40) * np.append(rng.normal(size=2) / np.linalg.norm(rng.normal(size=2)), 0.1)
    target = np.array([t0 + (k + 1) * tv for k in range(T)])
    pp = {i + 2: np.array([s0[0:3] + rng.uniform(-20, 20, 3) + (k + 1) * rng.uniform(-8, 8, 3) for k in range(T)])
          for i in range(peers)}
    return P3Problem(model, T, 20.0, 25.0, 20.0, Weights(), s0, target[-1], target, pp, envelope=envelope)


def _continuous(model: PointMassModel, v0: np.ndarray, controls: np.ndarray, n: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations along each step of the plan: "zoh" the closed form at n instants,
    "euler" the planned velocities and (v_{k+1} − v_k)/Δt. Speeds from v_1 on (the start is the vehicle's)."""
    m, dt, eta = model.mass, model.dt, model.eta
    if model.discretisation == "euler":
        v = [np.asarray(v0, float)]
        for u in controls:
            v.append((1 - eta) * v[-1] + dt * u / m)
        vel = np.array(v)
        return vel[1:], np.diff(vel, axis=0) / dt
    c = -math.log(1 - eta) / dt
    vel, acc = [], []
    v = np.asarray(v0, float)
    for k, u in enumerate(controls):
        vinf = u / (c * m)
        for i, s in enumerate(np.linspace(0, dt, n)):
            vs = vinf + (v - vinf) * math.exp(-c * s)
            if k > 0 or i == n - 1:  # step 0 starts from the vehicle's velocity: from v_1 on
                vel.append(vs)
            acc.append(u / m - c * vs)
        v = vinf + (v - vinf) * math.exp(-c * dt)
    return np.array(vel), np.array(acc)


def _breaches(model: PointMassModel, s0: np.ndarray, controls: np.ndarray, env: Envelope) -> dict[str, float]:
    vel, acc = _continuous(model, s0[3:6], controls)
    return {"v_h": float(np.linalg.norm(vel[:, 0:2], axis=1).max() - env.v_max_h),
            "v_up": float(vel[:, 2].max() - env.v_max_up), "v_down": float(-vel[:, 2].min() - env.v_max_down),
            "a": float(np.linalg.norm(acc, axis=1).max() - env.a_max)}


BACKENDS = ["bnb"] + (["scip"] if HAVE_SCIP else [])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("model", [ZOH, EULER], ids=["zoh", "euler"])
def test_random_plans_fly_within_the_envelope(backend: str, model: PointMassModel) -> None:
    rng = np.random.default_rng(20 if model is ZOH else 21)
    beyond = 0
    for _ in range(6 if backend == "bnb" else 3):
        problem = _problem(rng, model)
        res = solve_p3(problem, backend=backend, time_limit=30.0)
        assert res.usable, res.message
        b = _breaches(model, problem.agent_state, res.controls, DEFAULT_ENVELOPE)
        assert max(b.values()) <= TOL, b
        # the same instance with the paper's boxes only: the case bites
        free = solve_p3(dataclasses.replace(problem, envelope=None), backend=backend, time_limit=30.0)
        beyond += max(_breaches(model, problem.agent_state, free.controls, DEFAULT_ENVELOPE).values()) > 0.1
    assert beyond >= 1


@pytest.mark.skipif(not HAVE_SCIP, reason="pyscipopt not installed")
@pytest.mark.parametrize("model", [ZOH, EULER], ids=["zoh", "euler"])
@pytest.mark.parametrize("sides", [8, 16])
def test_condensed_and_miqp_forms_give_the_same_optimum(model: PointMassModel, sides: int) -> None:
    rng = np.random.default_rng(30 + sides)
    env = dataclasses.replace(DEFAULT_ENVELOPE, sides=sides)
    for _ in range(3):
        problem = _problem(rng, model, T=4, envelope=env)
        a, b = solve_p3(problem, "bnb"), solve_p3(problem, "scip", mip_gap=1e-9)
        assert a.status == b.status == "optimal", (a.message, b.message)
        assert abs(a.objective - b.objective) <= 1e-6 * max(1.0, abs(a.objective)) + 1e-5, (a.objective, b.objective)


@pytest.mark.skipif(not HAVE_SCIP, reason="pyscipopt not installed")
def test_p2_plans_fly_within_the_envelope() -> None:
    rng = np.random.default_rng(40)
    p = _problem(rng, ZOH, T=3, peers=0)
    states = np.vstack([p.agent_state, p.agent_state + [15, -10, 2, -6, 8, 0]])
    p2 = P2Problem(ZOH, 3, 20.0, 25.0, 20.0, Weights(), states, p.goal, p.target_prediction)
    res = solve_p2(p2)
    assert res.usable, res.message
    for k, plan in enumerate(res.plans):
        assert max(_breaches(ZOH, states[k], plan.controls, DEFAULT_ENVELOPE).values()) <= TOL


@pytest.mark.parametrize("model", [ZOH, EULER], ids=["zoh", "euler"])
def test_from_the_airframe_limits_a_plan_exists(model: PointMassModel) -> None:
    """Start velocities at the airframe's limits, off the polygon's faces: the drag alone brakes (u = 0)."""
    rng = np.random.default_rng(50)
    for th in np.linspace(0, 2 * np.pi, 7):
        p = _problem(rng, model)
        for vz in (DEFAULT_ENVELOPE.v_max_up, -DEFAULT_ENVELOPE.v_max_down):
            s0 = p.agent_state.copy()
            s0[3:6] = [20.0 * np.cos(th), 20.0 * np.sin(th), vz]
            res = solve_p3(dataclasses.replace(p, agent_state=s0))
            assert res.status == "optimal", res.message
            assert max(_breaches(model, s0, res.controls, DEFAULT_ENVELOPE).values()) <= TOL


def test_the_oracle_flags_a_plan_beyond_the_envelope() -> None:
    rng = np.random.default_rng(20)
    for _ in range(10):
        problem = _problem(rng, ZOH, envelope=None)
        res = solve_p3(problem)
        b = _breaches(ZOH, problem.agent_state, res.controls, DEFAULT_ENVELOPE)
        if b["v_h"] > 0.1 and b["a"] > 0.1:
            break
    else:
        pytest.fail("no paper plan beyond the airframe in 10 instances")
    out = verify.check_envelope(ZOH, problem.agent_state, res.velocities, res.controls, DEFAULT_ENVELOPE)
    assert any("horizontal speed" in m for m in out) and any("acceleration" in m for m in out), out
    # a plan within it passes; a vertical breach alone is named
    ok = solve_p3(dataclasses.replace(problem, envelope=DEFAULT_ENVELOPE))
    assert verify.check_envelope(ZOH, problem.agent_state, ok.velocities, ok.controls, DEFAULT_ENVELOPE) == []
    s0 = np.zeros(6)
    controls = np.tile([0.0, 0.0, 3.25 * 4.0], (3, 1))  # 4 m/s² up: climbs past 5 m/s by step 2
    states = ZOH.rollout(s0, controls)
    out = verify.check_envelope(ZOH, s0, states[:, 3:6], controls, DEFAULT_ENVELOPE)
    assert len(out) == 1 and "vertical speed" in out[0], out


def test_the_envelope_rows_are_inscribed() -> None:
    """Every corner of the speed polygon and of the acceleration prism lies within the airframe's limits."""
    for sides in (8, 16):
        env = dataclasses.replace(DEFAULT_ENVELOPE, sides=sides)
        N, lo, hi = env.acceleration_rows()
        th = 2 * np.pi * (np.arange(sides) + 0.5) / sides  # corners between face normals
        r = env.a_max_h / math.cos(math.pi / sides)
        for z in (-env.a_max_z, env.a_max_z):
            corners = np.column_stack([r * np.cos(th), r * np.sin(th), np.full(sides, z)])
            assert np.all(corners @ N.T <= hi + 1e-9) and np.all(corners @ N.T >= lo - 1e-9)  # on the polytope
            assert np.allclose(np.linalg.norm(corners, axis=1), env.a_max)  # and on the sphere
        N, lo, hi = env.velocity_rows()
        assert hi[-1] == env.v_max_up and lo[-1] == -env.v_max_down
        assert np.allclose(hi[:-1], env.v_max_h * math.cos(math.pi / sides))


def test_the_mission_threads_the_airframe_into_the_plans_and_the_vehicles(tmp_path: Path) -> None:
    from companion.frames import GeodeticOrigin
    from sim_bridge.bridge import build_vehicles
    from sim_bridge.scenario import load_scenario

    f = tmp_path / "m.toml"
    f.write_text(BASE + "[agent_vehicle]\nv_max_m_s = 15.0\nu_max_n = 20.0\n[airframe]\nv_max_m_s = 18.0\nv_max_up_m_s = 4.0\nv_max_down_m_s = 2.0\nenvelope_sides = 8\n")
    m = load_mission(f)
    assert m.planner_settings().envelope == Envelope(18.0, 4.0, 2.0, 8.0, 8, DEFAULT_ENVELOPE.a_z_share)
    f.write_text(BASE + "[agent_vehicle]\nv_max_m_s = 15.0\nu_max_n = 20.0\n[airframe]\nenvelope_in_plans = false\n")
    assert load_mission(f).planner_settings().envelope is None
    smoke = Path(__file__).parents[2] / "config" / "scenarios" / "bridge_smoke.toml"
    text = smoke.read_text()
    s = tmp_path / "s.toml"
    s.write_text(text + "\n[airframe]\nv_max_up_m_s = 4.0\nv_max_down_m_s = 2.5\n" if "[airframe]" not in text else text)
    sc = load_scenario(s)
    for v in build_vehicles(sc, GeodeticOrigin(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m), 0.0):
        cfg = v.vehicle.config
        assert (cfg.v_max_h_m_s, cfg.v_max_up_m_s, cfg.v_max_down_m_s, cfg.a_max_m_s2) == \
            (sc.airframe.v_max_m_s, sc.airframe.v_max_up_m_s, sc.airframe.v_max_down_m_s, sc.airframe.a_max_m_s2)


def test_the_default_airframe_is_the_emulated_vehicles() -> None:
    from companion import defaults as D
    from sim_bridge.vehicle import Flavour, VehicleConfig

    cfg = VehicleConfig(Flavour.PX4)
    assert (D.AIRFRAME_V_MAX_M_S, D.AIRFRAME_V_MAX_UP_M_S, D.AIRFRAME_V_MAX_DOWN_M_S, D.AIRFRAME_A_MAX_M_S2) == \
        (cfg.v_max_h_m_s, cfg.v_max_up_m_s, cfg.v_max_down_m_s, cfg.a_max_m_s2)


@pytest.mark.parametrize("airframe, key", [
    ("envelope_sides = 12\n", "airframe.envelope_sides"),
    ("envelope_a_z_share = 1.5\n", "airframe.envelope_a_z_share"),
    ("v_max_up_m_s = 0\n", "airframe.v_max_up_m_s"),
    # the drag at 5 m/s climb (1.12 m/s²) beyond the prism's 0.4 m/s² vertical half-height
    ("envelope_a_z_share = 0.05\n", "airframe.v_max_up_m_s: the drag at 5.0 m/s decelerates at 1.12 m/s²"),
    # the drag at 20 m/s (4.46 m/s²) beyond the prism's sides from a_max 4.5 m/s²
    ("a_max_m_s2 = 4.5\n", "airframe.v_max_m_s: the drag at 20.0 m/s decelerates at 4.46 m/s²"),
])
def test_config_refuses_an_envelope_no_plan_can_meet(tmp_path: Path, airframe: str, key: str) -> None:
    f = tmp_path / "m.toml"
    f.write_text(BASE + "[agent_vehicle]\nv_max_m_s = 15.0\nu_max_n = 10.0\n[airframe]\n" + airframe)
    with pytest.raises(ConfigError) as e:
        load_mission(f)
    assert key in str(e.value), str(e.value)
    if "drag" in key:  # the paper's boxes only: nothing to meet
        f.write_text(f.read_text() + "envelope_in_plans = false\n")
        load_mission(f)
