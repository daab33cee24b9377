import numpy as np
import pytest

from sb3_dbd.curves import aggregate_seeds


def test_aggregate_interpolates_on_shared_steps():
    curves = [(np.array([0.0, 10.0, 20.0]), np.array([0.0, 1.0, 2.0])), (np.array([5.0, 15.0]), np.array([4.0, 6.0]))]
    steps, mean, low, high = aggregate_seeds(curves)
    np.testing.assert_array_equal(steps, [5.0, 10.0, 15.0])  # union of steps, within both ranges
    np.testing.assert_allclose(low, [0.5, 1.0, 1.5])
    np.testing.assert_allclose(high, [4.0, 5.0, 6.0])
    np.testing.assert_allclose(mean, [2.25, 3.0, 3.75])


def test_seeds_on_the_same_steps_are_averaged_exactly_and_unsorted_steps_are_sorted():
    curves = [([2500, 5000, 7500], [100.0, 200.0, 300.0]), ([7500, 2500, 5000], [330.0, 110.0, 240.0])]
    steps, mean, low, high = aggregate_seeds(curves)
    np.testing.assert_array_equal(steps, [2500, 5000, 7500])
    np.testing.assert_allclose(mean, [105.0, 220.0, 315.0])
    np.testing.assert_allclose(low, [100.0, 200.0, 300.0])
    np.testing.assert_allclose(high, [110.0, 240.0, 330.0])


def test_seeds_without_a_shared_range_use_the_seeds_covering_each_step():
    steps, mean, low, _ = aggregate_seeds([([0, 1], [1.0, 3.0]), ([5, 6], [10.0, 20.0])])
    np.testing.assert_array_equal(steps, [0, 1, 5, 6])
    np.testing.assert_allclose(mean, [1.0, 3.0, 10.0, 20.0])
    np.testing.assert_allclose(low, mean)


def test_bad_curves_are_rejected_with_their_index():
    with pytest.raises(ValueError, match="at least one curve"):
        aggregate_seeds([])
    with pytest.raises(ValueError, match=r"curve 1: .* got shapes \(2,\) and \(3,\)"):
        aggregate_seeds([([0, 1], [0.0, 1.0]), ([0, 1], [0.0, 1.0, 2.0])])
    with pytest.raises(ValueError, match=r"curve 0: .*non-empty"):
        aggregate_seeds([([], [])])
