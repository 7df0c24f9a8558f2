"""Independent checks of a plan before anyone may fly it, over plain arrays.

A solver's status is never trusted alone: each plan is re-simulated through the
dynamics, checked against every bound and polytope, and the solver's claims
(detections it is rewarded for, interference it does not pay for, its objective)
are checked against the geometry of the plan. Every function returns a list of
problems, empty when the plan passes.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import max_violation

if TYPE_CHECKING:
    from companion.core.models import PointMassModel
    from companion.core.planning.envelope import Envelope

Array = NDArray[np.float64]
Halfspaces = tuple[Array, Array]

ABS_TOL = 1e-5  # metres, m/s, N: far below the 1 mm strict-inequality margin


def rollout(Phi: Array, Gamma: Array, s0: Array, controls: Array) -> Array:
    """States s_{t+1..t+T} of s_{k+1} = Φ s_k + Γ u_k (eqs. P1_1, P3_1)."""
    out = np.empty((controls.shape[0], s0.size))
    s = np.asarray(s0, float)
    for k, u in enumerate(controls):
        s = Phi @ s + Gamma @ u
        out[k] = s
    return out


def check_trajectory(Phi: Array, Gamma: Array, s0: Array, positions: Array, velocities: Array, controls: Array,
                     v_max: float, u_max: float) -> list[str]:
    """Finite values, the dynamics, and the elementwise speed and input bounds (eqs. P3_9–P3_11)."""
    if not all(np.all(np.isfinite(a)) for a in (positions, velocities, controls)):
        return ["non-finite values in plan"]
    problems: list[str] = []
    sim = rollout(Phi, Gamma, s0, controls)
    scale = 1.0 + float(np.abs(sim).max())
    err = max(np.abs(sim[:, 0:3] - positions).max(), np.abs(sim[:, 3:6] - velocities).max())
    if err > ABS_TOL * scale:
        problems.append(f"dynamics residual {err:.3g}")
    if np.abs(velocities).max() > v_max + ABS_TOL:
        problems.append(f"speed {np.abs(velocities).max():.6g} exceeds v_max {v_max}")
    if np.abs(controls).max() > u_max + ABS_TOL:
        problems.append(f"input {np.abs(controls).max():.6g} exceeds u_max {u_max}")
    return problems


#: samples per step of the continuous ("zoh") profile that `check_envelope` checks
ENVELOPE_SAMPLES = 5


def check_envelope(model: PointMassModel, s0: Array, velocities: Array, controls: Array,
                   envelope: Envelope) -> list[str]:
    """The airframe's envelope as norms, not as the planner's rows (docs/planner.md "The airframe's envelope"):
    ‖v_xy‖ ≤ v_max_h, −v_max_down ≤ v_z ≤ v_max_up and ‖a‖ ≤ a_max. "zoh": the continuous velocity and
    acceleration of each step (u held) at `ENVELOPE_SAMPLES` instants from its start to its end; "euler":
    the planned velocities and the mean acceleration (v_{k+1} − v_k)/Δt of each step. The start velocity
    s0[3:6] is the vehicle's and is not checked; the acceleration out of it is."""
    v = np.asarray(velocities, float)
    u = np.asarray(controls, float)
    v_start = np.vstack([np.asarray(s0, float)[None, 3:6], v[:-1]])
    if model.discretisation == "zoh":
        s = np.linspace(0.0, model.dt, ENVELOPE_SAMPLES)
        T = v.shape[0]
        x = np.zeros((T * s.size, 6))
        x[:, 3:6] = np.repeat(v_start, s.size, axis=0)
        _, vel, acc = model.within_step(x, np.repeat(u, s.size, axis=0), np.tile(s, T))
        # speed along steps 1..T−1 and at every planned velocity; not along step 0, which starts from the
        # vehicle's velocity (any, the plan's to bring within the envelope by v_1)
        vel = np.vstack([vel.reshape(T, s.size, 3)[1:].reshape(-1, 3), v])
    else:
        vel, acc = v, np.diff(np.vstack([v_start[:1], v]), axis=0) / model.dt
    problems: list[str] = []
    h = float(np.linalg.norm(vel[:, 0:2], axis=1).max())
    if h > envelope.v_max_h + ABS_TOL:
        problems.append(f"horizontal speed {h:.6g} exceeds the airframe's {envelope.v_max_h}")
    if vel[:, 2].max() > envelope.v_max_up + ABS_TOL or vel[:, 2].min() < -envelope.v_max_down - ABS_TOL:
        problems.append(f"vertical speed {vel[:, 2].min():.6g}..{vel[:, 2].max():.6g} beyond the airframe's "
                        f"-{envelope.v_max_down}..{envelope.v_max_up}")
    a = float(np.linalg.norm(acc, axis=1).max())
    if a > envelope.a_max + ABS_TOL:
        problems.append(f"acceleration {a:.6g} exceeds the airframe's {envelope.a_max}")
    return problems


