"""Monte-Carlo sweeps like the paper's Fig. 6 (weights) and Fig. 8 (team size), and any parameter grid.

A sweep file names a base scenario (all parameters not sampled), the number of
trials, a seed, the sampling rules, a list of configurations (agents, w1, w2) and
an optional `[grid]` of further parameters (`agents`, `seed`, or any dotted
scenario key such as `radar.range_m` or `planner.horizon`, each with a list of
values). The sweep's points are every configuration times every grid combination.
Trial k of a point draws the target start, the goal (at least
`min_goal_distance_m` away) and the agent positions (uniform in a sphere of
`agent_radius_m` around the target, nested: n agents are the first n) from the
seed sequence (point's seed, k), the same for every point of that seed (common
random numbers: points differ only in what they configure).

Trials run on a Dask cluster (`sim_bridge.experiment.executor`); the client
writes each result atomically to DIR/trials/<point>/<k>.json with the sha-256 of
the trial's scenario, so an interrupted sweep resumes where it stopped and a
directory of another sweep's trials is refused rather than mixed in.
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from sim_bridge.experiment.scenario import (
    NonNeg, Positive, ScenarioError, ScenarioIn, StrictModel, apply_overrides, load_scenario, read_toml,
    scenario_from_dict,
)
from companion.instances import format_validation_error

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]

#: scenario keys every trial sets itself (sampled geometry, identity): neither --set nor a grid may set them
SAMPLED_KEYS = ("mission", "seed", "agents", "obstacles", "target.mu0", "target.goal_m")
#: grid keys that are the sweep's own, not scenario keys
SWEEP_GRID_KEYS = ("agents", "seed")


class SamplingIn(StrictModel):
    agent_radius_m: Positive  # agents uniform in a ball of this radius around the target start
    min_goal_distance_m: NonNeg = 100.0
    margin_m: NonNeg = 30.0  # target start and goal stay this far inside the area


class ConfigIn(StrictModel):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")]
    agents: Annotated[int, Field(ge=1, le=20)]
    w1: NonNeg
    w2: NonNeg


class SweepIn(StrictModel):
    schema_version: Literal[1]
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")]
    description: str = ""
    base_scenario: str  # path relative to the sweep file
    trials: Annotated[int, Field(ge=1, le=10_000)]
    seed: Annotated[int, Field(ge=0)]
    duration_steps: Annotated[int, Field(ge=1, le=10_000)]
    horizon: Annotated[int, Field(ge=2, le=20)] | None = None  # overrides the base scenario's T
    sampling: SamplingIn
    configs: Annotated[list[ConfigIn], Field(min_length=1)]
    grid: dict[str, Any] = {}  # dotted key -> list of values (nested tables are dotted keys)

    @model_validator(mode="after")
    def _unique(self) -> "SweepIn":
        names = [c.name for c in self.configs]
        if len(set(names)) != len(names):
            raise ValueError(f"configs: names must be unique, got {names}")
        return self


@dataclass(frozen=True)
class Point:
    """One configuration of the sweep: a file configuration refined by one grid combination."""

    name: str  # directory name under trials/
    config: ConfigIn
    agents: int
    seed: int
    grid_values: tuple[tuple[str, Any], ...]  # this point's value of every grid key

    @property
    def overrides(self) -> tuple[tuple[str, Any], ...]:
        """The dotted scenario keys this point sets in every trial."""
        return tuple((k, v) for k, v in self.grid_values if k not in SWEEP_GRID_KEYS)

    def columns(self) -> dict[str, Any]:
        """The point's parameters as table columns (w1, w2 as the trials fly them)."""
        cols: dict[str, Any] = {"config": self.name, "agents": self.agents, "w1": self.config.w1, "w2": self.config.w2}
        for key, value in self.grid_values:
            if key != "agents":
                cols[{"planner.weights.w1": "w1", "planner.weights.w2": "w2"}.get(key, key)] = value
        return cols


def flatten_grid(table: dict[str, Any], where: str = "grid", prefix: str = "") -> dict[str, list[Any]]:
    """`{radar: {range_m: [15, 20]}}` or `{"radar.range_m": [15, 20]}` -> `{"radar.range_m": [15, 20]}`."""
    out: dict[str, list[Any]] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_grid(v, where, key + "."))
        elif isinstance(v, list) and v:
            out[key] = v
        else:
            raise ScenarioError(f"{where}.{key}: expected a non-empty list of values, got {v!r}")
    return out


