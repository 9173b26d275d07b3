"""Distributions as plain functions of float32 arrays (DreamerV3 v1.5 semantics;
docs/algorithm.md §2.1).

Network heads return raw float32 outputs (logits, means, ...); everything here turns those into
samples, modes, log-probabilities, entropies and losses. Also the percentile return normaliser
(docs/algorithm.md §3.2).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

sg = jax.lax.stop_gradient
f32 = jnp.float32


# --------------------------------------------------------------------------------------------
# Noise: every sampler takes uniform noise, drawn up front with a single threefry call
# --------------------------------------------------------------------------------------------


def uniform_noise(key, shapes: dict) -> dict:
    """Uniform (0, 1) noise for every named shape from one ``jax.random.uniform`` call.

    Why: each threefry call site costs seconds of XLA compile time on CPU and launches its own
    kernel on GPU; one update needs dozens of samples, so they all come from one draw.
    """
    sizes = {name: int(np.prod(shape)) for name, shape in shapes.items()}
    tiny = float(jnp.finfo(f32).tiny)
    flat = jax.random.uniform(key, (max(1, sum(sizes.values())),), f32, tiny, 1.0)
    out, start = {}, 0
    for name, shape in shapes.items():
        out[name] = flat[start:start + sizes[name]].reshape(shape)
        start += sizes[name]
    return out


def gumbel_from_uniform(u) -> jax.Array:
    return -jnp.log(-jnp.log(u))


def normal_from_uniform(u) -> jax.Array:
    """Standard normal by the inverse CDF (as ``jax.random.normal``)."""
    low = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))
    return math.sqrt(2.0) * jax.lax.erf_inv(jnp.clip(2.0 * u - 1.0, low, 1.0))


# --------------------------------------------------------------------------------------------
# symlog and the two-hot discrete regression head (``symlog_disc``)
# --------------------------------------------------------------------------------------------


def symlog(x):
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x):
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def symlog_bins(num: int = 255, low: float = -20.0, high: float = 20.0) -> jax.Array:
    """``num`` equally spaced points in symlog space (symexp-spaced in value space)."""
    return jnp.linspace(low, high, num, dtype=f32)


def twohot(x, bins) -> jax.Array:
    """Weights on the two bins nearest to ``x`` (already in bin space); outside the range all
    weight goes to the edge bin. Shape ``x.shape + (len(bins),)``."""
    x = jnp.asarray(x, f32)
    num = bins.shape[0]
    below = jnp.sum((bins <= x[..., None]).astype(jnp.int32), -1) - 1
    above = num - jnp.sum((bins > x[..., None]).astype(jnp.int32), -1)
    below = jnp.clip(below, 0, num - 1)
    above = jnp.clip(above, 0, num - 1)
    equal = below == above
    to_below = jnp.where(equal, 1.0, jnp.abs(bins[below] - x))
    to_above = jnp.where(equal, 1.0, jnp.abs(bins[above] - x))
    total = to_below + to_above
    weight_below = to_above / total
    weight_above = to_below / total
    return (jax.nn.one_hot(below, num) * weight_below[..., None]
            + jax.nn.one_hot(above, num) * weight_above[..., None])


def twohot_encode(value, bins) -> jax.Array:
    return twohot(symlog(value), bins)


def twohot_decode(weights, bins) -> jax.Array:
    """symexp of the expectation in symlog space; the inverse of :func:`twohot_encode`."""
    return symexp(jnp.sum(weights * bins, -1))


def disc_mean(logits, bins) -> jax.Array:
    return twohot_decode(jax.nn.softmax(logits.astype(f32), -1), bins)


def disc_log_prob(logits, bins, value) -> jax.Array:
    """Two-hot cross-entropy target of symlog(value), as a log-probability."""
    log_pred = jax.nn.log_softmax(logits.astype(f32), -1)
    return jnp.sum(twohot_encode(value, bins) * log_pred, -1)


# --------------------------------------------------------------------------------------------
# Regression heads (``symlog_mse``, ``mse``) and the Bernoulli continue head (``binary``)
# --------------------------------------------------------------------------------------------


def symlog_mse_loss(pred, target, tol: float = 1e-8) -> jax.Array:
    """Σ over the last axis of (pred − symlog(target))², squared errors below tol set to 0."""
    dist = (pred.astype(f32) - symlog(target.astype(f32))) ** 2
    return jnp.sum(jnp.where(dist < tol, 0.0, dist), -1)


def mse_loss(pred, target, event_dims: int) -> jax.Array:
    """Σ over the last ``event_dims`` axes of (pred − target)²."""
    axes = tuple(range(-event_dims, 0))
    return jnp.sum((pred.astype(f32) - target.astype(f32)) ** 2, axes)


def binary_log_prob(logit, target) -> jax.Array:
    logit = logit.astype(f32)
    return target * jax.nn.log_sigmoid(logit) + (1.0 - target) * jax.nn.log_sigmoid(-logit)


def binary_mode(logit) -> jax.Array:
    return (logit > 0).astype(f32)


# --------------------------------------------------------------------------------------------
# Categoricals: RSSM latents (groups x classes) and discrete actions
# --------------------------------------------------------------------------------------------


def unimix_logits(logits, unimix: float) -> jax.Array:
    """log((1 − unimix)·softmax(logits) + unimix / classes) over the last axis."""
    probs = jax.nn.softmax(logits.astype(f32), -1)
    if unimix:
        probs = (1.0 - unimix) * probs + unimix / probs.shape[-1]
    return jnp.log(probs)


def onehot_sample(logits, noise) -> jax.Array:
    """One-hot sample (Gumbel-max on uniform ``noise`` of the logits' shape) with
    straight-through gradients: sample + p − sg(p)."""
    probs = jax.nn.softmax(logits.astype(f32), -1)
    index = jnp.argmax(sg(logits.astype(f32)) + gumbel_from_uniform(noise), -1)
    sample = jax.nn.one_hot(index, logits.shape[-1], dtype=f32)
    return sample + (probs - sg(probs))


def onehot_mode(logits) -> jax.Array:
    return jax.nn.one_hot(jnp.argmax(logits, -1), logits.shape[-1], dtype=f32)


def onehot_log_prob(logits, onehot) -> jax.Array:
    return jnp.sum(onehot * jax.nn.log_softmax(logits.astype(f32), -1), -1)


def categorical_entropy(logits) -> jax.Array:
    logp = jax.nn.log_softmax(logits.astype(f32), -1)
    return -jnp.sum(jnp.exp(logp) * logp, -1)


def categorical_kl(lhs_logits, rhs_logits) -> jax.Array:
    """KL[lhs ‖ rhs] of (..., groups, classes) logits, summed over classes and groups."""
    lhs = jax.nn.log_softmax(lhs_logits.astype(f32), -1)
    rhs = jax.nn.log_softmax(rhs_logits.astype(f32), -1)
    return jnp.sum(jnp.exp(lhs) * (lhs - rhs), (-2, -1))


def dyn_loss(post_logits, prior_logits, free: float) -> jax.Array:
    """max(free, KL[sg(q) ‖ p]): trains the prior toward the posterior."""
    return jnp.maximum(free, categorical_kl(sg(post_logits), prior_logits))


def rep_loss(post_logits, prior_logits, free: float) -> jax.Array:
    """max(free, KL[q ‖ sg(p)]): trains the posterior (and encoder) toward the prior."""
    return jnp.maximum(free, categorical_kl(post_logits, sg(prior_logits)))


# --------------------------------------------------------------------------------------------
# Bounded normal (continuous actions)
# --------------------------------------------------------------------------------------------

_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)


def bounded_normal(mean_out, std_out, minstd: float, maxstd: float):
    """mean = tanh(out₁), std = (maxstd − minstd)·σ(out₂ + 2) + minstd."""
    mean = jnp.tanh(mean_out.astype(f32))
    std = (maxstd - minstd) * jax.nn.sigmoid(std_out.astype(f32) + 2.0) + minstd
    return mean, std


def normal_sample(mean, std, noise) -> jax.Array:
    """Reparameterised, unsquashed sample from uniform ``noise`` of the mean's shape."""
    return mean + std * normal_from_uniform(noise)


def normal_log_prob(mean, std, x) -> jax.Array:
    """Independent over the last axis."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z ** 2 - jnp.log(std) - 0.5 * math.log(2.0 * math.pi), -1)


def normal_entropy(std) -> jax.Array:
    return jnp.sum(_HALF_LOG_2PI_E + jnp.log(std), -1)


# --------------------------------------------------------------------------------------------
# Percentile return normaliser (retnorm: perc_ema)
# --------------------------------------------------------------------------------------------


def retnorm_init() -> dict:
    return {"lo": jnp.zeros((), f32), "hi": jnp.zeros((), f32)}


def retnorm_update(stats: dict, returns, decay: float, perclo: float, perchi: float) -> dict:
    """EMA (no bias correction) of the batch's low and high percentiles."""
    x = sg(returns.astype(f32)).reshape(-1)
    lo, hi = jnp.percentile(x, jnp.array([perclo, perchi], f32))
    return {"lo": decay * stats["lo"] + (1.0 - decay) * lo,
            "hi": decay * stats["hi"] + (1.0 - decay) * hi}


def retnorm_scale(stats: dict, max_scale: float) -> jax.Array:
    """S = max(1 / max, hi − lo)."""
    return sg(jnp.maximum(1.0 / max_scale, stats["hi"] - stats["lo"]))
