"""Brute-force oracle for tiny P3 instances, independent of the MIQP formulation.

Enumerates every combination of per-step discrete choices (detection in/out;
per peer: inside-and-penalised or outside through face l; per peer and step,
hard separation: outside the keep-out polytope of inradius d_min through face l;
per obstacle, inflated, and segment: both ends outside through face l), with the airframe's
envelope rebuilt from its limits (every polygon face one-sided), solves
the convex QP of each with Clarabel on the condensed problem (controls only, with the
tie-break ε‖U‖² of the objective),
with the area box as rows, and returns the best objective. Geometry is rebuilt
here from the problem's fields (corners, radii), not read from the planner.

A separation choice is left out where the peer is beyond the reach of the agent
(its whole reachable ball, from the input bound alone, lies outside the keep-out
polytope's circumsphere): keep the instances small.
"""
from __future__ import annotations

import itertools

import clarabel
import numpy as np
import scipy.sparse as sp

from companion.core.geometry import dodecahedron_halfspaces
from companion.core.planning.p3 import P3Problem


def _affine_rollout(problem: P3Problem):
    T = problem.horizon
    m = problem.model
    zero = m.rollout(problem.agent_state, np.zeros((T, 3)))
    cols = []
    for j in range(3 * T):
        U = np.zeros(3 * T)
        U[j] = 1.0
        cols.append(m.rollout(problem.agent_state, U.reshape(T, 3)) - zero)
    G = np.stack(cols, axis=-1)  # (T, 6, 3T)
    return zero, G


def _solve_qp(Hq: np.ndarray, c: np.ndarray, const: float, A: np.ndarray, ub: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float | None:
    """min ½zᵀHz + cᵀz + const s.t. A z ≤ ub, lo ≤ z ≤ hi, by Clarabel (interior point, tight tolerances)."""
    n = c.size
    G = np.vstack([A, np.eye(n), -np.eye(n)])
    h = np.concatenate([ub, hi, -lo])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(Hq)), c, sp.csc_matrix(G), h,
                                    [clarabel.NonnegativeConeT(G.shape[0])], settings)
    sol = solver.solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    return float(sol.obj_val) + const


