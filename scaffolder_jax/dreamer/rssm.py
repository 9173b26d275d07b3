"""The RSSM (docs/algorithm.md §2.3): a flax module for the per-step networks, plus pure functions
that step, observe (``lax.scan`` over T) and imagine (``lax.scan`` over H) with explicit params and
noise.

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

from scaffolder_jax import dists, nets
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
        """h_t = GRU(h_{t−1}, [z_{t−1}; a_{t−1}]) with the v1.5 gating (docs/algorithm.md §2.3,
        step 2)."""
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

    def posterior_from_share(self, deter, embed_share):
        """:meth:`posterior` with the embedding's share of its first matmul given
        (:func:`embed_share`); the params' obs_out kernel then holds the h rows only
        (:func:`scan_params`)."""
        return self._logits(self.obs_logits, self.obs_out(deter, extra=embed_share))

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


def prior_logit(rssm: RSSM, params, deter) -> jax.Array:
    """The prior's logits on h (any leading shape)."""
    return rssm.apply({"params": params}, deter, method=RSSM.prior)


def obs_step(rssm: RSSM, params, state: dict, action, embed, is_first, noise, init=None):
    """Reset on is_first, then one posterior step. Returns (post, prior_logit)."""
    state, action = reset_where_first(rssm, params, state, action, is_first, init)
    post = post_step(rssm, params, state, action, embed, noise)
    return post, prior_logit(rssm, params, post["deter"])


def embed_share(rssm: RSSM, params, embed) -> jax.Array:
    """e·W_e, float32: the embedding's share of the posterior's first matmul [h; e]·W, which
    depends on no recurrent state, so observe computes it for all steps before its scan."""
    kernel = params["obs_out"]["kernel"][rssm.deter:]
    return jnp.dot(embed.astype(rssm.dtype), kernel.astype(rssm.dtype),
                   preferred_element_type=f32)


def scan_params(rssm: RSSM, params) -> dict:
    """The params the observe scan reads: obs_out's kernel keeps only its h rows (the
    embedding's rows enter through :func:`embed_share`). Every cell of one size then has the
    same param shapes inside the scan, whatever its embedding size."""
    obs_out = params["obs_out"]
    return {**params, "obs_out": {**obs_out, "kernel": obs_out["kernel"][:rssm.deter]}}


def _same_shapes(trees) -> bool:
    first = jax.tree.map(lambda x: (x.shape, x.dtype), trees[0])
    return all(jax.tree.map(lambda x: (x.shape, x.dtype), t) == first for t in trees[1:])


def _hyperparameters(rssm: RSSM) -> tuple:
    return (rssm.deter, rssm.units, rssm.stoch, rssm.classes, rssm.unimix, rssm.action_clip,
            jnp.dtype(rssm.dtype))


def observe(cells: Sequence[tuple[RSSM, Any]], embeds: Sequence[jax.Array], actions, is_first,
            noises: Sequence[jax.Array], states: Sequence[dict] | None = None,
            unroll: int = 1, hoist_weight_grads: bool = False):
    """Scan every cell jointly over time.

    embeds[i]: (B, T, E_i); actions: (B, T, A), the action each step consumes (a_{t−1});
    is_first: (B, T); noises[i]: (B, T, S, C) uniform noise of cell i's posterior samples;
    states: initial states (default: the learned initial state; index 0 is normally is_first
    anyway); unroll: steps per scan iteration (config.RSSMConfig.unroll);
    hoist_weight_grads: see :func:`_hoisted_posterior_scan` (config.RSSMConfig).
    Returns a list, per cell, of (posts, prior_logits) with a (B, T) leading shape.

    The scan carries only what the recurrence needs: reset, GRU and posterior sample. Work
    that reads no recurrent state leaves the sequential loop and runs on all T x B rows at once:
    the prior (it reads h alone and feeds nothing back: two of the step's six dense layers) and
    the embedding's share of the posterior's first matmul (:func:`embed_share`). Cells of the
    same hyperparameters (Scaffolder's two world models) are then alike inside the scan and
    step as one, vmapped over a cell axis: each layer is one batched matmul for both cells.
    """
    batch = is_first.shape[0]
    modules, params = [rssm for rssm, _ in cells], [p for _, p in cells]
    inits = [initial_state(rssm, p, (batch,)) for rssm, p in cells]
    states = inits if states is None else list(states)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (B, T, ...) <-> (T, B, ...)
    shares = [swap(embed_share(rssm, p, e)) for rssm, p, e in zip(modules, params, embeds)]
    inner = [scan_params(rssm, p) for rssm, p in cells]
    noises = [swap(n) for n in noises]
    actions, is_first = swap(actions), swap(is_first)
    scan = _hoisted_posterior_scan if hoist_weight_grads else _posterior_scan
    per_cell = (inner, inits, states, shares, noises)
    alike = (len({_hyperparameters(rssm) for rssm in modules}) == 1
             and all(_same_shapes(trees) for trees in per_cell))
    if alike and len(cells) > 1:
        def one_cell(params, init, state, share, noise):
            return scan(modules[:1], unroll, [params], [init], [state],
                        ([share], actions, is_first, [noise]))[0]

        stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
        stacked = jax.vmap(one_cell)(*[stack(trees) for trees in per_cell])
        posts = [jax.tree.map(lambda x: x[i], stacked) for i in range(len(cells))]
    else:
        posts = scan(modules, unroll, inner, inits, states, (shares, actions, is_first, noises))
    return [(jax.tree.map(swap, post), swap(prior_logit(rssm, p, post["deter"])))
            for rssm, p, post in zip(modules, params, posts)]


