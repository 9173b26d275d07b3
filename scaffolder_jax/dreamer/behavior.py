"""Actors, critics, λ-returns and the actor and critic losses (docs/algorithm.md §2.6, §3.2-§3.5).

A trajectory is a dict of named state parts with a leading H + 1 axis: ``deter``/``stoch`` for
s⁻, ``full_deter``/``full_stoch`` for s⁺, and ``action``. Networks read the parts they are
configured for, concatenated in the listed order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from envs_mjx.core import ActionSpec
from scaffolder_jax import dists, nets
from scaffolder_jax.dreamer.config import ActorConfig, AgentConfig, CriticConfig

f32 = jnp.float32
sg = jax.lax.stop_gradient

TARGET_STATE = ("deter", "stoch")
FULL_STATE = ("full_deter", "full_stoch")


def state_input(traj: dict, names: tuple) -> jax.Array:
    """Concatenate the named parts; ``*stoch`` parts (…, S, C) are flattened."""
    parts = []
    for name in names:
        x = traj[name]
        parts.append(x.reshape(x.shape[:-2] + (-1,)) if name.endswith("stoch") else x)
    return jnp.concatenate(parts, -1)


def named_state(state: dict, prefix: str = "") -> dict:
    """An RSSM state as trajectory parts: {"deter", "stoch"} or {"full_deter", "full_stoch"}."""
    return {f"{prefix}deter": state["deter"], f"{prefix}stoch": state["stoch"]}


def input_size(config: AgentConfig, names: tuple) -> int:
    r = config.rssm
    return sum(r.deter if name.endswith("deter") else r.stoch * r.classes for name in names)


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------


class Actor:
    """π(a | s): bounded normal (continuous) or unimix one-hot (discrete)."""

    def __init__(self, config: ActorConfig, action_spec: ActionSpec, inputs: tuple, dtype):
        self.inputs = inputs
        self.discrete = action_spec.discrete
        kind = "onehot" if self.discrete else "normal"
        self.net = nets.Head(kind, action_spec.size, config.layers, config.units, True,
                             config.outscale, config.minstd, config.maxstd, config.unimix, dtype)
        grad = config.grad if config.grad != "auto" else (
            "reinforce" if self.discrete else "backprop")
        if grad not in ("backprop", "reinforce"):
            raise ValueError(f"actor.grad must be auto, backprop or reinforce, got {grad!r}")
        if grad == "backprop" and self.discrete:
            raise ValueError("actor.grad='backprop' needs continuous actions; discrete actions "
                             "use 'reinforce'")
        self.grad = grad

    def init(self, key, size: int):
        return self.net.init(key, jnp.zeros((1, size), f32))["params"]

    def dist(self, params, x) -> dict:
        return self.net.apply({"params": params}, x)

    def sample(self, dist: dict, noise):
        """``noise``: uniform, shaped (..., action_size)."""
        if self.discrete:
            return dists.onehot_sample(dist["logits"], noise)
        return dists.normal_sample(dist["mean"], dist["std"], noise)

    def mode(self, dist: dict):
        return dists.onehot_mode(dist["logits"]) if self.discrete else dist["mean"]

    def log_prob(self, dist: dict, action):
        if self.discrete:
            return dists.onehot_log_prob(dist["logits"], action)
        return dists.normal_log_prob(dist["mean"], dist["std"], action)

    def entropy(self, dist: dict):
        if self.discrete:
            return dists.categorical_entropy(dist["logits"])
        return dists.normal_entropy(dist["std"])

    def policy(self, params):
        """``(traj_parts, noise) -> (action, dist)`` acting on sg(state) (docs/algorithm.md §3.4).

        A REINFORCE actor's action is stop-gradiented: its loss reaches the actor only through
        log π(sg(a) | sg(s)), so the straight-through sample's gradient could only feed the
        imagined dynamics, whose states no loss differentiates. Without the stop, autodiff
        still runs the whole backward pass through every imagined RSSM step (NLI: both GRUs,
        the embed head and the target posterior) to produce zeros."""
        def act(parts, noise):
            dist = self.dist(params, sg(state_input(parts, self.inputs)))
            action = self.sample(dist, noise)
            return (sg(action) if self.grad == "reinforce" else action), dist
        return act


class Critic:
    """v(s) as a 255-bin symlog_disc head (outscale 0: it starts at exactly 0)."""

    def __init__(self, config: CriticConfig, inputs: tuple, dtype):
        self.config = config
        self.inputs = inputs
        self.bins = dists.symlog_bins(config.bins)
        self.net = nets.Head("symlog_disc", config.bins, config.layers, config.units, True,
                             config.outscale, dtype=dtype)

    def init(self, key, size: int):
        return self.net.init(key, jnp.zeros((1, size), f32))["params"]

    def logits(self, params, traj: dict):
        return self.net.apply({"params": params}, state_input(traj, self.inputs))["logits"]

    def mean(self, params, traj: dict):
        return dists.disc_mean(self.logits(params, traj), self.bins)


# --------------------------------------------------------------------------------------------
# Returns and weights
# --------------------------------------------------------------------------------------------


def lambda_returns(rewards, values, conts, discount: float, lam: float, unroll: int = 1):
    """R_H = v_H; R_t = r_{t+1} + γ c_{t+1} [(1 − λ) v_{t+1} + λ R_{t+1}] for t = H−1 … 0.

    rewards: (H, ...) = r_1 … r_H; values, conts: (H + 1, ...). Returns R_0 … R_{H−1}.
    ``unroll``: steps per scan iteration (a GPU pays loop overhead per iteration of this
    otherwise tiny scan; the actor loss unrolls it whole).
    """
    disc = conts[1:] * discount
    interm = rewards + disc * values[1:] * (1.0 - lam)

    def step(following, xs):
        interm_t, disc_t = xs
        ret = interm_t + disc_t * lam * following
        return ret, ret

    _, returns = jax.lax.scan(step, values[-1], (interm, disc), reverse=True, unroll=unroll)
    return returns


def trajectory_weights(conts, discount: float):
    """w_t = γ^t ∏_{k≤t} c_k = cumprod(γ c) / γ, stop-gradient."""
    return sg(jnp.cumprod(discount * conts, 0) / discount)


# --------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------


def actor_loss(actor: Actor, config: AgentConfig, traj: dict, actor_dist: dict, rewards,
               values, retnorm: dict):
    """The actor loss of docs/algorithm.md §3.4 on one imagined trajectory.

    traj: needs "action" and "weight" (H + 1, N); actor_dist: π's outputs at each state (on
    sg(s)); rewards (H, N); values (H + 1, N) from the online critic (not stop-gradiented).
    Returns (loss, (returns, new retnorm stats, metrics)).
    """
    # Unrolled whole: the recurrence is H elementwise steps, which XLA then fuses into a few
    # kernels, forward and backward, instead of a loop of H tiny iterations.
    returns = lambda_returns(rewards, values, traj["cont"], config.discount,
                             config.return_lambda, unroll=rewards.shape[0])
    rn = config.retnorm
    retnorm = dists.retnorm_update(retnorm, returns, rn.decay, rn.perclo, rn.perchi)
    scale = dists.retnorm_scale(retnorm, rn.max)
    adv = (returns - values[:-1]) / scale
    logpi = actor.log_prob(actor_dist, sg(traj["action"]))[:-1]
    if actor.grad == "backprop":
        loss = -adv
    else:
        loss = -logpi * sg(adv)
    entropy = actor.entropy(actor_dist)[:-1]
    loss = loss - config.actor.entropy * entropy
    loss = jnp.mean(loss * traj["weight"][:-1]) * config.loss_scales.actor
    metrics = {"return_mean": returns.mean(), "return_std": returns.std(),
               "return_min": returns.min(), "return_max": returns.max(),
               "adv_mean": adv.mean(), "adv_std": adv.std(), "adv_abs_max": jnp.abs(adv).max(),
               "value_mean": values.mean(), "entropy": entropy.mean(), "logpi": logpi.mean(),
               "imag_reward_mean": rewards.mean(), "imag_cont_mean": traj["cont"].mean(),
               "retnorm_lo": retnorm["lo"], "retnorm_hi": retnorm["hi"],
               "retnorm_scale": scale}
    return loss, (sg(returns), retnorm, metrics)


def critic_loss(critic: Critic, config: AgentConfig, params, slow_params, traj: dict, returns):
    """Two-hot CE to sg(R_t) plus slowreg · CE to the slow critic's mean, weighted by w_t."""
    states = jax.tree.map(lambda x: sg(x[:-1]), traj)
    logits = critic.logits(params, states)
    slow_mean = critic.mean(slow_params, states)
    loss = -dists.disc_log_prob(logits, critic.bins, sg(returns))
    loss = loss - critic.config.slowreg * dists.disc_log_prob(logits, critic.bins, sg(slow_mean))
    loss = jnp.mean(loss * sg(traj["weight"][:-1])) * config.loss_scales.critic
    value = dists.disc_mean(logits, critic.bins)
    return loss, {"critic_value_mean": value.mean(), "slow_value_mean": slow_mean.mean()}


def slow_update(slow, online, updates, fraction: float, every: int):
    """Hard copy at the first update, then slow ← fraction·online + (1 − fraction)·slow."""
    need_update = (updates % every == 0).astype(f32)
    mix = jnp.clip((updates == 0).astype(f32) + fraction * need_update, 0.0, 1.0)
    flat_slow, unravel = ravel_pytree(slow)
    return unravel(mix * ravel_pytree(online)[0] + (1.0 - mix) * flat_slow)


def bc_loss(actor: Actor, params, student_input, teacher_action):
    """−log π⁻(sg(â) | sg(s⁻)) averaged over replay states (dreamerv3_bc;
    docs/algorithm.md §6.2)."""
    dist = actor.dist(params, sg(student_input))
    return -jnp.mean(actor.log_prob(dist, sg(teacher_action)))
