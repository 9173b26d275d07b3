"""Evaluation of the deployed policy (and of π⁺ where a family has one) as one jitted rollout
per seed, its keys, its log line, and the rendering of the videos.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.chunk import host_counters
from scaffolder_jax.runtime.config import RunState, Setup
from scaffolder_jax.runtime.logger import standard_error
from scaffolder_jax.runtime.seeds import (
    over_seeds,
    replicated,
    seed_keys,
    seeds_sharding,
    state_sharding,
)

if TYPE_CHECKING:
    from scaffolder_jax.runtime.compilation import Compiled


def eval_rollout(setup: Setup, agent_state, key: jax.Array, env_step: jax.Array,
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


def eval_blocks(agent) -> int:
    """Blocks of ``eval_episodes`` eval envs: one per evaluated policy when they share one
    rollout. Guided observability evaluates π⁻ with the privileged keys dropped, which a
    per-env policy mask cannot express, so there each policy keeps a rollout of its own."""
    return 2 if agent.has_explore_policy and not agent.guided else 1


def evaluate_one(setup: Setup, agent_state, key, env_step):
    """Both policies in one rollout where they can share it (see ``eval_blocks``): π⁻ on the
    first ``eval_episodes`` envs, π⁺ on the rest. The env step and the agent are then traced
    and compiled once, not once per policy: for the hand that halves the evaluation's share of
    the time to the first chunk."""
    policies, episodes = eval_policies(setup), setup.run.eval_episodes
    record = should_record(setup)
    if eval_blocks(setup.agent) == 2:
        use_explore = jnp.arange(2 * episodes) >= episodes
        result, frames = eval_rollout(setup, agent_state, key, env_step, use_explore, record)
        split = {"target": slice(0, episodes), "explore": slice(episodes, None)}
        return {policy: {k: v[split[policy]] for k, v in result.items()}
                for policy in policies}, frames
    results, frames = {}, None
    for index, policy in enumerate(policies):
        agent_policy = "eval" if policy == "target" else "explore"
        record_this = record and policy == "target"
        results[policy], recorded = eval_rollout(setup, agent_state, jax.random.fold_in(
            key, index), env_step, agent_policy, record_this)
        if record_this:
            frames = recorded
    return results, frames


def make_evaluate(setup: Setup):
    """jit(``over_seeds``): ``evaluate(agent_states, keys, env_step) -> (results, frames)``;
    ``results[policy][k]``: (seeds, eval_episodes); ``frames``: env 0's states and a visibility
    mask (until its first episode ends) when videos are recorded, else None."""
    evaluate = over_seeds(functools.partial(evaluate_one, setup), in_axes=(0, 0, None))
    if setup.mesh is None:
        return jax.jit(evaluate)
    return jax.jit(evaluate, out_shardings=seeds_sharding(setup), in_shardings=(
        state_sharding(setup).agent, seeds_sharding(setup), replicated(setup)))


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