def parse_grid_option(items: list[str]) -> dict[str, list[Any]]:
    """`--grid KEY=V1,V2` items (values TOML, bare words strings) as a grid table."""
    out: dict[str, list[Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key or not text:
            raise ScenarioError(f"--grid {item!r}: expected KEY=V1,V2,...")
        out[key] = [apply_overrides({}, [f"v={t}"])["v"] for t in text.split(",")]
    return out


def _in_keys(key: str, keys: tuple[str, ...]) -> bool:
    return any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in keys)


class Sweep:
    """A validated sweep: its base scenario loaded (with any --set applied) and its points expanded."""

    def __init__(self, spec: SweepIn, base: ScenarioIn, grid: dict[str, list[Any]] | None = None,
                 sets: tuple[str, ...] = ()) -> None:
        self.spec, self.base, self.sets = spec, base, sets
        self.grid = flatten_grid(spec.grid if grid is None else grid)
        for key, values in self.grid.items():
            if _in_keys(key, SAMPLED_KEYS) and key not in SWEEP_GRID_KEYS:
                raise ScenarioError(f"grid.{key}: sampled per trial by the sweep, cannot be a grid key")
            low = {"agents": 1, "seed": 0}.get(key)
            if low is not None and not all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in values):
                raise ScenarioError(f"grid.{key}: expected integers >= {low}, got {values!r}")
            if len(set(map(repr, values))) != len(values):
                raise ScenarioError(f"grid.{key}: repeated values {values!r}")
        self.points = self._expand()

    @property
    def name(self) -> str:
        return self.spec.name

    def with_grid(self, extra: dict[str, list[Any]]) -> "Sweep":
        """The same sweep with `extra` grid keys added (a key already in the file's grid is replaced)."""
        return Sweep(self.spec, self.base, {**self.grid, **extra}, self.sets)

    def with_overrides(self, sets: list[str]) -> "Sweep":
        """The same sweep with `--set KEY=VALUE` applied to the base scenario, validated as `trackjam experiment` does."""
        if not sets:
            return self
        for item in sets:
            key = item.partition("=")[0]
            if _in_keys(key, SAMPLED_KEYS):
                raise ScenarioError(f"--set {key}: sampled per trial by the sweep, cannot be set")
            if key in ("planner.weights.w1", "planner.weights.w2"):
                raise ScenarioError(f"--set {key}: set by the sweep's configurations; use --grid or the sweep file")
            if key in self.grid:
                raise ScenarioError(f"--set {key}: also a grid key; give it in one place")
            if key == "duration_steps" or (key == "planner.horizon" and self.spec.horizon is not None):
                raise ScenarioError(f"--set {key}: set by the sweep file (use --duration-steps, or a grid)")
        raw = apply_overrides(self.base.model_dump(), sets)
        return Sweep(self.spec, scenario_from_dict(raw, "--set"), self.grid, self.sets + tuple(sets))

    def _expand(self) -> list[Point]:
        keys = list(self.grid)
        combos = list(itertools.product(*(self.grid[k] for k in keys)))

        def name(config: ConfigIn, combo: tuple[Any, ...], whole: bool) -> str:
            label = (lambda k: k.replace(".", "-")) if whole else (lambda k: k.rsplit(".", 1)[-1])
            return config.name + "".join(f"_{label(k)}{_fmt(v)}" for k, v in zip(keys, combo))

        names = [name(c, combo, False) for c in self.spec.configs for combo in combos]
        whole = len(set(names)) != len(names)  # two keys with the same last component: name by whole keys
        points = []
        for c in self.spec.configs:
            for combo in combos:
                vals = dict(zip(keys, combo))
                points.append(Point(name(c, combo, whole), c, int(vals.get("agents", c.agents)),
                                    int(vals.get("seed", self.spec.seed)), tuple(vals.items())))
        from companion.core.planning.backends import available_backends

        for p in points:  # every point's scenario validates before any trial runs
            backend = trial_scenario(self, p, 0).planner.backend
            if backend not in available_backends():
                where = "--set" if self.sets and backend == self.base.planner.backend else f"grid point {p.name}"
                raise ScenarioError(f"{where}: planner.backend: unknown backend {backend!r}; "
                                    f"choose from {available_backends()}")
        return points

    def point(self, config: ConfigIn) -> Point:
        return Point(config.name, config, config.agents, self.spec.seed, ())


