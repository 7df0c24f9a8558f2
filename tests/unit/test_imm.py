"""Motion hypotheses: the IMM filter, its fusion and the mixture prediction (issue 21, part 2)."""
import numpy as np
import pytest
from pydantic import ValidationError

from companion import schema
from companion.core import radar
from companion.core.estimation import fusion, imm
from companion.core.estimation.particle_filter import sample_gaussian
from companion.core.estimation.prediction import predict_trajectory
from companion.core.models import PointMassModel

MODEL = PointMassModel(1.0, 0.2, 3.25)
Q = np.diag([1, 1, 1, 0.5, 0.5, 0.5])
SIGMA = np.diag([0.5, np.pi / 50, np.pi / 50])
R = 20.0
U_MAX = 10.0
P0 = np.diag([2.0, 2.0, 2.0, 0.8, 0.8, 0.8])


def test_switching_matrix_is_row_stochastic_and_checked():
    P = imm.switching_matrix(4, 0.9)
    assert np.allclose(P.sum(axis=1), 1.0) and np.allclose(np.diag(P), 0.9)
    assert np.allclose(P[0, 1:], 0.1 / 3)
    with pytest.raises(ValueError):
        imm.switching_matrix(3, 0.0)
    with pytest.raises(ValueError, match="transition"):
        imm.IMMFilter(imm.default_hypotheses(MODEL, Q, U_MAX), SIGMA, R, 100, transition=np.eye(2))


@pytest.mark.parametrize("bad", [[0.5, 0.5, 0.1, 0.0], [1.2, -0.2, 0.0, 0.0], [np.nan, 1.0, 0.0, 0.0], [1.0, 0.0]])
def test_model_probabilities_are_checked(bad):
    with pytest.raises(ValueError, match="model_probabilities"):
        imm.check_probabilities(np.array(bad), 4)


def test_default_hypotheses_sizes_the_manoeuvre_noise_by_u_max():
    hyps = {h.name: h for h in imm.default_hypotheses(MODEL, Q, U_MAX)}
    assert tuple(hyps) == imm.MODEL_NAMES
    a = U_MAX / MODEL.mass
    assert hyps["manoeuvre"].Q[3, 3] == pytest.approx(Q[3, 3] + a**2)
    assert hyps["cv"].model.eta == 0.0 and np.allclose(hyps["cv"].Q, 4 * Q)
    assert [h.name for h in imm.default_hypotheses(MODEL, Q, U_MAX, with_p1=False)] == ["cv", "manoeuvre", "land"]


def test_land_feedback_reaches_its_setpoint_within_the_force_bound():
    h = {h.name: h for h in imm.default_hypotheses(MODEL, Q, U_MAX)}["land"]
    x = np.array([0.0, 0.0, 30.0, 12.0, -9.0, 0.0])
    for _ in range(15):
        u = h.control(x, np.zeros(3))
        assert np.all(np.abs(u) <= U_MAX + 1e-12)
        x = MODEL.step(x, u)
    assert np.allclose(x[3:6], [0.0, 0.0, -imm.LAND_DESCENT_M_S], atol=1e-9)


def test_one_hypothesis_predicts_as_eq_state_prediction(rng):
    h = imm.default_hypotheses(MODEL, Q, U_MAX)[:1]
    mean = np.array([10.0, 20.0, 30.0, 3.0, -2.0, 0.5])
    u = rng.normal(size=(1, 5, 3))
    mix = imm.predict_mixture(h, mean, P0, np.ones(1), u)
    m, P = predict_trajectory(MODEL, mean, P0, u[0], Q)
    assert np.allclose(mix.means, m) and np.allclose(mix.covs, P)


def test_mixture_prediction_matches_a_monte_carlo_of_the_mixture(rng):
    hyps = imm.default_hypotheses(MODEL, Q, U_MAX)
    p = np.array([0.5, 0.2, 0.2, 0.1])
    mean = np.array([50.0, 50.0, 30.0, 10.0, 10.0, 0.0])
    controls = np.zeros((4, 5, 3))
    controls[0] = 6.5  # p1: a thrust that keeps 10 m/s against the drag
    mix = imm.predict_mixture(hyps, mean, P0, p, controls)
    # oracle: draw the model, then the state from that model's Gaussian at each τ
    n = 200_000
    k = rng.choice(4, size=n, p=p)
    for tau in (0, 4):
        draws = np.empty((n, 6))
        for m in range(4):
            sel = k == m
            draws[sel] = sample_gaussian(mix.model_means[m, tau], _branch_cov(hyps[m], mean, controls[m], tau),
                                         int(sel.sum()), rng)
        assert np.allclose(draws.mean(axis=0), mix.means[tau], atol=0.1)
        assert np.allclose(np.cov(draws.T), mix.covs[tau], rtol=0.03, atol=0.3)
    # the spread of the means makes the mixture wider than any branch's weighted average
    avg = np.einsum("m,mij->ij", p, np.stack([_branch_cov(h, mean, controls[m], 4) for m, h in enumerate(hyps)]))
    assert np.trace(mix.covs[4]) > np.trace(avg) + 1.0


