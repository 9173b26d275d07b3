"""The Agent: init, act and update for every method preset.

It offers what the runtime asks of an agent (``scaffolder_jax.runtime.config.Agent``;
``tests/fake_agent.py`` is a minimal one): ``init(key)``, ``initial_carry(batch_size)``,
``act(train_state, carry, obs, is_first, key, policy, env_step)`` with ``policy`` one of
``"target"`` (π⁻), ``"explore"`` (π⁺), ``"eval"`` (what the preset deploys) or a (B,) bool mask
where π⁺ acts, and ``update(train_state, batch, key, env_step) -> (train_state, metrics)`` on
``replay.sample``'s layout, whose ``metrics["nonfinite"] > 0`` says the update was discarded.
``values(train_state, carry)`` serves the learning tests.

The preset's switches (config.MethodConfig) decide which networks exist:

- ``arch="single"`` (dreamerv3, dreamerv3_privileged, informed_dreamer, guided_obs): one world
  model ``wm`` with its own encoder/decoder key sets, one actor, one critic, plain imagination.
- ``arch="dual"`` (scaffolder, dreamerv3_bc, ablations): target WM ``wm`` (encodes o⁻) and
  scaffolded WM ``full_wm`` (encodes o⁺, carries the embed head when ``pred_embed``); π⁻
  (``actor``) with critic v (``critic``) trained by NLI or in the target WM; π⁺
  (``full_actor``) with v⁺ (``full_critic``) trained in the scaffolded WM, unless
  ``full_policy_rollout_every == 0``.

Build agents with ``make_agent``: with ``AgentConfig.td_probe`` (analysis only, NLI presets) it
returns ``td_lambda.ProbedAgent``, this Agent plus a probe critic on s⁻ alone that the TD(λ)
analysis reads (scaffolder_jax/dreamer/td_lambda.py). Subclasses add critics through
``critics`` and ``extra_trajectories``; the Agent itself ignores ``td_probe``.

One update (docs/algorithm.md §4.1) is one pure function: world-model step, start states, π⁺ step,
π⁻ step, v⁺ step, v step, then the steps of critics a subclass adds. If any loss or gradient is
non-finite the whole update is discarded (the old state is kept, ``skipped`` counts it) and
``metrics["nonfinite"]`` is 1.

The update stays a small compiled program (docs/architecture.md): one uniform draw for all
its randomness, flat optimiser states, the finite check once behind an optimisation barrier
(``_commit``), one rollout scan for π⁺ and π⁻ where both imagine in the scaffolded WM
(``fuses_actor_steps``), and named scopes per piece (``update.UPDATE_PHASES``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from envs_mjx.core import ActionSpec, ObsSpec
from scaffolder_jax import dists
from scaffolder_jax.dreamer import config as config_lib
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.behavior import (FULL_STATE, TARGET_STATE, Actor, Critic, actor_loss,
                                             critic_loss, input_size, named_state, slow_update,
                                             state_input)
from scaffolder_jax.dreamer.actor_losses import explore_actor_loss, target_actor_loss
from scaffolder_jax.dreamer.config import SCAFFOLDED, AgentConfig, validate_method
from scaffolder_jax.dreamer.imagine import (Bound, imagine_nested_and_full, imagine_noise_shapes,
                                            nested_noise_shapes)
from scaffolder_jax.dreamer.update import (CRITIC_OF, CRITICS, TrainState,
                                           flatten_shapes, flatten_starts,
                                           StepOutput, actor_metrics, make_optimizer,
                                           merge_step, nest_noise, phase, prefixed,
                                           commit, weighted_total)
from scaffolder_jax.dreamer.world_model import WorldModel, compute_dtype, select_keys

f32 = jnp.float32
sg = jax.lax.stop_gradient


def fuses_actor_steps(config: AgentConfig) -> bool:
    """π⁺ and π⁻ train from one rollout scan (config.AgentConfig.imag_fused): π⁺ trains, both
    imagine in the scaffolded WM, and π⁻'s loss reads nothing of π⁺ (no BC term)."""
    method = config.method
    has_explore_policy = method.arch == "dual" and method.full_policy_rollout_every > 0
    return (config.imag_fused and has_explore_policy and method.train_policy_in_full_wm
            and not method.bc_weight)