def _fmt(value: Any) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return "".join(ch if ch.isalnum() or ch in "_-" else "p" if ch == "." else "-" for ch in text)


def load_sweep(path: str | Path) -> Sweep:
    p = Path(path)
    raw = read_toml(p)
    try:
        spec = SweepIn.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioError(f"{p}: {format_validation_error(exc)}") from exc
    base_path = (p.parent / spec.base_scenario).resolve()
    if not base_path.is_file():
        raise ScenarioError(f"{p}: base_scenario: no such file {base_path}")
    try:
        return Sweep(spec, load_scenario(base_path))
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from exc


def _uniform_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * radius * rng.random((n, 1)) ** (1.0 / 3.0)


def trial_scenario(sweep: Sweep, point: Point | ConfigIn, trial: int, duration_steps: int | None = None) -> ScenarioIn:
    """The scenario of one trial: sampled geometry, the point's team size, weights and grid values."""
    if isinstance(point, ConfigIn):
        point = sweep.point(point)
    spec, base = sweep.spec, sweep.base
    ss = np.random.SeedSequence([point.seed, trial])
    geo_ss, run_ss = ss.spawn(2)
    rng = np.random.default_rng(geo_ss)
    lo = np.asarray(base.area.min) + spec.sampling.margin_m
    hi = np.asarray(base.area.max) - spec.sampling.margin_m
    start = rng.uniform(lo, hi)
    while True:
        goal = rng.uniform(lo, hi)
        if np.linalg.norm(goal - start) >= spec.sampling.min_goal_distance_m:
            break
    max_agents = max([c.agents for c in spec.configs] + [int(v) for v in sweep.grid.get("agents", [])])
    offsets = _uniform_ball(rng, max_agents, spec.sampling.agent_radius_m)  # nested: n agents = first n
    agents = [{"id": j + 1, "position_m": (start + offsets[j]).tolist()} for j in range(point.agents)]
    raw = base.model_dump()
    raw.update(
        mission=f"{spec.name}_{point.name}_{trial:03d}"[:64], seed=int(run_ss.generate_state(1)[0]),
        duration_steps=duration_steps or spec.duration_steps, agents=agents, obstacles=[],
    )
    raw["target"] = {**raw["target"], "mu0": start.tolist() + [0.0, 0.0, 0.0], "goal_m": goal.tolist()}
    raw["planner"] = {**raw["planner"], "weights": {**raw["planner"]["weights"], "w1": point.config.w1,
                                                    "w2": point.config.w2}}
    if spec.horizon is not None:
        raw["planner"]["horizon"] = spec.horizon
    for key, value in point.overrides:
        _set_dotted(raw, key, value)
    return scenario_from_dict(raw, f"{spec.name}/{point.name}/{trial}")


