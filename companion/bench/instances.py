"""Seeded planner instances for the paper's Table 1 configurations and harder variants.

A `Scenario` is one planning step of the team: agent and target states in the
300×300×100 m area (Sec. Simulation Setup), the target's goal, its predicted
trajectory (the target's own P1 toward the goal, as the agents predict it;
docs/architecture.md, "Target motion model") and optional cuboid obstacles between
target and goal. Families:
- "random": agents and target uniform in the area (Table 1);
- "clustered": agents within 30 m of the target (like Fig. 8): detection and
  interference binaries all in reach, the hard case.
`sequential_round` turns a scenario into the P3 instances one step of the
distributed controller solves (Sec. Distributed Control): agent j sees this
step's plans of agents i < j and constant-velocity predictions of i > j.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid
from companion.core.models import PointMassModel
from companion.core.planning.p1 import P1Problem, solve_p1
from companion.core.planning.p2 import P2Problem
from companion.core.planning.p3 import P3Problem, Weights
from companion.core.planning.result import PlanResult
from companion.instances import problem_to_instance

Array = NDArray[np.float64]

AREA_M = np.array([300.0, 300.0, 100.0])
MODEL = PointMassModel(dt=1.0, eta=0.2, mass=3.25)
TARGET_V_MAX, TARGET_U_MAX, TARGET_SMOOTHING = 15.0, 10.0, 0.01
AGENT_V_MAX, AGENT_U_MAX, RADIUS = 20.0, 25.0, 20.0
FAMILIES = ("random", "clustered")


class InstanceError(RuntimeError):
    """No valid instance could be drawn (e.g. the target's P1 failed every retry)."""


@dataclass(frozen=True)
class Scenario:
    family: str
    horizon: int
    agent_states: Array  # (N, 6)
    target_state: Array  # (6,)
    goal: Array  # (3,)
    target_prediction: Array  # (T, 3)
    weights: Weights = Weights()
    obstacles: tuple[Cuboid, ...] = field(default_factory=tuple)

    @property
    def n_agents(self) -> int:
        return int(self.agent_states.shape[0])

    def p3(self, k: int, peer_plans: dict[int, Array]) -> P3Problem:
        """Agent k's (0-based; id k+1) P3 with the given peers' plans."""
        return P3Problem(
            model=MODEL, horizon=self.horizon, v_max=AGENT_V_MAX, u_max=AGENT_U_MAX, radius=RADIUS,
            weights=self.weights, agent_state=self.agent_states[k], goal=self.goal,
            target_prediction=self.target_prediction, peer_plans=peer_plans, obstacles=self.obstacles,
        )

    def p2(self) -> P2Problem:
        return P2Problem(
            model=MODEL, horizon=self.horizon, v_max=AGENT_V_MAX, u_max=AGENT_U_MAX, radius=RADIUS,
            weights=self.weights, agent_states=self.agent_states, goal=self.goal,
            target_prediction=self.target_prediction, obstacles=self.obstacles,
        )


def constant_velocity_plan(state: Array, horizon: int, dt: float = MODEL.dt) -> Array:
    """Positions at steps 1..T holding the current velocity: the stand-in plan of a peer not yet solved."""
    k = np.arange(1, horizon + 1, dtype=float)[:, None]
    return np.asarray(state[0:3], float) + k * dt * np.asarray(state[3:6], float)


def _uniform_in_area(rng: np.random.Generator, n: int, z_lo: float = 10.0, z_hi: float = 90.0) -> Array:
    lo = np.array([0.0, 0.0, z_lo]); hi = np.array([AREA_M[0], AREA_M[1], z_hi])
    return rng.uniform(lo, hi, size=(n, 3))


def _draw_goal(rng: np.random.Generator, target: Array, min_dist: float = 100.0) -> Array:
    for _ in range(1000):
        g = _uniform_in_area(rng, 1, 20.0, 80.0)[0]
        if np.linalg.norm(g - target) >= min_dist:
            return g
    raise InstanceError("no goal at least 100 m from the target")


def _draw_obstacles(rng: np.random.Generator, n: int, target: Array, goal: Array, keep_clear: Array) -> tuple[Cuboid, ...]:
    """n cuboids on the way from the target to its goal, 20–60 m ahead, clear of every listed point by 3 m."""
    direction = (goal - target) / np.linalg.norm(goal - target)
    out: list[Cuboid] = []
    for _ in range(200 * max(n, 1)):
        if len(out) == n:
            break
        centre = target + rng.uniform(20.0, 60.0) * direction + rng.uniform(-12.0, 12.0, 3)
        half = rng.uniform(5.0, 12.0, 3)
        lo, hi = centre - half, centre + half
        if np.any(np.all((keep_clear > lo - 3.0) & (keep_clear < hi + 3.0), axis=1)):
            continue
        out.append(Cuboid(tuple(lo.tolist()), tuple(hi.tolist())))  # type: ignore[arg-type]
    if len(out) < n:
        raise InstanceError(f"could not place {n} obstacles clear of the agents and target")
    return tuple(out)


def make_scenario(
    rng: np.random.Generator, n_agents: int, horizon: int, family: str = "random", n_obstacles: int = 0,
    weights: Weights = Weights(), p1_backend: str = "bnb",
) -> Scenario:
    """Draw one scenario; the target prediction is the target's exact P1 plan toward its goal."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if n_agents < 1 or horizon < 1:
        raise ValueError("n_agents and horizon must be >= 1")
    for _ in range(20):
        target = _uniform_in_area(rng, 1, 20.0, 80.0)[0]
        target_state = np.concatenate([target, rng.uniform(-3.0, 3.0, 3)])
        goal = _draw_goal(rng, target)
        if family == "random":
            agents = _uniform_in_area(rng, n_agents)
        else:
            d = rng.normal(size=(n_agents, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            agents = target + d * 30.0 * rng.uniform(0.0, 1.0, (n_agents, 1)) ** (1 / 3)
        agent_states = np.hstack([agents, rng.uniform(-3.0, 3.0, (n_agents, 3))])
        try:
            obstacles = _draw_obstacles(rng, n_obstacles, target, goal, np.vstack([agents, target, goal])) \
                if n_obstacles else ()
        except InstanceError:
            continue
        p1 = P1Problem(MODEL, horizon, TARGET_V_MAX, TARGET_U_MAX, TARGET_SMOOTHING, target_state, goal, obstacles)
        plan = solve_p1(p1, backend=p1_backend)
        if plan.usable and plan.positions is not None:
            return Scenario(family, horizon, agent_states, target_state, goal, plan.positions, weights, obstacles)
    raise InstanceError("target P1 failed on every retry")


Solver = Callable[[P3Problem], PlanResult]


def sequential_round(scenario: Scenario, solve: Solver) -> list[tuple[P3Problem, PlanResult]]:
    """One step of the distributed controller: agents 1..N solve P3 in id order.

    Agent j (0-based k) gets the plans just computed by agents before it and
    constant-velocity predictions of the agents after it; an unusable plan is
    replaced by its constant-velocity prediction for the later agents.
    """
    T = scenario.horizon
    plans = {k + 1: constant_velocity_plan(s, T) for k, s in enumerate(scenario.agent_states)}
    out = []
    for k in range(scenario.n_agents):
        problem = scenario.p3(k, {i: p for i, p in plans.items() if i != k + 1})
        result = solve(problem)
        if result.usable and result.positions is not None:
            plans[k + 1] = result.positions
        out.append((problem, result))
    return out


def export_round(round_: list[tuple[P3Problem, PlanResult]]) -> list[dict[str, object]]:
    """The round's P3 instances in the `trackjam plan` JSON format."""
    return [problem_to_instance(problem) for problem, _ in round_]
