"""AAC and RMA+ as programs of the shared training loop: PPO's collection and update on device.

One iteration, per seed, is one jitted body (``runtime.chunk.run_iterations`` loops over them)::

    collect: scan over rollout_length batched env steps (observe, act, env.step)
    learn:   update the running statistics, recompute values and log-probabilities, GAE,
             then epochs x minibatches of the clipped PPO update (a scan over a scan)

RMA+ runs the same iteration as PPO with the teacher π(o⁻, μ(sim_state)) until
``teacher_steps`` env steps, then stage 2: the student's latent φ(history) drives collection
and φ regresses μ(sim_state) (MSE, μ frozen: its output is the target with stopped gradients).
The stage is part of the agent's state (``TrainState.stage``), so it is checkpointed and a
resumed run continues the stage it was in. Everything around the chunk (seeds, compiles,
evaluation of the deployed policy, checkpoints, signals, logs) is ``scaffolder_jax.runtime``.

Episodes the RMA+ teacher collects are counted under the ``explore`` policy (it reads the
simulator state, which the deployed policy never sees), the student's and AAC's under
``target``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_mjx import core
from scaffolder_jax.ppo import agent as ppo_agent
from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.chunk import (
    count_collection,
    count_update,
    episode_stats,
    run_iterations,
    zero_counters,
)
from scaffolder_jax.runtime.config import ChunkCounts, Programs, RunConfig, Setup
from scaffolder_jax.runtime.seeds import max_over_seeds

f32 = jnp.float32
sg = jax.lax.stop_gradient
PPO_METRICS = ("ppo/loss", "ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl",
               "ppo/clipfrac", "ppo/lr")
ADAPT_METRICS = ("adapt/loss",)


@dataclasses.dataclass(frozen=True)
class PPOSchedule(ChunkCounts):
    num_envs: int
    steps_per_iter: int      # rollout length: batched env steps per iteration
    updates_per_iter: int    # epochs x minibatches
    iters_per_chunk: int
    minibatch_size: int
    prefill_steps: int = 0


def make_ppo_schedule(run: RunConfig, config) -> PPOSchedule:
    batch = config.rollout_length * run.num_envs
    if batch % config.minibatches:
        raise ValueError(f"a rollout holds rollout_length x num_envs = {config.rollout_length} x "
                         f"{run.num_envs} = {batch} steps, which {config.minibatches} minibatches "
                         f"do not divide; change --run.num_envs or --agent.minibatches")
    iters = max(1, run.chunk_steps // batch)
    return PPOSchedule(run.num_envs, config.rollout_length, config.epochs * config.minibatches,
                       iters, batch // config.minibatches)


@struct.dataclass
class PPOState:
    agent: Any                 # ppo_agent.TrainState
    env: core.EnvState         # (num_envs, ...)
    carry: Any                 # the acting carry for num_envs
    rng: jax.Array
    counters: dict             # int32 scalars, runtime.config.COUNTERS

    @property
    def replay(self) -> None:
        """PPO keeps no replay: its rollout lives inside one iteration."""
        return None


def sim_state_size(task: core.Env) -> int:
    shapes = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
    return int(shapes.info["sim_state"].shape[-1])


def make_ppo_setup(task: core.Env, config, run: RunConfig) -> Setup:
    """The shared loop's ``Setup`` for AAC or RMA+ (``config``: a ``PPOConfig``) on the
    unwrapped ``task``. Each seed runs on one device (``run.env_devices`` must be 1)."""
    if run.env_devices != 1:
        raise distributed.DeviceLayoutError(
            f"{config.method} runs each seed's envs on one device: use --run.env_devices=1")
    schedule = make_ppo_schedule(run, config)
    mesh = distributed.make_mesh(run.devices, run.env_devices, len(run.seeds), run.num_envs)
    agent = ppo_agent.PPOAgent(config, task.obs_spec, task.action_spec, sim_state_size(task))
    return Setup(task=task, agent=agent, run=run, schedule=schedule,
                 train_env=core.wrap_for_training(task, run.num_envs),
                 eval_env=core.wrap_for_training(task, run.eval_episodes), mesh=mesh,
                 programs=PPO)


def _init_one(setup: Setup, key: jax.Array) -> PPOState:
    agent_key, env_key, rng = jax.random.split(key, 3)
    return PPOState(agent=setup.agent.init(agent_key), env=setup.train_env.reset(env_key),
                    carry=setup.agent.initial_carry(setup.schedule.num_envs), rng=rng,
                    counters=zero_counters())


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------


def _latent(agent: ppo_agent.PPOAgent, params, norm, teacher: bool, sim_state, history):
    if not agent.rma:
        return None
    if teacher:
        return agent.teacher_latent(params, norm, sim_state)
    return agent.student_latent(params, norm, history)


def _rollout_step(setup: Setup, teacher: bool, state: PPOState, _):
    """One batched env step with the current policy; the record of o_t, a_t and what followed
    (the reward for a_t, whether o_{t+1} is terminal or ends the episode). At an ``is_last``
    step the env ignores the action (delayed auto-reset): such a record is not a decision."""
    agent, env_state = setup.agent, state.env
    params, norm = state.agent.params, state.agent.norm
    rng, key = jax.random.split(state.rng)
    carry = agent.observe(state.carry, env_state.obs, env_state.is_first)
    sim_state = env_state.info["sim_state"]
    latent = _latent(agent, params, norm, teacher, sim_state, carry.get("history"))
    action = ppo_agent.sample(agent.policy(params, norm, carry["frames"], latent), key)
    carry["action"] = action
    privileged = jnp.full(env_state.is_last.shape, agent.rma and teacher)
    stats = episode_stats(env_state, privileged)
    counters = count_collection(state.counters, env_state, privileged)
    counters["env_steps"] = counters["env_steps"] + setup.schedule.num_envs
    record = {"frames": carry["frames"], "obs": env_state.obs, "action": action,
              "valid": ~env_state.is_last}
    if agent.rma:
        record.update(sim_state=sim_state, history=carry["history"])
    next_env = setup.train_env.step(env_state, action)
    record.update(reward=next_env.reward, terminal=next_env.is_terminal, last=next_env.is_last)
    state = state.replace(env=next_env, carry=carry, rng=rng, counters=counters)
    return state, (record, stats)


def _collect(setup: Setup, teacher: bool, state: PPOState):
    """``rollout_length`` steps: the state after them, the time-major records (T, N, ...) and
    the episode statistics summed over the steps."""
    state, (records, stats) = jax.lax.scan(functools.partial(_rollout_step, setup, teacher),
                                           state, None, length=setup.schedule.steps_per_iter)
    return state, records, jax.tree.map(lambda x: jnp.sum(x, axis=0), stats)


def _updated_norm(agent: ppo_agent.PPOAgent, norm: dict, records: dict, final_obs: dict) -> dict:
    """The running statistics after the rollout's observations (every frame, also the one the
    next rollout starts from)."""
    norm = dict(norm)
    for name in norm:
        if name == ppo_agent.SIM_STATE:
            values = records["sim_state"]
        else:
            stream, key = name.split("/", 1)
            values = jnp.concatenate([records["obs"][stream][key],
                                      final_obs[stream][key][None]], axis=0)
        norm[name] = ppo_agent.norm_update(norm[name], values)
    return norm


# --------------------------------------------------------------------------------------------
# PPO's update
# --------------------------------------------------------------------------------------------


def _flat(tree):
    """(T, N, ...) leaves as (T·N, ...)."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)


