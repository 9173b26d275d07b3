"""Known answers for the distribution functions, returns and the return normaliser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scaffolder_jax import dists
from scaffolder_jax.dreamer import behavior

RNG = np.random.default_rng(0)


def test_symlog_symexp_round_trip_and_values():
    x = jnp.array([-1e6, -10.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 10.0, 1e6])
    np.testing.assert_allclose(dists.symexp(dists.symlog(x)), x, rtol=1e-5)
    np.testing.assert_allclose(dists.symlog(jnp.array([np.e - 1.0, -(np.e - 1.0)])), [1.0, -1.0],
                               rtol=1e-6)
    assert float(dists.symlog(0.0)) == 0.0


def test_symlog_bins_are_equally_spaced_in_symlog_space():
    bins = dists.symlog_bins()
    assert bins.shape == (255,)
    np.testing.assert_allclose([bins[0], bins[127], bins[-1]], [-20.0, 0.0, 20.0], atol=1e-6)
    np.testing.assert_allclose(np.diff(bins), 40.0 / 254.0, rtol=1e-4)


def test_twohot_weights_on_the_two_nearest_bins():
    bins = jnp.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    weights = dists.twohot(jnp.array([0.25, -1.0, 5.0, -7.0, 1.9]), bins)
    expected = np.zeros((5, 5))
    expected[0, 2], expected[0, 3] = 0.75, 0.25   # 0.25 between bins 0 and 1
    expected[1, 1] = 1.0                            # exactly on a bin
    expected[2, 4] = 1.0                            # above the range: edge bin
    expected[3, 0] = 1.0                            # below the range: edge bin
    expected[4, 3], expected[4, 4] = 0.1, 0.9
    np.testing.assert_allclose(weights, expected, atol=1e-6)


def test_twohot_encode_decode_round_trip():
    bins = dists.symlog_bins()
    values = jnp.asarray(RNG.normal(size=200) * 100.0, jnp.float32)
    weights = dists.twohot_encode(values, bins)
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-6)
    assert int((weights > 0).sum(-1).max()) <= 2
    np.testing.assert_allclose(dists.twohot_decode(weights, bins), values, rtol=1e-4, atol=1e-4)


def test_disc_log_prob_is_twohot_cross_entropy_and_mean_is_symexp_expectation():
    bins = dists.symlog_bins()
    logits = jnp.asarray(RNG.normal(size=(3, 255)), jnp.float32)
    value = jnp.array([0.5, -30.0, 1000.0])
    log_softmax = np.asarray(jax.nn.log_softmax(logits))
    target = np.asarray(dists.twohot_encode(value, bins))
    np.testing.assert_allclose(dists.disc_log_prob(logits, bins, value),
                               (target * log_softmax).sum(-1), rtol=1e-5)
    probs = np.exp(log_softmax)
    expected_mean = np.sign(probs @ np.asarray(bins)) * np.expm1(np.abs(probs @ np.asarray(bins)))
    np.testing.assert_allclose(dists.disc_mean(logits, bins), expected_mean, rtol=1e-4)
    # Zero logits (outscale 0 heads) predict exactly 0.
    assert float(dists.disc_mean(jnp.zeros(255), bins)) == pytest.approx(0.0, abs=1e-6)


def test_symlog_mse_and_mse_losses():
    pred = jnp.array([[1.0, 2.0], [0.0, 1e-5]])
    target = jnp.array([[np.e - 1.0, 0.0], [0.0, 0.0]])
    # squared errors: (1 - 1)^2 = 0, (2 - 0)^2 = 4; second row 0 and 1e-10 < tol → 0
    np.testing.assert_allclose(dists.symlog_mse_loss(pred, target), [4.0, 0.0], atol=1e-6)
    image = jnp.ones((2, 4, 4, 3))
    np.testing.assert_allclose(dists.mse_loss(image, jnp.zeros_like(image), 3), [48.0, 48.0])


def test_binary_log_prob_and_mode():
    logit = jnp.array([-2.0, 0.0, 3.0])
    np.testing.assert_allclose(dists.binary_log_prob(logit, jnp.ones(3)),
                               np.log(1.0 / (1.0 + np.exp(-np.asarray(logit)))), rtol=1e-6)
    np.testing.assert_allclose(dists.binary_log_prob(logit, jnp.zeros(3)),
                               np.log(1.0 / (1.0 + np.exp(np.asarray(logit)))), rtol=1e-6)
    np.testing.assert_array_equal(dists.binary_mode(logit), [0.0, 0.0, 1.0])


def test_unimix_probabilities():
    logits = jnp.array([[10.0, 0.0, -10.0, -10.0]])
    probs = np.exp(np.asarray(dists.unimix_logits(logits, 0.01)))
    softmax = np.asarray(jax.nn.softmax(logits))
    np.testing.assert_allclose(probs, 0.99 * softmax + 0.01 / 4, rtol=1e-5)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-6)
    assert probs.min() >= 0.01 / 4 * 0.999


def test_onehot_sample_frequencies_and_straight_through_gradient():
    logits = jnp.log(jnp.array([0.1, 0.2, 0.7]))
    noise = jax.random.uniform(jax.random.PRNGKey(0), (20000, 3), minval=1e-12)
    samples = dists.onehot_sample(jnp.broadcast_to(logits, (20000, 3)), noise)
    np.testing.assert_array_equal(np.asarray(samples).sum(-1), 1.0)
    assert set(np.unique(np.asarray(samples))) <= {0.0, 1.0}
    np.testing.assert_allclose(np.asarray(samples).mean(0), [0.1, 0.2, 0.7], atol=0.015)
    # d/dlogits of <w, sample> equals d/dlogits of <w, softmax(logits)> (straight-through).
    w = jnp.array([1.0, -2.0, 0.5])
    grad = jax.grad(lambda lg: jnp.sum(w * dists.onehot_sample(lg, noise[0])))(logits)
    expected = jax.grad(lambda lg: jnp.sum(w * jax.nn.softmax(lg)))(logits)
    np.testing.assert_allclose(grad, expected, rtol=1e-6)


def test_categorical_kl_entropy_and_log_prob():
    p = RNG.dirichlet(np.ones(4), size=(2, 3))
    q = RNG.dirichlet(np.ones(4), size=(2, 3))
    kl = dists.categorical_kl(jnp.log(p), jnp.log(q))
    np.testing.assert_allclose(kl, (p * (np.log(p) - np.log(q))).sum((-2, -1)), rtol=1e-5)
    np.testing.assert_allclose(dists.categorical_entropy(jnp.log(p)),
                               -(p * np.log(p)).sum(-1), rtol=1e-5)
    onehot = np.eye(4)[[0, 3, 1]]
    np.testing.assert_allclose(dists.onehot_log_prob(jnp.log(p[0]), onehot),
                               np.log(p[0][np.arange(3), [0, 3, 1]]), rtol=1e-5)


def test_free_bits_clamp_and_stop_gradient_sides():
    post = jnp.asarray(RNG.normal(size=(2, 4, 4)) * 3.0, jnp.float32)
    prior = jnp.asarray(RNG.normal(size=(2, 4, 4)) * 3.0, jnp.float32)
    kl = dists.categorical_kl(post, prior)
    assert float(kl.min()) > 1.0
    np.testing.assert_allclose(dists.dyn_loss(post, prior, 1.0), kl, rtol=1e-6)
    np.testing.assert_allclose(dists.rep_loss(post, prior, 1.0), kl, rtol=1e-6)
    # Below the free bits the loss is exactly `free` and has no gradient at all.
    np.testing.assert_array_equal(dists.dyn_loss(post, post + 1e-3, 1.0), 1.0)
    flat = jax.grad(lambda a: dists.dyn_loss(a, a + 1e-3, 1.0).sum())(post)
    np.testing.assert_array_equal(flat, 0.0)
    # dyn: KL[sg(q) ‖ p] trains only the prior; rep: KL[q ‖ sg(p)] trains only the posterior.
    d_post, d_prior = jax.grad(lambda a, b: dists.dyn_loss(a, b, 1.0).sum(), (0, 1))(post, prior)
    assert np.all(np.asarray(d_post) == 0.0) and np.abs(np.asarray(d_prior)).max() > 1e-3
    r_post, r_prior = jax.grad(lambda a, b: dists.rep_loss(a, b, 1.0).sum(), (0, 1))(post, prior)
    assert np.all(np.asarray(r_prior) == 0.0) and np.abs(np.asarray(r_post)).max() > 1e-3


def test_bounded_normal_sample_log_prob_entropy():
    mean, std = dists.bounded_normal(jnp.array([0.0, 100.0]), jnp.array([-100.0, 100.0]), 0.1, 1.0)
    np.testing.assert_allclose(mean, [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(std, [0.1, 1.0], atol=1e-6)
    _, std0 = dists.bounded_normal(jnp.zeros(1), jnp.zeros(1), 0.1, 1.0)
    np.testing.assert_allclose(std0, 0.9 / (1.0 + np.exp(-2.0)) + 0.1, rtol=1e-6)
    noise = jax.random.uniform(jax.random.PRNGKey(1), (50000, 2), minval=1e-7)
    samples = np.asarray(dists.normal_sample(jnp.array([0.5, -0.3]), jnp.array([0.2, 1.0]),
                                             noise))
    np.testing.assert_allclose(samples.mean(0), [0.5, -0.3], atol=0.02)
    np.testing.assert_allclose(samples.std(0), [0.2, 1.0], rtol=0.02)
    m, s, x = np.array([0.1, -0.2]), np.array([0.5, 2.0]), np.array([0.3, 1.0])
    expected = (-0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)).sum()
    np.testing.assert_allclose(dists.normal_log_prob(m, s, x), expected, rtol=1e-5)
    np.testing.assert_allclose(dists.normal_entropy(s),
                               (0.5 * np.log(2 * np.pi * np.e * s ** 2)).sum(), rtol=1e-5)


def test_uniform_noise_shapes_range_and_independence():
    noise = dists.uniform_noise(jax.random.PRNGKey(0), {"a": (3, 4), "b": (1000,), "c": (0,)})
    assert noise["a"].shape == (3, 4) and noise["b"].shape == (1000,) and noise["c"].shape == (0,)
    b = np.asarray(noise["b"])
    assert b.min() > 0.0 and b.max() < 1.0 and abs(b.mean() - 0.5) < 0.05
    assert not np.allclose(np.asarray(noise["a"]).ravel(), b[:12])


def _numpy_lambda_returns(rewards, values, conts, discount, lam):
    horizon = rewards.shape[0]
    returns = np.zeros_like(rewards)
    following = values[-1]
    for t in reversed(range(horizon)):
        following = rewards[t] + discount * conts[t + 1] * (
            (1 - lam) * values[t + 1] + lam * following)
        returns[t] = following
    return returns


def test_lambda_returns_match_numpy_reference():
    horizon, batch = 15, 7
    rewards = RNG.normal(size=(horizon, batch)).astype(np.float32)
    values = RNG.normal(size=(horizon + 1, batch)).astype(np.float32)
    conts = (RNG.uniform(size=(horizon + 1, batch)) > 0.2).astype(np.float32)
    got = behavior.lambda_returns(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(conts),
                                  0.997, 0.95)
    np.testing.assert_allclose(got, _numpy_lambda_returns(rewards, values, conts, 0.997, 0.95),
                               rtol=1e-5, atol=1e-5)
    # λ = 0 is the one-step TD target.
    got0 = behavior.lambda_returns(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(conts),
                                   0.9, 0.0)
    np.testing.assert_allclose(got0, rewards + 0.9 * conts[1:] * values[1:], rtol=1e-5)


def test_trajectory_weights():
    conts = jnp.array([[1.0], [1.0], [0.0], [1.0]])
    np.testing.assert_allclose(behavior.trajectory_weights(conts, 0.9)[:, 0],
                               [1.0, 0.9, 0.0, 0.0], rtol=1e-6)


def test_percentile_normaliser_matches_numpy():
    stats = dists.retnorm_init()
    lo = hi = 0.0
    for _ in range(3):
        returns = RNG.normal(size=(15, 64)).astype(np.float32) * 5.0
        stats = dists.retnorm_update(stats, jnp.asarray(returns), 0.99, 5.0, 95.0)
        lo = 0.99 * lo + 0.01 * np.percentile(returns, 5)
        hi = 0.99 * hi + 0.01 * np.percentile(returns, 95)
    np.testing.assert_allclose([stats["lo"], stats["hi"]], [lo, hi], rtol=1e-5)
    # The EMA is still tiny after 3 updates, so the scale is clamped to max(1, hi − lo) = 1.
    assert float(dists.retnorm_scale(stats, 1.0)) == 1.0
    wide = {"lo": jnp.array(-3.0), "hi": jnp.array(4.5)}
    assert float(dists.retnorm_scale(wide, 1.0)) == pytest.approx(7.5)
