"""DreamerV3 presets on device: collection, replay and updates as jitted scans.

This module holds what the Dreamer presets bring to the shared training runtime
(``scaffolder_jax.runtime``: host loop, compile orchestration, evaluation, checkpoints and
the seed axis), as the ``DREAMER`` programs.

One ``DreamerState`` pytree (a ``runtime.config.RunState``) holds everything a run changes:
the agent's train state, the batched env state, the acting carry, the per-env policy flag, the
replay, the rng and integer counters. Independent seeds are its leading axis on every leaf
(``jax.vmap`` over seeds; one seed runs unbatched). On several
devices (``run.devices``) that axis is sharded over the ``seeds`` axis of a
``jax.sharding.Mesh`` (``scaffolder_jax.runtime.distributed``), optionally each seed's envs and
replay over its ``envs`` axis
(``run.env_devices``); the jitted functions below declare that layout for their inputs and
outputs, so the state stays sharded from initialisation through every chunk and checkpoint.

One chunk (``runtime.chunk.make_train_chunk``) is, per seed::

    loop over num_iters iterations (a traced count: one compile serves every chunk length):
        collect: scan over K batched env steps (act with pi+ or pi- per env, insert, env.step)
        learn:   scan over U updates (sample B windows of T steps, Agent.update)

K and U follow the train ratio exactly (docs/algorithm.md §5.3): replayed steps per env step
``U * B * T / (K * N) == train_ratio`` with the smallest integer K (``make_schedule``). Before the
first chunk a prefill with uniformly random actions fills the replay with at least ``B * T``
windows; prefill steps count toward the budget but not toward the train-ratio phase.

Collection (docs/algorithm.md §5.1-5.2): every env step yields one transition
``o_t, a_t, r_t, flags``; at an
``is_last`` step the action is not executed (delayed auto-reset) and a zero action is stored. Each
env carries a flag ``explore`` (True: pi+ drives its current episode) that flips at each of its
episode ends; even env indices start with pi+. ``expl_until`` forces pi+ everywhere before that
many env steps. Presets without pi+ collect with pi- only.

The host loop (``runtime.host_loop.train``) only starts the run, logs, evaluates, checkpoints
and prints progress between chunks; no host sync happens inside a chunk.

Timing chunks without the CLI (benchmarks)::

    setup = make_setup(task, agent, run_config, batch_size, batch_length)
    # or: experiments.experiment.build(experiments.experiment.parse_args(["--env=blind_nav"]))
    # with make_prefill, make_train_chunk, full_chunk from runtime.chunk and
    # init_run_state from runtime.seeds:
    state = make_prefill(setup)(init_run_state(setup))
    chunk = make_train_chunk(setup)
    state, outputs = chunk(state, full_chunk(setup))   # compile + first chunk
    # each further call: schedule.chunk_env_steps env steps, schedule.chunk_updates updates
"""

from __future__ import annotations

import dataclasses
import fractions
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx import core
from scaffolder_jax.dreamer import replay as replay_lib
from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.chunk import (
    count_collection,
    count_update,
    episode_stats,
    run_iterations,
    zero_counters,
)
from scaffolder_jax.runtime.config import ChunkCounts, Programs, RunConfig, Setup
from scaffolder_jax.runtime.evaluation import eval_blocks
from scaffolder_jax.checks import INT32_MAX

# --------------------------------------------------------------------------------------------
# Schedule
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Schedule(ChunkCounts):
    num_envs: int
    batch_size: int
    batch_length: int
    steps_per_iter: int      # K batched env steps per iteration
    updates_per_iter: int    # U updates per iteration
    iters_per_chunk: int
    prefill_steps: int       # batched env steps of random prefill
    capacity: int            # replay steps per env

    @property
    def train_ratio(self) -> fractions.Fraction:
        replayed = self.updates_per_iter * self.batch_size * self.batch_length
        return fractions.Fraction(replayed, self.steps_per_iter * self.num_envs)


def check_update_count(run: RunConfig, ratio: fractions.Fraction, batch_size: int,
                       batch_length: int) -> None:
    """The train ratio must give at least one update, and the run's updates must fit the int32
    counter that counts them (ValueError naming the range otherwise)."""
    replayed_per_update = batch_size * batch_length
    updates = ratio * run.steps / replayed_per_update
    if updates < 1:   # ratio is kept to 1/1000, so a smaller one is 0
        least = max(0.001, replayed_per_update / run.steps)
        raise ValueError(f"train_ratio={run.train_ratio:g} gives no update in a budget of "
                         f"steps={run.steps:,} (each update replays batch_size*batch_length="
                         f"{replayed_per_update} steps); use a train_ratio of at least "
                         f"{least:.3g}")
    if updates > INT32_MAX:
        raise ValueError(f"train_ratio={run.train_ratio:g} gives {float(updates):.3g} updates "
                         f"over steps={run.steps:,}, more than the int32 update counter holds "
                         f"({INT32_MAX:,}); use a train_ratio of at most "
                         f"{INT32_MAX * replayed_per_update / run.steps:.3g}")


