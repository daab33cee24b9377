import numpy as np
import pytest

from sb3_dbd.representation_metrics import (
    discounted_reward_distance,
    invariance_ratio,
    other_indices,
    probe_r2_transfer,
    reward_error_heldout,
    state_targets,
)


def test_invariance_ratio_by_hand():
    anchor = np.zeros((2, 2))
    other_background = np.array([[3.0, 4.0], [0.0, 0.0]])  # distances 5 and 0: mean 2.5
    other_state = np.array([[0.0, 1.0], [0.0, 3.0]])  # distances 1 and 3: mean 2
    result = invariance_ratio(anchor, other_background, other_state)
    assert result.ratio == pytest.approx(1.25)
    assert result.background_shift == pytest.approx(2.5)
    assert result.state_sensitivity == pytest.approx(2.0)


def test_invariance_ratio_limits():
    rng = np.random.default_rng(0)
    anchor, other_state = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    assert invariance_ratio(anchor, anchor, other_state).ratio == 0.0  # background ignored
    assert invariance_ratio(anchor, other_state, other_state).ratio == 1.0  # background moves it like a state change
    # A common offset or rotation of all three leaves the ratio unchanged.
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    other_background = anchor + 0.1 * rng.normal(size=(50, 3))
    moved = [x @ rotation + 5.0 for x in (anchor, other_background, other_state)]
    assert invariance_ratio(*moved).ratio == pytest.approx(invariance_ratio(anchor, other_background, other_state).ratio)


def test_invariance_ratio_errors():
    with pytest.raises(ValueError, match="must have the same shape"):
        invariance_ratio(np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="state sensitivity 0"):
        invariance_ratio(np.ones((2, 2)), np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="anchor must contain only finite"):
        invariance_ratio(np.full((2, 2), np.nan), np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match=r"other_state must have shape \(n_samples, dim\)"):
        invariance_ratio(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(2))


def test_other_indices():
    for n in (2, 3, 10, 101):
        indices = other_indices(n, np.random.default_rng(n))
        assert sorted(indices.tolist()) == list(range(n))  # a permutation
        assert np.all(indices != np.arange(n))  # without fixed points
    np.testing.assert_array_equal(other_indices(2, np.random.default_rng(0)), [1, 0])
    with pytest.raises(ValueError, match="at least 2 steps"):
        other_indices(1, np.random.default_rng(0))


def test_probe_r2_transfer_by_hand():
    train_latents, train_targets = np.array([[0.0], [1.0], [2.0]]), np.array([[0.0], [2.0], [4.0]])
    test_latents, test_targets = np.array([[3.0], [4.0]]), np.array([[6.0], [8.0]])
    # Without a penalty the map y = 2x transfers exactly.
    assert probe_r2_transfer(train_latents, train_targets, test_latents, test_targets, ridge=0.0) == pytest.approx(1.0)
    # Standardised latents z = (x − 1)/√(2/3) have Σz² = 3: ridge 3 halves the slope, ŷ = x + 1 → 4, 5 against 6, 8:
    # R² = 1 − (2² + 3²)/(1² + 1²) = −5.5.
    assert probe_r2_transfer(train_latents, train_targets, test_latents, test_targets, ridge=3.0) == pytest.approx(-5.5)


def test_probe_r2_transfer_properties():
    rng = np.random.default_rng(0)
    weights = rng.normal(size=(6, 3))
    train, test = rng.normal(size=(200, 6)), rng.normal(size=(100, 6))
    assert probe_r2_transfer(train, train @ weights, test, test @ weights, ridge=1e-6) == pytest.approx(1.0, abs=1e-6)
    # Latents unrelated to the targets score about 0 or below.
    assert probe_r2_transfer(train, rng.normal(size=(200, 3)), test, rng.normal(size=(100, 3))) < 0.05
    # A constant latent column is harmless; constant test targets are left out (all constant: NaN).
    with_constant = np.hstack([train, np.ones((200, 1))]), np.hstack([test, np.ones((100, 1))])
    assert probe_r2_transfer(with_constant[0], train @ weights, with_constant[1], test @ weights) > 0.99
    assert np.isnan(probe_r2_transfer(train, train @ weights, test, np.ones((100, 3))))


def test_probe_r2_transfer_errors():
    with pytest.raises(ValueError, match="one row per sample"):
        probe_r2_transfer(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros((2, 2)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="same columns"):
        probe_r2_transfer(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((2, 3)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="ridge must be >= 0"):
        probe_r2_transfer(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((2, 2)), np.zeros((2, 1)), ridge=-1.0)


def test_reward_error_heldout_by_hand():
    # RMS error √(4/3); std of [1, 2, 5] is √(78/27).
    expected = np.sqrt(4 / 3) / np.sqrt(78 / 27)
    assert reward_error_heldout(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 5.0])) == pytest.approx(expected)
    rewards = np.array([0.0, 1.0, 2.0, 3.0])
    assert reward_error_heldout(rewards, rewards) == 0.0
    assert reward_error_heldout(np.full(4, rewards.mean()), rewards) == pytest.approx(1.0)  # predicting the mean
    with pytest.raises(ValueError, match="rewards are all equal"):
        reward_error_heldout(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="must have the same shape"):
        reward_error_heldout(np.zeros(3), np.arange(4.0))


def test_state_targets():
    states = np.array([[1.0, 0.0, 2.0], [3.0, np.pi / 2, 4.0]])
    expected = np.array([[1.0, 2.0, 1.0, 0.0], [3.0, 4.0, 0.0, 1.0]])
    np.testing.assert_allclose(state_targets(states, np.array([False, True, False])), expected, atol=1e-15)
    np.testing.assert_array_equal(state_targets(states, np.zeros(3, bool)), states)
    with pytest.raises(ValueError, match=r"angle_columns must have shape \(3,\)"):
        state_targets(states, np.zeros(2, bool))


def test_discounted_reward_distance_by_hand():
    # (1 − 0.5)·(|1 − 0| + 0.5·|1 − 3|) = 1
    distance = discounted_reward_distance(np.array([[1.0, 1.0], [2.0, 2.0]]), np.array([[0.0, 3.0], [2.0, 2.0]]), 0.5)
    np.testing.assert_allclose(distance, [1.0, 0.0])
    # Constant reward gap Δ over K steps: (1 − γ^K)·Δ.
    gap = discounted_reward_distance(np.full((1, 10), 2.0), np.zeros((1, 10)), 0.9)
    np.testing.assert_allclose(gap, [2.0 * (1 - 0.9**10)])
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\)"):
        discounted_reward_distance(np.zeros((1, 2)), np.zeros((1, 2)), 1.0)
