import math

import pytest
import torch as th

from torch.distributions import Normal, TanhTransform, TransformedDistribution

from sb3_dbd.losses import (
    bisimulation_loss,
    kl_loss,
    lambda_return,
    n_step_returns,
    open_loop_masks,
    return_range,
    self_prediction_loss,
    shift_left,
    symexp,
    symlog,
    tanh_gaussian_log_prob,
    w2_diag_gaussian,
)


def test_w2_matches_hand_computed_values():
    mean_a = th.tensor([[0.0, 0.0], [1.0, 1.0]])
    std_a = th.tensor([[1.0, 1.0], [1.0, 2.0]])
    mean_b = th.tensor([[3.0, 4.0], [1.0, 1.0]])
    std_b = th.tensor([[1.0, 1.0], [1.0, 0.0]])
    # row 0: sqrt(3² + 4²) = 5; row 1: sqrt(0 + (2 − 0)²) = 2
    assert th.allclose(w2_diag_gaussian(mean_a, std_a, mean_b, std_b), th.tensor([5.0, 2.0]))


def test_w2_is_symmetric_and_zero_on_identical_gaussians():
    generator = th.Generator().manual_seed(0)
    mean_a, mean_b = th.randn(6, 3, generator=generator), th.randn(6, 3, generator=generator)
    std_a, std_b = th.rand(6, 3, generator=generator) + 0.1, th.rand(6, 3, generator=generator) + 0.1
    assert th.allclose(w2_diag_gaussian(mean_a, std_a, mean_b, std_b), w2_diag_gaussian(mean_b, std_b, mean_a, std_a))
    assert th.allclose(w2_diag_gaussian(mean_a, std_a, mean_a, std_a), th.zeros(6))


def _bisim_case():
    latent = th.tensor([[1.0, 0.0], [0.0, 0.0]], requires_grad=True)
    partner = th.tensor([[0.0, 0.0], [1.0, 0.0]], requires_grad=True)
    reward = th.tensor([1.0, 0.0], requires_grad=True)
    partner_reward = th.tensor([0.0, 1.0], requires_grad=True)
    next_mean = th.tensor([[0.0, 0.0], [2.0, 2.0]], requires_grad=True)
    next_std = th.ones(2, 2, requires_grad=True)
    partner_next_mean = th.tensor([[3.0, 4.0], [2.0, 2.0]], requires_grad=True)
    partner_next_std = th.ones(2, 2, requires_grad=True)
    return latent, partner, reward, partner_reward, next_mean, next_std, partner_next_mean, partner_next_std


def test_bisimulation_loss_matches_hand_computed_value():
    inputs = _bisim_case()
    loss = bisimulation_loss(*inputs, gamma=0.5)
    # row 0: ‖Δs‖₁ = 1, target = 0.5·|1 − 0| + 0.5·W2 = 0.5 + 0.5·5 = 3 → (1 − 3)² = 4
    # row 1: ‖Δs‖₁ = 1, target = 0.5·|0 − 1| + 0.5·0 = 0.5 → (1 − 0.5)² = 0.25
    assert loss.item() == pytest.approx((4.0 + 0.25) / 2)


def test_bisimulation_loss_gradients_reach_only_the_latents():
    inputs = _bisim_case()
    bisimulation_loss(*inputs, gamma=0.5).backward()
    latent, partner, *targets = inputs
    # d/ds[0,0] of mean((|s − s'|₁ − target)²) = 2·(1 − 3)·1 / 2 = −2 ; dimension 1 has Δ = 0.
    assert th.allclose(latent.grad, th.tensor([[-2.0, 0.0], [-0.5, 0.0]]))
    assert th.allclose(partner.grad, -latent.grad)
    for target in targets:
        assert target.grad is None


def test_bisimulation_loss_is_zero_when_distances_match_the_metric():
    latent = th.tensor([[0.0, 0.0], [3.0, 0.0]])
    partner = latent.flip(0)
    reward = th.tensor([0.0, 2.0])
    next_mean = th.tensor([[0.0, 0.0], [0.0, 0.0]])
    std = th.ones(2, 2)
    # ‖Δs‖₁ = 3 and target = 0.5·|Δr| + 0.5·W2 = 1 + 0.5·W2, so W2 = 4 makes them equal
    partner_next_mean = th.tensor([[0.0, 4.0], [0.0, -4.0]])
    loss = bisimulation_loss(latent, partner, reward, reward.flip(0), next_mean, std, partner_next_mean, std, gamma=0.5)
    assert loss.item() == pytest.approx(0.0)


