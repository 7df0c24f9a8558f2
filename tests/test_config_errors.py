"""Every invalid config value fails at load with a message naming its key (issue 7, "Bad input").

One table over the files a user writes: the agent config, the mission file and the one scenario
format, read by the bridge and by `trackjam sitl`. Each row breaks one key of a valid file.
Then hostile configs (issue 16): limits against each other and the airframe, insecure field
configs, loose key files — each refused naming its key, and on the command line with exit 2.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

import subprocess
import sys

from companion.mission import ConfigError, load_agent_config, load_mission
from companion.signing import write_signing_key
from companion.zenoh_security import generate_team_certs
from sim_bridge.scenario import ScenarioError, load_scenario
from sim_bridge.sitl.plan import ScenarioFileError, dump_toml
from sim_bridge.sitl.plan import load as load_sitl

ROOT = Path(__file__).resolve().parents[1]
MISSION = {"mission": "m", "target": {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [250.0, 250.0, 30.0]}}
AGENT = {"agent_id": 1, "mission_file": "mission.toml", "signing_key_file": "KEY",
         "zenoh": {"listen": ["tls/127.0.0.1:7448"], "connect": ["tls/127.0.0.1:7447"], "tls_dir": "CERTS"}}

CASES: list[tuple[str, str, Any]] = [
    # agent config
    ("agent", "agent_id", 0), ("agent", "agent_id", 256), ("agent", "agent_id", "one"),
    ("agent", "flavour", "inav"), ("agent", "clock", "gps"), ("agent", "system_id", 0),
    ("agent", "setpoint_rate_hz", 5.0), ("agent", "status_rate_hz", 1000.0), ("agent", "per_solve_budget_s", -1.0),
    ("agent", "peer_wait_s", 0.0), ("agent", "seed", -3), ("agent", "autostart", "maybe"),
    ("agent", "zenoh.mode", "router"), ("agent", "zenoh.listen", "tcp/127.0.0.1:1"), ("agent", "radar_source", "lidar"),
    ("agent", "signing_key_file", "/nonexistent/key"), ("agent", "mission_fil", "x.toml"),
    ("agent", "zenoh.tls_dir", "/nonexistent/certs"), ("agent", "insecure", "yes"),
    # mission file
    ("mission", "mission", "bad name!"), ("mission", "dt_s", 0.0), ("mission", "dt_s", math.inf),
    ("mission", "start_s", -1.0), ("mission", "origin.lat_deg", 91.0), ("mission", "origin.lon_deg", -181.0),
    ("mission", "area.max", [0.0, 0.0, 0.0]),  # a cross-field check: the message names the table ("area: ...")
    ("mission", "area.min", [0.0, 0.0]),
    ("mission", "agent_vehicle.v_max_m_s", 0.0), ("mission", "agent_vehicle.eta", 1.0),
    ("mission", "target.mu0", [1.0, 2.0]), ("mission", "target.P0_diag", [1.0, 1.0, 1.0, 1.0, 1.0, -1.0]),
    ("mission", "target.Q_diag", [0.0] * 6), ("mission", "target.failsafe_jammed_steps", 0),
    ("mission", "radar.range_m", -20.0), ("mission", "radar.Sigma_diag", [0.5, 0.1]),
    ("mission", "planner.horizon", 1), ("mission", "planner.horizon", 50), ("mission", "planner.time_limit_s", 0.0),
    ("mission", "planner.qp_limit", -1),
    ("mission", "planner.mip_gap", 1.0), ("mission", "planner.agent_goal", "moon"),
    ("mission", "planner.weights.w1", -1.0), ("mission", "planner.weights.w4", 1.0),
    ("mission", "estimation.particles", 5), ("mission", "estimation.target_model", "magic"),
    ("mission", "safety.min_altitude_m", -5.0), ("mission", "safety.fault_action", "explode"),
    ("mission", "safety.heartbeat_timeout_s", 0.0), ("mission", "safety.lookahead_s", math.nan),
    ("mission", "obstacles", [{"min": [0.0, 0.0, 0.0], "max": [0.0, 1.0, 1.0]}]),
    # bridge scenario (mission keys + simulation keys)
    ("bridge", "seed", -1), ("bridge", "duration_steps", 0), ("bridge", "bridge.geofence_action", "explode"),
    ("bridge", "bridge.radar_rate_hz", 0.0), ("bridge", "bridge.mavlink.api_port_base", 70000),
    ("bridge", "bridge.mavlink.signing_key_hex", "abc"), ("bridge", "bridge.mavlink.signing_key_file", "/nonexistent"),
    ("bridge", "bridge.lockstep.deadline_s", 0.0), ("bridge", "bridge.vehicle.tau_s", -0.3),
    ("bridge", "bridge.vehicle.link_loss_action", "panic"), ("bridge", "bridge.target_mip_gap", 2.0),
    ("bridge", "bridge.zenoh.listen", 7447),
    # SITL / experiment scenario
    ("sitl", "duration_steps", 0), ("sitl", "seed", "x"), ("sitl", "sitl.warmup_s", 500.0),
    ("sitl", "sitl.flavours", ["px4", "betaflight", "px4"]), ("sitl", "sitl.mavlink_port_base", 80),
    ("sitl", "sitl.zenoh_port_base", 70000), ("sitl", "sitl.lockstep_deadline_s", 0.0),
    ("sitl", "sitl.max_speedup", -1.0),
    ("sitl", "safety.fence_margin_m", -2.0), ("sitl", "planner.horizon", 0), ("sitl", "target.goal_m", [1.0]),
    ("sitl", "sitl.unknown", 1),
]


def _set(d: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = tomllib.loads(dump_toml(d))
    cur = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def _write(path: Path, d: dict[str, Any]) -> Path:
    path.write_text(dump_toml(d))
    return path


def _secure_agent(tmp: Path) -> dict[str, Any]:
    """AGENT with a real team certificate directory and signing key (0600) in `tmp`."""
    certs, key = tmp / "certs", tmp / "mavlink.key"
    if not (certs / "ca.pem").is_file():
        generate_team_certs(certs, 1, days=1)
    if not key.is_file():
        write_signing_key(key)
    return {**AGENT, "signing_key_file": str(key), "zenoh": {**AGENT["zenoh"], "tls_dir": str(certs)}}


def _load(kind: str, tmp: Path, key: str, value: Any) -> None:
    if kind == "agent":
        _write(tmp / "mission.toml", MISSION)
        load_agent_config(_write(tmp / "agent.toml", _set(_secure_agent(tmp), key, value)))
    elif kind == "mission":
        load_mission(_write(tmp / "mission.toml", _set(MISSION, key, value)))
    elif kind == "bridge":
        base = tomllib.loads((ROOT / "config/scenarios/bridge_smoke.toml").read_text())
        load_scenario(_write(tmp / "s.toml", _set(base, key, value)))
    else:
        base = tomllib.loads((ROOT / "tests/data/short_scenario.toml").read_text())
        load_sitl(_write(tmp / "s.toml", _set(base, key, value)))


@pytest.mark.parametrize("kind,key,value", CASES, ids=[f"{k}:{key}={v!r}"[:60] for k, key, v in CASES])
def test_invalid_value_fails_at_load_naming_its_key(tmp_path: Path, kind: str, key: str, value: Any) -> None:
    with pytest.raises((ConfigError, ScenarioError, ScenarioFileError)) as err:
        _load(kind, tmp_path, key, value)
    assert _named(key, str(err.value)), str(err.value)


def _named(key: str, message: str) -> bool:
    """The key is named; a cross-field check (max > min) names its table."""
    return key in message or (key == "area.max" and ": area: " in message)


def test_the_base_files_load(tmp_path: Path) -> None:
    """The table's rows fail because of the broken key, not because the base is bad."""
    for kind in ("agent", "mission", "bridge", "sitl"):
        _load(kind, tmp_path, "description" if kind in ("bridge", "sitl") else "seed" if kind == "agent" else "dt_s",
              "ok" if kind in ("bridge", "sitl") else 1 if kind == "agent" else 1.0)