def learning_rate(config, env_step, stage_steps: int, iter_steps: int):
    """The step size, annealed linearly over ``stage_steps`` env steps (CleanRL: the last
    iteration still moves, at 1/iterations of the initial rate)."""
    if not config.anneal_lr:
        return jnp.asarray(config.lr, f32)
    left = 1.0 - jnp.asarray(env_step, f32) / stage_steps
    return config.lr * jnp.clip(left, iter_steps / stage_steps, 1.0)


def _ppo_loss(agent: ppo_agent.PPOAgent, params, norm, batch):
    config = agent.config
    latent = _latent(agent, params, norm, True, batch.get("sim_state"), None)
    out = agent.policy(params, norm, batch["frames"], latent)
    log_ratio = ppo_agent.log_prob(out, batch["action"]) - batch["log_prob"]
    mask = batch["valid"]
    advantage = batch["advantage"]
    if config.norm_adv:
        mean = ppo_agent.masked_mean(advantage, mask)
        std = jnp.sqrt(ppo_agent.masked_mean(jnp.square(advantage - mean), mask))
        advantage = (advantage - mean) / (std + 1e-8)
    policy_loss = ppo_agent.clipped_surrogate(log_ratio, advantage, config.clip, mask)
    value = agent.value(params, norm, batch["frames"], batch["obs"], latent)
    value_loss = ppo_agent.value_loss(value, batch["value"], batch["return"],
                                config.clip if config.clip_value else None, mask)
    entropy = ppo_agent.masked_mean(ppo_agent.entropy(out), mask)
    loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * entropy
    ratio = jnp.exp(log_ratio)
    metrics = {"ppo/loss": loss, "ppo/policy_loss": policy_loss, "ppo/value_loss": value_loss,
               "ppo/entropy": entropy,
               "ppo/approx_kl": ppo_agent.masked_mean((ratio - 1.0) - log_ratio, mask),
               "ppo/clipfrac": ppo_agent.masked_mean(
                   (jnp.abs(ratio - 1.0) > config.clip).astype(f32), mask)}
    return loss, metrics


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _apply_if_finite(params, opt, new_params, new_opt, finite):
    """The new parameters and optimiser state, or the old ones where anything is non-finite."""
    def keep(new, old):
        return jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)

    return keep(new_params, params), keep(new_opt, opt)