@pytest.mark.parametrize(
    "position, bad, match",
    [
        (0, th.zeros(2, 3), "same shape"),
        (2, th.zeros(2, 1), "1-D tensor"),
        (3, th.zeros(3), "same shape"),
        (4, th.zeros(3, 2), "must have 2 rows"),
        (0, th.zeros(2), "2-D tensor"),
    ],
)
def test_bisimulation_loss_rejects_bad_shapes(position, bad, match):
    inputs = [x.detach() for x in _bisim_case()]
    if position == 0:
        inputs[1] = th.zeros(2, 2)
    inputs[position] = bad
    with pytest.raises(ValueError, match=match):
        bisimulation_loss(*inputs, gamma=0.5)


def test_bisimulation_loss_rejects_bad_gamma():
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        bisimulation_loss(*_bisim_case(), gamma=1.0)


def test_w2_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="same shape"):
        w2_diag_gaussian(th.zeros(2, 3), th.zeros(2, 3), th.zeros(2, 2), th.zeros(2, 3))


def test_kl_loss_free_nats_clamp_and_value():
    mean = th.zeros(4, 2)
    std = th.ones(4, 2)
    # KL(N(0,1) ‖ N(1,1)) = 0.5 per dimension → 1.0 per row; the batch mean is 1.0
    loss, kl = kl_loss(mean, std, mean + 1.0, std, free_nats=3.0)
    assert kl.item() == pytest.approx(1.0)
    assert loss.item() == pytest.approx(3.0)
    loss, kl = kl_loss(mean, std, mean + 3.0, std, free_nats=3.0)
    assert kl.item() == pytest.approx(9.0) and loss.item() == pytest.approx(9.0)


def test_kl_loss_has_no_gradient_below_free_nats():
    mean = th.zeros(3, 2, requires_grad=True)
    loss, _ = kl_loss(mean, th.ones(3, 2), th.full((3, 2), 0.1), th.ones(3, 2), free_nats=3.0)
    loss.backward()
    assert th.all(mean.grad == 0)


def _kl_gradients(balance, free_nats):
    posterior_mean = th.zeros(4, 2, requires_grad=True)
    prior_mean = th.full((4, 2), 3.0, requires_grad=True)
    loss, kl = kl_loss(posterior_mean, th.ones(4, 2), prior_mean, th.ones(4, 2), free_nats=free_nats, balance=balance)
    loss.backward()
    return loss, kl, posterior_mean.grad, prior_mean.grad


@pytest.mark.parametrize("balance", [0.0, 0.8, 1.0])
def test_kl_balance_splits_the_gradient(balance):
    # KL = 0.5·Σ(μq − μp)² = 9 per row. Plain KL: d/dμq = (μq − μp)/4 = −0.75 per entry (batch mean of 4), d/dμp = +0.75.
    loss, kl, posterior_grad, prior_grad = _kl_gradients(balance, free_nats=1.0)
    assert loss.item() == pytest.approx(9.0) and kl.item() == pytest.approx(9.0)
    th.testing.assert_close(posterior_grad, th.full((4, 2), -0.75 * (1.0 - balance)))
    th.testing.assert_close(prior_grad, th.full((4, 2), 0.75 * balance))
    # under the free nats neither side is trained
    loss, _, posterior_grad, prior_grad = _kl_gradients(balance, free_nats=10.0)
    assert loss.item() == pytest.approx(10.0)
    assert th.all(posterior_grad == 0) and th.all(prior_grad == 0)


def test_kl_balance_one_half_is_the_plain_kl():
    loss, _, posterior_grad, prior_grad = _kl_gradients(0.5, free_nats=1.0)
    assert loss.item() == pytest.approx(9.0)
    th.testing.assert_close(posterior_grad, th.full((4, 2), -0.75))
    th.testing.assert_close(prior_grad, th.full((4, 2), 0.75))
    with pytest.raises(ValueError, match="balance"):
        kl_loss(th.zeros(1, 1), th.ones(1, 1), th.zeros(1, 1), th.ones(1, 1), free_nats=0.0, balance=1.5)


def _lambda_return_loop(rewards, values, continues, lam):
    horizon = rewards.shape[0]
    returns = th.zeros_like(rewards)
    next_return = values[horizon]
    for k in range(horizon - 1, -1, -1):
        next_return = rewards[k] + continues[k] * ((1 - lam) * values[k + 1] + lam * next_return)
        returns[k] = next_return
    return returns


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.95, 1.0])
def test_lambda_return_matches_a_plain_loop(lam):
    generator = th.Generator().manual_seed(1)
    rewards, continues = th.randn(5, 3, generator=generator), th.rand(5, 3, generator=generator)
    values = th.randn(6, 3, generator=generator)
    assert th.allclose(lambda_return(rewards, values, continues, lam), _lambda_return_loop(rewards, values, continues, lam))