class Agent:
    def __init__(self, config: AgentConfig, obs_spec: ObsSpec, action_spec: ActionSpec):
        validate_method(config.method)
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

    @property
    def critics(self) -> dict:
        """Name → every critic that exists: "critic", and where π⁺ exists "full_critic"."""
        return {name: getattr(self, name) for name in CRITICS
                if getattr(self, name) is not None}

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
        opt = {name: self._optimizer(name).init(ravel_pytree(value)[0])
               for name, value in self._opt_groups(params).items()}
        critics = [n for n in CRITICS if n in params]
        actors = [n for n in ("actor", "full_actor") if n in params]
        return TrainState(params=params, slow={n: params[n] for n in critics}, opt=opt,
                          retnorm={n: dists.retnorm_init() for n in actors},
                          updates=jnp.zeros((), jnp.int32), skipped=jnp.zeros((), jnp.int32))

    def _opt_group_names(self, params: dict) -> dict:
        """Optimiser name → the names of the networks it updates."""
        groups = {}
        if self.dual and self.method.model_opt_shared:
            groups["model"] = ("wm", "full_wm")
        else:
            groups["model"] = ("wm",)
            if self.dual:
                groups["full_model"] = ("full_wm",)
        for name in ("actor", "critic", "full_actor", "full_critic"):
            if name in params:
                groups[name] = (name,)
        return groups

    def _opt_groups(self, params: dict) -> dict:
        """Optimiser name → the params it updates (a network's own params where it is the
        group's only one; the world models' keyed by name)."""
        return {name: ({n: params[n] for n in names} if name in ("model", "full_model")
                       else params[names[0]])
                for name, names in self._opt_group_names(params).items()}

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
                params["full_actor"],
                state_input(named_state(full_state, SCAFFOLDED), FULL_STATE))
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
        output), one per ``critics``: "critic" (π⁻'s, on its configured inputs: s⁻, or s⁻
        and s⁺ for Scaffolder) and where π⁺ exists "full_critic" (on s⁺). For analyses and
        tests: how well the critics know the value of real states."""
        parts = named_state(carry["state"])
        if "full_state" in carry:
            parts.update(named_state(carry["full_state"], SCAFFOLDED))
        values = {}
        for name, critic in self.critics.items():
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
            total, metrics = weighted_total(losses, self.wm.loss_scales(), "loss/")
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
                full_total, full_metrics = weighted_total(full_losses, full_scales,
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
        noise = nest_noise(dists.uniform_noise(key,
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
        starts = flatten_starts(aux)
        terminal = data["is_terminal"].reshape(-1)

        # 3-5. Actors (each trajectory generated once, with the pre-update actor), then critics.
        parts = {"params": params, "opt": opt, "grad_norms": grads_norms, "metrics": metrics,
                 "slow": dict(ts.slow)}
        retnorm = dict(ts.retnorm)
        if self.fuses_actor_steps:
            step, trajs, new_retnorm = self._actor_pair_step(params, starts, terminal,
                                                             ts.retnorm, noise, opt)
            parts = merge_step(parts, step)
            retnorm.update(new_retnorm)
        else:
            trajs = {}
            if self.has_explore_policy:
                loss_fn = lambda p: explore_actor_loss(self,   # noqa: E731
                    p, params, starts, terminal, ts.retnorm["full_actor"], noise["full_imag"])
                step, trajs["full_critic"], retnorm["full_actor"] = self._actor_step(
                    "full_actor", loss_fn, parts["params"], parts["opt"])
                parts = merge_step(parts, step)
            # π⁻'s loss reads π⁺ after its step (the BC teacher of dreamerv3_bc).
            after_explore = parts["params"]
            loss_fn = lambda p: target_actor_loss(  # noqa: E731
                self, p, after_explore, starts, terminal, ts.retnorm["actor"], noise["imag"])
            step, trajs["critic"], retnorm["actor"] = self._actor_step(
                "actor", loss_fn, parts["params"], parts["opt"])
            parts = merge_step(parts, step)
        extra_trajs, extra_metrics = self.extra_trajectories(parts["params"], ts.params, starts,
                                                             terminal, key)
        trajs = {**trajs, **extra_trajs}
        parts = {**parts, "metrics": {**parts["metrics"], **extra_metrics}}
        for name, (traj, returns) in trajs.items():
            parts = merge_step(parts, self._critic_step(
                name, traj, returns, parts["params"], parts["slow"], parts["opt"], ts.updates))
        return self._commit(ts, parts["params"], parts["slow"], parts["opt"], retnorm,
                            parts["metrics"], parts["grad_norms"])

    # ---- update pieces -----------------------------------------------------------------------

    def extra_trajectories(self, params, old_params, starts, terminal, key):
        """The extension point for critics of a subclass (``td_lambda.ProbedAgent``), trained
        after the actor steps alongside v and v⁺: ({critic name: (traj, returns)}, metrics).
        ``params`` are the update's so far (world models and actors stepped), ``old_params``
        the train state's, ``starts``/``terminal`` the imagination starts and ``key`` the
        update's key. Each critic named must be in ``critics`` and have params, a slow copy
        and an optimiser state of its name. The Agent's own: none."""
        return {}, {}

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
        return flatten_shapes(shapes)

    def _apply(self, name: str, params, grads, opt_state):
        """One optimiser step on the flattened params: a handful of kernels instead of a dozen
        per leaf (compile time on CPU, launch overhead on GPU). Optimiser states are flat."""
        with phase("optimizer"):
            flat, unravel = ravel_pytree(params)
            flat_grads, _ = ravel_pytree(grads)
            updates, opt_state = self._optimizer(name).update(flat_grads, opt_state, flat)
            return unravel(flat + updates), opt_state, optax.tree.norm(flat_grads)

    def _actor_step(self, name: str, loss_fn, params, opt):
        """One actor optimiser step → (its ``StepOutput``, (traj, returns), new retnorm
        stats)."""
        with phase(name):
            (loss, (traj, returns, retnorm, mets)), grads = jax.value_and_grad(
                loss_fn, has_aux=True)(params[name])
            new, opt_state, norm = self._apply(name, params[name], grads, opt[name])
        step = StepOutput(params={name: new}, opt={name: opt_state}, grad_norms={name: norm},
                          metrics=actor_metrics(name, loss, mets))
        return step, (jax.tree.map(sg, traj), returns), retnorm

    def _actor_pair_step(self, params, starts, terminal, retnorms, noise, opt):
        """π⁺'s and π⁻'s optimiser steps from one rollout scan (``fuses_actor_steps``). The
        loss differentiated is their sum: neither rollout reads the other actor's params, so
        its gradient w.r.t. each actor is that actor's own loss gradient, as in two separate
        steps. Returns (their ``StepOutput``, {critic name: (traj, returns)}, {actor name: new
        retnorm stats})."""
        names = ("full_actor", "actor")
        cfg = self.config

        def loss_fn(actor_params):
            with phase("imagine"):
                nested, full = imagine_nested_and_full(
                    Bound(self.wm, params["wm"]), Bound(self.full_wm, params["full_wm"]),
                    Bound(self.actor, actor_params["actor"]),
                    Bound(self.full_actor, actor_params["full_actor"]), starts, terminal,
                    cfg.imag_horizon, (noise["imag"], noise["full_imag"]), cfg.discount)
            outs = {}
            with phase("actor_loss"):
                for name, (traj, dist, rewards) in zip(names, (full, nested)):
                    critic = CRITIC_OF[name]
                    values = getattr(self, critic).mean(params[critic], traj)
                    loss, (returns, retnorm, mets) = actor_loss(
                        getattr(self, name), cfg, traj, dist, rewards, values, retnorms[name])
                    outs[name] = (loss, traj, returns, retnorm, mets)
            return sum(outs[name][0] for name in names), outs

        with phase("actors"):
            (_, outs), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                {name: params[name] for name in names})
            applied = {name: self._apply(name, params[name], grads[name], opt[name])
                       for name in names}
        trajs, new_retnorms, metrics = {}, {}, {}
        for name in names:
            loss, traj, returns, retnorm, mets = outs[name]
            metrics.update(actor_metrics(name, loss, mets))
            trajs[CRITIC_OF[name]] = (jax.tree.map(sg, traj), returns)
            new_retnorms[name] = retnorm
        step = StepOutput(params={n: applied[n][0] for n in names},
                          opt={n: applied[n][1] for n in names},
                          grad_norms={n: applied[n][2] for n in names}, metrics=metrics)
        return step, trajs, new_retnorms

    def _critic_step(self, name, traj, returns, params, slow, opt, updates) -> StepOutput:
        """One critic optimiser step on ``(traj, returns)``, then its slow copy's update."""
        critic = self.critics[name]
        with phase(name):
            (loss, mets), grads = jax.value_and_grad(critic_loss, argnums=2, has_aux=True)(
                critic, self.config, params[name], slow[name], traj, returns)
            new, opt_state, norm = self._apply(name, params[name], grads, opt[name])
            c = self.config.critic
            new_slow = slow_update(slow[name], new, updates, c.slow_fraction,
                                   c.slow_update_every)
        return StepOutput(params={name: new}, opt={name: opt_state}, grad_norms={name: norm},
                          metrics={f"loss/{name}": loss, **prefixed(mets, f"{name}/")},
                          slow={name: new_slow})

    def _commit(self, ts: TrainState, params, slow, opt, retnorm, metrics, grads_norms):
        """Apply the update only if every loss and gradient is finite (``commit``)."""
        groups = list(self._opt_group_names(params).values())
        grouped = {n for names in groups for n in names}
        groups += [(n,) for n in params if n not in grouped]   # a subclass's own networks
        with phase("commit"):
            return commit(ts, TrainState(params=params, slow=slow, opt=opt, retnorm=retnorm,
                                         updates=ts.updates, skipped=ts.skipped),
                          groups, metrics, grads_norms)


def make_agent(config: AgentConfig, obs_spec: ObsSpec, action_spec: ActionSpec) -> Agent:
    """The agent ``config`` describes: ``td_lambda.ProbedAgent`` with ``config.td_probe``, else
    ``Agent``."""
    if config.td_probe:
        from scaffolder_jax.dreamer.td_lambda import ProbedAgent  # it subclasses Agent
        return ProbedAgent(config, obs_spec, action_spec)
    return Agent(config, obs_spec, action_spec)
