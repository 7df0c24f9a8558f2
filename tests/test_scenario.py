"""Scenario and sweep files: one format for every reader; the shipped ones load; a bad one fails naming its key."""
from __future__ import annotations

from pathlib import Path

import pytest

from companion.cli.main import main
from sim_bridge.experiment.scenario import ScenarioError, apply_overrides, load_scenario, read_toml
from sim_bridge.experiment.sweep import load_sweep, trial_scenario

ROOT = Path(__file__).resolve().parents[1]
FIG4 = ROOT / "config" / "scenarios" / "paper_fig4.toml"
SHIPPED = sorted((ROOT / "config" / "scenarios").glob("*.toml")) + [ROOT / "tests" / "data" / "short_scenario.toml"]


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_scenario_loads_under_every_reader(path: Path, tmp_path: Path) -> None:
    """experiment, sitl (and the files it writes), bridge and companion read the same file with one model."""
    from companion.mission import load_agent_config, load_mission
    from sim_bridge.scenario import load_scenario as load_bridge
    from sim_bridge.sitl.plan import prepare

    sc = load_bridge(path)
    assert load_mission(path) == sc.mission_in()  # the companion's view is the scenario's mission part
    if sc.duration_steps is not None:
        assert load_scenario(path) == sc  # trackjam experiment
    plan = prepare(path, tmp_path / "run")  # trackjam sitl
    flown = load_bridge(plan.bridge_file)  # what its bridge reads
    assert flown.mission_in().model_copy(update={"start_s": 0.0, "safety": sc.safety}) == \
        sc.mission_in().model_copy(update={"start_s": 0.0})  # the mission the companions fly is the file's
    assert [(a.id, a.flavour, a.position_m) for a in flown.agents] == [(a.id, a.flavour, a.position_m) for a in sc.agents]
    for aid, f in plan.agent_files.items():
        cfg, mission = load_agent_config(f)  # what each companion reads
        assert cfg.agent_id == aid and mission == flown.mission_in() and not cfg.insecure
        assert cfg.flavour == sc.agents[aid - 1].flavour


def test_the_harness_writes_its_files_by_dumping_the_model(tmp_path: Path) -> None:
    """Secure by default (per-run CA, certificates, signing key); `insecure` writes none; dump and load agree."""
    from sim_bridge.scenario import load_scenario as load_bridge
    from sim_bridge.sitl.plan import dump_model, prepare

    plan = prepare(FIG4, tmp_path / "run")
    assert plan.secure and plan.bridge_endpoint.startswith("tls/")
    assert (tmp_path / "run/certs/ca.pem").is_file() and (tmp_path / "run/certs/agent-3.key").stat().st_mode & 0o077 == 0
    assert Path(plan.sitl.signing_key_file).stat().st_mode & 0o077 == 0
    flown = load_bridge(plan.bridge_file)
    assert dump_model(flown) == plan.bridge_file.read_text()  # a fixed point: nothing is lost or renamed
    assert flown.bridge.mavlink.signing_key_file == plan.sitl.signing_key_file
    assert flown.bridge.zenoh.tls_dir == plan.sitl.tls_dir and flown.start_s == 6.0 and flown.duration_steps == 26
    assert flown.bridge.lockstep.wait_for_companions == 3
    plain = prepare(FIG4, tmp_path / "plain", insecure=True)
    assert not plain.secure and plain.bridge_endpoint.startswith("tcp/") and not (tmp_path / "plain/certs").exists()
    assert "insecure = true" in plain.agent_files[1].read_text()
    assert plan.security_line().startswith("security: Zenoh mTLS + ACL") and "MAVLink 2 signed" in plan.security_line()
    assert "INSECURE" in plain.security_line() and "INSECURE" not in plan.security_line()


@pytest.mark.parametrize("name", ["paper_fig4", "paper_fig5", "paper_fig7", "demo"])
def test_the_drones_solver_is_the_default(name: str) -> None:
    from companion import defaults

    sc = load_scenario(ROOT / "config" / "scenarios" / f"{name}.toml")
    assert sc.planner.backend == defaults.BACKEND == "bnb" and sc.bridge.target_solver == "bnb"
    assert sc.planner.qp_limit == defaults.QP_LIMIT and sc.planner_settings().backend == "bnb"


@pytest.mark.parametrize("name", ["paper_fig4", "paper_fig5", "paper_fig7"])
def test_paper_scenarios_load(name: str) -> None:
    sc = load_scenario(ROOT / "config" / "scenarios" / f"{name}.toml")
    assert len(sc.agents) == 3 and sc.planner.horizon == 5 and sc.estimation.particles == 1500
    assert sc.radar.range_m == 20.0 and sc.target.vehicle.v_max_m_s == 15.0 and sc.agent_vehicle.u_max_n == 25.0
    assert sc.target.failsafe_jammed_steps is None  # off in the paper scenarios


def test_fig5_differs_from_fig4_only_in_w2() -> None:
    a = load_scenario(FIG4).model_dump()
    b = load_scenario(ROOT / "config" / "scenarios" / "paper_fig5.toml").model_dump()
    assert b["planner"]["weights"]["w2"] == 0.0
    for d in (a, b):
        d.pop("mission"), d.pop("description"), d["planner"].pop("weights")
    assert a == b


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text, encoding="utf-8")
    return p


