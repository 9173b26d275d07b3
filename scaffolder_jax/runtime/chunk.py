"""The scanned chunk every family runs: counters and episode sums of collection, the loop over
a traced number of iterations, and the jitted chunk and prefill with the run state donated.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

from envs_mjx import core
from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.config import COUNTERS, RunState, Setup
from scaffolder_jax.runtime.seeds import over_seeds, replicated, seeds_sharding, state_sharding


def episode_stats(env_state: core.EnvState, use_explore: jax.Array) -> dict:
    """Sums and counts of the episodes that end at this step, split by the collecting policy."""
    done = env_state.is_last
    last = env_state.info["last_episode"]
    stats = {}
    for policy, mask in (("explore", done & use_explore), ("target", done & ~use_explore)):
        stats[f"{policy}/episodes"] = jnp.sum(mask).astype(jnp.float32)
        for key in ("return", "score", "length"):
            value = jnp.asarray(last[key], jnp.float32)
            stats[f"{policy}/{key}_sum"] = jnp.sum(jnp.where(mask, value, 0.0))
    return stats


def count_collection(counters: dict, env_state: core.EnvState, use_explore: jax.Array) -> dict:
    """The step and episode counters after one batched env step, split by policy."""
    done = env_state.is_last
    counters = dict(counters)
    for policy, mask in (("explore", use_explore), ("target", ~use_explore)):
        counters[f"{policy}_steps"] += jnp.sum(mask).astype(jnp.int32)
        counters[f"{policy}_episodes"] += jnp.sum(done & mask).astype(jnp.int32)
    return counters


def count_update(counters: dict, metrics: dict) -> dict:
    """The update counters after one update whose metrics say whether it was non-finite (the
    agent then kept its previous parameters)."""
    if "nonfinite" not in metrics:
        raise KeyError(f"update metrics must contain 'nonfinite'; got {sorted(metrics)}")
    nonfinite = metrics["nonfinite"] > 0
    counters = dict(counters)
    counters["updates"] += 1
    counters["nonfinite"] += nonfinite.astype(jnp.int32)
    counters["nonfinite_streak"] = jnp.where(nonfinite, counters["nonfinite_streak"] + 1, 0)
    counters["nonfinite_max_streak"] = jnp.maximum(counters["nonfinite_max_streak"],
                                                   counters["nonfinite_streak"])
    return counters


def zero_counters() -> dict:
    return {name: jnp.zeros((), jnp.int32) for name in COUNTERS}


def host_counters(state: RunState) -> dict:
    """Counters of every seed as numpy arrays (one small device-to-host copy)."""
    return {k: np.asarray(v) for k, v in distributed.to_host(state.counters).items()}


def state_jit(setup: Setup, fn, in_rest=(), out_rest=None):
    """``jax.jit(fn)`` whose first argument (donated) and output are the run state; with a mesh
    the state's layout is declared on both sides so every output stays sharded like the input.
    ``in_rest``: shardings of the other arguments; ``out_rest``: of the other outputs."""
    if setup.mesh is None:
        return jax.jit(fn, donate_argnums=0)
    state = state_sharding(setup)
    outputs = state if out_rest is None else (state, out_rest)
    return jax.jit(fn, in_shardings=(state, *in_rest), out_shardings=outputs, donate_argnums=0)


def trace_once(fn, *args):
    """``fn`` traced once at ``args``: (a function replaying that trace, its output shapes).

    The chunk's loop needs the shapes of one iteration's outputs before it can start. Asking
    ``jax.eval_shape`` for them would trace the iteration a second time, and tracing the hand
    env and the update is a large share of the time to the first chunk
    (benchmarks/results/LEARNED.md). The replay binds the recorded primitives without running
    their Python again."""
    closed, out_shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
    replay_flat = jex_core.jaxpr_as_fun(closed)
    out_tree = jax.tree.structure(out_shapes)

    def replay(*call_args):
        return jax.tree.unflatten(out_tree, replay_flat(*jax.tree.leaves(call_args)))

    return replay, out_shapes


def run_iterations(iteration, state, num_iters: jax.Array, updates_per_iter: int):
    """``num_iters`` calls of ``iteration(state, None) -> (state, (stats, metrics))`` in a
    ``fori_loop`` (the count is traced, so one compiled chunk serves every length: the host
    shortens the chunk that reaches the budget or an evaluation point). Returns the state and
    the chunk's outputs: every metric's mean over the chunk's updates and the collection sums
    as ``collect/<key>``."""
    iteration, (_, sums_shape) = trace_once(iteration, state, None)
    zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), sums_shape)

    def body(_, carry):
        state, sums = carry
        state, new = iteration(state, None)
        return state, jax.tree.map(jnp.add, sums, new)

    state, (stats, metrics) = jax.lax.fori_loop(0, num_iters, body, (state, zeros))
    updates = jnp.maximum(num_iters * updates_per_iter, 1).astype(jnp.float32)
    out = {key: value / updates for key, value in metrics.items()}
    out.update({f"collect/{key}": value for key, value in stats.items()})
    return state, out


def make_train_chunk(setup: Setup):
    """jit(``over_seeds``) of one chunk: ``chunk(state, num_iters) -> (state, outputs)``, with
    ``num_iters`` an int32 scalar (``setup.schedule.iters_per_chunk`` for a full chunk); the
    state is donated. ``outputs`` holds, per seed, the mean of every update metric over the
    chunk and ``collect/<policy>/{episodes, return_sum, score_sum, length_sum}`` (sums over the
    chunk)."""
    chunk = over_seeds(functools.partial(setup.programs.chunk_one, setup), in_axes=(0, None))
    return state_jit(setup, chunk, in_rest=(replicated(setup),), out_rest=seeds_sharding(setup))


def make_prefill(setup: Setup):
    """jit(``over_seeds``) of the family's prefill (None where it has none)."""
    if setup.programs.prefill_one is None:
        return None
    return state_jit(setup, over_seeds(functools.partial(setup.programs.prefill_one, setup)))


def full_chunk(setup: Setup) -> np.int32:
    return np.int32(setup.schedule.iters_per_chunk)
