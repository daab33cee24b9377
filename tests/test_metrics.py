import numpy as np
import pytest
from scipy.stats import spearmanr

from sb3_dbd.metrics import default_rank_weight, linear_probe_r2, neighbour_ranks, order_distance, rank_correlation

# Three 1-D samples whose latent positions swap the last two states:
#   states  g = 0, 1, 2
#   latents v = 0, 2, 1
STATES_3 = np.array([[0.0], [1.0], [2.0]])
LATENTS_3 = np.array([[0.0], [2.0], [1.0]])


def _random_rotation(dim: int, rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    return q * np.sign(np.diag(r))


@pytest.fixture
def points():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(60, 4))
    latents = np.tanh(states @ rng.normal(size=(4, 6))) + 0.3 * rng.normal(size=(60, 6))
    return latents, states


def test_neighbour_ranks_hand_case():
    # Row i lists the rank of every j by distance to point i; ties (distance 1 from point 1) go by index.
    expected = np.array([[0, 1, 2], [1, 0, 2], [2, 1, 0]])
    np.testing.assert_array_equal(neighbour_ranks(STATES_3), expected)


def test_neighbour_ranks_self_first_with_duplicates():
    # Points 0 and 1 coincide: a plain stable sort would put point 0 before point 1 in row 1.
    ranks = neighbour_ranks(np.array([[0.0], [0.0], [1.0]]))
    np.testing.assert_array_equal(np.diag(ranks), 0)
    np.testing.assert_array_equal(ranks, [[0, 1, 2], [1, 0, 2], [1, 2, 0]])
    np.testing.assert_array_equal(np.sort(ranks, axis=1), np.tile(np.arange(3), (3, 1)))


def test_identity_map(points):
    _, states = points
    assert order_distance(states, states) == 0.0
    assert rank_correlation(states, states) == pytest.approx(1.0)
    # Extra constant latent dimensions change no distance.
    padded = np.hstack([states, np.ones((len(states), 3))])
    assert order_distance(padded, states) == 0.0
    assert rank_correlation(padded, states) == pytest.approx(1.0)


def test_identity_with_duplicate_points():
    states = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    assert order_distance(states, states) == 0.0


def test_rotation_translation_and_scale_invariance(points):
    latents, states = points
    rng = np.random.default_rng(1)
    moved_states = 3.0 * states @ _random_rotation(4, rng) + rng.normal(size=4)
    moved_latents = latents @ _random_rotation(6, rng) - 5.0
    for metric in (order_distance, rank_correlation):
        reference = metric(latents, states)
        assert metric(latents, moved_states) == pytest.approx(reference, rel=1e-12)
        assert metric(moved_latents, states) == pytest.approx(reference, rel=1e-12)


def test_order_distance_hand_case():
    # Latent ranks pi(j, v_i) (rows i, columns j):   State ranks pi(j, g_i):
    #   i=0: v = 0,2,1 -> [0, 2, 1]                     [0, 1, 2]
    #   i=1: v dists 2,0,1 -> [2, 0, 1]                 [1, 0, 2]  (tie of j=0, j=2 broken by index)
    #   i=2: v dists 1,1,0 -> [1, 2, 0]                 [2, 1, 0]
    # |difference|: [0, 1, 1], [1, 0, 1], [1, 1, 0]
    # weights 1/(1+rank) of the latent ranks: [1, 1/3, 1/2], [1/3, 1, 1/2], [1/2, 1/3, 1]
    # L_0 = 1/3 + 1/2, L_1 = 1/3 + 1/2, L_2 = 1/2 + 1/3  ->  mean 5/6
    assert order_distance(LATENTS_3, STATES_3) == pytest.approx(5 / 6)
    # The metric is not symmetric in general, but here swapping gives the same 5/6.
    assert order_distance(STATES_3, LATENTS_3) == pytest.approx(5 / 6)


def test_order_distance_custom_weight():
    # Unit weights: every row has two displaced neighbours, each off by one rank -> L_i = 2.
    assert order_distance(LATENTS_3, STATES_3, weight=np.ones_like) == pytest.approx(2.0)
    # Weight only the nearest latent neighbour (latent rank 1): j=2 for i=0, j=2 for i=1, j=0 for i=2,
    # whose state ranks are 2, 2 and 2 -> each row contributes |1 - 2| = 1 -> mean 1.
    assert order_distance(LATENTS_3, STATES_3, weight=lambda k: (k == 1).astype(float)) == pytest.approx(1.0)
    # Weight the farthest latent neighbour (rank 2): j=1, j=0, j=1 with state ranks 1, 1, 1 -> mean 1 too;
    # weight rank 0 (the point itself): always 0.
    assert order_distance(LATENTS_3, STATES_3, weight=lambda k: (k == 2).astype(float)) == pytest.approx(1.0)
    assert order_distance(LATENTS_3, STATES_3, weight=lambda k: (k == 0).astype(float)) == 0.0


def test_order_distance_default_weight_is_explicit(points):
    latents, states = points
    assert order_distance(latents, states) == order_distance(latents, states, weight=default_rank_weight)
    assert order_distance(latents, states) > 0.0
    np.testing.assert_allclose(default_rank_weight(np.array([0, 1, 3])), [1.0, 0.5, 0.25])