def _reset_post_step(rssm: RSSM, params, init: dict, state: dict, inputs: tuple,
                     probes=None, record: bool = False):
    """One observe step of one cell: reset on is_first, then :func:`post_step` from the
    embedding's share (``params``: :func:`scan_params`). ``inputs``: (embed share, action,
    is_first, noise). With ``record``, also every matmul's input
    ({layer: {"x": ...}}); ``probes`` (None, or {layer: {"y": zeros}}) are added to the matmul
    outputs (nets.MATMUL_PROBES)."""
    share, action, is_first, noise = inputs
    state, action = reset_where_first(rssm, params, state, action, is_first, init)
    variables = {"params": params}
    if probes is not None:
        variables[nets.MATMUL_PROBES] = probes
    mutable = [nets.MATMUL_INPUTS] if record else False
    deter = rssm.apply(variables, state, action, method=RSSM.sequence, mutable=mutable)
    deter, seq_inputs = deter if record else (deter, {})
    logit = rssm.apply(variables, deter, share, method=RSSM.posterior_from_share,
                       mutable=mutable)
    logit, post_inputs = logit if record else (logit, {})
    post = {"deter": deter, "stoch": dists.onehot_sample(logit, noise), "logit": logit}
    return post, {**seq_inputs.get(nets.MATMUL_INPUTS, {}),
                  **post_inputs.get(nets.MATMUL_INPUTS, {})}


def _cell_inputs(xs: tuple, i: int) -> tuple:
    """Cell i's (embed share, action, is_first, noise) from the scan's shared inputs."""
    shares, actions, is_first, noises = xs
    return shares[i], actions, is_first, noises[i]


def _scan_posteriors(modules, unroll: int, params, inits, states, xs, probes=None,
                     record: bool = False):
    """The observe scan: per step and cell, reset on is_first and one posterior step. Returns
    (posts, matmul inputs if ``record``), both per cell with a leading T axis."""
    def step(carry, inputs):
        xs_t, probes_t = inputs
        posts, recorded = [], []
        for i, rssm in enumerate(modules):
            post, inputs_i = _reset_post_step(rssm, params[i], inits[i], carry[i],
                                              _cell_inputs(xs_t, i),
                                              None if probes_t is None else probes_t[i],
                                              record)
            posts.append(post)
            recorded.append(inputs_i)
        return posts, (posts, recorded)

    _, (posts, recorded) = jax.lax.scan(step, states, (xs, probes), unroll=unroll)
    return posts, recorded


def _posterior_scan(modules, unroll: int, params, inits, states, xs):
    return _scan_posteriors(modules, unroll, params, inits, states, xs)[0]


def _with_kernels(params, kernels: dict):
    """``params`` with the kernels of the layers in ``kernels`` replaced."""
    return {name: ({**value, "kernel": kernels[name]} if name in kernels else value)
            for name, value in params.items()}


