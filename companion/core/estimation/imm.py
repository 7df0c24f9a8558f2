"""Several motion hypotheses for the target: an interacting-multiple-model mixture in the filter and the prediction.

The paper's filter and prediction assume one transition, P1 toward a known goal
(eq. target_dynamics with the controls of P1). A target that lands, turns, evades or
flies elsewhere breaks it. Here the transition density is a Markov-switched mixture
over hypotheses m (default `default_hypotheses`):

* ``p1``        – P1 toward the believed goal: Φ, Γu_m with u_m from P1, Q (the paper's model);
* ``cv``        – near-constant velocity: no drag (η = 0), u = 0, 4Q;
* ``manoeuvre`` – unknown input: no drag (a manoeuvring drone keeps its speed), u = 0, Q plus
  the velocity change the target's u_max can make in a step ((u_max Δt / m)² per axis) –
  turning, jinking, evading;
* ``land``      – the fail-safe of a jammed drone: the force (within ±u_max) that drives the
  velocity to (0, 0, −v_descent) as fast as the bound allows, per particle, and 2Q plus the
  manoeuvre's vertical terms (a descent may be faster than v_descent).

Each agent keeps one particle set per hypothesis (its local, model-conditional posterior);
the team exchanges only the collapsed Gaussian and the model probabilities. One step:

1. fusion feedback (docs/architecture.md "One planning step", 3: the Gaussian reset): the agent's sets are mapped by
   the affine x ↦ μ_f + A (x − μ_l), A = L_f L_l⁻¹ (Cholesky factors), so the mixture's mean
   and covariance become the fused (μ_f, P_f) while the differences between the models
   (a landing branch's lower speed, say) are kept (`reset_sets`); without sets (first step,
   a new agent) every set is drawn from N(μ_f, P_f);
2. interaction: c = pᵀΠ (Π the Markov switching matrix) and model j's prior set is drawn
   from the sets i with the mixing probabilities Π_ij p_i / c_j;
3. each hypothesis predicts its set; the measurement weighs all of them
   (`particle_filter.mixture_update`, with the re-seeding of a far return); the model
   probabilities become c_m Λ_m / Σ c_k Λ_k (Λ_m the model's evidence);
4. the EAP mean and covariance of the whole weighted set (eq. EAP), which include the spread
   of the model means, are the local estimate; each model's set is resampled for the next step.

The velocity a hypothesis implies shows in the measurement only one step later (position
integrates velocity), which is why the sets must persist: with one Gaussian carried between
steps (GPB1) every model would start each step from the same velocity and the model
probabilities would barely move.

Fusion: covariance intersection is the normalised weighted geometric mean of the two
Gaussians, so the model probabilities are fused the same way with the same ω:
p ∝ p₁^ω p₂^(1−ω) (`fusion.fuse_chain_with_models`). The prediction over the horizon
is the mixture's (`predict_mixture`).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.core.estimation.particle_filter import (
    FilterResult, Reseed, eap, mixture_update, predict, sample_gaussian, systematic_resample,
)
from companion.core.estimation.prediction import predict_trajectory
from companion.core.models import PointMassModel

Array = NDArray[np.float64]

#: names of the default hypotheses, in the order the arrays use (also the schema's keys)
MODEL_NAMES = ("p1", "cv", "manoeuvre", "land")
#: descent speed of the land hypothesis (m/s): a multirotor's auto-land
LAND_DESCENT_M_S = 2.0
#: smallest model probability kept after an update, so no hypothesis is locked out for good
PROBABILITY_FLOOR = 1e-3


@dataclass(frozen=True)
class MotionHypothesis:
    """One transition density N(Φx + Γu, Q) of the mixture.

    u is the caller's per-step input, unless `velocity_setpoint` is set: then u is the state
    feedback u(x) = clip(m/Δt · (v_sp − (1−η) v), ±u_max) (`feedback_control`), per particle.
    """

    name: str  # "p1", "cv", "manoeuvre", "land"; "p1:k" for P1 toward goal candidate k
    model: PointMassModel
    Q: Array
    velocity_setpoint: Array | None = None
    u_max: float = 0.0

    @property
    def kind(self) -> str:
        """The name without a candidate index: the key of `companion.schema.Estimate.model_probabilities`."""
        return self.name.split(":")[0]

    def control(self, states: Array, given: Array) -> Array:
        """The input for `states` (N, 6) or (6,): the given one, or the feedback toward the set-point."""
        if self.velocity_setpoint is None:
            return np.asarray(given, float)
        return feedback_control(self.model, states, self.velocity_setpoint, self.u_max)


def feedback_control(model: PointMassModel, states: Array, velocity_setpoint: Array, u_max: float) -> Array:
    """The force within ±u_max that brings the next velocity closest to the set-point (eq. target_dynamics)."""
    v = np.asarray(states, float)[..., 3:6]
    u = model.mass / model.dt * (np.asarray(velocity_setpoint, float) - model.phi * v)
    return np.clip(u, -u_max, u_max)


def default_hypotheses(
    model: PointMassModel, Q: Array, u_max: float, with_p1: bool = True, goal_candidates: int = 1,
) -> tuple[MotionHypothesis, ...]:
    """p1 (the paper's model), cv (η = 0, 4Q), manoeuvre (η = 0, Q + the u_max step), land.

    `with_p1=False`: no goal believed, no p1. `goal_candidates` = K > 1: one P1 hypothesis per candidate
    goal, "p1:0".."p1:K-1" (the caller gives each its P1 control): the goal is then estimated by the
    filter itself (`goal_probabilities`), each branch keeping the velocity history its goal implies.
    """
    Q = np.asarray(Q, float)
    a = u_max / model.mass  # m/s² the target's force bound allows per axis
    qv, qp = (a * model.dt) ** 2, (0.5 * a * model.dt**2) ** 2
    hyps = [
        MotionHypothesis("cv", PointMassModel(model.dt, 0.0, model.mass), 4.0 * Q),
        MotionHypothesis("manoeuvre", PointMassModel(model.dt, 0.0, model.mass), Q + np.diag([qp, qp, qp, qv, qv, qv])),
        MotionHypothesis("land", model, 2.0 * Q + np.diag([0.0, 0.0, qp, 0.0, 0.0, qv]),
                         np.array([0.0, 0.0, -LAND_DESCENT_M_S]), u_max),
    ]
    if with_p1:
        if goal_candidates > 1:
            hyps[0:0] = [MotionHypothesis(f"p1:{k}", model, Q) for k in range(goal_candidates)]
        else:
            hyps.insert(0, MotionHypothesis("p1", model, Q))
    return tuple(hyps)


def switching_matrix(n: int, stay: float = 0.9) -> Array:
    """Markov matrix Π (rows: from, columns: to) keeping a model with probability `stay`, else switching uniformly."""
    if n < 1:
        raise ValueError(f"need at least one model, got {n}")
    if not (0.0 < stay <= 1.0):
        raise ValueError(f"stay must be in (0, 1], got {stay}")
    if n == 1:
        return np.ones((1, 1))
    P = np.full((n, n), (1.0 - stay) / (n - 1))
    np.fill_diagonal(P, stay)
    return P


def floor_probabilities(p: Array, floor: float = PROBABILITY_FLOOR) -> Array:
    """Normalised probabilities with every entry at least about `floor`."""
    q = np.maximum(np.asarray(p, float), floor)
    return q / q.sum()


def check_probabilities(p: Array, n: int) -> Array:
    """`p` as a float array of n finite, non-negative entries summing to 1 (1e-6); ValueError otherwise."""
    a = np.asarray(p, float)
    if a.shape != (n,):
        raise ValueError(f"model_probabilities: expected {n} entries, got shape {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0) or abs(a.sum() - 1.0) > 1e-6:
        raise ValueError(f"model_probabilities must be finite, >= 0 and sum to 1, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class Belief:
    """The Gaussian the team carries between steps plus its model probabilities."""

    mean: Array  # (6,)
    cov: Array  # (6, 6)
    model_probabilities: Array  # (M,), in the filter's hypothesis order
    #: this agent's model-conditional particle sets from its last update (local, never broadcast); None: none yet
    model_particles: tuple[Array, ...] | None = None


@dataclass(frozen=True)
class IMMResult(FilterResult):
    """A FilterResult plus the model probabilities after the update and each model's evidence."""

    model_names: tuple[str, ...] = ()
    model_probabilities: Array = field(default_factory=lambda: np.ones(1))
    log_evidence: Array = field(default_factory=lambda: np.zeros(1))

    model_particles: tuple[Array, ...] = ()

    def belief(self) -> Belief:
        return Belief(self.mean, self.cov, self.model_probabilities, self.model_particles or None)

    def model_means(self) -> Array:
        """(M, 6) mean of each model's posterior set."""
        return np.stack([x.mean(axis=0) for x in self.model_particles])

    def probabilities_by_name(self) -> dict[str, float]:
        """{kind: probability}, p1 branches summed: the `model_probabilities` field of `companion.schema.Estimate`."""
        out: dict[str, float] = {}
        for n, p in zip(self.model_names, self.model_probabilities):
            k = n.split(":")[0]
            out[k] = out.get(k, 0.0) + float(p)
        return out


@dataclass
class IMMFilter:
    """The Gaussian-reset particle filter (docs/architecture.md "One planning step", 3) over a Markov-switched set of hypotheses.

    `n_particles` are predicted per hypothesis from the same prior draws; `reseed` (on by
    default) re-seeds from a detection that no hypothesis explains.
    """

    hypotheses: Sequence[MotionHypothesis]
    Sigma: Array
    radius: float
    n_particles: int = 1500
    transition: Array | None = None  # Π (M, M); None: switching_matrix(M, 0.9)
    reseed: Reseed | None = Reseed()

    def __post_init__(self) -> None:
        if self.n_particles < 10:
            raise ValueError(f"n_particles must be at least 10, got {self.n_particles}")
        if not self.hypotheses:
            raise ValueError("hypotheses: need at least one motion hypothesis")
        M = len(self.hypotheses)
        if self.transition is None:
            self.transition = switching_matrix(M)
        T = np.asarray(self.transition, float)
        if T.shape != (M, M) or np.any(T < 0) or not np.allclose(T.sum(axis=1), 1.0):
            raise ValueError(f"transition must be a ({M}, {M}) row-stochastic matrix")
        self.transition = T

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(h.name for h in self.hypotheses)

    def initial_probabilities(self, p1_share: float = 0.8) -> Array:
        """A prior over the hypotheses: `p1_share` on the p1 branches (split evenly) when present, the rest even."""
        M = len(self.hypotheses)
        is_p1 = np.array([h.kind == "p1" for h in self.hypotheses])
        if not is_p1.any() or is_p1.all():
            return np.full(M, 1.0 / M)
        return np.where(is_p1, p1_share / is_p1.sum(), (1.0 - p1_share) / (~is_p1).sum())

    def step(
        self, prior: Belief, controls: Array, measurement: Array | None, agent_pos: Array, rng: np.random.Generator,
    ) -> IMMResult:
        """One filter step: switch (c = pᵀΠ), predict per hypothesis, weigh, collapse (eq. EAP), resample.

        `controls` (M, 3): each hypothesis' input u_t (P1's first control for p1, zeros for the others).
        """
        M = len(self.hypotheses)
        p = check_probabilities(prior.model_probabilities, M)
        u = np.asarray(controls, float).reshape(M, 3)
        T = self.transition
        c = p @ T  # type: ignore[operator]
        sets = self._prior_sets(prior, p, rng)
        pool = np.vstack(sets)
        mixed = []
        for j in range(M):
            mix = T[:, j] * p / c[j]  # type: ignore[index]
            w = np.concatenate([np.full(x.shape[0], mix[i] / x.shape[0]) for i, x in enumerate(sets)])
            mixed.append(pool[systematic_resample(w / w.sum(), rng, self.n_particles)])
        predicted = [predict(x, h.model, h.control(x, u[m]), h.Q, rng)
                     for m, (h, x) in enumerate(zip(self.hypotheses, mixed))]
        return self._finish(predicted, c, measurement, agent_pos, rng)

    def _prior_sets(self, prior: Belief, p: Array, rng: np.random.Generator) -> list[Array]:
        M = len(self.hypotheses)
        if prior.model_particles is None or len(prior.model_particles) != M:
            x0 = sample_gaussian(prior.mean, prior.cov, self.n_particles, rng)
            return [x0] * M
        return reset_sets(list(prior.model_particles), p, prior.mean, prior.cov)

    def initial_update(
        self, prior: Belief, measurement: Array | None, agent_pos: Array, rng: np.random.Generator,
    ) -> IMMResult:
        """The update of the prior N(μ0, P0) at t = 0, with no transition (the prior is already of x_0)."""
        M = len(self.hypotheses)
        p = check_probabilities(prior.model_probabilities, M)
        x0 = sample_gaussian(prior.mean, prior.cov, self.n_particles, rng)
        return self._finish([x0] * M, p, measurement, agent_pos, rng)

    def _finish(self, predicted: list[Array], c: Array, measurement: Array | None, agent_pos: Array,
                rng: np.random.Generator) -> IMMResult:
        up = mixture_update(predicted, c, measurement, agent_pos, self.radius, self.Sigma, rng, self.reseed)
        mean, cov = eap(up.particles, up.weights)
        ess = float(1.0 / np.sum(up.weights**2))
        resampled = up.particles[systematic_resample(up.weights, rng, self.n_particles)]
        # split the weighted pool back into model-conditional sets; born particles join every model in
        # proportion to its posterior probability from the predicted evidence
        n = [x.shape[0] for x in predicted]
        edges = np.concatenate([[0], np.cumsum(n)])
        born_x, born_w = up.particles[edges[-1]:], up.weights[edges[-1]:]
        model_w = np.array([up.weights[edges[m]:edges[m + 1]].sum() for m in range(len(n))])
        model_w = model_w + born_w.sum() * up.model_probabilities
        sets = []
        for m in range(len(n)):
            xs = np.vstack([up.particles[edges[m]:edges[m + 1]], born_x])
            ws = np.concatenate([up.weights[edges[m]:edges[m + 1]], born_w * up.model_probabilities[m]])
            tot = ws.sum()
            ws = ws / tot if tot > 0 else np.full(ws.shape[0], 1.0 / ws.shape[0])
            sets.append(xs[systematic_resample(ws, rng, self.n_particles)])
        probs = floor_probabilities(model_w / model_w.sum() if model_w.sum() > 0 else up.model_probabilities)
        return IMMResult(mean, cov, resampled, up.degenerate, ess, measurement is not None, up.reseeded,
                         self.names, probs, up.log_evidence, tuple(sets))


def _chol(cov: Array) -> Array:
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, v = np.linalg.eigh(c)
    return np.linalg.cholesky((v * np.maximum(w, 1e-6 * max(1.0, float(w.max())))) @ v.T)


def reset_sets(sets: list[Array], probabilities: Array, mean: Array, cov: Array) -> list[Array]:
    """The sets mapped by x ↦ μ + A (x − μ_l), A = L L_l⁻¹, so that their mixture (weights p_m / n_m) has
    mean μ and covariance P exactly: the fused Gaussian fed back, the models' differences kept."""
    w = np.concatenate([np.full(x.shape[0], p / x.shape[0]) for p, x in zip(probabilities, sets)])
    w = w / w.sum()
    pool = np.vstack(sets)
    mu_l = w @ pool
    d = pool - mu_l
    P_l = (w[:, None] * d).T @ d
    A = _chol(cov) @ np.linalg.inv(_chol(P_l))
    return [np.asarray(mean, float) + (x - mu_l) @ A.T for x in sets]


def branch_controls(h: MotionHypothesis, mean: Array, given: Array) -> Array:
    """(T, 3) inputs of hypothesis h along its own mean from `mean`: the given ones, or the feedback's."""
    if h.velocity_setpoint is None:
        return np.asarray(given, float)
    out = np.empty_like(np.asarray(given, float))
    x = np.asarray(mean, float)
    for k in range(out.shape[0]):
        out[k] = h.control(x, given[k])
        x = h.model.step(x, out[k])
    return out


def goal_probabilities(names: Sequence[str], model_probabilities: Array) -> Array:
    """(K,) probability of each goal candidate: the "p1:k" branches' probabilities, normalised."""
    idx = [(int(n.split(":")[1]), i) for i, n in enumerate(names) if n.startswith("p1:")]
    if not idx:
        raise ValueError("goal_probabilities: no per-candidate p1 hypotheses")
    p = np.zeros(max(k for k, _ in idx) + 1)
    for k, i in idx:
        p[k] = model_probabilities[i]
    return p / p.sum()


@dataclass(frozen=True)
class MixturePrediction:
    """The predicted target over the horizon as the hypotheses' mixture."""

    means: Array  # (T, 6) Σ_m p_m μ_m(τ): what P3 plans against (X̂_t)
    covs: Array  # (T, 6, 6) Σ_m p_m (P_m(τ) + (μ_m − μ)(μ_m − μ)ᵀ)
    model_means: Array  # (M, T, 6)
    model_probabilities: Array  # (M,)


def predict_mixture(
    hypotheses: Sequence[MotionHypothesis], mean: Array, cov: Array, probabilities: Array, controls: Array,
    start_means: Array | None = None,
) -> MixturePrediction:
    """eq. state_prediction per hypothesis from the fused N(μ, P), mixed with the model probabilities.

    `controls` (M, T, 3): each hypothesis' predicted inputs over the horizon (a feedback hypothesis
    computes its own along its mean, `branch_controls`; its covariance ignores the feedback's
    contraction, which overstates it). Each branch keeps its
    model over the horizon, and the weights are the current probabilities; the mixture
    covariance adds the spread of the branch means, so the uncertainty grows where they disagree.
    `start_means` (M, 6): each branch's own start (the model-conditional means, `IMMResult.model_means`
    after the fusion reset); default: every branch starts at `mean`.
    """
    M = len(hypotheses)
    p = check_probabilities(probabilities, M)
    u = np.asarray(controls, float)
    if u.ndim != 3 or u.shape[0] != M or u.shape[2] != 3:
        raise ValueError(f"controls: expected shape ({M}, T, 3), got {u.shape}")
    starts = np.broadcast_to(np.asarray(mean, float), (M, 6)) if start_means is None else np.asarray(start_means, float)
    branches = [predict_trajectory(h.model, starts[m], cov, branch_controls(h, starts[m], u[m]), h.Q)
                for m, h in enumerate(hypotheses)]
    model_means = np.stack([b[0] for b in branches])  # (M, T, 6)
    model_covs = np.stack([b[1] for b in branches])  # (M, T, 6, 6)
    means = np.einsum("m,mti->ti", p, model_means)
    d = model_means - means[None]
    covs = np.einsum("m,mtij->tij", p, model_covs + d[..., :, None] * d[..., None, :])
    return MixturePrediction(means, 0.5 * (covs + np.swapaxes(covs, 1, 2)), model_means, p)
