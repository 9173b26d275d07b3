"""Imagination: plain Dreamer rollouts in one world model, and Nested Latent Imagination (NLI,
docs/algorithm.md §4.2), both as ``lax.scan`` over the horizon; ``imagine_nested_and_full`` runs
Scaffolder's two (π⁻'s NLI, π⁺'s plain rollout in the scaffolded WM) as one scan.

Each returns ``(traj, actor_dist, rewards)``: ``traj`` holds the named state parts, ``action``,
``cont`` (c₀ = 1 − is_terminal of the start, then the continue head's mode) and ``weight``, all
with a leading H + 1 axis; ``actor_dist`` the actor's outputs at every state; ``rewards`` r₁…r_H.

Both rollouts' scans unroll ``imag_unroll`` steps per loop iteration and, with ``imag_remat``,
recompute each step in the backward pass (``scan_options``, from the world model's config:
config.AgentConfig; rssm.py says why unrolling helps on a GPU).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from scaffolder_jax import dists
from scaffolder_jax.dreamer import config as config_lib
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.behavior import Actor, named_state, trajectory_weights
from scaffolder_jax.dreamer.config import SCAFFOLDED
from scaffolder_jax.dreamer.world_model import WorldModel

f32 = jnp.float32


def _continues(wm: WorldModel, wm_params, feats, start_terminal):
    """c₀ = 1 − is_terminal(start); c_t = mode of the continue head (hard, no gradient)."""
    cont = dists.binary_mode(wm.cont_logit(wm_params, feats))
    first = 1.0 - start_terminal.astype(f32)
    return jnp.concatenate([first[None], cont[1:]], 0)


def imagine_noise_shapes(wm: WorldModel, batch: int, horizon: int) -> dict:
    return rssm_lib.imagine_noise_shapes(wm.rssm, batch, wm.action_size, horizon)


def _plain_trajectory(wm: WorldModel, wm_params, states: dict, actions, start_terminal,
                      prefix: str, discount: float):
    """(traj, rewards) of a rollout in ``wm``: its states' parts, actions, continues, weights;
    rewards from ``wm``'s reward head."""
    feats = rssm_lib.feat(states)
    rewards = wm.reward(wm_params, feats)[1:]
    traj = {**named_state(states, prefix), "action": actions}
    traj["cont"] = _continues(wm, wm_params, feats, start_terminal)
    traj["weight"] = trajectory_weights(traj["cont"], discount)
    return traj, rewards


def _nested_trajectory(full_wm: WorldModel, full_params, states: dict, full_states: dict,
                       actions, start_terminal, discount: float):
    """(traj, rewards) of an NLI rollout: the scaffolded chain's trajectory (R⁺ and C⁺ read
    s⁺) with the target chain's parts added."""
    traj, rewards = _plain_trajectory(full_wm, full_params, full_states, actions,
                                      start_terminal, SCAFFOLDED, discount)
    return {**traj, **named_state(states)}, rewards


def scan_options(wm: WorldModel) -> dict:
    """How the rollout scans run, from the world model's config: steps unrolled per loop
    iteration and whether each step is recomputed in the backward pass."""
    return {"unroll": config_lib.resolve_unroll(wm.config.imag_unroll),
            "remat": wm.config.imag_remat}


def _stack_first(first, later):
    """Index 0 (the start) before the scan's H outputs, on every leaf."""
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], 0), first, later)


def imagine(wm: WorldModel, wm_params, actor: Actor, actor_params, start: dict, start_terminal,
            horizon: int, noise: dict, prefix: str, discount: float):
    """Standard imagination in ``wm`` from its posterior ``start`` (N, ...).

    ``prefix`` names the state parts: "" for s⁻ (target WM), ``SCAFFOLDED`` for s⁺ (scaffolded WM).
    The actor must read exactly these parts. ``noise``: :func:`imagine_noise_shapes`.
    """
    act = actor.policy(actor_params)
    policy = lambda state, k: act(named_state(state, prefix), k)  # noqa: E731
    states, actions, actor_dist = rssm_lib.imagine(wm.rssm, wm_params["rssm"], start, policy,
                                                   horizon, noise, **scan_options(wm))
    traj, rewards = _plain_trajectory(wm, wm_params, states, actions, start_terminal, prefix,
                                      discount)
    return traj, actor_dist, rewards


