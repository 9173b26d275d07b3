"""The Agent: init, act and update for every method preset.

The interface the training loop (``scaffolder_jax.runtime``) relies on, which any agent must offer
(``tests/fake_agent.py`` is a minimal one):

- ``Agent(config, obs_spec, action_spec)``; everything below must be jittable and vmappable
  over a leading seed axis (pure functions of their arguments, no host side effects).
- ``has_explore_policy``: a static bool, whether a privileged exploration policy π⁺ exists.
  When it does, the loop alternates π⁺ and π⁻ per env and episode and evaluates both.
- ``guided``: a static bool for guided observability; the loop
  then evaluates π⁻ and π⁺ in separate rollouts, since π⁻'s must drop the privileged keys.
- ``init(key) -> train_state``: every learned quantity as one pytree. The loop keeps it in the
  run state, shards and checkpoints it whole, and hands it to ``act`` and ``update``.
- ``initial_carry(batch_size) -> carry``: the acting state between env steps, a pytree whose
  leaves have a leading ``batch_size`` axis.
- ``act(train_state, carry, obs, is_first, key, policy, env_step=0) -> (carry, action)``:
  ``obs`` is the batched observation ``{"target": {...}, "privileged": {...}}`` (leading axis
  B), ``is_first`` a (B,) bool array (the agent resets its own state there), ``env_step`` the
  env steps so far. ``policy`` is ``"target"`` (π⁻), ``"explore"`` (π⁺), ``"eval"`` (what the
  preset deploys) as a static string, or a (B,) bool array, possibly traced, that is True where
  π⁺ acts; without π⁺ every choice is π⁻. ``action``: float32 (B, action_size), sampled,
  one-hot for discrete actions.
- ``update(train_state, batch, key, env_step=0) -> (train_state, metrics)``: ``batch`` is
  ``replay.sample``'s layout, leaves (B, T, ...): ``obs`` (both streams, no ``log_*`` keys),
  ``action`` (the action taken at o_t, zero at ``is_last``), ``reward`` (received on arriving
  at o_t), ``is_first`` (True at index 0), ``is_last``, ``is_terminal``. ``metrics`` is a flat
  dict of float scalars that must contain ``"nonfinite"`` (> 0: the update was discarded,
  its parameters unchanged); the loop averages every metric over a chunk.

``values(train_state, carry)`` (the critics' values of the states an acting step left in
``carry``) serves the learning tests, not the loop.

The preset's switches (config.MethodConfig) decide which networks exist:

- ``arch="single"`` (dreamerv3, dreamerv3_privileged, informed_dreamer, guided_obs): one world
  model ``wm`` with its own encoder/decoder key sets, one actor, one critic, plain imagination.
- ``arch="dual"`` (scaffolder, dreamerv3_bc, ablations): target WM ``wm`` (encodes o⁻) and
  scaffolded WM ``full_wm`` (encodes o⁺, carries the embed head when ``pred_embed``); π⁻
  (``actor``) with critic v (``critic``) trained by NLI or in the target WM; π⁺
  (``full_actor``) with v⁺ (``full_critic``) trained in the scaffolded WM, unless
  ``full_policy_rollout_every == 0``.
- ``td_probe`` (analysis only, NLI presets): ``probe_critic``, a critic on s⁻ alone trained on
  π⁻'s rollouts in the target WM with R⁻ and C⁻, DreamerV3's way; nothing else reads it
  (scaffolder_jax/td_lambda.py compares its λ-return with NLI's).

One update (docs/algorithm.md §4.1) is one pure function: world-model step, start states, π⁺ step,
π⁻ step, v⁺ step, v step. If any loss or gradient is non-finite the whole update is discarded (the
old state is kept, ``skipped`` counts it) and ``metrics["nonfinite"]`` is 1.

Four implementation choices keep the compiled program small (XLA compile time grows with the
number of kernels, and so does GPU launch overhead):
- all randomness of one update (or one acting step) comes from a single uniform draw
  (``dists.uniform_noise``); samplers take that noise instead of PRNG keys;
- each optimiser works on its parameter group flattened into one vector (``ravel_pytree``), so
  clip + Adam is a handful of kernels instead of a dozen per leaf; optimiser states are flat;
- the finite check is computed once, behind an optimisation barrier (``_commit``);
- where π⁺ and π⁻ both imagine in the scaffolded WM, one scan rolls out both
  (``fuses_actor_steps``).

The update's pieces run under named scopes (``UPDATE_PHASES``), which XLA keeps in every op's
metadata, so a profile can say which piece each kernel's time belongs to
(benchmarks/update_profile.py). Scopes change no op.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from envs_mjx.core import ActionSpec, ObsSpec
from scaffolder_jax import config as config_lib, dists, rssm as rssm_lib
from scaffolder_jax.behavior import (FULL_STATE, TARGET_STATE, Actor, Critic, actor_loss, bc_loss,
                                     critic_loss, input_size, lambda_returns, named_state,
                                     slow_update, state_input)
from scaffolder_jax.config import AgentConfig, OptConfig, validate_method, validate_td_probe
from scaffolder_jax.imagine import (imagine, imagine_nested, imagine_nested_and_full,
                                    imagine_noise_shapes, nested_noise_shapes)
from scaffolder_jax.world_model import WorldModel, compute_dtype, select_keys

f32 = jnp.float32
sg = jax.lax.stop_gradient

# The named scopes of one update, outermost first where they nest: the world-model step
# (encode, observe, the heads' losses, their optimiser steps), each actor step (imagine, then
# the critic's values and the actor loss; "actors" where both share one rollout scan), each
# critic step (the probe critic's with its own rollout, ``td_probe``), and the final commit.
UPDATE_PHASES = ("world_models", "encode", "observe", "wm_losses", "full_wm_losses",
                 "actor", "full_actor", "actors", "imagine", "actor_loss", "critic",
                 "full_critic", "probe_critic", "optimizer", "commit")

# Folded into the update key for the probe critic's rollout noise (``td_probe``). A key of its
# own, not a new name in the update's one draw, because every other network must train exactly
# as without the probe: a longer draw keeps the numbers of a shorter one only under
# jax_threefry_partitionable (the default); without it every number changes.
PROBE_NOISE_TAG = 0x7D1A
# Folded into the init key for the probe critic's initial parameters, for the same reason: the
# other networks' keys come from one split that must not change.
PROBE_INIT_TAG = 0x7D1B


def phase(name: str):
    """The named scope of one piece of the update (``UPDATE_PHASES``)."""
    if name not in UPDATE_PHASES:
        raise ValueError(f"unknown update phase {name!r}; valid: {', '.join(UPDATE_PHASES)}")
    return jax.named_scope(name)


@struct.dataclass
class TrainState:
    params: dict          # wm, [full_wm], actor, critic, [full_actor, full_critic], [probe_critic]
    slow: dict            # slow critics: critic, [full_critic], [probe_critic]
    opt: dict             # optax states: model, [full_model], actor, critic, [full_*]
    retnorm: dict         # return normalisers: actor, [full_actor]
    updates: jax.Array    # int32: applied updates
    skipped: jax.Array    # int32: updates discarded because something was non-finite


def make_optimizer(config: OptConfig) -> optax.GradientTransformation:
    """Global-norm clip → Adam(β 0.9, 0.999) → constant learning rate (docs/algorithm.md §3.6)."""
    return optax.chain(optax.clip_by_global_norm(config.clip),
                       optax.adam(config.lr, b1=0.9, b2=0.999, eps=config.eps))


def fuses_actor_steps(config: AgentConfig) -> bool:
    """π⁺ and π⁻ train from one rollout scan (config.AgentConfig.imag_fused): π⁺ trains, both
    imagine in the scaffolded WM, and π⁻'s loss reads nothing of π⁺ (no BC term)."""
    method = config.method
    has_explore_policy = method.arch == "dual" and method.full_policy_rollout_every > 0
    return (config.imag_fused and has_explore_policy and method.train_policy_in_full_wm
            and not method.bc_weight)


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def _flatten_starts(tree):
    """(B, T, ...) → (B·T, ...): every replay step is an imagination start
    (docs/algorithm.md §4.1, step 3)."""
    return jax.tree.map(lambda x: sg(x.reshape((-1,) + x.shape[2:])), tree)


