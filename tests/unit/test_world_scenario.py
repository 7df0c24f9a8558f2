"""World (target, radar, jamming) and scenario loading, without sockets."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.cli.main import main
from companion.core.models import PointMassModel
from sim_bridge.bridge import fence_to_local
from sim_bridge.scenario import ScenarioError, load_scenario, parse_scenario
from sim_bridge.world import Target, TargetSpec, jamming_and_interference, radar_readings

SMOKE = Path(__file__).parent.parent.parent / "config" / "scenarios" / "bridge_smoke.toml"


def spec(**kw: object) -> TargetSpec:
    base: dict[str, object] = dict(initial_state=np.array([95.0, 95.0, 30.0, 3.0, 3.0, 0.0]),
                                   goal=np.array([286.0, 282.0, 30.0]), Q=np.diag([1, 1, 1, 0.5, 0.5, 0.5]),
                                   v_max=15.0, u_max=10.0, smoothing=0.01, horizon=5,
                                   model=PointMassModel(1.0, 0.2, 3.25))
    base.update(kw)
    return TargetSpec(**base)  # type: ignore[arg-type]


def test_target_flies_p1_toward_goal(rng: np.random.Generator) -> None:
    t = Target(spec(), rng)
    d0 = np.linalg.norm(t.state[:3] - t.spec.goal)
    for _ in range(5):
        t.advance(t.plan_control(t.state), jammed=False)
    assert np.linalg.norm(t.state[:3] - t.spec.goal) < d0 - 30  # closes in at up to 15 m/s
    assert t.p1_failures == 0


def test_process_noise_statistics() -> None:
    # zero control, no drag effect on position noise: one step's position spread matches Q
    rng = np.random.default_rng(0)
    ends = []
    for _ in range(400):
        t = Target(spec(planner="none"), rng)
        t.advance(np.zeros(3), jammed=False)
        ends.append(t.state[:3])
    mean_expected = spec().model.step(spec().initial_state, np.zeros(3))[:3]
    ends_a = np.array(ends)
    assert np.allclose(ends_a.mean(axis=0), mean_expected, atol=0.2)
    assert np.allclose(ends_a.var(axis=0), 1.0, atol=0.25)


def test_failsafe_lands_after_k_jammed_seconds(rng: np.random.Generator) -> None:
    t = Target(spec(failsafe_jammed_s=3.0, planner="none"), rng)
    for k in range(2):
        t.advance(np.zeros(3), jammed=True)
    assert not t.landed
    t.advance(np.zeros(3), jammed=False)  # the count restarts when jamming stops
    for k in range(3):
        t.advance(np.zeros(3), jammed=True)
    assert t.landed
    for _ in range(30):
        t.advance(np.zeros(3), jammed=False)
    assert t.state[2] == 0.0 and np.allclose(t.state[3:], 0.0)


def test_jamming_interference_and_radar(rng: np.random.Generator) -> None:
    pos = {1: np.array([0.0, 0.0, 30.0]), 2: np.array([15.0, 0.0, 30.0]), 3: np.array([100.0, 0.0, 30.0]),
           4: np.array([5.0, 0.0, 30.0])}
    air = {1: True, 2: True, 3: True, 4: False}
    jam, pairs = jamming_and_interference(np.array([10.0, 0.0, 30.0]), pos, air, 20.0)
    assert jam == (1, 2) and pairs == ((1, 2), (2, 1))  # agent 4 is on the ground: silent
    rngs = {i: np.random.default_rng(i) for i in pos}
    readings = {r.agent_id: r for r in radar_readings(np.array([10.0, 0.0, 30.0]), pos, 20.0,
                                                      np.diag([1e-6, 1e-6, 1e-6]), rngs)}
    assert readings[3].measurement is None
    assert readings[1].measurement is not None and np.allclose(readings[1].measurement, [10.0, 0.0, np.pi / 2],
                                                                atol=0.01)


def test_fence_to_local() -> None:
    f = fence_to_local((0.0, 0.0, 0.0), (300.0, 200.0, 100.0), np.array([100.0, 50.0, 0.0]), "hold")
    assert f.min_ned == (-50.0, -100.0, -100.0) and f.max_ned == (150.0, 200.0, 0.0)
    assert f.inside(np.array([0.0, 0.0, -10.0])) and not f.inside(np.array([0.0, 0.0, -101.0]))


def test_scenario_loads_and_bad_values_name_their_key(tmp_path: Path) -> None:
    import tomllib

    sc = load_scenario(SMOKE)
    assert sc.mission == "bridge_smoke" and [a.id for a in sc.agents] == [1, 2, 3]
    assert sc.duration_s == 30.0 and sc.target_spec().failsafe_jammed_s == 10.0
    assert sc.target.mu0 == [95.0, 95.0, 30.0, 3.0, 3.0, 0.0] and sc.airframe.v_max_m_s == 20.0
    assert [a.airborne for a in sc.agents] == [False] * 3 and sc.agents[2].flavour == "ardupilot"
    spec = sc.target_spec()  # the simulated target flies the mission's target model with the drones' solver
    assert spec.solver == "bnb" and spec.v_max == 15.0 and spec.model.mass == 3.25 and spec.horizon == 5
    # the same file is a valid mission file for the companions, and the scenario's mission part is that mission
    from companion.mission import load_mission

    assert load_mission(SMOKE) == sc.mission_in()
    raw = tomllib.loads(SMOKE.read_text())
    for mutate, key in [(lambda d: d["agents"][1].update(flavour="inav"), "agents.1.flavour"),
                        (lambda d: d["agents"][1].update(position_m=[900.0, 0.0]), "agents.1.position_m"),
                        (lambda d: d["radar"].update(range_m=-1), "radar.range_m"),
                        (lambda d: d["target"].update(goal_m=[1, 2]), "target.goal_m"),
                        (lambda d: d.update(colour="red"), "colour"),
                        (lambda d: d["origin"].update(lat_deg=95), "origin.lat_deg"),
                        (lambda d: d["bridge"]["mavlink"].update(gcs_port=70000), "bridge.mavlink.gcs_port"),
                        (lambda d: d["bridge"].update(geofence_action="explode"), "bridge.geofence_action"),
                        (lambda d: d["bridge"].update(target_solver="cplex"), "bridge.target_solver"),
                        (lambda d: d["target"].update(mu0=[float("nan")] * 6), "target.mu0")]:
        d = tomllib.loads(SMOKE.read_text())
        mutate(d)
        with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
            parse_scenario(d)
    d = dict(raw)
    d["agents"] = [raw["agents"][0], raw["agents"][0]]
    with pytest.raises(ScenarioError, match="ids must be 1..N"):
        parse_scenario(d)
    d = tomllib.loads(SMOKE.read_text())
    d["agents"][1]["sysid"] = 1
    with pytest.raises(ScenarioError, match="sysids must be unique"):
        parse_scenario(d)
    d = tomllib.loads(SMOKE.read_text())
    d["target"].pop("goal_m")
    with pytest.raises(ScenarioError, match="goal_m"):
        parse_scenario(d)
    bad = tmp_path / "bad.toml"
    bad.write_text("mission = 'x'\n[origin\n")
    with pytest.raises(ScenarioError):
        load_scenario(bad)


def test_the_bridge_flies_every_shipped_scenario_as_written() -> None:
    """The vehicles the bridge builds from each shipped file: the file's agents, flavours and start states."""
    from companion.frames import GeodeticOrigin
    from sim_bridge.bridge import build_vehicles
    from sim_bridge.vehicle import Flavour

    for path in sorted((SMOKE.parent).glob("*.toml")):
        sc = load_scenario(path)
        vs = build_vehicles(sc, GeodeticOrigin(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m), 0.0)
        assert [v.agent_id for v in vs] == [a.id for a in sc.agents], path.name
        for v, a in zip(vs, sc.agents):
            assert v.vehicle.config.flavour is Flavour(a.flavour)
            assert v.vehicle.config.v_max_h_m_s == sc.airframe.v_max_m_s


def test_cli_bad_scenario_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "s.toml"
    bad.write_text(SMOKE.read_text().replace('flavour = "ardupilot"', 'flavour = "inav"'))
    assert main(["bridge", str(bad)]) == 2
    assert "agents.2.flavour" in capsys.readouterr().err
