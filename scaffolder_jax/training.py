"""The training loop every method shares: host loop, compile orchestration, evaluation, state.

A method family contributes its per-seed device programs as a :class:`Programs` (pure functions
of the static :class:`Setup`): the initial run state, one chunk of training (collection and
updates), optionally a prefill. Everything else is here and identical for every method: the
seed axis (``jax.vmap`` over seeds, or the unbatched function for one seed) and its sharding
over devices, ahead-of-time compilation in threads, the evaluation of the deployed policy,
checkpoints with exact resume, signals, logging and the memory check. The DreamerV3 presets
bring their programs from ``scaffolder_jax.loop``, the model-free baselines from
``scaffolder_jax.ppo_loop``.

The run state is any flax struct with ``agent`` (the agent's train state, what evaluation
reads), ``env``, ``rng`` and ``counters`` (int32 scalars named in ``COUNTERS``). An agent acts
through ``agent.act(train_state, carry, obs, is_first, key, policy, env_step) -> (carry,
action)`` with ``agent.initial_carry(batch)`` and ``agent.has_explore_policy``: the evaluation
rollout needs nothing else.

The host loop (``train``) only starts the run, logs, evaluates, checkpoints and prints progress
between chunks; no host sync happens inside a chunk.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import math
import os
import pathlib
import signal
import sys
import threading
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

from envs_mjx import core
from scaffolder_jax import distributed
from scaffolder_jax.checkpoint import Checkpointer
from scaffolder_jax.config import AT_LEAST_1, NON_NEGATIVE, POSITIVE, check_ranges
from scaffolder_jax.logger import Logger, progress_line, standard_error

COUNTERS = ("env_steps", "updates", "prefill_steps", "explore_steps", "target_steps",
            "explore_episodes", "target_episodes", "nonfinite", "nonfinite_streak",
            "nonfinite_max_streak")
POLICIES = ("explore", "target")
RunState = Any  # a family's run state: a flax struct with agent, env, rng and counters


# --------------------------------------------------------------------------------------------
# Configuration and schedule
# --------------------------------------------------------------------------------------------


def _setting(default, meaning: str):
    """A run setting with what it means (and its unit): ``--help`` lists them."""
    return dataclasses.field(default=default, metadata={"help": meaning})


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Run-level settings (the task's values from ``config.TASK_SETTINGS`` by default)."""

    steps: int = _setting(250_000, "budget in env steps per seed (the seeds step together), "
                                   "prefill included")
    num_envs: int = _setting(4, "parallel envs per seed")
    train_ratio: float = _setting(512.0, "replayed steps per env step")
    replay_size: int = _setting(1_000_000, "replay capacity in steps over all envs, capped by "
                                           "the budget")
    expl_until: int = _setting(0, "env steps before which the privileged policy collects "
                                  "everywhere")
    eval_every: int = _setting(15_000, "env steps between evaluations")
    eval_episodes: int = _setting(15, "episodes per evaluation and seed")
    eval_initial: bool = _setting(True, "evaluate once before training")
    save_every: float = _setting(900.0, "seconds between checkpoints (0: no time cadence); "
                                        "one is also written after the first chunk, at a stop "
                                        "and at the end")
    save_every_steps: int = _setting(0, "env steps between checkpoints (0: no step cadence)")
    chunk_steps: int = _setting(4096, "env steps per jitted chunk (whole iterations)")
    max_nonfinite_streak: int = _setting(10, "stop after this many consecutive non-finite "
                                             "updates (0: never stop)")
    seeds: tuple[int, ...] = _setting((0,), "seeds, trained together (vmapped)")
    video: bool = _setting(True, "evaluation videos where the env renders")
    video_fps: int = _setting(20, "frames per second of the videos")
    memory_fraction: float = _setting(0.9, "share of device memory the run may plan to use")
    devices: int = _setting(0, "devices to spread the seeds over (0: all visible)")
    env_devices: int = _setting(1, "devices each seed's envs and replay are split over")

    def __post_init__(self):  # every construction, dataclasses.replace and override included
        check_ranges(self, {
            "steps": AT_LEAST_1, "num_envs": AT_LEAST_1, "train_ratio": POSITIVE,
            "replay_size": AT_LEAST_1, "expl_until": NON_NEGATIVE, "eval_every": AT_LEAST_1,
            "eval_episodes": AT_LEAST_1, "save_every": NON_NEGATIVE,
            "save_every_steps": NON_NEGATIVE, "chunk_steps": AT_LEAST_1,
            "max_nonfinite_streak": NON_NEGATIVE, "video_fps": AT_LEAST_1,
            "memory_fraction": (lambda v: 0 < v <= 1, "in (0, 1]"),
            "devices": NON_NEGATIVE, "env_devices": AT_LEAST_1})
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"invalid config: seeds must be distinct and non-empty, got "
                             f"{self.seeds}")