def _fig4_with(tmp_path: Path, old: str, new: str) -> Path:
    text = FIG4.read_text(encoding="utf-8")
    assert old in text
    return _write(tmp_path, text.replace(old, new, 1))


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("w2 = 1.0", "w2 = 1.0\nw4 = 1.0", "planner.weights.w4"),  # unknown key
        ("w1 = 1.0", "w1 = -1.0", "planner.weights.w1"),  # negative weight
        ("horizon = 5", "horizon = 0", "planner.horizon"),
        ("agent_goal = \"target_prediction\"", "agent_goal = \"goal\"", "planner.agent_goal"),
        ("seed = 4\n", "", "seed"),  # required key missing
        ("mu0 = [95.0, 95.0, 30.0, 3.0, 3.0, 0.0]", "mu0 = [95.0, 95.0, 30.0]", "target.mu0"),
        ("id = 3", "id = 5", "agents"),  # ids must be 1..N
        ("[planner]", "[planner]\nbackend = \"bnbb\"", "planner.backend: 'bnbb' is not one of"),
        ("[planner]", "[planner]\nbackend = \"gurobbi\"", "(did you mean 'gurobi'?)"),
        ("[planner]", "[planner]\nbacknd = \"bnb\"", "unknown key planner.backnd (did you mean planner.backend?)"),
        ("[planner]", "[planner]\ninterference_polytope = \"sphere\"", "planner.interference_polytope"),
        ("id = 3", "id = 3\nflavour = \"inav\"", "agents.2.flavour"),
        ("[planner]", "[sitl]\nflavours = [\"px4\"]\n\n[planner]", "unknown key sitl.flavours"),
        ("[planner]", "[bridge]\ntarget_solver = \"cplex\"\n\n[planner]", "bridge.target_solver"),
        ("duration_steps = 20\n", "", "duration_steps: required"),
        ("goal_m = [250.0, 250.0, 30.0]", "goal_m = [250.0, 250.0, nan]", "target.goal_m"),
        ("[planner]", "[radar]\nrange_m = -20.0\n\n[planner]", "radar.range_m"),
        ("[planner]", "[[obstacles]]\nmin = [0.0, 0.0, 0.0]\nmax = [10.0, -1.0, 5.0]\n\n[planner]", "obstacles.0"),
    ],
)
def test_bad_scenario_names_its_key(tmp_path: Path, old: str, new: str, key: str) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario(_fig4_with(tmp_path, old, new))
    assert key in str(err.value)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "seed = = 3"))
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")


def test_cli_bad_scenario_exits_2_and_runs_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = _fig4_with(tmp_path, "w2 = 1.0", "w2 = 1.0\nw4 = 1.0")
    out = tmp_path / "out"
    assert main(["experiment", str(bad), "--out", str(out)]) == 2
    assert "planner.weights.w4" in capsys.readouterr().err
    assert not out.exists()
    assert main(["experiment", str(FIG4), "--out", str(out), "--set", "planner.wieghts.w2=0"]) == 2
    assert "unknown key planner.wieghts (did you mean planner.weights?)" in capsys.readouterr().err
    assert main(["experiment", str(FIG4), "--out", str(out), "--set", "planner.backend=gurobbi"]) == 2
    err = capsys.readouterr().err
    assert "planner.backend: 'gurobbi' is not one of 'bnb', 'scip', 'gurobi' (did you mean 'gurobi'?)" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_overrides() -> None:
    raw = apply_overrides(read_toml(FIG4), ["planner.weights.w2=0.0", "planner.agent_goal=target_goal"])
    assert raw["planner"]["weights"]["w2"] == 0.0 and raw["planner"]["agent_goal"] == "target_goal"  # type: ignore[index]
    with pytest.raises(ScenarioError):
        apply_overrides(read_toml(FIG4), ["seed"])


@pytest.mark.parametrize("name", ["paper_fig6", "paper_fig8"])
def test_paper_sweeps_load_and_sample(name: str) -> None:
    sweep = load_sweep(ROOT / "config" / "sweeps" / f"{name}.toml")
    assert sweep.spec.trials == 50
    radius = sweep.spec.sampling.agent_radius_m
    for c in sweep.spec.configs[:2]:
        for k in range(3):
            sc = trial_scenario(sweep, c, k)
            start, goal = sc.target.mu0[0:3], sc.target.goal_m
            assert sum((a - b) ** 2 for a, b in zip(start, goal)) ** 0.5 >= 100.0
            for a in sc.agents:
                assert sum((p - q) ** 2 for p, q in zip(a.position_m, start)) ** 0.5 <= radius
            assert sc.planner.weights.w1 == c.w1 and sc.planner.weights.w2 == c.w2 and len(sc.agents) == c.agents
    # common random numbers: trial k has the same geometry under every weighting
    c0, c1 = sweep.spec.configs[0], sweep.spec.configs[1]
    assert trial_scenario(sweep, c0, 1).target.mu0 == trial_scenario(sweep, c1, 1).target.mu0


def test_bad_sweep_names_its_key(tmp_path: Path) -> None:
    text = (ROOT / "config" / "sweeps" / "paper_fig6.toml").read_text(encoding="utf-8")
    p = tmp_path / "sw.toml"
    p.write_text(text.replace("agent_radius_m = 25.0", "agent_radius = 25.0").replace(
        "../scenarios/paper_fig4.toml", str(FIG4)), encoding="utf-8")
    with pytest.raises(ScenarioError, match="sampling.agent_radius"):
        load_sweep(p)


def test_the_configuration_reference_is_generated_from_the_models() -> None:
    """docs/configuration.md equals `python docs/gen_config_reference.py` output: the page cannot drift."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_config_reference", ROOT / "docs" / "gen_config_reference.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    page = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    assert page == gen.generate(), "docs/configuration.md is out of date: run python docs/gen_config_reference.py"
    for key in ("`planner.backend`", "`agents.position_m`", "`sitl.insecure`", "`insecure`", "`airframe.v_max_m_s`"):
        assert key in page