def test_config_errors_figure(tmp_path: Path) -> None:
    named = 0
    for kind, key, value in CASES:
        try:
            _load(kind, tmp_path, key, value)
        except (ConfigError, ScenarioError, ScenarioFileError) as exc:
            named += _named(key, str(exc))
    print(f"\nFIGURE config: {len(CASES)} invalid values over 4 config kinds, {named} refused at load naming the key")
    assert named == len(CASES)


# ------------------------------------------------------------------ enumerations and near misses

@pytest.mark.parametrize("kind,key,value,hint", [
    ("mission", "planner.backend", "bnbb", "'bnb'"), ("mission", "planner.backend", "gurobbi", "'gurobi'"),
    ("mission", "planner.agent_goal", "target_goals", "'target_goal'"),
    ("mission", "planner.interference_polytope", "circumscribd", "'circumscribed'"),
    ("mission", "estimation.target_model", "zero-input", "'zero_input'"),
    ("mission", "safety.fault_action", "retrun", "'return'"),
    ("agent", "flavour", "ardupliot", "'ardupilot'"), ("agent", "clock", "wal", "'wall'"),
    ("agent", "radar_source", "simm", "'sim'"),
    ("bridge", "bridge.target_solver", "scipp", "'scip'"), ("bridge", "bridge.geofence_action", "hodl", "'hold'"),
    ("mission", "planner.backnd", "bnb", "planner.backend"), ("mission", "planner.weights.w22", 1.0, "planner.weights.w2"),
    ("bridge", "bridge.lockstep.dealine_s", 1.0, "bridge.lockstep.deadline_s"),
    ("sitl", "sitl.warmup", 1.0, "sitl.warmup_s"), ("agent", "zenoh.tlsdir", "x", "zenoh.tls_dir"),
])
def test_a_near_miss_gets_a_did_you_mean(tmp_path: Path, kind: str, key: str, value: Any, hint: str) -> None:
    with pytest.raises(ConfigError) as err:
        _load(kind, tmp_path, key, value)
    msg = str(err.value)
    assert key in msg and f"(did you mean {hint}?)" in msg and "\n" not in msg, msg