# --------------------------------------------------------------------------------------------
# What a method family contributes, and the static setup
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Programs:
    """A method family's per-seed device programs (unbatched: the seed axis is added here).

    ``init_one(setup, key) -> state``; ``chunk_one(setup, state, num_iters) -> (state,
    outputs)`` with ``outputs`` holding update-metric means and the ``collect/<policy>/...`` sums
    of ``episode_stats``; ``prefill_one(setup, state) -> state`` or None (no prefill);
    ``shard_envs(setup, shapes, shardings) -> shardings`` lays each seed's envs over the
    ``envs`` mesh axis (None: the family supports one device per seed only)."""

    name: str
    init_one: Callable
    chunk_one: Callable
    prefill_one: Callable | None = None
    shard_envs: Callable | None = None


class ChunkCounts:
    """What one chunk holds, for a schedule with ``num_envs``, ``steps_per_iter`` (batched env
    steps per iteration), ``updates_per_iter`` and ``iters_per_chunk``."""

    @property
    def chunk_env_steps(self) -> int:
        return self.iters_per_chunk * self.steps_per_iter * self.num_envs

    @property
    def chunk_updates(self) -> int:
        return self.iters_per_chunk * self.updates_per_iter


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Everything static about a run: the wrapped envs, the agent, the configs, the schedule
    (``num_envs``, ``steps_per_iter`` batched env steps and ``updates_per_iter`` updates per
    iteration, ``iters_per_chunk``) and the family's programs."""

    task: core.Env
    agent: Any
    run: RunConfig
    schedule: Any
    train_env: core.Env
    eval_env: core.Env
    mesh: jax.sharding.Mesh | None = None   # None: everything on the first device
    programs: Programs | None = None



def _over_seeds(fn, in_axes=0):
    """``jax.vmap(fn, in_axes)`` over the leading seed axis, but a single seed runs ``fn`` on its
    slice and gets the axis put back. The same computation, to float rounding (XLA may order a
    batched and an unbatched reduction differently, as it does for different seed counts). It
    lowers faster, since vmap's batching rules run for every traced primitive even at size 1
    (benchmarks/results/LEARNED.md, compile time), and lowering is on the path to the
    first step: the chunk's compile starts when its lowering ends, and with a warm compilation
    cache the lowerings are the whole compile phase. Decided from the argument shapes at trace
    time, so one function serves any seed count."""
    vmapped = jax.vmap(fn, in_axes=in_axes, axis_name=SEED_AXIS)

    def over_seeds(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        sizes = {x.shape[0] for arg, axis in zip(args, axes) if axis == 0
                 for x in jax.tree.leaves(arg)}
        if sizes != {1}:
            return vmapped(*args)
        one = [jax.tree.map(lambda x: x[0], arg) if axis == 0 else arg
               for arg, axis in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*one))

    return over_seeds


SEED_AXIS = "seeds"   # the name of the vmapped seed axis inside the per-seed programs


def max_over_seeds(x: jax.Array) -> jax.Array:
    """The maximum of ``x`` over the seeds, inside a per-seed program (``x`` itself where one
    seed runs unbatched). A branch chosen on it is one branch for every seed, so under vmap a
    ``lax.cond`` on it stays a conditional; on a per-seed predicate vmap turns it into a
    select that runs both branches. Meant for values the seeds share (they step together)."""
    try:
        return jax.lax.pmax(x, SEED_AXIS)
    except NameError:  # no seed axis: one seed, unbatched
        return x


def seed_keys(seeds) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])




def _shapes(setup: Setup, seeds=None):
    keys = seed_keys(setup.run.seeds if seeds is None else seeds)
    return jax.eval_shape(_over_seeds(functools.partial(setup.programs.init_one, setup)), keys)



@functools.lru_cache(maxsize=8)
def state_sharding(setup: Setup):
    """A ``NamedSharding`` per leaf of the run state (None without a mesh): every leaf's seed
    axis over the mesh's ``seeds`` axis; with ``run.env_devices > 1`` the family's
    ``shard_envs`` also lays the env axis of its per-env leaves over ``envs``."""
    if setup.mesh is None:
        return None
    shapes = _shapes(setup)
    shardings = jax.tree.map(lambda _: distributed.seed_sharding(setup.mesh), shapes)
    if setup.run.env_devices == 1:
        return shardings
    if setup.programs.shard_envs is None:
        raise distributed.DeviceLayoutError(
            f"{setup.programs.name} runs each seed on one device: use --run.env_devices=1")
    return setup.programs.shard_envs(setup, shapes, shardings)



def seeds_sharding(setup: Setup):
    """The layout of per-seed values (chunk outputs, evaluation keys and results)."""
    return None if setup.mesh is None else distributed.seed_sharding(setup.mesh)


def _replicated(setup: Setup):
    return None if setup.mesh is None else distributed.replicated(setup.mesh)




@functools.lru_cache(maxsize=8)
def _jitted_init(setup: Setup):
    init = _over_seeds(functools.partial(setup.programs.init_one, setup))
    if setup.mesh is None:
        return jax.jit(init)
    # Created in place, shard by shard: the whole state never has to fit on one device.
    return jax.jit(init, in_shardings=_replicated(setup), out_shardings=state_sharding(setup))



