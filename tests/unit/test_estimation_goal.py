"""The target's goal from its track when it is not known (issue 21, part 3)."""
import numpy as np
import pytest

from companion.core.estimation import goal
from companion.core.models import PointMassModel

MODEL = PointMassModel(1.0, 0.2, 3.25)
CANDIDATES = np.array([[250.0, 250.0, 30.0], [280.0, 150.0, 30.0], [150.0, 280.0, 30.0]])
QV = 0.5 * np.eye(3)


def test_travel_velocities_point_at_each_candidate_at_the_given_speed():
    v = goal.travel_velocities(np.array([100.0, 100.0, 30.0]), CANDIDATES, 15.0)
    assert np.allclose(np.linalg.norm(v, axis=1), 15.0)
    assert np.allclose(v[0], 15.0 / np.sqrt(2) * np.array([1.0, 1.0, 0.0]))
    assert np.allclose(goal.travel_velocities(CANDIDATES[1], CANDIDATES, 15.0)[1], 0.0)


def test_p1_velocities_are_one_model_step():
    x = np.array([0.0, 0.0, 30.0, 5.0, 0.0, 0.0])
    u = np.array([[3.25, 0.0, 0.0], [0.0, 3.25, 0.0]])
    v = goal.p1_velocities(MODEL, x, u)
    assert np.allclose(v, [[0.8 * 5.0 + 1.0, 0.0, 0.0], [4.0, 1.0, 0.0]])


def test_log_likelihood_is_the_gaussian_density():
    from scipy.stats import multivariate_normal

    v, Pv = np.array([1.0, 2.0, 0.0]), np.diag([0.3, 0.2, 0.1])
    exp = np.array([[1.0, 1.0, 0.0], [3.0, 2.0, 1.0]])
    ll = goal.goal_log_likelihood(v, Pv, exp, QV)
    ref = [multivariate_normal(e, Pv + QV).logpdf(v) for e in exp]
    assert np.allclose(ll, ref)


def _fly(seed: int, true_k: int, steps: int, switch_to: int | None = None, switch_at: int = 0) -> np.ndarray:
    """A target flying at 15 m/s toward candidate true_k (then switch_to), observed through a noisy
    velocity estimate (σ 1.5 m/s per axis); returns the goal probabilities per step."""
    rng = np.random.default_rng(seed)
    p = np.array([95.0, 95.0, 30.0])
    probs = np.full(3, 1.0 / 3.0)
    Pv = 1.5**2 * np.eye(3)
    out = []
    for t in range(steps):
        k = switch_to if switch_to is not None and t >= switch_at else true_k
        v_true = goal.travel_velocities(p, CANDIDATES[k:k + 1], 15.0)[0]
        v_hat = v_true + rng.normal(0.0, 1.5, 3)
        probs = goal.update_goal_probabilities(
            probs, goal.goal_log_likelihood(v_hat, Pv, goal.travel_velocities(p, CANDIDATES, 15.0), QV))
        out.append(probs)
        p = p + v_true
    return np.array(out)


def test_the_true_candidate_wins_within_a_few_steps():
    for k in range(3):
        final = np.array([_fly(s, k, 5)[-1] for s in range(20)])
        assert np.mean(np.argmax(final, axis=1) == k) >= 0.95
        assert np.median(final[:, k]) > 0.9


def test_a_goal_switch_is_followed():
    runs = np.array([_fly(s, 0, 14, switch_to=1, switch_at=6) for s in range(20)])
    assert np.mean(runs[:, 5, 0] > 0.9) >= 0.9
    assert np.mean(runs[:, 10, 1] > 0.9) >= 0.9


def test_an_uninformative_estimate_leaves_the_probabilities_nearly_unchanged():
    prior = np.array([0.5, 0.3, 0.2])
    exp = goal.travel_velocities(np.array([95.0, 95.0, 30.0]), CANDIDATES, 15.0)
    post = goal.update_goal_probabilities(prior, goal.goal_log_likelihood(exp[1], 1e6 * np.eye(3), exp, QV), stay=1.0)
    assert np.allclose(post, prior, atol=1e-3)


def test_believed_goal_and_bad_inputs():
    g, k = goal.believed_goal(CANDIDATES, np.array([0.2, 0.5, 0.3]))
    assert k == 1 and np.allclose(g, CANDIDATES[1])
    with pytest.raises(ValueError):
        goal.update_goal_probabilities(np.array([]), np.array([]))
    with pytest.raises(ValueError):
        goal.update_goal_probabilities(np.array([0.5, -0.5]), np.zeros(2))
    with pytest.raises(ValueError):
        goal.update_goal_probabilities(np.array([0.5, 0.5]), np.array([0.0, np.nan]))