def brute_force_objective(problem: P3Problem) -> float | None:
    T, w = problem.horizon, problem.weights
    zero, G = _affine_rollout(problem)
    n = 3 * T
    D, C = problem.detection_polytope()
    K, KC = problem.keepout_polytope()
    eps = problem.margin
    base_rows, base_ub = [], []
    for k in range(T):  # |velocity| <= v_max
        for r in range(3):
            base_rows += [G[k, 3 + r], -G[k, 3 + r]]
            base_ub += [problem.v_max - zero[k, 3 + r], problem.v_max + zero[k, 3 + r]]
    env = problem.envelope
    if env is not None:  # the airframe's envelope, rebuilt from its limits: every face of each polygon one-sided
        m = problem.model
        drag = -np.log1p(-m.eta) / m.dt if m.discretisation == "zoh" else m.eta / m.dt
        th = 2 * np.pi * np.arange(env.sides) / env.sides
        ring = np.column_stack([np.cos(th), np.sin(th), np.zeros(env.sides)])
        cos_n = np.cos(np.pi / env.sides)
        h = env.a_z_share * env.a_max
        a_face = np.sqrt(env.a_max**2 - h**2) * cos_n  # prism corners on the a_max sphere
        ez = np.array([0.0, 0.0, 1.0])
        for k in range(T):
            vk, Vk = zero[k, 3:6], G[k, 3:6]
            for nrm in ring:
                base_rows.append(nrm @ Vk); base_ub.append(env.v_max_h * cos_n - nrm @ vk)
            base_rows += [ez @ Vk, -ez @ Vk]; base_ub += [env.v_max_up - vk[2], env.v_max_down + vk[2]]
            # a_k = u_k / m − drag v_k, v_0 the start velocity
            Ak = np.zeros((3, n)); Ak[:, 3 * k:3 * k + 3] = np.eye(3) / m.mass
            if k == 0:
                ak = -drag * np.asarray(problem.agent_state, float)[3:6]
            else:
                Ak, ak = Ak - drag * G[k - 1, 3:6], -drag * zero[k - 1, 3:6]
            for nrm in ring:
                base_rows.append(nrm @ Ak); base_ub.append(a_face - nrm @ ak)
            base_rows += [ez @ Ak, -ez @ Ak]; base_ub += [h - ak[2], h + ak[2]]
    Pk = lambda k: (zero[k, 0:3], G[k, 0:3])  # noqa: E731
    choices = []  # one entry per discrete decision: list of (cost, rows, ubs)
    for tau in range(T - 1):
        p0, Gp = Pk(tau)
        xh = problem.target_prediction[tau]
        if w.w1 > 0:
            # inside: D (x̂ − p) ≤ C − ε  ⇔  −D Gp z ≤ C − ε − D (x̂ − p0)
            choices.append([(0.0, [], []), (-w.w1, list(-D @ Gp), list(C - eps - D @ (xh - p0)))])
        if w.w2 > 0:
            for plan in problem.peer_plans.values():
                s = plan[tau]
                opts = [(w.w2, [], [])]
                for l in range(12):  # outside through face l: K_l (s − p) ≥ KC_l + ε
                    opts.append((0.0, [K[l] @ Gp], [K[l] @ (s - p0) - KC[l] - eps]))
                choices.append(opts)
    grow = problem.obstacle_inflation_m - problem.relax_m
    start = np.asarray(problem.agent_state, float)[0:3]
    for ob in problem.obstacles:
        lo_c, hi_c = np.asarray(ob.min_corner) - grow, np.asarray(ob.max_corner) + grow
        A = np.vstack([np.eye(3), -np.eye(3)])
        B = np.concatenate([hi_c, -lo_c])
        if not problem.obstacle_segments:  # the paper's condition: every step outside through some face
            for k in range(T):
                pk, Gk = Pk(k)
                choices.append([(0.0, [-A[l] @ Gk], [-(B[l] + eps) + A[l] @ pk]) for l in range(6)])
            continue
        for k in range(T):  # segment p_k -> p_{k+1}, p_0 = start; option l: both ends A_l p >= B_l + eps
            opts = []
            for l in range(6):
                rows, ubs = [], []
                for j in (k - 1, k):
                    if j < 0:
                        if A[l] @ start < B[l] + eps:
                            break  # the fixed start does not clear face l
                        continue
                    pj, Gj = Pk(j)
                    rows.append(-A[l] @ Gj)
                    ubs.append(-(B[l] + eps) + A[l] @ pj)
                else:
                    opts.append((0.0, rows, ubs))
            choices.append(opts)
    d = problem.min_separation_m
    if d > 0:
        N, C1 = dodecahedron_halfspaces(1.0)
        Ks = N  # same normals; offsets d - relax: the polytope whose inscribed sphere has radius d
        circum = d / float(C1.min())
        for tau in range(T):
            p0, Gp = Pk(tau)
            reach = problem.u_max * float(np.linalg.norm(np.abs(Gp).sum(axis=1)))
            for plan in problem.peer_plans.values():
                q = np.asarray(plan[tau], float)
                if np.linalg.norm(q - p0) > reach + circum + 1.0:
                    continue
                # outside through face l: K_l (p - q) >= d - relax + eps
                choices.append([(0.0, [-Ks[l] @ Gp], [Ks[l] @ (p0 - q) - (d - problem.relax_m) - eps])
                                for l in range(12)])
    if problem.area_lo is not None:
        lo_a, hi_a = np.asarray(problem.area_lo) - problem.relax_m, np.asarray(problem.area_hi) + problem.relax_m
        for k in range(T):
            p0, Gp = Pk(k)
            for r in range(3):
                base_rows += [Gp[r], -Gp[r]]
                base_ub += [hi_a[r] - p0[r], -(lo_a[r] - p0[r])]
    pT, GT = Pk(T - 1)
    Hq = 2.0 * w.w3 * GT.T @ GT + 2.0 * problem.tie_break * np.eye(n)  # + the tie-break ε‖U‖²
    c = 2.0 * w.w3 * GT.T @ (pT - problem.goal)
    const = w.w3 * float((pT - problem.goal) @ (pT - problem.goal))
    best: float | None = None
    lo, hi = np.full(n, -problem.u_max), np.full(n, problem.u_max)
    for combo in itertools.product(*choices):
        disc = sum(o[0] for o in combo)
        if best is not None and disc >= best:
            continue  # the quadratic part is ≥ 0
        rows = base_rows + [r for o in combo for r in o[1]]
        ubs = base_ub + [u for o in combo for u in o[2]]
        if any(not np.any(r) and u < 0 for r, u in zip(rows, ubs)):
            continue
        val = _solve_qp(Hq, c, const + disc, np.array(rows), np.array(ubs), lo, hi)
        if val is not None and (best is None or val < best):
            best = val
    return best