def init_run_state(setup: Setup, seeds=None, sharding=None, init=None) -> RunState:
    """A fresh ``RunState`` with a leading seed axis (default: ``setup.run.seeds``).

    Its arrays are committed to ``sharding`` (default: the setup's layout, ``state_sharding``,
    or the first device without a mesh), exactly like a state restored from a checkpoint, so
    fresh and restored states hit the same compiled chunk. ``init``: the initialiser compiled
    ahead of time for ``setup.run.seeds`` (``Compiled.init``), else it is jitted here."""
    keys = np.asarray(seed_keys(setup.run.seeds if seeds is None else seeds))
    state = (init or _jitted_init(setup))(keys)
    if sharding is None and setup.mesh is not None:
        return state
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.device_put(state, sharding)


def abstract_run_state(setup: Setup, seeds=None):
    """``jax.ShapeDtypeStruct`` leaves of the run state, with the setup's shardings where it
    has a mesh (the target of compilation and of a checkpoint restore)."""
    shapes = _shapes(setup, seeds)
    if setup.mesh is None:
        return shapes
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                        shapes, state_sharding(setup))




# --------------------------------------------------------------------------------------------
# Pieces of a chunk every family uses
# --------------------------------------------------------------------------------------------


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



def _state_jit(setup: Setup, fn, in_rest=(), out_rest=None):
    """``jax.jit(fn)`` whose first argument (donated) and output are the run state; with a mesh
    the state's layout is declared on both sides so every output stays sharded like the input.
    ``in_rest``: shardings of the other arguments; ``out_rest``: of the other outputs."""
    if setup.mesh is None:
        return jax.jit(fn, donate_argnums=0)
    state = state_sharding(setup)
    outputs = state if out_rest is None else (state, out_rest)
    return jax.jit(fn, in_shardings=(state, *in_rest), out_shardings=outputs, donate_argnums=0)




def _trace_once(fn, *args):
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
    iteration, (_, sums_shape) = _trace_once(iteration, state, None)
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
    """jit(over seeds, `_over_seeds`) of one chunk: ``chunk(state, num_iters) -> (state, outputs)``, with
    ``num_iters`` an int32 scalar (``setup.schedule.iters_per_chunk`` for a full chunk); the
    state is donated. ``outputs`` holds, per seed, the mean of every update metric over the
    chunk and ``collect/<policy>/{episodes, return_sum, score_sum, length_sum}`` (sums over the
    chunk)."""
    chunk = _over_seeds(functools.partial(setup.programs.chunk_one, setup), in_axes=(0, None))
    return _state_jit(setup, chunk, in_rest=(_replicated(setup),), out_rest=seeds_sharding(setup))


def make_prefill(setup: Setup):
    """jit(over seeds, `_over_seeds`) of the family's prefill (None where it has none)."""
    if setup.programs.prefill_one is None:
        return None
    return _state_jit(setup, _over_seeds(functools.partial(setup.programs.prefill_one, setup)))



def full_chunk(setup: Setup) -> np.int32:
    return np.int32(setup.schedule.iters_per_chunk)


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _eval_rollout(setup: Setup, agent_state, key: jax.Array, env_step: jax.Array,
                  policy: str | jax.Array, record: bool):
    """Every eval env (``eval_episodes`` per evaluated policy block) runs one episode (the first
    one to end is kept); ``policy`` is a policy name or a per-env explore mask. Returns
    per-episode score/return/length and, if ``record``, env 0's states over time with their
    visibility mask (else None)."""
    env, agent = setup.eval_env, setup.agent
    episodes = env.batch_shape[0]
    reset_key, key = jax.random.split(key)
    zeros = jnp.zeros((episodes,), jnp.float32)
    init = (env.reset(reset_key), agent.initial_carry(episodes), key,
            jnp.zeros((episodes,), bool), {"score": zeros, "return": zeros, "length": zeros})

    def step(carry, _):
        env_state, agent_carry, key, finished, result = carry
        key, act_key = jax.random.split(key)
        agent_carry, action = agent.act(agent_state, agent_carry, env_state.obs,
                                        env_state.is_first, act_key, policy, env_step)
        env_state = env.step(env_state, action)
        # Env 0's frames after each step, shown until (and including) its first last frame.
        frame = jax.tree.map(lambda x: x[0], env_state) if record else None
        visible = ~finished[0]
        ended = env_state.info["episode_done"] & ~finished
        last = env_state.info["last_episode"]
        result = {k: jnp.where(ended, jnp.asarray(last[k], jnp.float32), v)
                  for k, v in result.items()}
        return (env_state, agent_carry, key, finished | ended, result), (frame, visible)

    # episode_length steps end every episode (truncation at the latest).
    (_, _, _, _, result), (frames, visible) = jax.lax.scan(step, init, None,
                                                           length=env.episode_length)
    return result, (frames, visible) if record else None


