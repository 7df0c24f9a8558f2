"""Sweeps: a tiny one on the local Dask cluster (table, plot, resume after an interruption); --set, grids and
resume checks validated before any trial runs."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim_bridge.experiment.sweep import load_sweep, run_sweep, write_tables

pytestmark = pytest.mark.slow

SWEEP = Path(__file__).resolve().parent / "data" / "short_sweep.toml"


def test_sweep_runs_aggregates_and_resumes(tmp_path: Path) -> None:
    sweep = load_sweep(SWEEP)
    seen: list[tuple[int, int]] = []
    table = run_sweep(sweep, tmp_path, workers=2, progress=lambda d, t: seen.append((d, t)))
    assert [r["config"] for r in table] == ["a", "b"] and all(r["trials"] == 2 for r in table)
    assert seen[0] == (0, 4) and seen[-1] == (4, 4)
    for r in table:
        trials = [json.loads((tmp_path / "trials" / r["config"] / f"{k:03d}.json").read_text()) for k in range(2)]
        mean = sum(t["mean_detections_per_step"] for t in trials) / 2
        assert abs(r["detections_mean"] - mean) < 1e-12
    assert (tmp_path / "table.csv").read_text().splitlines()[0].startswith("config,agents,w1,w2,trials")
    assert (tmp_path / "ci_sweep.png").stat().st_size > 1000
    # "interrupt": lose one trial; the rerun computes only that one and leaves the others untouched
    kept = tmp_path / "trials" / "a" / "000.json"
    mtime = kept.stat().st_mtime_ns
    (tmp_path / "trials" / "b" / "001.json").unlink()
    partial = write_tables(sweep, tmp_path, 2, figures=False)  # only finished trials count
    assert [r["trials"] for r in partial] == [2, 1]
    seen.clear()
    again = run_sweep(sweep, tmp_path, workers=1, progress=lambda d, t: seen.append((d, t)), figures=False)
    assert seen[0] == (3, 4) and seen[-1] == (4, 4)
    assert kept.stat().st_mtime_ns == mtime
    def untimed(rows: list[dict[str, object]]) -> list[dict[str, object]]:
        return [{k: v for k, v in r.items() if k != "solve_ms_median"} for r in rows]

    assert untimed(again) == untimed(table)  # same seeds, same trial results


# --- overrides, grids and resume checks: validated before any trial runs (no cluster needed) ------------------

import numpy as np  # noqa: E402

from companion.cli.main import main  # noqa: E402
from sim_bridge.experiment.scenario import ScenarioError  # noqa: E402
from sim_bridge.experiment.sweep import parse_grid_option, pending_trials, trial_scenario  # noqa: E402


@pytest.mark.parametrize("bad, key", [("planner.weights.w4=1", "planner.weights.w4"), ("backend=nonexistent", "backend"),
                                      ("planner.backend=nonexistent", "planner.backend"),
                                      ("estimation.particles=-3", "estimation.particles"), ("agents=[]", "agents")])
def test_sweep_bad_set_exits_2_naming_the_key_before_any_trial(bad: str, key: str, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "sweep", str(SWEEP), "--out", str(tmp_path), "--set", bad]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert not list(tmp_path.rglob("*.json"))


def test_sweep_set_reaches_every_trial() -> None:
    sweep = load_sweep(SWEEP).with_overrides(["estimation.particles=123", "radar.range_m=17.5"])
    for p in sweep.points:
        for k in range(sweep.spec.trials):
            sc = trial_scenario(sweep, p, k)
            assert sc.estimation.particles == 123 and sc.radar.range_m == 17.5
    with pytest.raises(ScenarioError, match="planner.weights.w1"):
        load_sweep(SWEEP).with_overrides(["planner.weights.w1=3"])  # the configurations set it


def test_grid_is_the_product_with_common_random_numbers(tmp_path: Path) -> None:
    text = SWEEP.read_text(encoding="utf-8").replace('base_scenario = "short_scenario.toml"',
                                                     f'base_scenario = "{SWEEP.parent / "short_scenario.toml"}"')
    p = tmp_path / "grid.toml"
    p.write_text(text + '\n[grid]\nagents = [1, 3]\nradar.range_m = [15.0, 20.0]\n"planner.weights.w3" = [0.5]\n',
                 encoding="utf-8")
    sweep = load_sweep(p)
    assert sweep.grid == {"agents": [1, 3], "radar.range_m": [15.0, 20.0], "planner.weights.w3": [0.5]}
    assert len(sweep.points) == 2 * 4 and len({q.name for q in sweep.points}) == 8
    # the CLI's --grid gives the same table, and replaces a key of the file's
    assert parse_grid_option(["agents=1,3", "radar.range_m=15.0,20.0", "planner.weights.w3=0.5"]) == sweep.grid
    assert len(sweep.with_grid({"agents": [2]}).points) == 2 * 2
    scenarios = [trial_scenario(sweep, q, 1) for q in sweep.points]
    for q, sc in zip(sweep.points, scenarios):
        assert len(sc.agents) == q.agents and sc.planner.weights.w3 == 0.5
        assert sc.radar.range_m == dict(q.grid_values)["radar.range_m"]
        assert sc.planner.weights.w1 == q.config.w1
    # common random numbers: one geometry per trial, agents nested (n agents = the first n of the larger team)
    assert len({tuple(sc.target.mu0) for sc in scenarios}) == 1
    big = next(sc for sc in scenarios if len(sc.agents) == 3)
    small = next(sc for sc in scenarios if len(sc.agents) == 1)
    assert np.allclose(small.agent_states(), big.agent_states()[:1])
    # a seed grid gives independent trials: another geometry for the same k
    seeds = load_sweep(SWEEP).with_grid({"seed": [1, 2]})
    assert trial_scenario(seeds, seeds.points[0], 0).target.mu0 != trial_scenario(seeds, seeds.points[1], 0).target.mu0
    rows = [{**q.columns(), "trials": 1} for q in sweep.points]
    assert {"w1", "w2", "radar.range_m", "planner.weights.w3"} <= set(rows[0]) and "agents" in rows[0]


@pytest.mark.parametrize("grid, key", [({"target.mu0": [[0, 0, 0, 0, 0, 0]]}, "target.mu0"),
                                       ({"planner.weights.w4": [1.0]}, "planner.weights.w4"),
                                       ({"radar.range_m": [-1.0]}, "radar.range_m"), ({"agents": [0]}, "agents"),
                                       ({"radar.range_m": []}, "radar.range_m")])
def test_bad_grid_names_its_key(grid: dict[str, list[object]], key: str) -> None:
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        load_sweep(SWEEP).with_grid(grid)


def test_resume_refuses_trials_of_another_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sweep = load_sweep(SWEEP)
    jobs, done = pending_trials(sweep, tmp_path, 2)
    assert done == 0 and len(jobs) == 4 and len({j.key for j in jobs}) == 4
    first = jobs[0]
    Path(first.path).write_text(json.dumps({"trial": {"id": first.trial_id, "scenario_sha256": first.sha256}}))
    assert pending_trials(sweep, tmp_path, 2)[1] == 1  # the same scenario: counted as done
    other = sweep.with_overrides(["estimation.particles=99"])
    assert {j.key for j in pending_trials(other, tmp_path / "x", 2)[0]}.isdisjoint({j.key for j in jobs})
    with pytest.raises(ScenarioError, match="another scenario"):
        pending_trials(other, tmp_path, 2)
    assert main(["experiment", "sweep", str(SWEEP), "--out", str(tmp_path), "--set", "estimation.particles=99"]) == 2
    assert "fresh --out" in capsys.readouterr().err


def test_sweep_options_refused_for_a_single_experiment(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = SWEEP.parent / "short_scenario.toml"
    assert main(["experiment", str(scenario), "--out", str(tmp_path), "--grid", "agents=1,2"]) == 2
    assert "--grid" in capsys.readouterr().err
    assert main(["experiment", "sweep", str(SWEEP), "--out", str(tmp_path), "--workers", "2",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2
