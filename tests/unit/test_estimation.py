import numpy as np
import pytest
from scipy.linalg import expm  # noqa: F401  (scipy present; keeps import side effects honest)

from companion.core import radar
from companion.core.estimation import fusion, particle_filter as pf
from companion.core.estimation.prediction import predict_trajectory
from companion.core.models import PointMassModel

MODEL = PointMassModel(1.0, 0.2, 3.25)
Q = np.diag([1, 1, 1, 0.5, 0.5, 0.5])
SIGMA = np.diag([0.5, np.pi / 50, np.pi / 50])
R = 20.0


def _spd(rng, n=6, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n) * 0.1)


# --- covariance intersection -------------------------------------------------

def test_ci_scalar_closed_form():
    # 1-D: tr[(ω/a + (1-ω)/b)^-1] is minimised at the endpoint of the smaller variance
    w = fusion.ci_weight(np.array([[2.0]]), np.array([[5.0]]))
    assert w == pytest.approx(1.0, abs=1e-6)
    w = fusion.ci_weight(np.array([[5.0]]), np.array([[2.0]]))
    assert w == pytest.approx(0.0, abs=1e-6)


def test_ci_diagonal_closed_form():
    # P1 = diag(1, 4), P2 = diag(4, 1): by symmetry ω = 1/2, fused = diag(1.6, 1.6)
    m, P, w = fusion.covariance_intersection(np.zeros(2), np.diag([1.0, 4.0]), np.ones(2), np.diag([4.0, 1.0]))
    assert w == pytest.approx(0.5, abs=1e-6)
    assert np.allclose(P, np.diag([1.6, 1.6]), atol=1e-6)
    assert np.allclose(m, [0.2, 0.8], atol=1e-6)


def test_ci_matches_grid_oracle_and_never_worse(rng):
    for _ in range(8):
        P1, P2 = _spd(rng), _spd(rng, scale=rng.uniform(0.2, 5))
        w = fusion.ci_weight(P1, P2)
        grid = np.linspace(0, 1, 2001)
        I1, I2 = np.linalg.inv(P1), np.linalg.inv(P2)
        tr = [np.trace(np.linalg.inv(g * I1 + (1 - g) * I2)) for g in grid]
        best = grid[int(np.argmin(tr))]
        assert abs(w - best) < 1e-3  # grid resolution 5e-4
        tr_w = np.trace(np.linalg.inv(w * I1 + (1 - w) * I2))
        assert tr_w <= min(tr) + 1e-9
        assert tr_w <= min(np.trace(P1), np.trace(P2)) + 1e-9


def test_ci_weight_never_worse_than_a_bounded_brent_search_on_the_direct_trace(rng):
    from scipy.optimize import minimize_scalar

    for k in range(200):
        P1 = _spd(rng, scale=rng.uniform(0.01, 10))
        P2 = P1 * rng.uniform(0.5, 2.0) + _spd(rng, scale=1e-3) if k % 3 == 0 else _spd(rng, scale=rng.uniform(0.01, 10))
        I1, I2 = np.linalg.inv(P1), np.linalg.inv(P2)
        ref = minimize_scalar(fusion._trace_of_fused, bounds=(0.0, 1.0), args=(I1, I2), method="bounded",
                              options={"xatol": 1e-9})
        best = min(float(ref.fun), fusion._trace_of_fused(0.0, I1, I2), fusion._trace_of_fused(1.0, I1, I2))
        w = fusion.ci_weight(P1, P2)
        assert 0.0 <= w <= 1.0
        assert fusion._trace_of_fused(w, I1, I2) <= best * (1 + 1e-12)


def test_ci_weight_precision_1e6(rng):
    P1, P2 = _spd(rng), _spd(rng)
    w = fusion.ci_weight(P1, P2)
    I1, I2 = np.linalg.inv(P1), np.linalg.inv(P2)
    f = lambda g: np.trace(np.linalg.inv(g * I1 + (1 - g) * I2))  # noqa: E731
    if 1e-6 < w < 1 - 1e-6:
        # stationary point: the derivative changes sign within ±1e-6
        assert f(w) <= f(w - 1e-6) + 1e-12 and f(w) <= f(w + 1e-6) + 1e-12


def test_fuse_chain_id_order_and_errors(rng):
    ests = [(3, rng.normal(size=6), _spd(rng)), (1, rng.normal(size=6), _spd(rng)), (2, rng.normal(size=6), _spd(rng))]
    a = fusion.fuse_chain(ests)
    b = fusion.fuse_chain(list(reversed(ests)))
    assert np.allclose(a[0], b[0]) and np.allclose(a[1], b[1])
    # equals the explicit chain 1 ⊕ 2 ⊕ 3
    by_id = {i: (m, P) for i, m, P in ests}
    m12, P12, _ = fusion.covariance_intersection(*by_id[1], *by_id[2])
    m123, P123, _ = fusion.covariance_intersection(m12, P12, *by_id[3])
    assert np.allclose(a[0], m123) and np.allclose(a[1], P123)
    assert np.trace(a[1]) <= min(np.trace(P) for _, _, P in ests) + 1e-9
    with pytest.raises(ValueError):
        fusion.fuse_chain([])