def eval_policies(setup: Setup) -> tuple[str, ...]:
    """"target" (what the preset deploys, ``policy="eval"``) and, where it exists, "explore"."""
    return ("target", "explore") if setup.agent.has_explore_policy else ("target",)


def should_record(setup: Setup) -> bool:
    return bool(setup.run.video and setup.task.can_render)


def _eval_blocks(agent) -> int:
    """Blocks of ``eval_episodes`` eval envs: one per evaluated policy when they share one
    rollout. Guided observability evaluates π⁻ with the privileged keys dropped, which a
    per-env policy mask cannot express, so there each policy keeps a rollout of its own."""
    return 2 if agent.has_explore_policy and not getattr(agent, "guided", False) else 1


def _evaluate_one(setup: Setup, agent_state, key, env_step):
    """Both policies in one rollout where they can share it (see ``_eval_blocks``): π⁻ on the
    first ``eval_episodes`` envs, π⁺ on the rest. The env step and the agent are then traced
    and compiled once, not once per policy: for the hand that halves the evaluation's share of
    the time to the first chunk."""
    policies, episodes = eval_policies(setup), setup.run.eval_episodes
    record = should_record(setup)
    if _eval_blocks(setup.agent) == 2:
        use_explore = jnp.arange(2 * episodes) >= episodes
        result, frames = _eval_rollout(setup, agent_state, key, env_step, use_explore, record)
        split = {"target": slice(0, episodes), "explore": slice(episodes, None)}
        return {policy: {k: v[split[policy]] for k, v in result.items()}
                for policy in policies}, frames
    results, frames = {}, None
    for index, policy in enumerate(policies):
        agent_policy = "eval" if policy == "target" else "explore"
        record_this = record and policy == "target"
        results[policy], recorded = _eval_rollout(setup, agent_state, jax.random.fold_in(
            key, index), env_step, agent_policy, record_this)
        if record_this:
            frames = recorded
    return results, frames


def make_evaluate(setup: Setup):
    """jit(over seeds, `_over_seeds`): ``evaluate(agent_states, keys, env_step) -> (results, frames)``;
    ``results[policy][k]``: (seeds, eval_episodes); ``frames``: env 0's states and a visibility
    mask (until its first episode ends) when videos are recorded, else None."""
    evaluate = _over_seeds(functools.partial(_evaluate_one, setup), in_axes=(0, 0, None))
    if setup.mesh is None:
        return jax.jit(evaluate)
    return jax.jit(evaluate, out_shardings=seeds_sharding(setup), in_shardings=(
        state_sharding(setup).agent, seeds_sharding(setup), _replicated(setup)))


def eval_keys(seeds, env_step: int) -> jax.Array:
    """Evaluation keys derived from the seed and the step, so evaluation never consumes the
    training rng (a resumed run trains bit-identically whether or not it evaluated)."""
    return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, 0x5EED), env_step))(
        seed_keys(seeds))


RENDER_BATCH = 16  # frames rendered per call: bounds the renderer's memory for long episodes


def make_render(setup: Setup):
    """jit(vmap) of ``task.render`` over a fixed batch of ``RENDER_BATCH`` env states."""
    return jax.jit(jax.vmap(setup.task.render))


def render_frames(render, states, visible) -> np.ndarray:
    """uint8 (T', H, W, 3): the frames of ``states`` (leading time axis) where ``visible``."""
    index = np.flatnonzero(np.asarray(visible))
    frames = []
    for begin in range(0, len(index), RENDER_BATCH):
        chosen = index[begin:begin + RENDER_BATCH]
        padded = np.pad(chosen, (0, RENDER_BATCH - len(chosen)), mode="edge")
        batch = jax.tree.map(lambda x: x[padded], states)
        frames.append(np.asarray(render(batch))[:len(chosen)])
    return np.concatenate(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)


# --------------------------------------------------------------------------------------------
# Device memory
# --------------------------------------------------------------------------------------------


def _shard_shape(x) -> tuple[int, ...]:
    sharding = getattr(x, "sharding", None)
    return tuple(x.shape) if sharding is None else tuple(sharding.shard_shape(x.shape))


def tree_bytes(tree) -> int:
    """Bytes of ``tree`` on one device: a sharded leaf counts its shard only."""
    return int(sum(math.prod(_shard_shape(x)) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(tree)))


def memory_plan(abstract_state: RunState, compiled_chunk=None) -> dict:
    """Bytes per device of the run state (abstract or allocated; replay and agent separately)
    and of the chunk's temporaries."""
    replay = getattr(abstract_state, "replay", None)  # families without a replay count 0
    plan = {"replay": tree_bytes(replay), "agent": tree_bytes(abstract_state.agent),
            "state": tree_bytes(abstract_state), "temp": 0}
    if compiled_chunk is not None:
        analysis = compiled_chunk.memory_analysis()
        plan["temp"] = int(getattr(analysis, "temp_size_in_bytes", 0) or 0)
    plan["total"] = plan["state"] + plan["temp"]
    return plan


