"""Every invalid config value fails at load with a message naming its key (issue 7, "Bad input").

One table over the four files a user writes: the agent config, the mission file, the bridge
scenario and the SITL/experiment scenario. Each row breaks one key of a valid file.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from companion.mission import ConfigError, load_agent_config, load_mission
from sim_bridge.scenario import ScenarioError, load_scenario
from sim_bridge.sitl.plan import ScenarioFileError, dump_toml
from sim_bridge.sitl.plan import load as load_sitl

ROOT = Path(__file__).resolve().parents[1]
MISSION = {"mission": "m", "target": {"mu0": [95.0, 95.0, 30.0, 3.0, 3.0, 0.0], "goal_m": [250.0, 250.0, 30.0]}}
AGENT = {"agent_id": 1, "mission_file": "mission.toml"}

CASES: list[tuple[str, str, Any]] = [
    # agent config
    ("agent", "agent_id", 0), ("agent", "agent_id", 256), ("agent", "agent_id", "one"),
    ("agent", "flavour", "inav"), ("agent", "clock", "gps"), ("agent", "system_id", 0),
    ("agent", "setpoint_rate_hz", 5.0), ("agent", "status_rate_hz", 1000.0), ("agent", "per_solve_budget_s", -1.0),
    ("agent", "peer_wait_s", 0.0), ("agent", "seed", -3), ("agent", "autostart", "maybe"),
    ("agent", "zenoh.mode", "router"), ("agent", "zenoh.listen", "tcp/127.0.0.1:1"), ("agent", "radar_source", "lidar"),
    ("agent", "signing_key_file", "/nonexistent/key"), ("agent", "mission_fil", "x.toml"),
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


def _load(kind: str, tmp: Path, key: str, value: Any) -> None:
    if kind == "agent":
        _write(tmp / "mission.toml", MISSION)
        load_agent_config(_write(tmp / "agent.toml", _set(AGENT, key, value)))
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
