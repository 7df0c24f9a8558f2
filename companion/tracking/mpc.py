"""A linear MPC over the vehicle's closed velocity loop, built once as a CasADi parametric QP.

Model (per axis, the autopilot's velocity loop as the emulated vehicles implement it,
sim_bridge/vehicle.py): the velocity follows the commanded velocity u through a first-order
lag of time constant τ, v̇ = (u − v)/τ, under an acceleration limit. Over a stage of length
h with u held, exactly: v⁺ = u + (v − u)e, p⁺ = p + h u + τ(1 − e)(v − u), e = exp(−h/τ).

QP over the N commands u_0..u_{N−1} (3 each) and one slack s ≥ 0:
    min Σ_i w_i‖p_{i+1} − r_i‖² + w_v‖v_{i+1} − ṙ_i‖² + w_du‖u_i − u_{i−1}‖² + ρ(s + s²)
    s.t. the acceleration (v_{i+1} − v_i)/h inside the limit (horizontal polygon, vertical box),
         u inside the speed limits (horizontal polygon, vertical box, the supervisor's per-axis v_max),
         lo − s ≤ p_{i+1} ≤ hi + s  (geofence with margin, floor, one face of each near keep-out box).
The states are eliminated (condensed), so the QP is dense and small; its matrices depend on the
parameters (x_0, references, stage weights, u_{−1}) and its bounds change per solve: compiled
once per model, numbers changed per solve (docs/architecture.md "Code rules": build once, solve many). Positions are soft (s), so a vehicle that
starts outside its box still gets a solution that heads back in.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LoopModel:
    """The autopilot's closed velocity loop as the tracker models it (per flavour, configurable per agent)."""

    tau_s: float = 0.3
    a_max_m_s2: float = 8.0
    v_max_h_m_s: float = 20.0
    v_max_up_m_s: float = 5.0
    v_max_down_m_s: float = 3.0
    #: share of a_max the vertical axis may use; the horizontal polygon gets the rest of the norm
    a_vertical_share: float = 0.3
    #: sides of the regular polygons inscribed in the horizontal speed and acceleration discs (a multiple of 4:
    #: faces on the x and y axes); the planner's envelope uses the same (`[airframe] envelope_sides`), so a
    #: planned speed is one the tracker may command
    sides: int = 16

    @property
    def inscription(self) -> float:
        """cos(π/sides): face distance of the inscribed polygon over its circumradius."""
        return math.cos(math.pi / self.sides)

    def diagonal_normals(self) -> list[tuple[float, float]]:
        """The polygon's face normals off the x and y axes (one per pair of opposite faces)."""
        k = self.sides // 2
        return [(math.cos(math.pi * j / k), math.sin(math.pi * j / k)) for j in range(k) if j % (k // 2)]

    def __post_init__(self) -> None:
        for name in ("tau_s", "a_max_m_s2", "v_max_h_m_s", "v_max_up_m_s", "v_max_down_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        if not 0.0 < self.a_vertical_share < 1.0:
            raise ValueError(f"a_vertical_share must be in (0, 1), got {self.a_vertical_share}")
        if self.sides < 4 or self.sides % 4:
            raise ValueError(f"sides must be a positive multiple of 4, got {self.sides}")


@dataclass(frozen=True)
class MpcWeights:
    position: float = 0.1  # on the profile between the boundaries
    knot: float = 300.0  # on the planned positions at the step boundaries
    velocity: float = 0.05
    smooth: float = 0.01  # on u_i − u_{i−1}
    slack: float = 1e6  # per metre outside the box (linear and squared): above any tracking gradient


@dataclass(frozen=True)
class MpcSolution:
    """One solve. `ok` False: `status` says why and the arrays are None."""

    ok: bool
    status: str
    solve_time_s: float
    commands: Array | None = None  # (N, 3) velocity commands
    positions: Array | None = None  # (N, 3) predicted p_1..p_N
    velocities: Array | None = None  # (N, 3) predicted v_1..v_N
    slack_m: float = 0.0


class VelocityLoopMpc:
    """Build once (`__init__`, tens of ms), solve many (`solve`)."""

    def __init__(self, model: LoopModel, horizon: int = 15, stage_s: float = 0.1,
                 weights: MpcWeights = MpcWeights(), qp_solver: str = "qpoases") -> None:
        import casadi as ca  # not in the lean install unless it earns its place: see docs/tracker.md

        if not ca.has_conic(qp_solver):
            raise RuntimeError(f"casadi {ca.__version__} has no QP plugin {qp_solver!r}")
        if horizon < 2 or not stage_s > 0:
            raise ValueError(f"horizon must be >= 2 and stage_s positive, got {horizon}, {stage_s}")
        self.model, self.N, self.h, self.weights, self.qp_solver = model, horizon, stage_s, weights, qp_solver
        N, h, tau = horizon, stage_s, model.tau_s
        e = math.exp(-h / tau)
        U = ca.SX.sym("u", 3, N)
        s = ca.SX.sym("s")
        x0 = ca.SX.sym("x0", 6)
        rp = ca.SX.sym("rp", 3, N)
        rv = ca.SX.sym("rv", 3, N)
        w = ca.SX.sym("w", N)
        u_prev = ca.SX.sym("u_prev", 3)
        p, v = x0[0:3], x0[3:6]
        f = weights.slack * (s + s * s)
        acc, pos, udiag = [], [], []
        normals = model.diagonal_normals()
        last = u_prev
        for i in range(N):
            u = U[:, i]
            v_next = u + (v - u) * e
            p = p + h * u + tau * (1 - e) * (v - u)
            a = (v_next - v) / h
            v = v_next
            d = p - rp[:, i]
            dv = v - rv[:, i]
            du = u - last
            f += w[i] * ca.dot(d, d) + weights.velocity * ca.dot(dv, dv) + weights.smooth * ca.dot(du, du)
            last = u
            acc.append(ca.vertcat(a[0], a[1], *[c * a[0] + sn * a[1] for c, sn in normals], a[2]))
            udiag.append(ca.vertcat(*[c * u[0] + sn * u[1] for c, sn in normals]))
            pos.append(ca.vertcat(p + s, p - s))
        g = ca.vertcat(*acc, *udiag, *pos)
        x = ca.vertcat(ca.vec(U), s)
        par = ca.vertcat(x0, ca.vec(rp), ca.vec(rv), w, u_prev)
        opts: dict[str, Any] = {"error_on_fail": False}
        if qp_solver == "qpoases":
            opts.update(printLevel="none", sparse=False, enableRegularisation=True)
        elif qp_solver == "osqp":
            opts.update(osqp={"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5, "polish": True}, warm_start_primal=True)
        self._solver = ca.qpsol("tracker_mpc", qp_solver, {"x": x, "p": par, "f": f, "g": g}, opts)
        # predicted states as a function of (x, p), for the result and the feedforward
        states = []
        p, v = x0[0:3], x0[3:6]
        for i in range(N):
            u = U[:, i]
            v_next = u + (v - u) * e
            p = p + h * u + tau * (1 - e) * (v - u)
            v = v_next
            states.append(ca.vertcat(p, v))
        self._predict = ca.Function("predict", [x, par], [ca.horzcat(*states)])
        # constant bounds
        ah = model.a_max_m_s2 * math.sqrt(1.0 - model.a_vertical_share**2) * model.inscription
        az = model.a_max_m_s2 * model.a_vertical_share
        a_hi = np.tile([ah] * (2 + len(normals)) + [az], N)
        vh = model.v_max_h_m_s * model.inscription
        self._lbg_acc, self._ubg_acc = -a_hi, a_hi
        self._udiag = np.full(len(normals) * N, vh)
        self._vh = vh
        self._x0_guess = np.zeros(3 * N + 1)
        # one solve at build time: the plugin's first call loads and allocates, never inside the stream
        zeros = np.zeros((N, 3))
        self.solve(np.zeros(6), zeros, zeros, np.ones(N), np.zeros(3), np.full(3, -1.0), np.full(3, 1.0), 1.0)

    def solve(self, state: Array, ref_positions: Array, ref_velocities: Array, stage_weights: Array,
              u_prev: Array, box_lo: Array, box_hi: Array, v_max_axis_m_s: float, warm: bool = True) -> MpcSolution:
        """One solve from `state` [p, v] (6,); references (N, 3) at the stage ends; box (3,) each. `warm`: start
        from the last solution (False: from zero, so the result depends on this call's numbers only)."""
        N = self.N
        m = self.model
        par = np.concatenate([np.asarray(state, float), np.asarray(ref_positions, float).T.ravel(order="F"),
                              np.asarray(ref_velocities, float).T.ravel(order="F"), np.asarray(stage_weights, float),
                              np.asarray(u_prev, float)])
        vx = min(self._vh, v_max_axis_m_s)
        lbu = np.tile([-vx, -vx, -min(m.v_max_down_m_s, v_max_axis_m_s)], N)
        ubu = np.tile([vx, vx, min(m.v_max_up_m_s, v_max_axis_m_s)], N)
        lbx = np.concatenate([lbu, [0.0]])
        ubx = np.concatenate([ubu, [np.inf]])
        lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
        inf3 = np.full(3, np.inf)
        lbg = np.concatenate([self._lbg_acc, -self._udiag, *([np.concatenate([lo, -inf3])] * N)])
        ubg = np.concatenate([self._ubg_acc, self._udiag, *([np.concatenate([inf3, hi])] * N)])
        t0 = time.perf_counter()
        try:
            out = self._solver(x0=self._x0_guess if warm else np.zeros_like(self._x0_guess), p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        except RuntimeError as exc:  # casadi raises on a malformed call or a solver crash
            return MpcSolution(False, f"solver error: {str(exc).splitlines()[0][:200]}", time.perf_counter() - t0)
        dt = time.perf_counter() - t0
        stats = self._solver.stats()
        if not stats.get("success", False):
            return MpcSolution(False, f"{self.qp_solver}: {stats.get('return_status', 'failed')}", dt)
        x = np.asarray(out["x"], float).ravel()
        if not np.all(np.isfinite(x)):
            return MpcSolution(False, f"{self.qp_solver}: non-finite solution", dt)
        self._x0_guess = x
        states = np.asarray(self._predict(x, par), float)  # (6, N)
        U = x[:3 * N].reshape(N, 3)
        return MpcSolution(True, "optimal", dt, U, states[0:3].T.copy(), states[3:6].T.copy(), float(x[-1]))


def held_response(model: LoopModel, state: Array, command: Array, duration_s: float, substep_s: float = 0.02) -> Array:
    """Position after holding `command` for `duration_s` from `state` [p, v]: the lag with the acceleration
    limit on the norm (which the QP's linear model leaves out), integrated in substeps."""
    n = max(1, math.ceil(duration_s / substep_s - 1e-9))
    h = duration_s / n
    keep = 1.0 - math.exp(-h / model.tau_s)
    p, v, u = np.array(state[0:3], float), np.array(state[3:6], float), np.asarray(command, float)
    for _ in range(n):
        dv = (u - v) * keep
        a = float(np.linalg.norm(dv)) / h
        if a > model.a_max_m_s2:
            dv *= model.a_max_m_s2 / a
        v_new = v + dv
        p += 0.5 * h * (v + v_new)
        v = v_new
    return p


def shoot_held_command(model: LoopModel, state: Array, target_enu_m: Array, command: Array, duration_s: float,
                       lo: Array, hi: Array, iterations: int = 8) -> Array:
    """The command that, held for `duration_s`, ends at `target_enu_m` under `held_response` (within [lo, hi]):
    the QP's first command corrected for the acceleration limit. Secant steps on the unsaturated slope
    ∂p/∂u = h − τ(1 − e^{−h/τ}), which is the saturated one's upper bound, so the steps do not overshoot."""
    slope = duration_s - model.tau_s * (1.0 - math.exp(-duration_s / model.tau_s))
    u = np.clip(np.asarray(command, float), lo, hi)
    for _ in range(iterations):
        miss = np.asarray(target_enu_m, float) - held_response(model, state, u, duration_s)
        if float(np.max(np.abs(miss))) < 1e-3:
            break
        u = np.clip(u + miss / slope, lo, hi)
    return u