def device_memory_limit(device=None) -> int | None:
    """Bytes the device may allocate, or None where the backend does not say (CPU)."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        return None
    return int(stats["bytes_limit"]) if stats and "bytes_limit" in stats else None


def check_memory(plan: dict, limit: int | None, fraction: float = 0.9) -> None:
    """Raise MemoryError naming the bytes needed if the planned run does not fit."""
    if limit is None:
        return
    if plan["total"] > fraction * limit:
        rest = plan["state"] - plan["replay"] - plan["agent"]
        raise MemoryError(
            f"the run needs {plan['total']:,} bytes of memory per device (replay "
            f"{plan['replay']:,}, agent {plan['agent']:,}, rest of the state {rest:,}, chunk "
            f"temporaries {plan['temp']:,}) but the device allows {limit:,} bytes (x {fraction} "
            f"usable); lower --run.replay_size, --seeds, the model size or --run.num_envs, or "
            f"spread the seeds over more --devices")


# --------------------------------------------------------------------------------------------
# Host loop
# --------------------------------------------------------------------------------------------


class Compiled:
    """The run's programs, each compiling in its own thread: reading ``prefill``, ``chunk``,
    ``evaluate`` or ``init`` waits for that program only. A new run thus initialises, evaluates
    and prefills while the chunk, the longest compile, is still compiling, and those steps are
    off the path to the first chunk. ``seconds`` waits for every program (``wall``: the time
    from the first lowering to the last compile's end)."""

    def __init__(self, futures: dict, seconds: dict, ended: dict, render, start: float):
        self._futures, self._seconds, self._ended = futures, seconds, ended
        self.render, self._start = render, start

    def _result(self, name: str):
        return self._futures[name].result() if name in self._futures else None

    prefill = property(lambda self: self._result("prefill"))
    chunk = property(lambda self: self._result("chunk"))
    evaluate = property(lambda self: self._result("evaluate"))
    init = property(lambda self: self._result("init"))  # None when the run resumes

    @property
    def seconds(self) -> dict:
        for future in self._futures.values():
            future.result()
        return {**self._seconds, "wall": max(self._ended.values()) - self._start}


def _silent(message: str) -> None:
    del message


def run_lowerings(setup: Setup, abstract_state: RunState, fresh: bool = False) -> dict:
    """"chunk", then "init" (only with ``fresh``), "evaluate", "prefill" (where the family has
    one) -> a function lowering
    that program at the run state's abstract shapes: the longest compile first, then in the
    order a new run uses them (what ``compile_run`` compiles; ``benchmarks.compile_parts``
    times them)."""
    iters = jax.ShapeDtypeStruct((), jnp.int32)
    keys = jax.ShapeDtypeStruct((len(setup.run.seeds), 2), jnp.uint32)
    step = jax.ShapeDtypeStruct((), jnp.int32)
    lowerings = {"chunk": lambda: make_train_chunk(setup).lower(abstract_state, iters)}
    if fresh:
        lowerings["init"] = lambda: _jitted_init(setup).lower(keys)
    lowerings["evaluate"] = lambda: make_evaluate(setup).lower(abstract_state.agent, keys, step)
    if setup.programs.prefill_one is not None:
        lowerings["prefill"] = lambda: make_prefill(setup).lower(abstract_state)
    return lowerings


def compile_run(setup: Setup, abstract_state: RunState, report=_silent,
                fresh: bool = False) -> Compiled:
    """Start compiling chunk, evaluation and prefill ahead of time (timed separately from
    training), and with ``fresh`` the initialiser of a new run state too (``Compiled.init``).

    Tracing needs the interpreter, so the programs are lowered here one after another, the
    chunk first; XLA compiles without holding it, so each compile starts in its own thread as
    soon as its lowering ends, and this returns once the last lowering has ended, the compiles
    still running (see ``Compiled``). The time to the first chunk is then about the chunk's
    lowering plus its compile (the longest of them by far), not the sum of every lowering, the
    longest compile, and the initialiser, the first
    evaluation and the prefill run one after another. ``seconds`` holds each lowering's and
    compile's own duration (the compiles overlap). ``report(message)`` hears of each phase as it
    ends, from the compiling thread, so a run stopped during a long compile still says where
    its time went."""
    start = time.perf_counter()
    seconds, ended, futures = {}, {}, {}
    lowerings = run_lowerings(setup, abstract_state, fresh)
    # the threads end with their compiles; shutdown(wait=False) below only stops new work
    pool = concurrent.futures.ThreadPoolExecutor(len(lowerings), "compile")

    def compile_one(name, lowered):
        began = time.perf_counter()
        compiled = lowered.compile()
        ended[name] = time.perf_counter()
        seconds[name] = ended[name] - began
        report(f"compiled {name} in {seconds[name]:.1f} s "
               f"({ended[name] - start:.1f} s since lowering began)")
        return compiled

    for name, lower in lowerings.items():
        began = time.perf_counter()
        lowered = lower()
        seconds[f"lower_{name}"] = time.perf_counter() - began
        report(f"lowered {name} in {seconds[f'lower_{name}']:.1f} s")
        futures[name] = pool.submit(compile_one, name, lowered)
    pool.shutdown(wait=False)
    render = make_render(setup) if should_record(setup) else None
    return Compiled(futures, seconds, ended, render, start)


def host_counters(state: RunState) -> dict:
    """Counters of every seed as numpy arrays (one small device-to-host copy)."""
    return {k: np.asarray(v) for k, v in distributed.to_host(state.counters).items()}


def chunk_records(outputs: dict, counters: dict) -> list[dict]:
    """Per-seed flat records: update-metric means, training-episode means per policy (only
    where episodes ended in the chunk) and the cumulative counters."""
    outputs = distributed.to_host(outputs)
    records = []
    for seed_index in range(len(next(iter(counters.values())))):
        record = {}
        for key, value in outputs.items():
            if not key.startswith("collect/"):
                record[key] = float(value[seed_index])
        for policy in POLICIES:
            episodes = float(outputs[f"collect/{policy}/episodes"][seed_index])
            record[f"train/{policy}/episodes"] = episodes
            for stat in ("return", "score", "length"):
                if episodes > 0:
                    total = float(outputs[f"collect/{policy}/{stat}_sum"][seed_index])
                    record[f"train/{policy}/{stat}"] = total / episodes
        record.update({f"counters/{k}": int(v[seed_index]) for k, v in counters.items()})
        records.append(record)
    return records


def check_nonfinite(counters: dict, run: RunConfig, logger, previous_total=None) -> None:
    """Report new non-finite updates (since ``previous_total`` per seed); stop with an error
    after ``run.max_nonfinite_streak`` in a row (0: never stop)."""
    total = counters["nonfinite"]
    previous = np.zeros_like(total) if previous_total is None else np.asarray(previous_total)
    if np.any(total > previous):
        logger.print(f"warning: non-finite updates so far per seed: {total.tolist()} (the agent "
                     f"kept its previous parameters for those updates)")
    streak = counters["nonfinite_max_streak"]
    limit = run.max_nonfinite_streak
    if limit > 0 and streak.max() >= limit:
        bad = [s for s, n in zip(run.seeds, streak) if n >= limit]
        raise FloatingPointError(
            f"seed(s) {bad}: {int(streak.max())} consecutive non-finite updates (limit "
            f"run.max_nonfinite_streak={limit}) at env step {int(counters['env_steps'][0])}; "
            f"stopping. Resume from the last checkpoint with a lower learning rate or float32 "
            f"precision, or set --run.max_nonfinite_streak=0 to never stop.")


def evaluation_line(step: int, scores: dict) -> str:
    """``eval at step 3,000 (15 episodes x 4 seeds): target score 0.400 ± 0.050 (s.e. over
    seeds)``; ``scores[policy]``: (seeds, episodes) per-episode scores."""
    seeds, episodes = next(iter(scores.values())).shape
    parts = []
    for policy, values in scores.items():
        per_seed = values.mean(axis=1)
        spread = f" ± {standard_error(per_seed):.3f}" if seeds > 1 else ""
        parts.append(f"{policy} score {per_seed.mean():.3f}{spread}")
    over = f"{episodes} episodes x {seeds} seeds" if seeds > 1 else f"{episodes} episodes"
    note = " (± s.e. over seeds)" if seeds > 1 else ""
    return f"eval at step {step:,} ({over}): " + ", ".join(parts) + note


def run_evaluation(setup: Setup, compiled: Compiled, state: RunState, logger) -> dict:
    """Evaluate every seed, write scores.jsonl (and a video of seed 0); returns the results."""
    step = int(host_counters(state)["env_steps"][0])
    keys = np.asarray(eval_keys(setup.run.seeds, step))  # host values: placed by evaluate
    results, frames = compiled.evaluate(state.agent, keys, np.int32(step))
    results = distributed.to_host(results)
    for policy, values in results.items():
        per_seed = [{k: v[i] for k, v in values.items()} for i in range(len(setup.run.seeds))]
        logger.write_scores(step, policy, per_seed)
    logger.print(evaluation_line(step, {p: np.asarray(v["score"]) for p, v in results.items()}))
    if frames is not None:
        states, visible = frames
        first_seed, first_visible = distributed.addressable(
            jax.tree.map(lambda x: x[0], (states, visible)))
        rgb = render_frames(compiled.render, first_seed, first_visible)
        if len(rgb):
            logger.write_video("eval_target", step, rgb, setup.run.video_fps)
    return results


def _restore_or_init(setup: Setup, checkpointer, abstract_state, logger,
                     init=None) -> RunState:
    """The newest readable checkpoint with the logs cut back to its step, or a new run state
    with the logs of any earlier attempt removed (a run killed before its first checkpoint
    starts over: nothing it logged may stay)."""
    if checkpointer.latest_step() is None:
        logger.start_over()
        return init_run_state(setup, init=init)
    step, state = checkpointer.restore_latest(abstract_state, logger.print)
    logger.print(f"resumed from the checkpoint at env step {step:,}")
    logger.truncate_after(step)
    return state


def _prepare(setup: Setup, checkpointer, logger) -> tuple[Compiled, RunState]:
    """Start compiling, check that the run state fits the device, then restore the newest
    checkpoint or initialise (both while the chunk still compiles)."""
    abstract = abstract_run_state(setup)
    fresh = checkpointer.latest_step() is None  # a resumed run needs no initialiser
    compiled = compile_run(setup, abstract, report=logger.print, fresh=fresh)
    # the state alone, before it is allocated; the chunk's temporaries once it has compiled
    check_memory(memory_plan(abstract), device_memory_limit(), setup.run.memory_fraction)
    return compiled, _restore_or_init(setup, checkpointer, abstract, logger, compiled.init)


def _await_compiled(setup: Setup, compiled: Compiled, state: RunState, logger) -> None:
    """Wait for every program, log their times, check the chunk's memory plan."""
    logger.print("compile seconds (time to first chunk): " + ", ".join(
        f"{k} {v:.1f}" for k, v in compiled.seconds.items()))
    plan = memory_plan(state, compiled.chunk)
    check_memory(plan, device_memory_limit(), setup.run.memory_fraction)
    logger.print(f"device memory plan: state {plan['state']:,} B (replay {plan['replay']:,} B), "
                 f"chunk temporaries {plan['temp']:,} B; {setup.schedule}")


def iterations_until(setup: Setup, step: int, target: int) -> int:
    """Iterations (each K batched env steps) needed to reach ``target`` env steps."""
    per_iter = setup.schedule.steps_per_iter * setup.schedule.num_envs
    return max(1, -(-(target - step) // per_iter))


def _train_chunk(setup: Setup, compiled: Compiled, state: RunState, num_iters: int,
                 logger) -> tuple[RunState, dict]:
    """One chunk of ``num_iters`` iterations, then its metrics and a progress line. The rates
    time the chunk alone: the executable is fetched and the input state is ready before the
    clock starts, so neither a compile nor earlier device work is counted."""
    schedule = setup.schedule
    chunk = compiled.chunk
    before = host_counters(state)["nonfinite"]   # also waits for the state to be computed
    start = time.perf_counter()
    state, outputs = chunk(state, np.int32(num_iters))
    counters = host_counters(state)  # waits for the chunk
    seconds = time.perf_counter() - start
    step = int(counters["env_steps"][0])
    env_rate = num_iters * schedule.steps_per_iter * schedule.num_envs / seconds
    update_rate = num_iters * schedule.updates_per_iter / seconds
    rates = {"perf/env_steps_per_s": env_rate, "perf/updates_per_s": update_rate}
    logger.write_metrics(step, [{**r, **rates} for r in chunk_records(outputs, counters)])
    logger.print(progress_line(step, setup.run.steps, int(counters["updates"][0]), env_rate,
                               update_rate, len(setup.run.seeds),
                               {"nonfinite": int(counters["nonfinite"].sum())}))
    check_nonfinite(counters, setup.run, logger, before)
    return state, counters


def process_logdir(logdir: pathlib.Path) -> pathlib.Path:
    """Where this process logs: the logdir for process 0, ``logdir/process_<i>`` for the other
    processes of a multi-host run (they compute the same records; only one copy is the run's)."""
    if distributed.is_main_process():
        return logdir
    return logdir / f"process_{jax.process_index()}"


# --------------------------------------------------------------------------------------------
# Stopping on a signal, and the checkpoint cadence
# --------------------------------------------------------------------------------------------

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunStopped(Exception):
    """Training stopped on a signal after checkpointing; ``exit_code`` is 128 + the signal."""

    def __init__(self, signum: int, step: int, logdir: pathlib.Path):
        name = signal.Signals(signum).name
        super().__init__(f"stopped by {name} at env step {step:,} with a checkpoint there; "
                         f"rerun the same command (logdir {logdir}) to resume")
        self.signum, self.step, self.exit_code = signum, step, 128 + signum


class StopRequest:
    """Remembers the first SIGINT or SIGTERM so that the host loop stops at a chunk boundary: a
    chunk is one device program and cannot be cut short, and the run state it returns is what
    the checkpoint needs. A second signal exits at once, saving nothing more."""

    def __init__(self, stream=None, exit_now: Callable[[int], None] = os._exit):
        self.signum: int | None = None
        self._stream, self._exit_now = stream, exit_now

    def __call__(self, signum: int, frame=None) -> None:
        del frame
        stream = self._stream or sys.stderr
        name = signal.Signals(signum).name
        if self.signum is not None:
            print(f"{name} again: exiting now, without a checkpoint", file=stream, flush=True)
            self._exit_now(128 + signum)
            return
        self.signum = signum
        print(f"{name} received: stopping after the chunk in flight, with a checkpoint "
              f"(send it again to exit at once)", file=stream, flush=True)

    @property
    def requested(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def handle_stop_signals(request: StopRequest):
    """Route SIGINT and SIGTERM to ``request`` while training. Python delivers signals to the
    main thread only; called from another thread this leaves the handlers as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {signum: signal.signal(signum, request) for signum in STOP_SIGNALS}
    try:
        yield request
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def checkpoint_due(run: RunConfig, step: int, saved_step: int | None, saved_at: float,
                   now: float) -> bool:
    """Whether to checkpoint at ``step``: first right after the run's first chunk, then by
    time (``save_every`` seconds) or by env steps (``save_every_steps``), whichever comes."""
    if saved_step is None:
        return True
    if step <= saved_step:
        return False
    by_time = run.save_every > 0 and now - saved_at >= run.save_every
    by_steps = (run.save_every_steps > 0
                and step // run.save_every_steps > saved_step // run.save_every_steps)
    return by_time or by_steps


def train(setup: Setup, logdir, logger=None,
          after_evaluation: Callable[[RunState, int], None] | None = None,
          stop: StopRequest | None = None) -> RunState | None:
    """Run (or resume) training until ``run.steps`` env steps; returns the final run state
    (None when the logdir already holds a complete run: nothing is compiled then).

    ``after_evaluation(state, env_step)``, where given, runs right after every evaluation (the
    initial and the final one included), before training goes on: analyses at the evaluation
    points (experiments/td_lambda.py). The state is donated to the next chunk once it returns.

    Rerunning with the same logdir resumes from the newest checkpoint in ``logdir/checkpoints``.
    Chunks end early where they would pass an evaluation point or the budget, so evaluations
    fall on multiples of ``eval_every`` (to within K batched env steps) and the budget is
    overshot by less than K * num_envs env steps.

    SIGINT and SIGTERM end the run at the next chunk boundary (``stop``: the ``StopRequest``
    that hears of them; by default one installed for this call): it checkpoints there, closes
    its logs and raises :class:`RunStopped`.
    """
    run = setup.run
    logdir = pathlib.Path(logdir)
    checkpointer = Checkpointer(logdir / "checkpoints")
    latest = checkpointer.latest_step()
    if latest is not None and latest >= run.steps:
        (logger or Logger(process_logdir(logdir), run.seeds, tensorboard=False)).print(
            f"the run in {logdir} is already complete ({latest:,} env steps)")
        checkpointer.close()
        return None
    own_logger, logger = logger is None, logger or Logger(process_logdir(logdir), run.seeds)
    request = stop or StopRequest(logger.stream)
    try:
        with handle_stop_signals(request):
            return _train_until(setup, logdir, checkpointer, logger, after_evaluation, request)
    finally:
        logger.flush()
        if own_logger:
            logger.close()
        checkpointer.close()


def _train_until(setup: Setup, logdir: pathlib.Path, checkpointer, logger, after_evaluation,
                 request: StopRequest) -> RunState:
    """``train``'s body: compile, restore or initialise, then chunks until the budget."""
    run = setup.run
    compiled, state = _prepare(setup, checkpointer, logger)
    saved_step, saved_at = checkpointer.latest_step(), time.monotonic()

    def evaluate(state: RunState, step: int) -> None:
        run_evaluation(setup, compiled, state, logger)
        if after_evaluation is not None:
            after_evaluation(state, step)

    counters = host_counters(state)
    step = evaluated_at = int(counters["env_steps"][0])
    if step == 0 and run.eval_initial:
        evaluate(state, step)
    if compiled.prefill is not None and counters["prefill_steps"][0] == 0:
        state = compiled.prefill(state)
        step = int(host_counters(state)["env_steps"][0])
    _await_compiled(setup, compiled, state, logger)
    next_eval = (step // run.eval_every + 1) * run.eval_every
    while step < run.steps:
        if request.requested:
            if saved_step != step:
                checkpointer.save(step, state)
            stopped = RunStopped(request.signum, step, logdir)
            logger.print(str(stopped))
            raise stopped
        num_iters = min(setup.schedule.iters_per_chunk, iterations_until(setup, step, next_eval),
                        iterations_until(setup, step, run.steps))
        state, counters = _train_chunk(setup, compiled, state, num_iters, logger)
        step = int(counters["env_steps"][0])
        if step >= next_eval:
            evaluate(state, step)
            evaluated_at, next_eval = step, (step // run.eval_every + 1) * run.eval_every
        if step < run.steps and checkpoint_due(run, step, saved_step, saved_at,
                                               time.monotonic()):
            checkpointer.save(step, state)
            saved_step, saved_at = step, time.monotonic()
    if evaluated_at != step:
        evaluate(state, step)
    if checkpointer.latest_step() != step:
        checkpointer.save(step, state)
    return state