def check_outside(obstacles: Sequence[Halfspaces], positions: Array, margin: float) -> list[str]:
    """No position inside any obstacle (by at least margin/2: the solver keeps ε, eqs. P3_6–P3_7)."""
    problems = []
    for o, (A, B) in enumerate(obstacles):
        bad = np.nonzero(np.atleast_1d(max_violation(A, B, positions)) < margin / 2)[0]
        if bad.size:
            problems.append(f"obstacle {o} entered at steps {(bad + 1).tolist()}")
    return problems


def check_claims(positions: Array, claims: Mapping[tuple[str, int, int | None], float], margin: float,
                 detection: Halfspaces | None = None, target: Array | None = None,
                 keepout: Halfspaces | None = None, peers: Mapping[int, Array] | None = None) -> list[str]:
    """A rewarded detection (cost < 0) must have the target `target[τ]` inside `detection` around
    the plan; an unpaid interference (cost 0) must have peer `peers[id][τ]` outside `keepout`.
    Both to margin/2. A claim whose choice held nowhere (cost NaN) is a problem too."""
    problems: list[str] = []
    for (kind, tau, peer), cost in sorted(claims.items(), key=lambda kv: (kv[0][1], kv[0][0], kv[0][2] or 0)):
        if np.isnan(cost):
            problems.append(f"{kind} at step {tau + 1}: no option holds at the returned plan")
        elif kind == "detection" and cost < 0 and detection is not None and target is not None:
            D, C = detection
            if float(max_violation(D, C, target[tau], positions[tau])) > -margin / 2:
                problems.append(f"detection claimed at step {tau + 1} but target not inside")
        elif kind == "interference" and cost == 0 and keepout is not None and peers is not None and peer is not None:
            K, KC = keepout
            if float(max_violation(K, KC, peers[peer][tau], positions[tau])) < margin / 2:
                problems.append(f"no interference claimed with agent {peer} at step {tau + 1} but it is inside")
    return problems


def check_objective(claimed: float | None, score: float) -> list[str]:
    """The solver's objective is what the plan and its claims score (relative 1e-6)."""
    if claimed is not None and abs(score - claimed) > 1e-6 * max(1.0, abs(score)):
        return [f"objective {claimed:.9g} does not match the plan's score {score:.9g}"]
    return []


def check_area(positions: Array, lo: Array, hi: Array) -> list[str]:
    """Every position inside the area box (x, y, and the altitude floor and ceiling in z)."""
    below = np.nonzero(np.any(positions < np.asarray(lo) - ABS_TOL, axis=1))[0]
    above = np.nonzero(np.any(positions > np.asarray(hi) + ABS_TOL, axis=1))[0]
    bad = sorted(set(below.tolist()) | set(above.tolist()))
    return [f"outside the area (floor, ceiling or bounds) at steps {[k + 1 for k in bad]}"] if bad else []


def check_separation(positions: Array, peers: Mapping[int, Array], K: Array, KC: Array, margin: float) -> list[str]:
    """Outside each peer's keep-out polytope (K, KC) around its planned position at every step, by margin/2."""
    problems = []
    for pid in sorted(peers):
        depth = np.atleast_1d(max_violation(K, KC, positions, np.asarray(peers[pid], float)))
        bad = np.nonzero(depth < margin / 2)[0]
        if bad.size:
            problems.append(f"closer than the minimum separation to agent {pid} at steps {(bad + 1).tolist()}")
    return problems


def segment_hits_box(p0: Array, p1: Array, lo: Array, hi: Array) -> bool:
    """Whether the closed segment p0 → p1 meets the closed box [lo, hi] (slab method)."""
    p0, d = np.asarray(p0, float), np.asarray(p1, float) - np.asarray(p0, float)
    t0, t1 = 0.0, 1.0
    for ax in range(3):
        if d[ax] == 0.0:
            if p0[ax] < lo[ax] or p0[ax] > hi[ax]:
                return False
            continue
        a, b = (lo[ax] - p0[ax]) / d[ax], (hi[ax] - p0[ax]) / d[ax]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
        if t0 > t1:
            return False
    return True


def check_segments(start: Array, positions: Array, boxes: Sequence[tuple[Array, Array]], margin: float) -> list[str]:
    """No segment start → p_1 → … → p_T meets an (inflated) obstacle box grown by margin/2: an exact
    geometric test, independent of the same-face condition the solver keeps."""
    pts = np.vstack([np.asarray(start, float)[None, 0:3], positions])
    problems = []
    for o, (lo, hi) in enumerate(boxes):
        lo_m, hi_m = np.asarray(lo) - margin / 2, np.asarray(hi) + margin / 2
        bad = [k + 1 for k in range(len(positions)) if segment_hits_box(pts[k], pts[k + 1], lo_m, hi_m)]
        if bad:
            problems.append(f"segments to steps {bad} cross obstacle {o}")
    return problems