def _prefixed(metrics: dict, prefix: str) -> dict:
    return {f"{prefix}{k}": v for k, v in metrics.items()}


class Agent:
    def __init__(self, config: AgentConfig, obs_spec: ObsSpec, action_spec: ActionSpec):
        validate_method(config.method)
        validate_td_probe(config)
        self.config, self.obs_spec, self.action_spec = config, obs_spec, action_spec
        method = self.method = config.method
        dtype = compute_dtype(config.precision)
        self.dual = method.arch == "dual"
        minres, ignore = config.encoder.minres, config.ignore_keys
        size = action_spec.size
        enc = select_keys(obs_spec, method.enc_keys, ignore, minres, "method.enc_keys")
        dec = select_keys(obs_spec, method.dec_keys, ignore, minres, "method.dec_keys")
        self.wm = WorldModel(config, size, enc, dec)
        self.full_wm = None
        if self.dual:
            full_enc = select_keys(obs_spec, method.full_enc_keys, ignore, minres,
                                   "method.full_enc_keys")
            full_dec = select_keys(obs_spec, method.full_dec_keys, ignore, minres,
                                   "method.full_dec_keys")
            embed_target = self.wm.embed_size if method.pred_embed else None
            self.full_wm = WorldModel(config, size, full_enc, full_dec, embed_target)
        self.actor = Actor(config.actor, action_spec, TARGET_STATE, dtype)
        critic_inputs = method.critic_inputs if self.dual else TARGET_STATE
        self.critic = Critic(config.critic, critic_inputs, dtype)
        self.full_actor = self.full_critic = None
        if self.has_explore_policy:
            self.full_actor = Actor(config.actor, action_spec, FULL_STATE, dtype)
            self.full_critic = Critic(config.critic, FULL_STATE, dtype)
        self.probe_critic = Critic(config.critic, TARGET_STATE, dtype) if config.td_probe else None
        self.model_opt = make_optimizer(config.model_opt)
        self.actor_opt = make_optimizer(config.actor_opt)
        self.critic_opt = make_optimizer(config.critic_opt)

    @property
    def has_explore_policy(self) -> bool:
        """π⁺ exists, trains and collects."""
        return self.dual and self.method.full_policy_rollout_every > 0

    @property
    def fuses_actor_steps(self) -> bool:
        return fuses_actor_steps(self.config)

    @property
    def guided(self) -> bool:
        return self.method.guided_keep_until is not None

    # ---- init --------------------------------------------------------------------------------

    def init(self, key) -> TrainState:
        keys = jax.random.split(key, 6)
        feat = input_size(self.config, TARGET_STATE)
        params = {"wm": self.wm.init(keys[0]), "actor": self.actor.init(keys[1], feat),
                  "critic": self.critic.init(keys[2], input_size(self.config,
                                                                 self.critic.inputs))}
        if self.dual:
            params["full_wm"] = self.full_wm.init(keys[3])
        if self.has_explore_policy:
            full_feat = input_size(self.config, FULL_STATE)
            params["full_actor"] = self.full_actor.init(keys[4], full_feat)
            params["full_critic"] = self.full_critic.init(keys[5], full_feat)
        if self.probe_critic is not None:
            params["probe_critic"] = self.probe_critic.init(jax.random.fold_in(
                key, PROBE_INIT_TAG), feat)
        opt = {name: self._optimizer(name).init(ravel_pytree(value)[0])
               for name, value in self._opt_groups(params).items()}
        critics = [n for n in CRITICS if n in params]
        actors = [n for n in ("actor", "full_actor") if n in params]
        return TrainState(params=params, slow={n: params[n] for n in critics}, opt=opt,
                          retnorm={n: dists.retnorm_init() for n in actors},
                          updates=jnp.zeros((), jnp.int32), skipped=jnp.zeros((), jnp.int32))

    def _opt_groups(self, params: dict) -> dict:
        """Optimiser name → the params it updates."""
        groups = {}
        if self.dual and self.method.model_opt_shared:
            groups["model"] = {"wm": params["wm"], "full_wm": params["full_wm"]}
        else:
            groups["model"] = {"wm": params["wm"]}
            if self.dual:
                groups["full_model"] = {"full_wm": params["full_wm"]}
        for name in ("actor", "critic", "full_actor", "full_critic", "probe_critic"):
            if name in params:
                groups[name] = params[name]
        return groups

    def _optimizer(self, name: str):
        if name in ("model", "full_model"):
            return self.model_opt
        return self.actor_opt if name.endswith("actor") else self.critic_opt

    # ---- acting ------------------------------------------------------------------------------

    def initial_carry(self, batch_size: int) -> dict:
        r = self.config.rssm
        zeros = {"deter": jnp.zeros((batch_size, r.deter), f32),
                 "stoch": jnp.zeros((batch_size, r.stoch, r.classes), f32),
                 "logit": jnp.zeros((batch_size, r.stoch, r.classes), f32)}
        carry = {"state": zeros, "action": jnp.zeros((batch_size, self.action_spec.size), f32)}
        if self.has_explore_policy:
            carry["full_state"] = jax.tree.map(jnp.copy, zeros)
        if self.guided:
            carry["keep"] = jnp.zeros((batch_size,), bool)
        return carry

    def keep_probability(self, env_step) -> jax.Array:
        """Guided observability: p_keep(t) = max(0, 1 − t / (keep_until · budget))."""
        until = self.method.guided_keep_until * self.config.budget
        return jnp.maximum(0.0, 1.0 - jnp.asarray(env_step, f32) / until)

    def _use_explore(self, policy, batch_size: int) -> jax.Array:
        if isinstance(policy, str):
            if policy not in ("target", "explore", "eval"):
                raise ValueError(f"policy must be 'target', 'explore', 'eval' or a (B,) bool "
                                 f"array, got {policy!r}")
            return jnp.full((batch_size,), policy == "explore" and self.has_explore_policy)
        policy = jnp.asarray(policy, bool)
        if policy.shape != (batch_size,):
            raise ValueError(f"policy array must have shape ({batch_size},), got {policy.shape}")
        return policy & self.has_explore_policy

    def act(self, train_state: TrainState, carry: dict, obs: dict, is_first, key, policy,
            env_step=0):
        """One acting step for a batch of envs; returns (carry, action). ``policy`` strings are
        static (Python), arrays may be traced."""
        params = train_state.params
        batch = is_first.shape[0]
        is_first = jnp.asarray(is_first, bool)
        r, size = self.config.rssm, self.action_spec.size
        noise = dists.uniform_noise(key, {
            "keep": (batch,), "post": (batch, r.stoch, r.classes), "action": (batch, size),
            "full_post": (batch, r.stoch, r.classes), "full_action": (batch, size)})
        carry = dict(carry)
        priv_keep = None
        if self.guided:
            draw = noise["keep"] < self.keep_probability(env_step)
            keep = jnp.where(is_first, draw, carry["keep"])
            if isinstance(policy, str) and policy == "eval":
                keep = jnp.zeros_like(keep)  # evaluation always drops the privileged keys
            carry["keep"] = keep
            priv_keep = keep.astype(f32)
        embed = self.wm.encode(params["wm"], obs, priv_keep)
        state, _ = rssm_lib.obs_step(self.wm.rssm, params["wm"]["rssm"], carry["state"],
                                     carry["action"], embed, is_first, noise["post"])
        dist = self.actor.dist(params["actor"], state_input(named_state(state), TARGET_STATE))
        action = self.actor.sample(dist, noise["action"])
        if self.has_explore_policy:
            full_embed = self.full_wm.encode(params["full_wm"], obs)
            full_state, _ = rssm_lib.obs_step(self.full_wm.rssm, params["full_wm"]["rssm"],
                                              carry["full_state"], carry["action"], full_embed,
                                              is_first, noise["full_post"])
            full_dist = self.full_actor.dist(
                params["full_actor"], state_input(named_state(full_state, "full_"), FULL_STATE))
            full_action = self.full_actor.sample(full_dist, noise["full_action"])
            use_full = self._use_explore(policy, batch)
            action = jnp.where(use_full[:, None], full_action, action)
            carry["full_state"] = full_state
        else:
            self._use_explore(policy, batch)  # still validate the argument
        action = sg(action).astype(f32)
        carry["state"], carry["action"] = state, action
        return carry, action

    def values(self, train_state: TrainState, carry: dict) -> dict:
        """Each critic's value of the states an acting step left in ``carry`` (``act``'s
        output): "critic" (π⁻'s, on its configured inputs: s⁻, or s⁻ and s⁺ for Scaffolder),
        where π⁺ exists "full_critic" (on s⁺), and with ``td_probe`` "probe_critic" (on s⁻).
        For analyses and tests: how well the critics know the value of real states."""
        parts = named_state(carry["state"])
        if "full_state" in carry:
            parts.update(named_state(carry["full_state"], "full_"))
        values = {}
        for name in CRITICS:
            critic = getattr(self, name)
            if critic is None:
                continue
            missing = [part for part in critic.inputs if part not in parts]
            if missing:
                raise ValueError(f"{name} reads {missing}, which acting does not compute for "
                                 f"method {self.method.name!r} (no π⁺, so no s⁺ while acting)")
            values[name] = critic.mean(train_state.params[name], parts)
        return values

    # ---- update ------------------------------------------------------------------------------

    def preprocess(self, batch: dict) -> dict:
        """Shift actions (the RSSM at t consumes a_{t−1}), cont = 1 − is_terminal, force
        is_first at index 0 (docs/algorithm.md §5.4)."""
        action = batch["action"].astype(f32)
        prev_action = jnp.concatenate([jnp.zeros_like(action[:, :1]), action[:, :-1]], 1)
        is_first = batch["is_first"].astype(bool).at[:, 0].set(True)
        is_terminal = batch["is_terminal"].astype(bool)
        return {"obs": batch["obs"], "prev_action": prev_action, "is_first": is_first,
                "is_terminal": is_terminal, "reward": batch["reward"].astype(f32),
                "cont": 1.0 - is_terminal.astype(f32)}

    def model_loss(self, model_params: dict, data: dict, priv_keep, noises):
        """Every world-model loss of docs/algorithm.md §3.1 (both WMs, jointly scanned)
        → (total, aux)."""
        wm_params = model_params["wm"]
        with phase("encode"):
            embeds = [self.wm.encode(wm_params, data["obs"], priv_keep)]
            if self.dual:
                embeds.append(self.full_wm.encode(model_params["full_wm"], data["obs"]))
        cells = [self.wm.cell(wm_params)]
        if self.dual:
            cells.append(self.full_wm.cell(model_params["full_wm"]))
        with phase("observe"):
            outs = rssm_lib.observe(cells, embeds, data["prev_action"], data["is_first"],
                                    noises[:len(cells)],
                                    unroll=config_lib.resolve_unroll(self.config.rssm.unroll),
                                    hoist_weight_grads=self.config.rssm.hoist_weight_grads)
        post, prior_logit = outs[0]
        with phase("wm_losses"):
            losses = self.wm.losses(wm_params, data, post, prior_logit, priv_keep)
            total, metrics = _weighted_total(losses, self.wm.loss_scales(), "loss/")
        aux = {"post": post}
        if self.dual:
            full_params = model_params["full_wm"]
            full_post, full_prior_logit = outs[1]
            with phase("full_wm_losses"):
                full_losses = self.full_wm.losses(full_params, data, full_post,
                                                  full_prior_logit)
                full_scales = self.full_wm.loss_scales()
                if self.method.pred_embed:
                    full_losses["embed"] = self.full_wm.embed_loss(full_params, full_post,
                                                                   embeds[0])
                    full_scales["embed"] = self.config.loss_scales.embed
                full_total, full_metrics = _weighted_total(full_losses, full_scales,
                                                           "loss/full_")
            total = total + full_total
            metrics.update(full_metrics)
            aux["full_post"] = full_post
        metrics["loss/model"] = total
        return total, (aux, metrics)

    def update(self, train_state: TrainState, batch: dict, key, env_step=0):
        """One training update (docs/algorithm.md §4.1) → (train_state, metrics)."""
        ts = train_state
        data = self.preprocess(batch)
        noise = _nest(dists.uniform_noise(key,
                                          self.update_noise_shapes(*data["is_first"].shape)))
        metrics, grads_norms = {}, {}
        priv_keep = None
        if self.guided:  # one Bernoulli(p_keep) draw per sequence (docs/algorithm.md §6.2)
            priv_keep = (noise["keep"] < self.keep_probability(env_step)).astype(f32)
        if priv_keep is not None:
            metrics["guided/p_keep"] = self.keep_probability(env_step)
            metrics["guided/keep_frac"] = priv_keep.mean()

        # 1-2. World-model step; its (pre-update) posteriors are the imagination starts.
        model_params = {k: ts.params[k] for k in ("wm", "full_wm") if k in ts.params}
        params, opt = dict(ts.params), dict(ts.opt)
        with phase("world_models"):
            (_, (aux, wm_metrics)), grads = jax.value_and_grad(self.model_loss, has_aux=True)(
                model_params, data, priv_keep, [noise["post"], noise["full_post"]])
            for name in [n for n in ("model", "full_model") if n in ts.opt]:
                group = self._opt_groups(ts.params)[name]
                sub_grads = {k: grads[k] for k in group}
                new, opt[name], grads_norms[name] = self._apply(name, group, sub_grads,
                                                                ts.opt[name])
                params.update(new)
        metrics.update(wm_metrics)
        starts = _flatten_starts(aux)
        terminal = data["is_terminal"].reshape(-1)

        # 3-5. Actors (each trajectory generated once, with the pre-update actor), then critics.
        retnorm = dict(ts.retnorm)
        trajs = {}
        if self.fuses_actor_steps:
            trajs, new_retnorm = self._actor_pair_step(params, starts, terminal, ts.retnorm,
                                                       noise, opt, metrics, grads_norms)
            retnorm.update(new_retnorm)
        else:
            if self.has_explore_policy:
                loss_fn = lambda p: self._full_actor_loss(  # noqa: E731
                    p, params, starts, terminal, ts.retnorm["full_actor"], noise["full_imag"])
                trajs["full_critic"], retnorm["full_actor"] = self._actor_step(
                    "full_actor", loss_fn, params, opt, metrics, grads_norms)
            loss_fn = lambda p: self._actor_loss(p, params, starts, terminal,  # noqa: E731
                                                 ts.retnorm["actor"], noise["imag"])
            trajs["critic"], retnorm["actor"] = self._actor_step("actor", loss_fn, params, opt,
                                                                 metrics, grads_norms)
        if self.probe_critic is not None:
            # π⁻ as it generated the other critics' trajectories: before its update.
            trajs["probe_critic"] = self._probe_trajectory(params, ts.params["actor"], starts,
                                                           terminal, key, metrics)
        slow = dict(ts.slow)
        for name, (traj, returns) in trajs.items():
            self._critic_step(name, traj, returns, params, slow, opt, metrics, grads_norms,
                              ts.updates)
        return self._commit(ts, params, slow, opt, retnorm, metrics, grads_norms)

    # ---- update pieces -----------------------------------------------------------------------

    def update_noise_shapes(self, batch: int, length: int) -> dict:
        """Every random number of one update, drawn at once (see dists.uniform_noise)."""
        r, starts, horizon = self.config.rssm, batch * length, self.config.imag_horizon
        latent = (batch, length, r.stoch, r.classes)
        shapes = {"keep": (batch,), "post": latent, "full_post": latent if self.dual else (0,)}
        if self.has_explore_policy:
            shapes["full_imag"] = imagine_noise_shapes(self.full_wm, starts, horizon)
        if self.dual and self.method.train_policy_in_full_wm:
            shapes["imag"] = nested_noise_shapes(self.wm, starts, horizon)
        else:
            shapes["imag"] = imagine_noise_shapes(self.wm, starts, horizon)
        return _flatten_shapes(shapes)

    def _apply(self, name: str, params, grads, opt_state):
        """One optimiser step on the flattened params: a handful of kernels instead of a dozen
        per leaf (compile time on CPU, launch overhead on GPU). Optimiser states are flat."""
        with phase("optimizer"):
            flat, unravel = ravel_pytree(params)
            flat_grads, _ = ravel_pytree(grads)
            updates, opt_state = self._optimizer(name).update(flat_grads, opt_state, flat)
            return unravel(flat + updates), opt_state, optax.tree.norm(flat_grads)

    def _actor_step(self, name: str, loss_fn, params, opt, metrics, grads_norms):
        """One actor optimiser step (mutates params/opt/metrics); returns ((traj, returns),
        new retnorm stats)."""
        with phase(name):
            (loss, (traj, returns, retnorm, mets)), grads = jax.value_and_grad(
                loss_fn, has_aux=True)(params[name])
            params[name], opt[name], grads_norms[name] = self._apply(name, params[name], grads,
                                                                     opt[name])
        _record_actor(name, loss, mets, metrics)
        return (jax.tree.map(sg, traj), returns), retnorm

    def _actor_pair_step(self, params, starts, terminal, retnorms, noise, opt, metrics,
                         grads_norms):
        """π⁺'s and π⁻'s optimiser steps from one rollout scan (``fuses_actor_steps``;
        mutates params/opt/metrics). The loss differentiated is their sum: neither rollout
        reads the other actor's params, so its gradient w.r.t. each actor is that actor's own
        loss gradient, as in two separate steps. Returns ({critic name: (traj, returns)},
        {actor name: new retnorm stats})."""
        names = ("full_actor", "actor")
        cfg = self.config

        def loss_fn(actor_params):
            with phase("imagine"):
                nested, full = imagine_nested_and_full(
                    self.wm, params["wm"], self.full_wm, params["full_wm"], self.actor,
                    actor_params["actor"], self.full_actor, actor_params["full_actor"],
                    starts["post"], starts["full_post"], terminal, cfg.imag_horizon,
                    noise["imag"], noise["full_imag"], cfg.discount)
            outs = {}
            with phase("actor_loss"):
                for name, (traj, dist, rewards) in zip(names, (full, nested)):
                    critic = _CRITIC_OF[name]
                    values = getattr(self, critic).mean(params[critic], traj)
                    loss, (returns, retnorm, mets) = actor_loss(
                        getattr(self, name), cfg, traj, dist, rewards, values, retnorms[name])
                    outs[name] = (loss, traj, returns, retnorm, mets)
            return sum(outs[name][0] for name in names), outs

        with phase("actors"):
            (_, outs), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                {name: params[name] for name in names})
            for name in names:
                params[name], opt[name], grads_norms[name] = self._apply(
                    name, params[name], grads[name], opt[name])
        trajs, new_retnorms = {}, {}
        for name in names:
            loss, traj, returns, retnorm, mets = outs[name]
            _record_actor(name, loss, mets, metrics)
            trajs[_CRITIC_OF[name]] = (jax.tree.map(sg, traj), returns)
            new_retnorms[name] = retnorm
        return trajs, new_retnorms

    def _critic_step(self, name, traj, returns, params, slow, opt, metrics, grads_norms,
                     updates):
        critic = getattr(self, name)
        with phase(name):
            (loss, mets), grads = jax.value_and_grad(critic_loss, argnums=2, has_aux=True)(
                critic, self.config, params[name], slow[name], traj, returns)
            params[name], opt[name], grads_norms[name] = self._apply(name, params[name],
                                                                     grads, opt[name])
            c = self.config.critic
            slow[name] = slow_update(slow[name], params[name], updates, c.slow_fraction,
                                     c.slow_update_every)
        metrics[f"loss/{name}"] = loss
        metrics.update(_prefixed(mets, f"{name}/"))

    def _probe_trajectory(self, params, actor_params, starts, terminal, key, metrics):
        """``td_probe``: π⁻ rolled out in the target WM from the target posteriors, with R⁻,
        C⁻ and the probe critic's own values (DreamerV3's imagination) → (traj, λ-returns).
        Its noise comes from a key of its own (``PROBE_NOISE_TAG``)."""
        cfg, horizon = self.config, self.config.imag_horizon
        noise = dists.uniform_noise(jax.random.fold_in(key, PROBE_NOISE_TAG),
                                    imagine_noise_shapes(self.wm, terminal.shape[0], horizon))
        with phase("probe_critic"), phase("imagine"):
            traj, _, rewards = imagine(self.wm, params["wm"], self.actor, actor_params,
                                       starts["post"], terminal, horizon, noise, "",
                                       cfg.discount)
        traj = jax.tree.map(sg, traj)
        values = self.probe_critic.mean(params["probe_critic"], traj)
        returns = sg(lambda_returns(sg(rewards), values, traj["cont"], cfg.discount,
                                    cfg.return_lambda, unroll=horizon))
        metrics["probe_critic/return_mean"] = returns.mean()
        return traj, returns

    def _full_actor_loss(self, actor_params, params, starts, terminal, retnorm, noise):
        """π⁺: standard imagination in the scaffolded WM with R⁺, C⁺, v⁺
        (docs/algorithm.md §4.3)."""
        cfg = self.config
        with phase("imagine"):
            traj, dist, rewards = imagine(self.full_wm, params["full_wm"], self.full_actor,
                                          actor_params, starts["full_post"], terminal,
                                          cfg.imag_horizon, noise, "full_", cfg.discount)
        with phase("actor_loss"):
            values = self.full_critic.mean(params["full_critic"], traj)
            loss, (returns, retnorm, mets) = actor_loss(self.full_actor, cfg, traj, dist,
                                                        rewards, values, retnorm)
        return loss, (traj, returns, retnorm, mets)

    def _actor_loss(self, actor_params, params, starts, terminal, retnorm, noise):
        """π⁻: NLI (scaffolded dynamics, R⁺, C⁺, v(s⁻, s⁺)) or plain imagination in the target
        WM; plus the BC term for dreamerv3_bc."""
        cfg, method = self.config, self.method
        with phase("imagine"):
            if self.dual and method.train_policy_in_full_wm:
                traj, dist, rewards = imagine_nested(
                    self.wm, params["wm"], self.full_wm, params["full_wm"], self.actor,
                    actor_params, starts["post"], starts["full_post"], terminal,
                    cfg.imag_horizon, noise, cfg.discount)
            else:
                traj, dist, rewards = imagine(self.wm, params["wm"], self.actor, actor_params,
                                              starts["post"], terminal, cfg.imag_horizon,
                                              noise, "", cfg.discount)
        with phase("actor_loss"):
            values = self.critic.mean(params["critic"], traj)
            loss, (returns, retnorm, mets) = actor_loss(self.actor, cfg, traj, dist, rewards,
                                                        values, retnorm)
        if method.bc_weight:
            teacher_input = state_input(named_state(starts["full_post"], "full_"), FULL_STATE)
            teacher = self.full_actor.mode(self.full_actor.dist(params["full_actor"],
                                                                teacher_input))
            bc = bc_loss(self.actor, actor_params,
                         state_input(named_state(starts["post"]), TARGET_STATE), teacher)
            mets["loss/bc"] = bc
            loss = loss + method.bc_weight * bc
        return loss, (traj, returns, retnorm, mets)

    def _commit(self, ts: TrainState, params, slow, opt, retnorm, metrics, grads_norms):
        """Apply the update only if every loss and gradient is finite."""
        with phase("commit"):
            losses = {k: v for k, v in metrics.items() if k.startswith("loss/")}
            # The barrier makes the check one small kernel whose flag the selects read. Without
            # it XLA copies the check, with the last scalar ops of every loss it reads, into
            # each fusion that selects a parameter leaf, about a third of the update's
            # instructions (benchmarks/results/LEARNED.md).
            finite = jax.lax.optimization_barrier(_all_finite((losses, grads_norms)))
            metrics.update({f"grad_norm/{k}": v for k, v in grads_norms.items()})
            metrics["nonfinite"] = 1.0 - finite.astype(f32)
            candidate = (params, slow, opt, retnorm)
            old = (ts.params, ts.slow, ts.opt, ts.retnorm)
            flat_new, unravel = ravel_pytree(candidate)
            flat_old, _ = ravel_pytree(old)
            params, slow, opt, retnorm = unravel(jnp.where(finite, flat_new, flat_old))
            new_ts = TrainState(params=params, slow=slow, opt=opt, retnorm=retnorm,
                                updates=ts.updates + finite.astype(jnp.int32),
                                skipped=ts.skipped + (~finite).astype(jnp.int32))
        metrics = {k: jnp.asarray(v, f32) for k, v in metrics.items()}
        return new_ts, metrics