def test_order_distance_weight_shape_checked():
    with pytest.raises(ValueError, match="same shape"):
        order_distance(LATENTS_3, STATES_3, weight=lambda k: np.ones(3))


def test_rank_correlation_hand_case():
    # Pairs (0,1), (0,2), (1,2): state distances 1, 2, 1 -> ranks 1.5, 3, 1.5
    #                            latent distances 2, 1, 1 -> ranks 3, 1.5, 1.5
    # Centred: [-0.5, 1, -0.5] and [1, -0.5, -0.5]; dot = -0.75; each norm^2 = 1.5 -> rho = -0.5
    assert rank_correlation(LATENTS_3, STATES_3) == pytest.approx(-0.5)


def test_rank_correlation_matches_scipy(points):
    from scipy.spatial.distance import pdist

    latents, states = points
    expected = spearmanr(pdist(latents), pdist(states)).statistic
    assert rank_correlation(latents, states) == pytest.approx(expected)


def test_rank_correlation_constant_is_nan():
    assert np.isnan(rank_correlation(np.zeros((5, 2)), np.arange(10.0).reshape(5, 2)))


def test_linear_probe_linear_map_of_states():
    rng = np.random.default_rng(2)
    states = rng.normal(size=(200, 4))
    latents = states @ rng.normal(size=(4, 10)) + rng.normal(size=10)
    assert linear_probe_r2(latents, states) == pytest.approx(1.0, abs=1e-9)


def test_linear_probe_independent_noise():
    rng = np.random.default_rng(3)
    latents, states = rng.normal(size=(500, 8)), rng.normal(size=(500, 4))
    assert linear_probe_r2(latents, states) < 0.1
    assert linear_probe_r2(latents, states, seed=1) < 0.1


def test_linear_probe_uniform_average_over_dims():
    # Dimension 0 is decodable (R^2 = 1), dimension 1 is independent noise (R^2 ~ 0): average ~ 0.5,
    # whatever the scale of the noise dimension.
    rng = np.random.default_rng(4)
    x = rng.normal(size=(1000, 1))
    noise = rng.normal(size=(1000, 1))
    r2 = linear_probe_r2(2.0 * x + 1.0, np.hstack([x, noise]))
    assert r2 == pytest.approx(0.5, abs=0.02)
    assert linear_probe_r2(2.0 * x + 1.0, np.hstack([x, 1000.0 * noise])) == pytest.approx(r2)


def test_linear_probe_constant_dimension_skipped():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 2))
    states = np.hstack([x, np.full((50, 1), 0.1)])
    assert linear_probe_r2(x, states) == pytest.approx(1.0, abs=1e-9)
    assert np.isnan(linear_probe_r2(x, np.full((50, 2), 0.1)))


def test_linear_probe_split_and_seed():
    rng = np.random.default_rng(6)
    latents, states = rng.normal(size=(40, 3)), rng.normal(size=(40, 2))
    assert linear_probe_r2(latents, states, seed=7) == linear_probe_r2(latents, states, seed=7)
    # Smallest valid input: 3 samples -> 1 fitting sample, 2 held out.
    assert np.isfinite(linear_probe_r2(latents[:3], states[:3]))


@pytest.mark.parametrize(
    ("latents", "states", "match"),
    [
        (np.zeros(5), np.zeros((5, 2)), r"latents must be a 2-D array of shape \(n_samples, latent_dim\), got 1-D"),
        (np.zeros((5, 2)), np.zeros((5, 2, 1)), r"states must be a 2-D array of shape \(n_samples, state_dim\), got 3-D"),
        (np.zeros((5, 2)), np.zeros((4, 2)), r"same number of rows.*\(5, 2\).*\(4, 2\)"),
        (np.zeros((1, 2)), np.zeros((1, 2)), r"at least 2 samples"),
        (np.zeros((5, 0)), np.zeros((5, 2)), r"latents must have at least one column"),
        (np.array([[0.0], [np.nan]]), np.zeros((2, 1)), r"latents must contain only finite values"),
        (np.zeros((3, 1)), np.array([[0.0], [np.inf], [1.0]]), r"states must contain only finite values"),
        ([["a"], ["b"]], np.zeros((2, 1)), r"latents must be a numeric array"),
    ],
)
def test_order_distance_bad_inputs(latents, states, match):
    with pytest.raises(ValueError, match=match):
        order_distance(latents, states)


def test_minimum_samples_per_metric():
    two = np.array([[0.0], [1.0]])
    assert order_distance(two, two) == 0.0
    with pytest.raises(ValueError, match="at least 3 samples"):
        rank_correlation(two, two)
    with pytest.raises(ValueError, match="at least 3 samples"):
        linear_probe_r2(two, two)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, 1.5])
def test_linear_probe_bad_fraction(fraction):
    with pytest.raises(ValueError, match=r"test_fraction must be in the open interval \(0, 1\)"):
        linear_probe_r2(np.zeros((10, 2)), np.zeros((10, 2)), test_fraction=fraction)


def test_accepts_lists_and_ints():
    assert order_distance([[0], [2], [1]], [[0], [1], [2]]) == pytest.approx(5 / 6)