def test_lambda_return_special_cases():
    rewards = th.tensor([[1.0], [2.0]])
    values = th.tensor([[0.0], [10.0], [20.0]])
    continues = th.full((2, 1), 0.5)
    # λ = 0: one-step targets r_k + c_k·v_{k+1}
    assert th.allclose(lambda_return(rewards, values, continues, 0.0), th.tensor([[6.0], [12.0]]))
    # λ = 1: discounted returns bootstrapped with v_H: G_1 = 2 + 0.5·20 = 12, G_0 = 1 + 0.5·12 = 7
    assert th.allclose(lambda_return(rewards, values, continues, 1.0), th.tensor([[7.0], [12.0]]))


def test_lambda_return_rejects_bad_value_shape():
    with pytest.raises(ValueError, match=r"\(H \+ 1, N\)"):
        lambda_return(th.zeros(3, 2), th.zeros(3, 2), th.zeros(3, 2), 0.95)


def test_tanh_gaussian_log_prob_matches_the_change_of_variables():
    distribution = Normal(th.tensor([[0.0, 1.0], [-2.0, 0.5]]), th.tensor([[1.0, 0.5], [2.0, 3.0]]))
    pre_tanh = th.tensor([[0.3, -1.2], [2.5, 0.0]])
    # log N(u) − log(1 − tanh²(u)), summed over the two action dimensions
    expected = (distribution.log_prob(pre_tanh) - th.log(1.0 - th.tanh(pre_tanh) ** 2)).sum(-1)
    assert th.allclose(tanh_gaussian_log_prob(distribution, pre_tanh), expected, atol=1e-5)
    squashed = TransformedDistribution(distribution, [TanhTransform()])
    assert th.allclose(tanh_gaussian_log_prob(distribution, pre_tanh), squashed.log_prob(th.tanh(pre_tanh)).sum(-1), atol=1e-4)


def test_tanh_gaussian_log_prob_is_finite_where_tanh_saturates():
    distribution = Normal(th.zeros(1, 1), th.full((1, 1), 5.0))
    # log(1 − tanh²(30)) = 2·(log 2 − 30 − softplus(−60)) ≈ −58.6: finite, where the naive formula gives log(0)
    value = tanh_gaussian_log_prob(distribution, th.full((1, 1), 30.0))
    assert th.isfinite(value).all()
    expected = Normal(0.0, 5.0).log_prob(th.tensor(30.0)) - 2.0 * (th.log(th.tensor(2.0)) - 30.0)
    assert th.allclose(value, expected.view(1), atol=1e-4)


def test_return_range_is_the_spread_between_quantiles():
    returns = th.arange(101.0).view(1, 101)  # quantile q of 0..100 is 100·q
    assert th.isclose(return_range(returns), th.tensor(90.0))
    assert th.isclose(return_range(returns, low=0.0, high=1.0), th.tensor(100.0))
    assert return_range(returns.requires_grad_()).requires_grad is False
    with pytest.raises(ValueError, match="low < high"):
        return_range(returns, low=0.9, high=0.1)


def test_symlog_values_and_inverse():
    x = th.tensor([-(math.e**2 - 1), -1.0, 0.0, math.e - 1, 1e6])
    expected = th.tensor([-2.0, -math.log(2.0), 0.0, 1.0, math.log1p(1e6)])
    th.testing.assert_close(symlog(x), expected)
    th.testing.assert_close(symexp(symlog(x)), x)
    th.testing.assert_close(symexp(th.tensor([0.0, 1.0, -2.0])), th.tensor([0.0, math.e - 1, -(math.e**2 - 1)]))


def test_shift_left_pads_with_zeros():
    sequence = th.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert th.equal(shift_left(sequence, 0), sequence)
    assert th.equal(shift_left(sequence, 1), th.tensor([[2.0, 3.0, 0.0], [5.0, 6.0, 0.0]]))
    assert th.equal(shift_left(sequence, 5), th.zeros(2, 3))
    assert shift_left(th.ones(2, 3, 4), 2).shape == (2, 3, 4)


