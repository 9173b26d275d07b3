"""The RSSM (spec §2.3): a flax module for the per-step networks, plus pure functions that step,
observe (``lax.scan`` over T) and imagine (``lax.scan`` over H) with explicit params and noise.

A state is ``{"deter": (..., D), "stoch": (..., S, C) one-hot, "logit": (..., S, C)}``, all
float32 (the recurrences run in float32; only the matmuls use the compute dtype).
``observe`` takes several (rssm, params) cells and scans them jointly: Scaffolder's two world
models share one scan over time. Samples take uniform noise drawn up front (one draw per update,
see ``dists.uniform_noise``), so the scans contain no PRNG work.

Both scans take ``unroll`` (``lax.scan``'s: k steps per loop iteration, default 1). The scans are
sequential and their steps small, so on a GPU the per-iteration loop overhead is a large part of
their time; unrolling cuts the iterations k-fold for a k-fold larger body to compile. The
results are the same up to float rounding (config.validate_unroll, tests/test_unroll.py).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from scaffolder_jax import dists
from scaffolder_jax.nets import Dense

f32 = jnp.float32
sg = jax.lax.stop_gradient


class RSSM(nn.Module):
    deter: int
    units: int
    stoch: int = 32
    classes: int = 32
    unimix: float = 0.01
    action_clip: float = 1.0
    dtype: Any = f32

    def setup(self):
        kw = dict(norm=True, act="silu", dtype=self.dtype)
        self.img_in = Dense(self.units, **kw)
        self.gru = Dense(3 * self.deter, norm=True, act="none", dtype=self.dtype)
        self.img_out = Dense(self.units, **kw)
        self.img_logits = Dense(self.stoch * self.classes, winit="uniform", dtype=self.dtype)
        self.obs_out = Dense(self.units, **kw)
        self.obs_logits = Dense(self.stoch * self.classes, winit="uniform", dtype=self.dtype)
        self.initial_deter = self.param("initial_deter", nn.initializers.zeros, (self.deter,), f32)

    def _logits(self, layer, x):
        logits = layer(x).astype(f32).reshape(x.shape[:-1] + (self.stoch, self.classes))
        return dists.unimix_logits(logits, self.unimix)

    def sequence(self, prev_state, prev_action):
        """h_t = GRU(h_{t−1}, [z_{t−1}; a_{t−1}]) with the v1.5 gating (spec §2.3 step 2)."""
        if self.action_clip > 0:
            prev_action = prev_action * sg(
                self.action_clip / jnp.maximum(self.action_clip, jnp.abs(prev_action)))
        stoch = prev_state["stoch"].reshape(prev_state["stoch"].shape[:-2] + (-1,))
        x = self.img_in(jnp.concatenate([stoch, prev_action], -1))
        deter = prev_state["deter"]
        parts = self.gru(jnp.concatenate([deter.astype(self.dtype), x], -1)).astype(f32)
        reset, cand, update = jnp.split(parts, 3, -1)
        reset = jax.nn.sigmoid(reset)
        cand = jnp.tanh(reset * cand)
        update = jax.nn.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * deter

    def prior(self, deter):
        return self._logits(self.img_logits, self.img_out(deter))

    def posterior(self, deter, embed):
        x = jnp.concatenate([deter.astype(self.dtype), embed.astype(self.dtype)], -1)
        return self._logits(self.obs_logits, self.obs_out(x))

    def initial(self, batch_shape: tuple = ()):
        """h₀ = tanh(W₀), z₀ = argmax one-hot of the prior of h₀, logit₀ = 0."""
        deter = jnp.broadcast_to(jnp.tanh(self.initial_deter), batch_shape + (self.deter,))
        stoch = dists.onehot_mode(self.prior(deter))
        return {"deter": deter, "stoch": stoch, "logit": jnp.zeros_like(stoch)}

    def __call__(self, prev_state, prev_action, embed):
        """Used only for ``init``: touches every layer."""
        deter = self.sequence(prev_state, prev_action)
        return self.prior(deter), self.posterior(deter, embed), self.initial(deter.shape[:-1])


# --------------------------------------------------------------------------------------------
# Pure functions over (module, params)
# --------------------------------------------------------------------------------------------


def feat(state: dict) -> jax.Array:
    """s = concat(h, flatten(z))."""
    stoch = state["stoch"]
    return jnp.concatenate([state["deter"], stoch.reshape(stoch.shape[:-2] + (-1,))], -1)


def init_params(rssm: RSSM, key, action_size: int, embed_size: int):
    state = {"deter": jnp.zeros((1, rssm.deter), f32),
             "stoch": jnp.zeros((1, rssm.stoch, rssm.classes), f32),
             "logit": jnp.zeros((1, rssm.stoch, rssm.classes), f32)}
    return rssm.init(key, state, jnp.zeros((1, action_size), f32),
                     jnp.zeros((1, embed_size), f32))["params"]


def initial_state(rssm: RSSM, params, batch_shape: tuple) -> dict:
    return rssm.apply({"params": params}, batch_shape, method=RSSM.initial)


def reset_where_first(rssm: RSSM, params, state: dict, action, is_first, init=None):
    """prev state and prev action × (1 − is_first), plus the initial state where is_first.
    ``init``: the initial state, if already computed (observe hoists it out of its scan)."""
    keep = 1.0 - is_first.astype(f32)
    if init is None:
        init = initial_state(rssm, params, is_first.shape)

    def mix(prev, first):
        k = keep.reshape(keep.shape + (1,) * (prev.ndim - keep.ndim))
        return prev * k + first * (1.0 - k)

    state = jax.tree.map(mix, state, init)
    return state, action * keep[..., None]


def img_step(rssm: RSSM, params, state: dict, action, noise) -> dict:
    """Prior step: h from the sequence model, z sampled from the prior (``noise``: uniform,
    shaped like the logits)."""
    variables = {"params": params}
    deter = rssm.apply(variables, state, action, method=RSSM.sequence)
    logit = rssm.apply(variables, deter, method=RSSM.prior)
    return {"deter": deter, "stoch": dists.onehot_sample(logit, noise), "logit": logit}


def post_step(rssm: RSSM, params, state: dict, action, embed, noise) -> dict:
    """Posterior step without reset and without the prior (NLI's target chain)."""
    variables = {"params": params}
    deter = rssm.apply(variables, state, action, method=RSSM.sequence)
    logit = rssm.apply(variables, deter, embed, method=RSSM.posterior)
    return {"deter": deter, "stoch": dists.onehot_sample(logit, noise), "logit": logit}


def obs_step(rssm: RSSM, params, state: dict, action, embed, is_first, noise, init=None):
    """Reset on is_first, then one posterior step. Returns (post, prior_logit)."""
    state, action = reset_where_first(rssm, params, state, action, is_first, init)
    variables = {"params": params}
    deter = rssm.apply(variables, state, action, method=RSSM.sequence)
    prior_logit = rssm.apply(variables, deter, method=RSSM.prior)
    logit = rssm.apply(variables, deter, embed, method=RSSM.posterior)
    post = {"deter": deter, "stoch": dists.onehot_sample(logit, noise), "logit": logit}
    return post, prior_logit


def observe(cells: Sequence[tuple[RSSM, Any]], embeds: Sequence[jax.Array], actions, is_first,
            noises: Sequence[jax.Array], states: Sequence[dict] | None = None,
            unroll: int = 1):
    """Scan every cell jointly over time.

    embeds[i]: (B, T, E_i); actions: (B, T, A), the action each step consumes (a_{t−1});
    is_first: (B, T); noises[i]: (B, T, S, C) uniform noise of cell i's posterior samples;
    states: initial states (default: the learned initial state; index 0 is normally is_first
    anyway); unroll: steps per scan iteration (config.RSSMConfig.unroll).
    Returns a list, per cell, of (posts, prior_logits) with a (B, T) leading shape.
    """
    batch = is_first.shape[0]
    inits = [initial_state(rssm, params, (batch,)) for rssm, params in cells]
    if states is None:
        states = inits
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (B, T, ...) <-> (T, B, ...)

    def step(carry, inputs):
        embeds_t, action_t, first_t, noises_t = inputs
        outs, new_carry = [], []
        for i, (rssm, params) in enumerate(cells):
            post, prior_logit = obs_step(rssm, params, carry[i], action_t, embeds_t[i],
                                         first_t, noises_t[i], inits[i])
            new_carry.append(post)
            outs.append((post, prior_logit))
        return new_carry, outs

    xs = ([swap(e) for e in embeds], swap(actions), swap(is_first), [swap(n) for n in noises])
    _, outs = jax.lax.scan(step, list(states), xs, unroll=unroll)
    return jax.tree.map(swap, outs)


def imagine_noise_shapes(rssm: RSSM, batch: int, action_size: int, horizon: int) -> dict:
    return {"latent": (horizon, batch, rssm.stoch, rssm.classes),
            "action": (horizon + 1, batch, action_size)}


def imagine(rssm: RSSM, params, start: dict, policy: Callable, horizon: int, noise: dict,
            unroll: int = 1):
    """Roll the prior forward ``horizon`` steps from ``start`` (N, ...) with
    ``policy(state, action_noise) -> (action, aux)``; ``noise`` as
    :func:`imagine_noise_shapes`; ``unroll``: steps per scan iteration
    (config.AgentConfig.imag_unroll). Returns (states, actions, auxes), each with a leading H + 1
    axis (index 0 = start)."""
    action0, aux0 = policy(start, noise["action"][0])

    def step(carry, step_noise):
        state, action = carry
        latent_noise, action_noise = step_noise
        state = img_step(rssm, params, state, action, latent_noise)
        action, aux = policy(state, action_noise)
        return (state, action), (state, action, aux)

    _, rest = jax.lax.scan(step, (start, action0), (noise["latent"], noise["action"][1:]),
                           unroll=unroll)
    stack = lambda first, later: jnp.concatenate([first[None], later], 0)  # noqa: E731
    return jax.tree.map(stack, (start, action0, aux0), rest)