def _ppo_minibatch(agent: ppo_agent.PPOAgent, lr, carry, batch):
    train_state, counters = carry
    trained = agent.ppo_params(train_state.params)
    grads, metrics = jax.grad(
        lambda p: _ppo_loss(agent, {**train_state.params, **p}, train_state.norm, batch),
        has_aux=True)(trained)
    updates, opt = ppo_agent.make_ppo_optimizer(agent.config).update(grads, train_state.opt["ppo"])
    new = optax.apply_updates(trained, jax.tree.map(lambda u: -lr * u, updates))
    finite = _all_finite((grads, metrics))
    new, opt = _apply_if_finite(trained, train_state.opt["ppo"], new, opt, finite)
    train_state = _commit(train_state, {**train_state.params, **new},
                          {**train_state.opt, "ppo": opt}, finite)
    metrics = {**metrics, "ppo/lr": lr, "nonfinite": (~finite).astype(f32)}
    return (train_state, count_update(counters, metrics)), metrics


def _commit(train_state, params, opt, finite):
    return train_state.replace(params=params, opt=opt,
                               updates=train_state.updates + finite.astype(jnp.int32),
                               skipped=train_state.skipped + (~finite).astype(jnp.int32))


def _epochs(setup: Setup, minibatch_step, state: PPOState, batch: dict, key):
    """``epochs`` passes over ``batch`` (flat, T·N rows), each in a fresh random order split
    into ``minibatches``; ``minibatch_step((train_state, counters), rows) -> (carry,
    metrics)``. Returns the state and the metrics summed over every update."""
    schedule, config = setup.schedule, setup.agent.config
    rows = schedule.steps_per_iter * schedule.num_envs

    def epoch(carry, epoch_key):
        order = jax.random.permutation(epoch_key, rows).reshape(config.minibatches, -1)
        return jax.lax.scan(lambda c, index: minibatch_step(
            c, jax.tree.map(lambda x: x[index], batch)), carry, order)

    (train_state, counters), metrics = jax.lax.scan(
        epoch, (state.agent, state.counters), jax.random.split(key, config.epochs))
    metrics = jax.tree.map(lambda x: jnp.sum(x, axis=(0, 1)), metrics)
    return state.replace(agent=train_state, counters=counters), metrics


def _ppoiteration(setup: Setup, state: PPOState):
    """Collect with the PPO policy (AAC's actor, RMA+'s teacher) and train it."""
    agent, config, schedule = setup.agent, setup.agent.config, setup.schedule
    step_before = state.counters["env_steps"]
    state, records, stats = _collect(setup, True, state)
    norm = _updated_norm(agent, state.agent.norm, records, state.env.obs)
    train_state = state.agent.replace(norm=norm)
    params = train_state.params
    # Values and log-probabilities under the statistics the update uses (at the first epoch
    # the probability ratio is then exactly 1).
    final_carry = agent.observe(state.carry, state.env.obs, state.env.is_first)
    latent = _latent(agent, params, norm, True, records.get("sim_state"), None)
    final_latent = _latent(agent, params, norm, True, state.env.info["sim_state"], None)
    value = jax.vmap(lambda f, o, z: agent.value(params, norm, f, o, z))(
        records["frames"], records["obs"], latent)
    final_value = agent.value(params, norm, final_carry["frames"], state.env.obs, final_latent)
    log_prob = jax.vmap(lambda f, z, a: ppo_agent.log_prob(agent.policy(params, norm, f, z), a))(
        records["frames"], latent, records["action"])
    next_value = jnp.concatenate([value[1:], final_value[None]], axis=0)
    advantage = ppo_agent.gae(records["reward"], value, next_value, records["terminal"],
                        records["last"], config.discount, config.gae_lambda)
    advantage = jnp.where(records["valid"], advantage, 0.0)
    batch = _flat({"frames": records["frames"], "obs": records["obs"],
                   "action": records["action"], "valid": records["valid"], "value": value,
                   "log_prob": log_prob, "advantage": advantage, "return": advantage + value,
                   **({"sim_state": records["sim_state"]} if agent.rma else {})})
    stage_steps = config.teacher_steps if agent.rma else config.budget
    lr = learning_rate(config, step_before, stage_steps,
                       schedule.steps_per_iter * schedule.num_envs)
    rng, key = jax.random.split(state.rng)
    state = state.replace(agent=train_state, rng=rng)
    state, metrics = _epochs(setup, functools.partial(_ppo_minibatch, agent, lr), state, batch,
                             key)
    metrics.update({k: jnp.zeros((), f32) for k in ADAPT_METRICS if agent.rma})
    return state, (stats, metrics)