def _branch_cov(h, mean, controls, tau):
    return predict_trajectory(h.model, mean, P0, imm.branch_controls(h, mean, controls), h.Q)[1][tau]


def test_reset_sets_give_the_fused_moments_and_keep_the_model_difference(rng):
    a = sample_gaussian(np.array([0.0, 0, 30, 10, 10, 0]), P0, 3000, rng)
    b = sample_gaussian(np.array([0.0, 0, 30, 2, 2, -2]), P0, 3000, rng)
    p = np.array([0.7, 0.3])
    mu_f = np.array([5.0, 6.0, 29.0, 8.0, 8.0, -0.5])
    P_f = np.diag([1.0, 1.0, 1.0, 2.0, 2.0, 0.5])
    out = imm.reset_sets([a, b], p, mu_f, P_f)
    w = np.r_[np.full(3000, 0.7 / 3000), np.full(3000, 0.3 / 3000)]
    pool = np.vstack(out)
    m = w @ pool
    d = pool - m
    assert np.allclose(m, mu_f, atol=1e-9)
    assert np.allclose((w[:, None] * d).T @ d, P_f, atol=1e-9)
    assert out[0][:, 3].mean() > out[1][:, 3].mean() + 1.0  # the fast branch stays the fast one


def test_model_probabilities_fuse_by_the_ci_weight():
    a, b = np.array([0.7, 0.1, 0.1, 0.1]), np.array([0.1, 0.1, 0.1, 0.7])
    assert np.allclose(fusion.fuse_model_probabilities(a, b, 1.0), a)
    assert np.allclose(fusion.fuse_model_probabilities(a, b, 0.0), b)
    g = np.sqrt(a * b)
    assert np.allclose(fusion.fuse_model_probabilities(a, b, 0.5), g / g.sum())


def test_fuse_chain_with_models_keeps_the_gaussian_chain(rng):
    est = []
    for j in (3, 1, 2):
        A = rng.normal(size=(6, 6))
        p = rng.dirichlet(np.ones(4))
        est.append((j, rng.normal(size=6), A @ A.T + np.eye(6), p))
    m, P, p = fusion.fuse_chain_with_models(est)
    m0, P0_ = fusion.fuse_chain([(j, mu, C) for j, mu, C, _ in est])
    assert np.allclose(m, m0) and np.allclose(P, P0_)
    assert p.shape == (4,) and p.sum() == pytest.approx(1.0) and np.all(p > 0)


def test_estimate_message_carries_validated_model_probabilities():
    base = dict(sender="1", time_pertaining=1.0, time_sent=1.0, step=1, mean_enu=[0.0] * 6,
                covariance_enu=np.eye(6).tolist(), detected=True)
    ok = schema.Estimate(**base, model_probabilities={"p1": 0.7, "cv": 0.1, "manoeuvre": 0.1, "land": 0.1})
    assert ok.model_probabilities["p1"] == 0.7
    assert schema.Estimate(**base).model_probabilities is None
    for bad in ({"p1": 0.5, "cv": 0.1}, {"p1": 1.2, "cv": -0.2}, {"p1": float("nan"), "cv": 1.0}, {"jump": 1.0}, {}):
        with pytest.raises(ValidationError):
            schema.Estimate(**base, model_probabilities=bad)