def make_schedule(run: RunConfig, batch_size: int, batch_length: int) -> Schedule:
    """K = the smallest number of batched env steps for which N*K*ratio/(B*T) updates is a whole
    number U (docs/algorithm.md §5.3: ratio 512, 4 envs -> K=1, U=2; ratio 16 -> K=16,
    U=1)."""
    ratio = fractions.Fraction(run.train_ratio).limit_denominator(1000)
    check_update_count(run, ratio, batch_size, batch_length)
    per_batched_step = run.num_envs * ratio / (batch_size * batch_length)
    steps, updates = per_batched_step.denominator, per_batched_step.numerator
    iters = max(1, run.chunk_steps // (steps * run.num_envs))
    # Prefill until the replay holds B*T windows: N * (filled - T + 1) >= B*T.
    prefill = batch_length - 1 + -(-batch_size * batch_length // run.num_envs)
    capacity = replay_lib.capacity_per_env(run.replay_size, run.steps, run.num_envs)
    if capacity < prefill:
        raise ValueError(
            f"the replay holds {capacity} steps per env (min(replay_size={run.replay_size}, "
            f"steps={run.steps}) / num_envs={run.num_envs}) but the prefill needs {prefill} "
            f"(batch_length - 1 + batch_size*batch_length/num_envs); raise replay_size/steps")
    return Schedule(run.num_envs, batch_size, batch_length, steps, updates, iters, prefill,
                    capacity)


# --------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------


@struct.dataclass
class DreamerState:
    agent: Any                 # the agent's TrainState
    env: core.EnvState         # (num_envs, ...)
    carry: Any                 # the agent's acting carry for num_envs
    explore: jax.Array         # (num_envs,) bool: pi+ drives this env's current episode
    replay: replay_lib.Replay
    rng: jax.Array
    counters: dict             # int32 scalars, see COUNTERS


def make_setup(task: core.Env, agent, run: RunConfig, batch_size: int,
               batch_length: int) -> Setup:
    """``task``: an unwrapped env (``envs_mjx.make(name)``); ``agent``: an ``Agent``. The mesh
    comes from ``run.devices``/``run.env_devices`` (``distributed.DeviceLayoutError`` if the
    seeds or envs do not divide evenly over it)."""
    schedule = make_schedule(run, batch_size, batch_length)
    mesh = distributed.make_mesh(run.devices, run.env_devices, len(run.seeds), run.num_envs)
    return Setup(task=task, agent=agent, run=run, schedule=schedule,
                 train_env=core.wrap_for_training(task, run.num_envs),
                 eval_env=core.wrap_for_training(task, run.eval_episodes * eval_blocks(agent)),
                 mesh=mesh, programs=DREAMER)


def _init_one(setup: Setup, key: jax.Array) -> DreamerState:
    agent_key, env_key, rng = jax.random.split(key, 3)
    num_envs = setup.schedule.num_envs
    explores = setup.agent.has_explore_policy
    return DreamerState(
        agent=setup.agent.init(agent_key),
        env=setup.train_env.reset(env_key),
        carry=setup.agent.initial_carry(num_envs),
        explore=(jnp.arange(num_envs) % 2 == 0) & explores,
        replay=replay_lib.init(setup.task.obs_spec, setup.task.action_spec, num_envs,
                               setup.schedule.capacity),
        rng=rng,
        counters=zero_counters())


def _along_envs(mesh, num_envs: int, env_axis: int, subtree, where: str):
    """``subtree``'s leaves sharded over seeds and, on axis ``env_axis``, over envs."""
    sharding = distributed.env_sharding(mesh, env_axis)

    def leaf(path, x):
        if len(x.shape) <= env_axis or x.shape[env_axis] != num_envs:
            raise ValueError(f"{where}{jax.tree_util.keystr(path)} has shape {x.shape}, not "
                             f"num_envs={num_envs} on axis {env_axis}: cannot shard its envs")
        return sharding

    return jax.tree_util.tree_map_with_path(leaf, subtree)


def _shard_envs(setup: Setup, shapes: DreamerState, shardings: DreamerState) -> DreamerState:
    """The env axis of the envs, acting carry, policy flags (axis 1) and replay steps (axis 2)
    over the mesh's ``envs`` axis (agent, rng and counters stay replicated inside each seed's
    group of devices)."""
    envs = functools.partial(_along_envs, setup.mesh, setup.schedule.num_envs)
    return shardings.replace(
        env=envs(1, shapes.env, "env"), carry=envs(1, shapes.carry, "carry"),
        explore=envs(1, shapes.explore, "explore"),
        replay=shardings.replay.replace(steps=envs(2, shapes.replay.steps, "replay.steps")))


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------


def _transition(setup: Setup, env_state: core.EnvState, action: jax.Array) -> dict:
    """The stored step: o_t (spec keys but log_*), a_t (zero at is_last), r_t and the flags."""
    is_last = env_state.is_last
    obs = replay_lib.select_stored(setup.task.obs_spec, env_state.obs)
    return {"obs": obs, "action": jnp.where(is_last[:, None], 0.0, action),
            "reward": env_state.reward, "is_first": env_state.is_first, "is_last": is_last,
            "is_terminal": env_state.is_terminal}


def _advance(setup: Setup, state: DreamerState, transition: dict, rng: jax.Array) -> DreamerState:
    """Insert the transition, step the envs, count the env steps."""
    counters = dict(state.counters)
    counters["env_steps"] = counters["env_steps"] + setup.schedule.num_envs
    return state.replace(env=setup.train_env.step(state.env, transition["action"]),
                         replay=replay_lib.insert(state.replay, transition), rng=rng,
                         counters=counters)


def _policy_step(setup: Setup, state: DreamerState, _) -> tuple[DreamerState, dict]:
    rng, key = jax.random.split(state.rng)
    env_state, counters = state.env, state.counters
    explores = setup.agent.has_explore_policy
    forced = explores & (counters["env_steps"] < setup.run.expl_until)
    use_explore = state.explore | forced
    carry, action = setup.agent.act(state.agent, state.carry, env_state.obs, env_state.is_first,
                                    key, use_explore, counters["env_steps"])
    transition = _transition(setup, env_state, action)
    stats = episode_stats(env_state, use_explore)
    counters = count_collection(counters, env_state, use_explore)
    # The flag flips when an episode ends, so the next episode of this env uses the other actor.
    explore = jnp.where(env_state.is_last, ~state.explore, state.explore) & explores
    state = state.replace(carry=carry, explore=explore, counters=counters)
    return _advance(setup, state, transition, rng), stats


def _random_step(setup: Setup, state: DreamerState, _) -> tuple[DreamerState, None]:
    rng, key = jax.random.split(state.rng)
    action = setup.task.action_spec.sample(key, (setup.schedule.num_envs,))
    counters = dict(state.counters)
    counters["prefill_steps"] = counters["prefill_steps"] + setup.schedule.num_envs
    state = state.replace(counters=counters)
    return _advance(setup, state, _transition(setup, state.env, action), rng), None


def _prefill_one(setup: Setup, state: DreamerState) -> DreamerState:
    step = functools.partial(_random_step, setup)
    state, _ = jax.lax.scan(step, state, None, length=setup.schedule.prefill_steps)
    return state


# --------------------------------------------------------------------------------------------
# Learning and the chunk
# --------------------------------------------------------------------------------------------


def _update_step(setup: Setup, state: DreamerState, _) -> tuple[DreamerState, dict]:
    rng, sample_key, update_key = jax.random.split(state.rng, 3)
    schedule = setup.schedule
    batch = replay_lib.sample(state.replay, sample_key, schedule.batch_size,
                              schedule.batch_length)
    agent_state, metrics = setup.agent.update(state.agent, batch, update_key,
                                              state.counters["env_steps"])
    counters = count_update(state.counters, metrics)
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
    return state.replace(agent=agent_state, rng=rng, counters=counters), metrics


def iteration(setup: Setup, state: DreamerState, _) -> tuple[DreamerState, tuple[dict, dict]]:
    """K collection steps then U updates; episode stats and update metrics summed."""
    schedule = setup.schedule
    state, stats = jax.lax.scan(functools.partial(_policy_step, setup), state, None,
                                length=schedule.steps_per_iter)
    state, metrics = jax.lax.scan(functools.partial(_update_step, setup), state, None,
                                  length=schedule.updates_per_iter)
    return state, jax.tree.map(lambda x: jnp.sum(x, axis=0), (stats, metrics))


def _chunk_one(setup: Setup, state: DreamerState,
               num_iters: jax.Array) -> tuple[DreamerState, dict]:
    """``num_iters`` iterations (``runtime.chunk.run_iterations``)."""
    return run_iterations(functools.partial(iteration, setup), state, num_iters,
                          setup.schedule.updates_per_iter)


DREAMER = Programs(name="dreamer", init_one=_init_one, chunk_one=_chunk_one,
                   prefill_one=_prefill_one, shard_envs=_shard_envs)