def _hoisted_posterior_scan(modules, unroll: int, params, inits, states, xs):
    """The observe scan with its weight gradients taken out of the loop; same values.

    Plain autodiff of a scan adds every step's weight gradient x_tᵀ·dy_t into a float32
    accumulator the size of the weights, inside the backward loop: at the training batch
    (B = 16) that read-modify-write of every weight, T times, moves several times the bytes
    of the step's own matmuls (which read each bf16 weight once). Here the backward loop
    differentiates the step with the matmul kernels held constant, and zero probes added to
    the matmul outputs collect the per-step cotangents dy_t; after the loop each kernel's
    gradient is one matmul over all T·B rows, einsum(x, dy), with the matmul inputs x
    recorded by the forward loop. Norm scales, biases and the learned initial state still
    accumulate in the loop (they are small).
    """
    def step_inputs(i: int, params, inits, states, xs) -> dict:
        """Cell i's matmul inputs at one step (shapes only): {layer: {"x": (B, in)}}."""
        first = jax.tree.map(lambda x: x[0], _cell_inputs(xs, i))
        return jax.eval_shape(lambda: _reset_post_step(modules[i], params[i], inits[i],
                                                       states[i], first, record=True)[1])

    @jax.custom_vjp
    def scan(params, inits, states, xs):
        return _scan_posteriors(modules, unroll, params, inits, states, xs)[0]

    def forward(params, inits, states, xs):
        recorded = [step_inputs(i, params, inits, states, xs) for i in range(len(modules))]
        steps = xs[1].shape[0]
        # one zero probe per matmul output and step: (T, B, out) in the matmul's dtype
        probes = [{name: {"y": jnp.zeros((steps,) + x["x"].shape[:-1]
                                         + (p[name]["kernel"].shape[-1],), x["x"].dtype)}
                   for name, x in rec.items()} for rec, p in zip(recorded, params)]
        kernels = [{name: p[name]["kernel"] for name in rec} for p, rec in zip(params, recorded)]

        def constant_kernels(params, inits, states, xs, probes):
            # the kernels come from the closure, so the loop carries no gradient for them
            params = [_with_kernels(p, k) for p, k in zip(params, kernels)]
            return _scan_posteriors(modules, unroll, params, inits, states, xs, probes,
                                    record=True)

        posts, pullback, inputs = jax.vjp(constant_kernels, params, inits, states, xs, probes,
                                          has_aux=True)
        return posts, (pullback, inputs)

    def backward(residuals, posts_cotangent):
        pullback, inputs = residuals
        params_ct, inits_ct, states_ct, xs_ct, probes_ct = pullback(posts_cotangent)
        kernels_ct = [{name: jnp.einsum("tbi,tbo->io", inp[name]["x"], probe[name]["y"],
                                        preferred_element_type=f32)
                       for name in inp} for inp, probe in zip(inputs, probes_ct)]
        params_ct = [_with_kernels(p, k) for p, k in zip(params_ct, kernels_ct)]
        return params_ct, inits_ct, states_ct, xs_ct

    scan.defvjp(forward, backward)
    return scan(params, inits, states, xs)


def imagine_noise_shapes(rssm: RSSM, batch: int, action_size: int, horizon: int) -> dict:
    return {"latent": (horizon, batch, rssm.stoch, rssm.classes),
            "action": (horizon + 1, batch, action_size)}


def remat_step(step: Callable, remat: bool) -> Callable:
    """An imagination scan's ``step``, or (``remat``, config.AgentConfig.imag_remat) the same
    function recomputed in the backward pass from its inputs with only its matmul outputs
    saved: without it the scan keeps every intermediate of every step for the backward pass."""
    if not remat:
        return step
    return jax.checkpoint(step, policy=jax.checkpoint_policies.dots_with_no_batch_dims_saveable)


def imagine(rssm: RSSM, params, start: dict, policy: Callable, horizon: int, noise: dict,
            unroll: int = 1, remat: bool = False):
    """Roll the prior forward ``horizon`` steps from ``start`` (N, ...) with
    ``policy(state, action_noise) -> (action, aux)``; ``noise`` as
    :func:`imagine_noise_shapes`; ``unroll``: steps per scan iteration
    (config.AgentConfig.imag_unroll); ``remat``: :func:`remat_step`. Returns (states, actions,
    auxes), each with a leading H + 1 axis (index 0 = start)."""
    action0, aux0 = policy(start, noise["action"][0])

    def step(carry, step_noise):
        state, action = carry
        latent_noise, action_noise = step_noise
        state = img_step(rssm, params, state, action, latent_noise)
        action, aux = policy(state, action_noise)
        return (state, action), (state, action, aux)

    _, rest = jax.lax.scan(remat_step(step, remat), (start, action0),
                           (noise["latent"], noise["action"][1:]), unroll=unroll)
    stack = lambda first, later: jnp.concatenate([first[None], later], 0)  # noqa: E731
    return jax.tree.map(stack, (start, action0, aux0), rest)