def _set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    node = raw
    for part in key.split(".")[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(f"grid.{key}: {part} is not a table")
        node = nxt
    node[key.rsplit(".", 1)[-1]] = value


def scenario_sha256(raw: dict[str, Any]) -> str:
    """A trial's identity: the same scenario gives the same result (the seed is in it)."""
    return hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest()


def _trial_path(out: Path, point: str, trial: int) -> Path:
    return out / "trials" / point / f"{trial:03d}.json"


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write-then-rename: a reader (or a resumed sweep) never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def pending_trials(sweep: Sweep, out: Path, n_trials: int, duration_steps: int | None = None) -> tuple[list[Any], int]:
    """The trials not yet in `out` (trial-major order) and how many are there.

    A trial file whose scenario differs from this sweep's trial (other --set, --grid,
    --duration-steps or code defaults) is an error, never silently mixed in."""
    from sim_bridge.experiment.executor import TrialJob

    jobs, done = [], 0
    for p in sweep.points:
        _trial_path(out, p.name, 0).parent.mkdir(parents=True, exist_ok=True)
    # trial-major order: a sweep stopped early still has its first trials for every point
    for k in range(n_trials):
        for p in sweep.points:
            raw = trial_scenario(sweep, p, k, duration_steps).model_dump()
            sha = scenario_sha256(raw)
            path = _trial_path(out, p.name, k)
            if path.is_file():
                have = json.loads(path.read_text(encoding="utf-8")).get("trial", {}).get("scenario_sha256")
                if have != sha:
                    raise ScenarioError(f"{path}: a trial of another scenario (other --set, --grid, --duration-steps "
                                        f"or code version); use a fresh --out")
                done += 1
            else:
                jobs.append(TrialJob(f"{p.name}/{k:03d}", f"trackjam-{sweep.name}-{p.name}-{k:03d}-{sha[:16]}",
                                     raw, sha, str(path)))
    return jobs, done


def run_sweep(
    sweep: Sweep, out: Path, workers: int = 2, max_trials: int | None = None,
    progress: ProgressFn | None = None, figures: bool = True, duration_steps: int | None = None,
    scheduler: str | None = None, on_trial: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) every trial, then write table.csv, table.json and the bar plots.

    `scheduler`: address of a running Dask scheduler; None starts a local cluster of
    `workers` processes. `on_trial(trial_id)` is called once per trial written."""
    from sim_bridge.experiment.executor import run_jobs

    spec = sweep.spec
    n_trials = spec.trials if max_trials is None else min(max_trials, spec.trials)
    jobs, done = pending_trials(sweep, out, n_trials, duration_steps)
    total = len(sweep.points) * n_trials
    if progress is not None:
        progress(done, total)

    def write(job: Any, summary: dict[str, Any], timing: dict[str, Any]) -> None:
        nonlocal done
        write_json_atomic(Path(job.path), {**summary, "trial": {"id": job.trial_id, "scenario_sha256": job.sha256,
                                                                **timing}})
        done += 1
        if on_trial is not None:
            on_trial(job.trial_id)
        if progress is not None:
            progress(done, total)

    if jobs:
        run_jobs(jobs, write, scheduler=scheduler, workers=workers)
    return write_tables(sweep, out, n_trials, figures)


def write_tables(sweep: Sweep, out: Path, n_trials: int, figures: bool = True) -> list[dict[str, Any]]:
    """table.json, table.csv and the bar plot from the finished trials in `out`."""
    table = aggregate(sweep, out, n_trials)
    if not table:
        raise ScenarioError(f"{out}: no finished trials to aggregate")
    write_json_atomic(out / "table.json", {"sweep": sweep.spec.name, "trials_requested": n_trials,
                                           "grid": sweep.grid, "set": list(sweep.sets), "rows": table})
    with (out / "table.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    if figures:
        from sim_bridge.report.sweep_figures import plot_sweep

        plot_sweep(table, out / f"{sweep.spec.name}.png", sweep.spec.name)
    return table


def aggregate(sweep: Sweep, out: Path, n_trials: int) -> list[dict[str, Any]]:
    """Mean and standard deviation over trials of the per-trial means, per point.

    Only finished trials count (`trials` says how many); a point with none is left out."""
    rows = []
    for p in sweep.points:
        paths = [_trial_path(out, p.name, k) for k in range(n_trials)]
        sums = [json.loads(q.read_text(encoding="utf-8")) for q in paths if q.is_file()]
        if not sums:
            log.warning("%s: no finished trials", p.name)
            continue
        row: dict[str, Any] = {**p.columns(), "trials": len(sums)}
        for key, col in (("mean_detections_per_step", "detections"), ("mean_interference_per_step", "interference"),
                         ("mean_tracking_error_m", "tracking_error")):
            v = np.array([s[key] for s in sums], dtype=float)
            row[f"{col}_mean"] = float(v.mean())
            row[f"{col}_std"] = float(v.std(ddof=1)) if v.size > 1 else 0.0
        pv = np.array([s["polytope"]["mean_interference_per_step"] for s in sums], dtype=float)
        row["polytope_interference_mean"] = float(pv.mean())
        row["polytope_interference_std"] = float(pv.std(ddof=1)) if pv.size > 1 else 0.0
        row["solve_ms_median"] = float(np.median([s["solve_ms"]["median"] for s in sums]))
        rows.append(row)
    return rows