def test_open_loop_masks_end_at_the_window_and_at_episode_starts():
    is_first = th.tensor([[1.0, 0.0, 1.0, 0.0, 0.0]])
    first, second = open_loop_masks(is_first, 2)
    assert first.tolist() == [[1.0, 0.0, 1.0, 1.0, 0.0]]  # t = 1 runs into the start at t = 2; t = 4 past the window
    assert second.tolist() == [[0.0, 0.0, 1.0, 0.0, 0.0]]


def test_self_prediction_loss_matches_hand_computed_value():
    # One window of 3 steps, no episode start inside, K = 1; embeddings of 2 dimensions.
    embeddings = th.tensor([[[1.0, 0.0], [3.0, 2.0], [2.0, 4.0]]])  # batch mean (2, 2)
    # Centred targets: t = 1 → (1, 0), t = 2 → (0, 2). Predictions for them at t = 0 and t = 1.
    predicted = th.tensor([[[[5.0, 0.0], [1.0, 1.0], [9.0, 9.0]]]])  # [K=1, B=1, T=3, E=2]; t = 2 is past the window
    expected = ((1.0 - 1.0) + (1.0 - 1.0 / math.sqrt(2.0))) / 2
    assert self_prediction_loss(predicted, embeddings, th.zeros(1, 3)).item() == pytest.approx(expected)
    # An episode starting at t = 2 leaves only the prediction made at t = 0.
    assert self_prediction_loss(predicted, embeddings, th.tensor([[0.0, 0.0, 1.0]])).item() == pytest.approx(0.0, abs=1e-7)
    # The loss does not depend on the predictions' length, and an opposite prediction scores 2.
    assert self_prediction_loss(-3.0 * predicted, embeddings, th.tensor([[0.0, 0.0, 1.0]])).item() == pytest.approx(2.0)


def test_self_prediction_loss_gives_no_gradient_to_the_target_nor_to_masked_predictions():
    th.manual_seed(0)
    embeddings = th.randn(2, 5, 4, requires_grad=True)
    is_first = th.tensor([[1.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    predicted = th.randn(2, 2, 5, 4, requires_grad=True)
    self_prediction_loss(predicted, embeddings, is_first).backward()
    assert embeddings.grad is None
    masks = open_loop_masks(is_first, 2)
    for k in range(2):
        counted = predicted.grad[k].abs().sum(dim=-1) > 0  # [B, T]
        assert th.equal(counted, masks[k].bool()), k


def test_self_prediction_loss_is_zero_when_nothing_counts_and_rejects_bad_shapes():
    assert self_prediction_loss(th.ones(1, 1, 2, 3), th.randn(1, 2, 3), th.ones(1, 2)).item() == 0.0
    with pytest.raises(ValueError, match="predicted_embeddings"):
        self_prediction_loss(th.ones(1, 2, 3), th.zeros(1, 2, 3), th.zeros(1, 2))
    with pytest.raises(ValueError, match="must agree"):
        self_prediction_loss(th.ones(1, 1, 2, 4), th.zeros(1, 2, 3), th.zeros(1, 2))
    with pytest.raises(ValueError, match="must agree"):
        self_prediction_loss(th.ones(1, 1, 2, 3), th.zeros(1, 2, 3), th.zeros(1, 3))


def test_n_step_returns_sum_the_rewards_that_followed_where_the_window_holds_them():
    rewards = th.tensor([[0.0, 1.0, 2.0, 3.0, 4.0]])  # r_{t-1} stored at t
    returns, known = n_step_returns(rewards, th.tensor([[1.0, 0.0, 0.0, 0.0, 0.0]]), horizon=2, gamma=0.5)
    # G_t = r'_{t+1} + 0.5·r'_{t+2}: 1 + 1, 2 + 1.5, 3 + 2; t = 3, 4 run past the window.
    assert returns.tolist() == [[2.0, 3.5, 5.0, 0.0, 0.0]] and known.tolist() == [[1.0, 1.0, 1.0, 0.0, 0.0]]
    returns, known = n_step_returns(rewards, th.tensor([[1.0, 0.0, 1.0, 0.0, 0.0]]), horizon=2, gamma=0.5)
    assert returns.tolist() == [[0.0, 0.0, 5.0, 0.0, 0.0]] and known.tolist() == [[0.0, 0.0, 1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="`horizon` must be >= 1"):
        n_step_returns(rewards, th.zeros(1, 5), horizon=0, gamma=0.5)
    with pytest.raises(ValueError, match=r"`gamma` must be in \[0, 1\]"):
        n_step_returns(rewards, th.zeros(1, 5), horizon=1, gamma=1.5)
    with pytest.raises(ValueError, match="same shape"):
        n_step_returns(rewards, th.zeros(1, 4), horizon=1, gamma=0.5)
