"""Re-seeding the particle filter from a far detection (issue 21, part 1)."""
import numpy as np
import pytest

from companion.core import radar
from companion.core.estimation import particle_filter as pf
from companion.core.models import PointMassModel

MODEL = PointMassModel(1.0, 0.2, 3.25)
Q = np.diag([1, 1, 1, 0.5, 0.5, 0.5])
SIGMA = np.diag([0.5, np.pi / 50, np.pi / 50])
R = 20.0
P = np.diag([2.0, 2.0, 2.0, 0.8, 0.8, 0.8])


def _spherical_to_enu(rho, theta, phi):
    # written out here, independent of radar.invert
    return np.array([rho * np.sin(phi) * np.cos(theta), rho * np.sin(phi) * np.sin(theta), rho * np.cos(phi)])


def test_born_particles_reproduce_the_measurement_distribution():
    rng = np.random.default_rng(3)
    agent = np.array([10.0, -5.0, 30.0])
    y = np.array([12.0, 0.7, 1.2])
    born = pf.particles_from_measurement(y, agent, SIGMA, R, 20000, np.array([1.0, 2.0, 0.0]), np.eye(3), rng)
    h = radar.measure(born[:, 0:3], agent)
    se = np.sqrt(np.diag(SIGMA) / born.shape[0])
    assert np.all(np.abs(h.mean(axis=0) - y) < 5 * se)
    assert np.allclose(np.cov(h.T), SIGMA, rtol=0.05, atol=0.005)  # ~4 standard errors
    assert np.all(np.linalg.norm(born[:, 0:3] - agent, axis=1) <= R + 1e-9)
    assert np.allclose(born[:, 3:6].mean(axis=0), [1.0, 2.0, 0.0], atol=0.05)


def test_a_far_return_is_lost_by_the_bootstrap_filter_and_kept_with_reseeding():
    truth = np.array([100.0, 100.0, 30.0])
    agent = np.array([105.0, 95.0, 32.0])
    prior = np.array([140.0, 140.0, 30.0, 10.0, 10.0, 0.0])  # the model believes the target 55 m away
    errs_plain, errs_reseed, flags = [], [], []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        y = radar.simulate(truth, agent, R, SIGMA, rng)
        plain = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 1000).step(prior, P, np.zeros(3), y, agent, rng)
        robust = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 1000, pf.Reseed()).step(prior, P, np.zeros(3), y, agent, rng)
        assert plain.degenerate and plain.reseeded == 0
        assert not robust.degenerate and robust.reseeded == 500
        assert robust.particles.shape == (1000, 6)
        errs_plain.append(np.linalg.norm(plain.mean[0:3] - truth))
        errs_reseed.append(np.linalg.norm(robust.mean[0:3] - truth))
        # the estimate is the measurement's own point, up to the curvature of the inversion
        flags.append(np.linalg.norm(robust.mean[0:3] - (agent + _spherical_to_enu(*y))) < 1.0)
    assert min(errs_plain) > 40.0
    # one radar return's position error, linearised: E|e|² = σ_ρ² + ρ² (σ_φ² + sin²φ σ_θ²)
    rho, phi = radar.measure(truth, agent)[[0, 2]]
    rms = np.sqrt(SIGMA[0, 0] + rho**2 * (SIGMA[2, 2] + np.sin(phi) ** 2 * SIGMA[1, 1]))
    assert np.sqrt(np.mean(np.square(errs_reseed))) < 1.3 * rms
    assert all(flags)


def test_a_consistent_return_never_reseeds_and_matches_the_bootstrap_filter():
    agent = np.array([0.0, 0.0, 30.0])
    x_prev = np.array([5.0, 5.0, 30.0, 3.0, 3.0, 0.0])
    reseeds = 0
    diffs = []
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        truth = MODEL.step(x_prev, np.zeros(3)) + pf.sample_gaussian(np.zeros(6), Q, 1, rng)[0]
        y = radar.simulate(truth[0:3], agent, R, SIGMA, rng)
        a = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 1500).step(x_prev, P, np.zeros(3), y, agent,
                                                                  np.random.default_rng(seed))
        b = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 1500, pf.Reseed()).step(x_prev, P, np.zeros(3), y, agent,
                                                                              np.random.default_rng(seed))
        reseeds += b.reseeded > 0
        diffs.append(np.linalg.norm(a.mean - b.mean))
    assert reseeds == 0
    assert max(diffs) < 1e-9  # same draws, same weights: the robust filter is the paper's when the model holds


def test_a_miss_with_mass_outside_the_sphere_is_the_plain_update():
    agent = np.array([0.0, 0.0, 30.0])
    prior = np.array([18.0, 0.0, 30.0, 0.0, 0.0, 0.0])  # on the sphere's edge: part of the mass survives
    a = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 500).step(prior, P, np.zeros(3), None, agent,
                                                             np.random.default_rng(0))
    b = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 500, pf.Reseed()).step(prior, P, np.zeros(3), None, agent,
                                                                          np.random.default_rng(0))
    assert not b.degenerate and b.reseeded == 0 and not b.detected
    assert np.allclose(a.mean, b.mean, atol=1e-9)
    assert np.all(np.linalg.norm(b.particles[:, 0:3] - agent, axis=1) > R)


def test_mixture_weight_of_the_born_set_follows_the_evidence():
    # β = α Λ_b / (α Λ_b + (1 − α) Λ_p): with a gate that always fires and a consistent prediction,
    # the born share of the weights matches the closed form from the two evidences
    rng = np.random.default_rng(5)
    agent = np.array([0.0, 0.0, 30.0])
    truth = np.array([8.0, 3.0, 31.0])
    y = radar.measure(truth, agent)
    pred = pf.sample_gaussian(np.r_[truth, 0, 0, 0], P, 4000, rng)
    rs = pf.Reseed(gate=1e-12, fraction=0.25, prior_mass=0.3)
    up = pf.mixture_update([pred], np.ones(1), y, agent, R, SIGMA, rng, rs)
    assert up.reseeded == 1000
    ll = pf.log_likelihood(pred, y, agent, R, SIGMA)
    lam_p = np.mean(np.exp(ll))
    lam_b = 1.0 / np.sqrt(np.linalg.det(2 * np.pi * 2 * SIGMA))
    beta = 0.3 * lam_b / (0.3 * lam_b + 0.7 * lam_p)
    assert up.weights[4000:].sum() == pytest.approx(beta, rel=1e-9)


def test_reseed_settings_are_checked():
    for bad in ({"gate": 0.0}, {"fraction": 0.0}, {"fraction": 1.5}, {"prior_mass": 1.0}, {"velocity_sd_m_s": -1}):
        with pytest.raises(ValueError):
            pf.Reseed(**bad)


def test_a_miss_over_the_whole_prediction_reseeds_just_outside_the_sphere():
    agent = np.array([0.0, 0.0, 30.0])
    prior = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])  # the prediction sits in the middle of the sphere
    for seed in range(10):
        rng = np.random.default_rng(seed)
        r = pf.GaussianResetFilter(MODEL, Q, SIGMA, R, 500, pf.Reseed()).step(prior, P, np.zeros(3), None, agent, rng)
        assert not r.degenerate and r.reseeded > 0
        d = np.linalg.norm(r.particles[:, 0:3] - agent, axis=1)
        assert np.all(d > R)  # negative information is respected
        assert np.median(d) < 2.5 * R  # and the target is still believed near