_CRITIC_OF = {"actor": "critic", "full_actor": "full_critic"}
CRITICS = ("critic", "full_critic", "probe_critic")  # those that exist carry slow copies


def _record_actor(name: str, loss, mets: dict, metrics: dict) -> None:
    """An actor step's loss and metrics under its name (loss terms keep theirs)."""
    metrics[f"loss/{name}"] = loss
    metrics.update({k if k.startswith("loss/") else f"{name}/{k}": v for k, v in mets.items()})


def _flatten_shapes(shapes: dict) -> dict:
    """Nested {name: shape | {name: shape}} → flat {"a/b": shape} for uniform_noise."""
    flat = {}
    for name, value in shapes.items():
        if isinstance(value, dict):
            flat.update({f"{name}/{k}": v for k, v in value.items()})
        else:
            flat[name] = value
    return flat


def _nest(flat: dict) -> dict:
    nested = {}
    for name, value in flat.items():
        head, _, tail = name.partition("/")
        if tail:
            nested.setdefault(head, {})[tail] = value
        else:
            nested[head] = value
    return nested


def _weighted_total(losses: dict, scales: dict, prefix: str):
    """mean_{b,t}(Σ scale · loss) and per-term means as metrics."""
    if set(losses) != set(scales):
        raise ValueError(f"loss terms {sorted(losses)} != scales {sorted(scales)}")
    total = jnp.mean(sum(scales[k] * losses[k] for k in losses))
    return total, {f"{prefix}{k}": jnp.mean(v) for k, v in losses.items()}