# --- prediction ----------------------------------------------------------------

def test_prediction_equals_closed_form(rng):
    mu, P = rng.normal(size=6), _spd(rng)
    U = rng.normal(size=(5, 3))
    means, covs = predict_trajectory(MODEL, mu, P, U, Q)
    Phi, Gamma = MODEL.Phi, MODEL.Gamma
    for tau in range(5):
        mp = np.linalg.matrix_power
        m = mp(Phi, tau + 1) @ mu + sum(mp(Phi, i) @ Gamma @ U[tau - i] for i in range(tau + 1))
        C = sum(mp(Phi, i) @ Q @ mp(Phi.T, i) for i in range(tau + 1)) + mp(Phi, tau + 1) @ P @ mp(Phi.T, tau + 1)
        assert np.allclose(means[tau], m) and np.allclose(covs[tau], C)


# --- particle filter ---------------------------------------------------------------

def test_filter_converges_on_simulated_track(rng):
    """A target flying a straight line, one agent riding 10 m beside it, a prior 10 m off:
    the filter converges and beats inverting each measurement on its own."""
    filt = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, n_particles=1500)
    x = np.array([0.0, 0.0, 30.0, 10.0, 0.0, 0.0])
    u = np.array([0.2 * 10.0 * 3.25, 0.0, 0.0])  # force that holds 10 m/s against the drag
    mean, cov = x + np.array([6, -6, 5, 1, -1, 0.5]), np.diag([2, 2, 2, 0.8, 0.8, 0.8]) * 10
    errors, raw = [], []
    for _ in range(25):
        x = MODEL.step(x, u) + pf.sample_gaussian(np.zeros(6), Q, 1, rng)[0]
        agent = x[0:3] + np.array([0.0, 10.0, 0.0])
        y = radar.simulate(x[0:3], agent, R, SIGMA, rng)
        assert y is not None
        res = filt.step(mean, cov, u, y, agent, rng)
        assert not res.degenerate
        mean, cov = res.mean, res.cov
        errors.append(np.linalg.norm(mean[0:3] - x[0:3]))
        raw.append(np.linalg.norm(radar.invert(y, agent) - x[0:3]))
    assert np.mean(errors[-15:]) < 4.0
    assert np.mean(errors[-15:]) < np.mean(raw[-15:])


def test_not_detected_moves_mass_out_of_sphere(rng):
    prior = pf.sample_gaussian(np.array([5.0, 0, 30, 0, 0, 0]), np.eye(6) * 25, 4000, rng)
    agent = np.array([0.0, 0.0, 30.0])
    ll = pf.log_likelihood(prior, None, agent, R, SIGMA)
    w, degenerate = pf.normalise(ll)
    assert not degenerate
    inside = radar.detected(prior[:, 0:3], agent, R)
    assert inside.mean() > 0.5  # most of the prior was inside
    assert w[inside].sum() == 0.0 and np.isclose(w[~inside].sum(), 1.0)
    mean, _ = pf.eap(prior, w)
    assert np.linalg.norm(mean[0:3] - agent) > np.linalg.norm(prior[:, 0:3].mean(axis=0) - agent)


def test_detection_likelihood_zero_outside_range(rng):
    particles = np.array([[10.0, 0, 0, 0, 0, 0], [30.0, 0, 0, 0, 0, 0]])
    y = radar.measure(np.array([10.0, 0, 0]), np.zeros(3))
    ll = pf.log_likelihood(particles, y, np.zeros(3), R, SIGMA)
    assert np.isfinite(ll[0]) and ll[1] == -np.inf


def test_all_zero_weights_fall_back_to_predicted_prior(rng):
    filt = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, n_particles=500)
    # prior far from the agent, but a detection claims the target is 5 m away
    agent = np.array([0.0, 0.0, 30.0])
    y = radar.measure(agent + [5.0, 0, 0], agent)
    res = filt.step(np.array([200.0, 200, 30, 0, 0, 0]), np.eye(6), np.zeros(3), y, agent, rng)
    assert res.degenerate
    assert np.all(np.isfinite(res.mean)) and np.all(np.isfinite(res.cov))
    assert np.linalg.norm(res.mean[0:3] - [200, 200, 30]) < 3  # the predicted prior, not garbage


def test_systematic_resample_counts_are_floor_or_ceil(rng):
    w = rng.dirichlet(np.ones(50))
    n = w.size
    for _ in range(20):
        counts = np.bincount(pf.systematic_resample(w, rng), minlength=n)
        assert counts.sum() == n
        assert np.all(counts >= np.floor(n * w) - 1e-9) and np.all(counts <= np.ceil(n * w) + 1e-9)


def test_sample_gaussian_handles_near_psd(rng):
    cov = np.diag([1.0, 0.0, 1e-18, 1.0, 1.0, 1.0])
    cov[0, 1] = cov[1, 0] = 1e-12
    s = pf.sample_gaussian(np.zeros(6), cov, 100, rng)
    assert np.all(np.isfinite(s))


def test_filter_rejects_too_few_particles():
    with pytest.raises(ValueError):
        pf.GaussianResetFilter(MODEL, Q, SIGMA, R, n_particles=1)