def test_agents_are_validated_per_entry(tmp_path: Path) -> None:
    base = tomllib.loads((ROOT / "config/scenarios/bridge_smoke.toml").read_text())
    base["agents"][2]["flavour"] = "ardupilott"
    with pytest.raises(ConfigError, match=r"agents\.2\.flavour: 'ardupilott' is not one of .*did you mean 'ardupilot'"):
        load_scenario(_write(tmp_path / "s.toml", base))
    base["agents"][2] = {"id": 3, "position_m": [1.0, 1.0, 0.0], "flavor": "px4"}
    with pytest.raises(ConfigError, match=r"unknown key agents\.2\.flavor \(did you mean agents\.2\.flavour\?\)"):
        load_scenario(_write(tmp_path / "s.toml", base))


# ------------------------------------------------------------------ hostile configs (issue 16)

HOSTILE_MISSION: list[tuple[str, Any, str]] = [
    ("agent_vehicle", {"v_max_m_s": 1000.0, "u_max_n": 25.0}, "agent_vehicle.v_max_m_s"),  # airframe: 20 m/s
    ("agent_vehicle", {"v_max_m_s": 20.0, "u_max_n": 1000.0}, "agent_vehicle.u_max_n"),  # 308 m/s² on 3.25 kg
    ("airframe.v_max_m_s", 1000.0, "airframe.v_max_m_s"),
    ("safety.min_altitude_m", 150.0, "safety.min_altitude_m"),  # the floor above the ceiling
    ("safety.takeoff_altitude_m", 99.5, "safety.takeoff_altitude_m"),  # above the ceiling (area top − margin)
    ("safety.fence_margin_m", 60.0, "safety.fence_margin_m"),  # wider than half the 100 m high area
    ("safety.estimate_max_age_s", 1e9, "safety.estimate_max_age_s"), ("safety.plan_max_age_s", 1e9, "safety.plan_max_age_s"),
    ("safety.peer_link_timeout_s", 1e9, "safety.peer_link_timeout_s"),
    ("safety.heartbeat_timeout_s", 1e9, "safety.heartbeat_timeout_s"), ("safety.hold_timeout_s", 1e9, "safety.hold_timeout_s"),
    ("safety.lookahead_s", 1e9, "safety.lookahead_s"), ("safety.plan_max_age_s", 0.1, "safety.plan_max_age_s"),
    ("planner.time_limit_s", 1e9, "planner.time_limit_s"), ("dt_s", 1e9, "dt_s"),
]


