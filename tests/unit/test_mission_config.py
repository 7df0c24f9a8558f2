from pathlib import Path

import pytest

from companion.mission import ConfigError, load_agent_config, load_mission

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_agent_configs_load(caplog):
    for i in (1, 2, 3):
        cfg, mission = load_agent_config(ROOT / f"config/agents/agent{i}.toml")
        assert cfg.agent_id == i and cfg.autopilot_url == f"udpin:127.0.0.1:{14539 + i}"
        assert cfg.insecure and f"INSECURE: agent {i}" in caplog.text  # the hand-run demo says so
        assert mission.mission == "demo" and mission.planner.horizon == 5
        lim = mission.safety_limits()
        assert lim.v_max_m_s == 20.0 and lim.geofence_max_enu_m == (300.0, 300.0, 100.0)


def test_every_shipped_scenario_is_a_mission_file():
    for path in sorted((ROOT / "config/scenarios").glob("*.toml")):
        m = load_mission(path)
        assert (m.target.goal_m is not None or m.target.goal_candidates_m) and m.planner.backend == "bnb"
        assert m.safety_limits().v_max_m_s <= m.airframe.v_max_m_s


@pytest.mark.parametrize("text, key", [
    ("agent_id = 0\nmission_file = 'm.toml'\n", "agent_id"),
    ("agent_id = 1\n", "mission_file"),
    ("agent_id = 1\nmission_file = 'm.toml'\nsetpoint_rate_hz = 5\n", "setpoint_rate_hz"),
    ("agent_id = 1\nmission_file = 'm.toml'\nflavour = 'inav'\n", "flavour"),
    ("agent_id = 1\nmission_file = 'm.toml'\nbogus = 1\n", "bogus"),
    ("agent_id = 1\nmission_file = 'm.toml'\n[zenoh]\nlisten = 3\n", "zenoh.listen"),
    ("agent_id = 1\nmission_file = 'm.toml'\n", "zenoh.tls_dir: required"),  # secure unless told otherwise
    ("agent_id = 1\nmission_file = 'm.toml'\ninsecure = 'true'\n", "insecure"),  # a bool, not a word
])
def test_bad_agent_config_names_the_key(tmp_path, text, key):
    (tmp_path / "m.toml").write_text('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n')
    f = tmp_path / "a.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_agent_config(f)
    assert key in str(e.value) and str(f) in str(e.value)


@pytest.mark.parametrize("text, key", [
    ('mission = "m"\n', "target"),
    ('mission = "m/x"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n', "mission"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0]\ngoal_m = [1,1,1]\n', "target.mu0"),
    ('mission = "m"\ndt_s = -1\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n', "dt_s"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n[safety]\nfault_action = "explode"\n', "safety.fault_action"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n[area]\nmin = [0,0,0]\nmax = [10,-1,10]\n', "area"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,nan]\n', "target.goal_m"),
    ('mission = "m"\n[target\n', "not valid TOML"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n[planner]\nbackend = "bnbb"\n',
     "planner.backend: 'bnbb' is not one of 'bnb', 'scip', 'gurobi' (did you mean 'bnb'?)"),
    ('mission = "m"\n[target]\nmu0 = [0,0,0,0,0,0]\ngoal_m = [1,1,1]\n[airframe]\nv_max_m_s = 10.0\n',
     "agent_vehicle.v_max_m_s: 20.0 m/s exceeds the airframe's airframe.v_max_m_s 10.0 m/s"),
])
def test_bad_mission_names_the_key(tmp_path, text, key):
    f = tmp_path / "m.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_mission(f)
    assert key in str(e.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_mission(tmp_path / "nope.toml")


def test_the_backend_enumeration_is_the_solver_registry():
    from typing import get_args

    from companion.core.planning.backends import DEFAULT_BACKEND, available_backends
    from companion import defaults
    from companion.mission import Backend

    assert sorted(get_args(Backend)) == available_backends()
    assert DEFAULT_BACKEND == defaults.BACKEND == "bnb"