def nested_noise_shapes(target_wm: WorldModel, batch: int, horizon: int) -> dict:
    """Uniform noise of NLI: scaffolded prior samples, target posterior samples, actions."""
    r = target_wm.rssm
    return {"full_latent": (horizon, batch, r.stoch, r.classes),
            "post_latent": (horizon, batch, r.stoch, r.classes),
            "action": (horizon + 1, batch, target_wm.action_size)}


def _target_follows(target_cell, full_wm: WorldModel, full_params, act, state: dict,
                    full_state: dict, action, post_noise, action_noise, real_embed):
    """NLI steps 2-4 once s⁺_{t+1} is known: ê⁻_{t+1} from the embed head (or ``real_embed``),
    the target posterior step, π⁻'s next action. Returns (s⁻_{t+1}, a_{t+1}, π⁻'s outputs)."""
    t_rssm, t_rssm_params = target_cell
    if real_embed is None:
        embed = full_wm.predict_embed(full_params, rssm_lib.feat(full_state))
    else:
        embed = real_embed
    state = rssm_lib.post_step(t_rssm, t_rssm_params, state, action, embed, post_noise)
    action, dist = act(named_state(state), action_noise)
    return state, action, dist


def imagine_nested(target_wm: WorldModel, target_params, full_wm: WorldModel, full_params,
                   actor: Actor, actor_params, start: dict, full_start: dict, start_terminal,
                   horizon: int, noise: dict, discount: float, embed_override=None):
    """NLI (docs/algorithm.md §4.2). Per step t = 0 … H−1:

    1. s⁺_{t+1} from the scaffolded prior on (s⁺_t, a_t);
    2. ê⁻_{t+1} = mean of the embed head on s⁺_{t+1};
    3. s⁻_{t+1} from the target *posterior* on (s⁻_t, a_t, ê⁻_{t+1}), no reset;
    4. a_{t+1} ~ π⁻(sg(s⁻_{t+1})).
    Rewards and continues come from R⁺, C⁺ on s⁺. ``noise``: :func:`nested_noise_shapes`.
    ``embed_override`` (H, N, E) replaces ê⁻ (tests only: with real target embeddings the target
    chain must equal ``observe`` given the same ``post_latent`` noise).
    """
    act = actor.policy(actor_params)
    action0, dist0 = act(named_state(start), noise["action"][0])
    target_cell = target_wm.cell(target_params)
    f_rssm, f_rssm_params = full_wm.cell(full_params)

    def step(carry, xs):
        state, full_state, action = carry
        full_noise, post_noise, action_noise, real_embed = xs
        full_state = rssm_lib.img_step(f_rssm, f_rssm_params, full_state, action, full_noise)
        state, action, dist = _target_follows(target_cell, full_wm, full_params, act, state,
                                              full_state, action, post_noise, action_noise,
                                              real_embed)
        return (state, full_state, action), (state, full_state, action, dist)

    xs = (noise["full_latent"], noise["post_latent"], noise["action"][1:], embed_override)
    options = scan_options(target_wm)
    _, rest = jax.lax.scan(rssm_lib.remat_step(step, options["remat"]),
                           (start, full_start, action0), xs, unroll=options["unroll"])
    states, full_states, actions, actor_dist = _stack_first((start, full_start, action0, dist0),
                                                            rest)
    traj, rewards = _nested_trajectory(full_wm, full_params, states, full_states, actions,
                                       start_terminal, discount)
    return traj, actor_dist, rewards


@dataclasses.dataclass(frozen=True)
class Bound:
    """A network with the parameters it runs with (a world model or an actor)."""

    module: Any
    params: Any