def _track(seed: int, k0: int, steps: int) -> np.ndarray:
    """One agent that follows the target at 8 m (so it detects every step) and an IMM filter in the
    Gaussian-reset loop. The target flies straight at 8 m/s (p1 = the thrust that holds it), then from
    k0 brakes with its full force and dives. Returns the model probabilities per step (steps, M)."""
    rng = np.random.default_rng(seed)
    hyps = imm.default_hypotheses(MODEL, Q, U_MAX)
    f = imm.IMMFilter(hyps, SIGMA, R, 500)
    x = np.array([50.0, 50.0, 40.0, 8.0, 8.0, 0.0])
    cruise = np.array([0.2 * 3.25 * 8.0, 0.2 * 3.25 * 8.0, 0.0])
    belief = imm.Belief(x + sample_gaussian(np.zeros(6), P0, 1, rng)[0], P0, f.initial_probabilities())
    controls = np.zeros((4, 3))
    controls[0] = cruise
    out = []
    for t in range(steps):
        if t >= k0:
            u = np.clip(-MODEL.mass / MODEL.dt * MODEL.phi * x[3:6], -U_MAX, U_MAX)
            u[2] = -U_MAX
        else:
            u = cruise
        x = MODEL.step(x, u) + sample_gaussian(np.zeros(6), Q, 1, rng)[0]
        agent = x[0:3] + np.array([8.0, 0.0, 0.0])
        y = radar.simulate(x[0:3], agent, R, SIGMA, rng)
        r = f.step(belief, controls, y, agent, rng)
        belief = r.belief()
        out.append(r.model_probabilities)
    return np.array(out)


def test_model_probabilities_switch_within_a_few_steps_of_a_known_manoeuvre():
    k0, seeds = 6, range(20)
    runs = np.stack([_track(s, k0, k0 + 4) for s in seeds])  # (seeds, steps, M)
    names = imm.MODEL_NAMES
    p1, manoeuvring = runs[..., names.index("p1")], runs[..., names.index("manoeuvre")] + runs[..., names.index("land")]
    # before the manoeuvre the paper's model explains the flight
    assert np.mean(p1[:, k0 - 1] > manoeuvring[:, k0 - 1]) >= 0.8
    # within 3 steps of it the manoeuvring models take over, in nearly every seed
    switched = np.array([np.any(manoeuvring[i, k0:k0 + 3] > 0.5) for i in range(len(seeds))])
    assert switched.mean() >= 0.85
    assert np.mean(manoeuvring[:, k0 + 2]) > np.mean(manoeuvring[:, k0 - 1]) + 0.3


def test_one_p1_branch_per_goal_candidate_and_their_probabilities():
    hyps = imm.default_hypotheses(MODEL, Q, U_MAX, goal_candidates=3)
    names = [h.name for h in hyps]
    assert names == ["p1:0", "p1:1", "p1:2", "cv", "manoeuvre", "land"]
    f = imm.IMMFilter(hyps, SIGMA, R, 50)
    p0 = f.initial_probabilities(0.6)
    assert np.allclose(p0, [0.2, 0.2, 0.2, 0.4 / 3, 0.4 / 3, 0.4 / 3])
    p = np.array([0.1, 0.5, 0.2, 0.1, 0.05, 0.05])
    assert np.allclose(imm.goal_probabilities(names, p), [0.125, 0.625, 0.25])
    r = imm.IMMResult(np.zeros(6), np.eye(6), np.zeros((1, 6)), False, 1.0, True, 0, tuple(names), p)
    by_kind = r.probabilities_by_name()
    assert by_kind == pytest.approx({"p1": 0.8, "cv": 0.1, "manoeuvre": 0.05, "land": 0.05})
    schema.Estimate(sender="1", time_pertaining=0.0, time_sent=0.0, step=0, mean_enu=[0.0] * 6,
                    covariance_enu=np.eye(6).tolist(), detected=True, model_probabilities=by_kind)


def test_goal_branches_find_the_goal_the_target_flies_to():
    # the target thrusts toward candidate 1 (east); the branches for the other two push north-east / north
    dirs = np.array([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]) / np.array([[np.sqrt(2)], [1.0], [1.0]])
    hits = 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        f = imm.IMMFilter(imm.default_hypotheses(MODEL, Q, U_MAX, goal_candidates=3), SIGMA, R, 400)
        x = np.array([0.0, 0.0, 30.0, 5.0, 5.0, 0.0])
        belief = imm.Belief(x, P0, f.initial_probabilities())
        controls = np.zeros((6, 3))
        controls[0:3] = U_MAX * dirs
        for _ in range(6):
            x = MODEL.step(x, controls[1]) + sample_gaussian(np.zeros(6), Q, 1, rng)[0]
            agent = x[0:3] + np.array([0.0, 8.0, 0.0])
            r = f.step(belief, controls, radar.simulate(x[0:3], agent, R, SIGMA, rng), agent, rng)
            belief = r.belief()
        hits += int(np.argmax(imm.goal_probabilities(f.names, r.model_probabilities)) == 1)
    assert hits >= 9
