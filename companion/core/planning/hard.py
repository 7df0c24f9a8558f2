"""Hard constraints a real vehicle needs, beyond the paper's P1/P3, in both generic forms and the checks.

- Area box, altitude floor and ceiling on every planned position: lo ≤ p_{τ+1} ≤ hi.
- Minimum separation d_min from every peer's plan at every step: outside the keep-out polytope of
  inradius d_min around the peer (the dodecahedron circumscribing the sphere of radius d_min, so a
  planned clear is a true ‖p − q‖ ≥ d_min; a hard disjunction like the interference one, eqs. P3_4–P3_5,
  without the option to pay).
- Obstacles clear along every segment p_k → p_{k+1}, not only at the steps (eqs. P1_2–P1_3, P3_6–P3_7):
  both ends outside through the same face of the cuboid inflated by the vehicle radius plus a
  tracking margin, an exact sufficient condition for the segment.

`relax` loosens every one of them by that many metres (the recovery plan: `disjunctive.slack_form`
finds the least violation any plan must accept, the second stage plans with it).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import Cuboid, circumscribing_dodecahedron_halfspaces, cuboid_halfspaces
from companion.core.planning import verify
from companion.core.planning.condensed import (
    area_rows, obstacle_disjunctions, segment_disjunctions, separation_disjunctions,
)
from companion.core.planning.disjunctive import Disjunction

if TYPE_CHECKING:  # the MIQP form's types: loaded by the MIQP backends' path only
    from companion.core.planning.miqp import MIQPBuilder
    from companion.core.planning.trajectory import TrajectoryVars

Array = NDArray[np.float64]

DEFAULT_MIN_SEPARATION_M = 5.0  # d_min between agents (docs/architecture.md, "Safety supervisor")
DEFAULT_VEHICLE_RADIUS_M = 0.5  # a small multirotor's half span
DEFAULT_TRACKING_MARGIN_M = 1.0  # how far the flown path may stray from the planned segment
DEFAULT_OBSTACLE_INFLATION_M = DEFAULT_VEHICLE_RADIUS_M + DEFAULT_TRACKING_MARGIN_M


@dataclass(frozen=True)
class HardSet:
    """The hard constraints of one vehicle's problem, as arrays (already inflated and relaxed)."""

    start: Array  # (3,) current position p_0: the first segment's fixed end
    boxes: tuple[tuple[Array, Array], ...]  # inflated obstacle corners (lo, hi)
    area: tuple[Array, Array] | None  # (lo, hi) of every planned position
    peers: Mapping[int, Array]  # id -> (T, 3) planned positions to keep d_min from
    separation: tuple[Array, Array] | None  # (K, KC) keep-out polytope around a peer
    segments: bool = True  # obstacles cleared along segments (False: at the steps only, as the paper)

    @property
    def halfspaces(self) -> list[tuple[Array, Array]]:
        return [cuboid_halfspaces(lo, hi) for lo, hi in self.boxes]


def hard_set(start: Array, obstacles: Sequence[Cuboid], inflation: float, relax: float,
             area_lo: Array | None, area_hi: Array | None, peers: Mapping[int, Array] | None = None,
             min_separation: float = 0.0, segments: bool = True) -> HardSet:
    grow = inflation - relax
    boxes = []
    for o in obstacles:
        lo = np.asarray(o.min_corner, float) - grow
        hi = np.asarray(o.max_corner, float) + grow
        if np.all(hi > lo):  # a relax beyond the inflated half extent leaves nothing to avoid
            boxes.append((lo, hi))
    area = None if area_lo is None or area_hi is None else \
        (np.asarray(area_lo, float) - relax, np.asarray(area_hi, float) + relax)
    sep = None
    if min_separation > 0 and peers:
        K, KC = circumscribing_dodecahedron_halfspaces(min_separation)
        sep = (K, KC - relax)
    return HardSet(np.asarray(start, float)[0:3], tuple(boxes), area, dict(peers or {}) if sep else {}, sep, segments)


def disjunctive_parts(h: HardSet, a: Array, G: Array, p_lo: Array, p_hi: Array, eps: float,
                      prune: bool = True) -> tuple[tuple[Array, Array, Array] | None, list[Disjunction]]:
    """(area rows lo ≤ A U ≤ hi or None, the separation and segment disjunctions) on p = a + G U."""
    rows = None if h.area is None else area_rows(a, G, *h.area)
    disj: list[Disjunction] = []
    if h.separation is not None:
        disj += separation_disjunctions(dict(h.peers), *h.separation, a, G, p_lo, p_hi, eps, prune=prune)
    if h.segments:
        disj += segment_disjunctions(h.halfspaces, h.start, a, G, p_lo, p_hi, eps, prune=prune)
    else:
        disj += obstacle_disjunctions(h.halfspaces, a, G, p_lo, p_hi, eps, prune=prune)
    return rows, disj


def add_to_miqp(b: MIQPBuilder, traj: TrajectoryVars, h: HardSet, eps: float) -> None:
    """The same constraints in the big-M MIQP form."""
    from companion.core.planning.disjunctions import Affine3, forbid_segment_inside, penalise_inside

    T = traj.states.shape[0]
    for k in range(T):
        idx = traj.states[k, 0:3]
        if h.area is not None:
            lo, hi = h.area
            for ax in range(3):
                b.add_le(idx[ax:ax + 1], np.array([1.0]), float(hi[ax]))
                b.add_le(idx[ax:ax + 1], np.array([-1.0]), -float(lo[ax]))
        if h.separation is not None:
            K, KC = h.separation
            for pid in sorted(h.peers):
                expr = Affine3(((idx, 1.0),), -np.asarray(h.peers[pid][k], float))  # p − q
                penalise_inside(b, f"sep{k}.{pid}", expr, K, KC, eps, hard=True)
    for o, (A, B) in enumerate(h.halfspaces):
        for k in range(T):
            if not h.segments:
                penalise_inside(b, f"obs{k}.{o}", traj.position(k), A, B, eps, hard=True)
                continue
            start = h.start if k == 0 else traj.position(k - 1)
            forbid_segment_inside(b, f"seg{k}.{o}", start, traj.position(k), A, B, eps)


def check(h: HardSet, positions: Array, eps: float) -> list[str]:
    """Every hard constraint at the plan (`verify`), with the solver's ε/2 of slack."""
    out = []
    if h.area is not None:
        out += verify.check_area(positions, *h.area)
    if h.separation is not None:
        out += verify.check_separation(positions, h.peers, *h.separation, eps)
    if h.segments:
        out += verify.check_segments(h.start, positions, h.boxes, eps)
    else:
        out += verify.check_outside(h.halfspaces, positions, eps)
    return out


def check_hard_fields(problem: object) -> None:
    """Validate a problem's hard-constraint fields (area_lo/area_hi, min_separation_m, obstacle_inflation_m,
    relax_m); a bad one is a ValueError naming it."""
    lo, hi = getattr(problem, "area_lo", None), getattr(problem, "area_hi", None)
    if (lo is None) != (hi is None):
        raise ValueError("area_lo and area_hi must be given together")
    if lo is not None:
        lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise ValueError("area_lo and area_hi must be finite arrays of shape (3,)")
        if not np.all(hi_a > lo_a):
            raise ValueError(f"area_hi {hi_a.tolist()} must exceed area_lo {lo_a.tolist()}")
    for k in ("min_separation_m", "obstacle_inflation_m", "relax_m"):
        v = getattr(problem, k, 0.0)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{k} must be finite and non-negative, got {v}")