def imagine_nested_and_full(target: Bound, scaffolded: Bound, actor: Bound, full_actor: Bound,
                            starts: dict, start_terminal, horizon: int, noises: tuple,
                            discount: float):
    """:func:`imagine_nested` for π⁻ and :func:`imagine` in the scaffolded WM for π⁺ (prefix
    ``SCAFFOLDED``), as one scan. Both roll the scaffolded prior forward from the same starts s⁺, so
    each step's prior runs once, on the two batches stacked (2N rows): one loop of H steps
    instead of two, and each of its matmuls twice as tall. The results are the two functions'
    (same noise, same values up to float rounding): ((traj, actor_dist, rewards) of NLI, the
    same of π⁺). ``target``/``scaffolded``: the world models, ``actor``/``full_actor``: π⁻ and
    π⁺; ``starts``: the posteriors ``post`` (s⁻) and ``full_post`` (s⁺); ``noises``: (π⁻'s,
    :func:`nested_noise_shapes`; π⁺'s, :func:`imagine_noise_shapes`)."""
    target_wm, target_params = target.module, target.params
    full_wm, full_params = scaffolded.module, scaffolded.params
    start, full_start = starts["post"], starts["full_post"]
    nested_noise, full_noise = noises
    actor, actor_params, full_actor, full_actor_params = (actor.module, actor.params,
                                                          full_actor.module, full_actor.params)
    act, full_act = actor.policy(actor_params), full_actor.policy(full_actor_params)
    action0, dist0 = act(named_state(start), nested_noise["action"][0])
    full_action0, full_dist0 = full_act(named_state(full_start, SCAFFOLDED),
                                        full_noise["action"][0])
    target_cell = target_wm.cell(target_params)
    f_rssm, f_rssm_params = full_wm.cell(full_params)
    rows = start_terminal.shape[0]
    stack = lambda a, b: jax.tree.map(lambda x, y: jnp.concatenate([x, y], 0), a, b)  # noqa: E731
    split = lambda tree: (jax.tree.map(lambda x: x[:rows], tree),  # noqa: E731
                          jax.tree.map(lambda x: x[rows:], tree))

    def step(carry, xs):
        state, nested_full, own_full, action, full_action = carry
        nested_latent, post_noise, action_noise, full_latent, full_action_noise = xs
        both = rssm_lib.img_step(f_rssm, f_rssm_params, stack(nested_full, own_full),
                                 jnp.concatenate([action, full_action], 0),
                                 jnp.concatenate([nested_latent, full_latent], 0))
        nested_full, own_full = split(both)
        state, action, dist = _target_follows(target_cell, full_wm, full_params, act, state,
                                              nested_full, action, post_noise, action_noise,
                                              None)
        full_action, full_dist = full_act(named_state(own_full, SCAFFOLDED), full_action_noise)
        return ((state, nested_full, own_full, action, full_action),
                (state, nested_full, action, dist, own_full, full_action, full_dist))

    xs = (nested_noise["full_latent"], nested_noise["post_latent"], nested_noise["action"][1:],
          full_noise["latent"], full_noise["action"][1:])
    carry = (start, full_start, full_start, action0, full_action0)
    options = scan_options(target_wm)
    _, rest = jax.lax.scan(rssm_lib.remat_step(step, options["remat"]), carry, xs,
                           unroll=options["unroll"])
    first = (start, full_start, action0, dist0, full_start, full_action0, full_dist0)
    (states, nested_fulls, actions, actor_dist, own_fulls, full_actions,
     full_dist) = _stack_first(first, rest)
    traj, rewards = _nested_trajectory(full_wm, full_params, states, nested_fulls, actions,
                                       start_terminal, discount)
    full_traj, full_rewards = _plain_trajectory(full_wm, full_params, own_fulls, full_actions,
                                                start_terminal, SCAFFOLDED, discount)
    return (traj, actor_dist, rewards), (full_traj, full_dist, full_rewards)