@pytest.mark.parametrize("key,value,named", HOSTILE_MISSION, ids=[f"{k}={v}" for k, v, _ in HOSTILE_MISSION])
def test_hostile_mission_limits_are_refused_naming_the_key(tmp_path: Path, key: str, value: Any, named: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_mission(_write(tmp_path / "mission.toml", _set(MISSION, key, value)))
    assert named in str(err.value), str(err.value)


def test_the_floor_and_the_margin_together_with_a_low_ceiling(tmp_path: Path) -> None:
    low = _set(_set(MISSION, "area.max", [300.0, 300.0, 6.0]), "safety.takeoff_altitude_m", 5.0)
    with pytest.raises(ConfigError, match="safety.min_altitude_m"):  # floor 5 m, ceiling 6 − 2 = 4 m
        load_mission(_write(tmp_path / "mission.toml", low))
    ok = _set(_set(low, "safety.min_altitude_m", 2.0), "safety.takeoff_altitude_m", 3.0)
    assert load_mission(_write(tmp_path / "mission.toml", ok)).safety.min_altitude_m == 2.0


def _agent_file(tmp: Path, d: dict[str, Any]) -> Path:
    _write(tmp / "mission.toml", MISSION)
    return _write(tmp / "agent.toml", d)


def test_the_field_config_refuses_to_start_insecure(tmp_path: Path) -> None:
    secure = _secure_agent(tmp_path)
    load_agent_config(_agent_file(tmp_path, secure))  # the secure base starts
    for drop, key in [("signing_key_file", "signing_key_file"), ("zenoh.tls_dir", "zenoh.tls_dir")]:
        d = tomllib.loads(dump_toml(secure))
        parts = drop.split(".")
        (d[parts[0]] if len(parts) == 2 else d).pop(parts[-1])
        with pytest.raises(ConfigError, match=f"{key}: required"):
            load_agent_config(_agent_file(tmp_path, d))
    plain = _set(secure, "zenoh.connect", ["tcp/10.42.0.2:7447"])
    with pytest.raises(ConfigError, match=r"zenoh: endpoints \['tcp/10.42.0.2:7447'\] are not tls/"):
        load_agent_config(_agent_file(tmp_path, plain))
    # said in so many words, it starts (and logs INSECURE)
    bare = {"agent_id": 1, "mission_file": "mission.toml", "insecure": True}
    cfg, _ = load_agent_config(_agent_file(tmp_path, bare))
    assert cfg.insecure


def test_key_files_readable_by_others_are_refused_at_start(tmp_path: Path) -> None:
    secure = _secure_agent(tmp_path)
    path = _agent_file(tmp_path, secure)
    key = Path(secure["signing_key_file"])
    key.chmod(0o644)
    with pytest.raises(ConfigError, match=r"signing_key_file: .* has mode 0644: group/other may read it"):
        load_agent_config(path)
    assert load_agent_config(path, check_key_permissions=False)[0].agent_id == 1  # the preflight reports it itself
    key.chmod(0o600)
    (tmp_path / "certs" / "agent-1.key").chmod(0o640)
    with pytest.raises(ConfigError, match=r"zenoh.tls_dir: .*agent-1.key has mode 0640"):
        load_agent_config(path)


def test_shipped_field_config_is_secure() -> None:
    import tomllib as t

    from companion.mission import AgentConfigIn, security_errors

    cfg = AgentConfigIn.model_validate(t.loads((ROOT / "deploy/etc/agent1.toml").read_text()))
    assert not cfg.insecure and security_errors(cfg) == []
    assert security_errors(cfg.model_copy(update={"signing_key_file": None})) != []


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli.main", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.slow  # seven CLI processes
def test_cli_refusals_are_one_line_exit_2_without_traceback(tmp_path: Path) -> None:
    hostile = _write(tmp_path / "mission.toml", _set(MISSION, "agent_vehicle", {"v_max_m_s": 1000.0, "u_max_n": 25.0}))
    agent = _write(tmp_path / "agent.toml", {"agent_id": 1, "mission_file": str(hostile), "insecure": True})
    insecure = _write(tmp_path / "agent2.toml", {"agent_id": 1, "mission_file": str(hostile)})
    fig4 = str(ROOT / "config/scenarios/paper_fig4.toml")
    typo = tmp_path / "typo.toml"
    typo.write_text((ROOT / "config/scenarios/paper_fig4.toml").read_text().replace("[planner]", '[planner]\nbackend = "bnbb"'))
    runs = [
        (_cli("companion", "--config", str(agent)), "agent_vehicle.v_max_m_s"),
        (_cli("companion", "--config", str(insecure)), "zenoh.tls_dir: required"),
        (_cli("experiment", fig4, "--out", str(tmp_path / "x"), "--set", "planner.backend=gurobbi"),
         "planner.backend: 'gurobbi' is not one of 'bnb', 'scip', 'gurobi' (did you mean 'gurobi'?)"),
        (_cli("experiment", fig4, "--out", str(tmp_path / "x"), "--set", "planner.backnd=bnb"),
         "unknown key planner.backnd (did you mean planner.backend?)"),
        (_cli("bridge", str(hostile)), "seed"),  # a mission file is not a scenario: no seed, no agents
        (_cli("sitl", str(typo), "--out", str(tmp_path / "x")), "(did you mean 'bnb'?)"),
        (_cli("bridge", str(typo)), "planner.backend: 'bnbb' is not one of"),
    ]
    for res, needle in runs:
        err = res.stderr.strip()
        assert res.returncode == 2, (res.returncode, err)
        assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x").exists()