# --------------------------------------------------------------------------------------------
# RMA+ stage 2: the adaptation regressor
# --------------------------------------------------------------------------------------------


def adaptation_loss(agent: ppo_agent.PPOAgent, adapt_params, params, norm, batch):
    """MSE between φ(history) and the teacher's latent μ(sim_state), which is a fixed target:
    its gradients are stopped, so stage 2 never moves μ."""
    target = sg(agent.teacher_latent(params, norm, batch["sim_state"]))
    predicted = agent.student_latent({**params, "adapt": adapt_params}, norm, batch["history"])
    error = jnp.mean(jnp.square(predicted - target), axis=-1)
    return ppo_agent.masked_mean(error, batch["valid"])


def _adapt_minibatch(agent: ppo_agent.PPOAgent, carry, batch):
    train_state, counters = carry
    params = train_state.params
    loss, grads = jax.value_and_grad(adaptation_loss, argnums=1)(
        agent, params["adapt"], params, train_state.norm, batch)
    optimizer = ppo_agent.make_adapt_optimizer(agent.config)
    updates, opt = optimizer.update(grads, train_state.opt["adapt"])
    new = optax.apply_updates(params["adapt"], updates)
    finite = _all_finite((grads, loss))
    new, opt = _apply_if_finite(params["adapt"], train_state.opt["adapt"], new, opt, finite)
    train_state = _commit(train_state, {**params, "adapt": new},
                          {**train_state.opt, "adapt": opt}, finite)
    metrics = {"adapt/loss": loss, "nonfinite": (~finite).astype(f32)}
    return (train_state, count_update(counters, metrics)), metrics


def _studentiteration(setup: Setup, state: PPOState):
    """Collect with the deployed student and regress its latent onto the teacher's."""
    state, records, stats = _collect(setup, False, state)
    batch = _flat({k: records[k] for k in ("history", "sim_state", "valid")})
    rng, key = jax.random.split(state.rng)
    state, metrics = _epochs(setup, functools.partial(_adapt_minibatch, setup.agent),
                             state.replace(rng=rng), batch, key)
    metrics.update({k: jnp.zeros((), f32) for k in PPO_METRICS})
    return state, (stats, metrics)


# --------------------------------------------------------------------------------------------
# The chunk
# --------------------------------------------------------------------------------------------


def iteration(setup: Setup, state: PPOState, _):
    agent = setup.agent
    if not agent.rma:
        return _ppoiteration(setup, state)
    # The stage only moves forward, once the teacher's share of the budget is spent. The
    # seeds step together, so they share it: one branch runs for all of them.
    reached = state.counters["env_steps"] >= agent.config.teacher_steps
    stage = max_over_seeds(jnp.maximum(state.agent.stage, reached.astype(jnp.int32)))
    state = state.replace(agent=state.agent.replace(stage=stage))
    return jax.lax.cond(stage == 0, functools.partial(_ppoiteration, setup),
                        functools.partial(_studentiteration, setup), state)


def _chunk_one(setup: Setup, state: PPOState, num_iters: jax.Array):
    return run_iterations(functools.partial(iteration, setup), state, num_iters,
                          setup.schedule.updates_per_iter)


PPO = Programs(name="ppo", init_one=_init_one, chunk_one=_chunk_one)
