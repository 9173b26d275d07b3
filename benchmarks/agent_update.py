"""Time one ``Agent.update`` and one ``Agent.act`` in isolation (no env, no replay).

    python -m benchmarks.agent_update --out DIR [--env=blind_pick] \
        [--method=scaffolder,dreamerv3] [--size=small] [--seeds=1] [--iters=20] \
        [--precision=bfloat16] [--agent.<field>=<value> ...]

Per configuration: ``compile_s`` (lowering + compilation of the jitted, vmapped update),
``update_ms`` (median wall time of one update over ``--iters`` calls, each ending in
``block_until_ready``, for all seeds together), ``updates_per_s`` per seed, ``act_ms`` (one
acting step for the task's env count), and the device's peak memory. The batch is random data of
the env's observation spec at B = 16, T = 64 (or the config's values). Records go to
``DIR/<date>-<card>.jsonl``; a markdown table is printed at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common, compile_parts
from envs_mjx import registry
from experiments.settings import (UsageError, agent_config, apply_dotted, has_task_settings,
                                  task_settings)
from scaffolder_jax.dreamer.agent import make_agent
from scaffolder_jax.dreamer.config import AgentConfig, resolve_unroll
from scaffolder_jax.runtime.device_turn import device_turn

COLUMNS = ["env", "method", "size", "seeds", "precision", "compile_s", "update_ms",
           "updates_per_s", "act_ms", "peak_mem_gb", "temp_bytes"]


def random_batch(obs_spec, action_spec, shape, rng):
    obs = {"target": {}, "privileged": {}}
    for stream, key, spec in obs_spec.items():
        if spec.kind == "image":
            obs[stream][key] = rng.integers(0, 256, shape + spec.shape).astype(np.uint8)
        else:
            obs[stream][key] = rng.normal(size=shape + spec.shape).astype(np.float32)
    action = rng.uniform(-1, 1, shape + (action_spec.size,)).astype(np.float32)
    flags = np.zeros(shape, bool)
    return jax.tree.map(jnp.asarray, {"obs": obs, "action": action, "is_first": flags,
                                      "is_last": flags, "is_terminal": flags,
                                      "reward": rng.normal(size=shape).astype(np.float32)})


def timed(fn, *args, iters: int):
    times = []
    out = None
    for _ in range(iters):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


@dataclasses.dataclass(frozen=True)
class _AgentTree:
    """The ``agent.`` group of experiments.run's config tree, for its dotted overrides."""
    agent: AgentConfig


def compiled_update(env_name, method, size, seeds, precision, overrides=()):
    """The jitted, vmapped ``Agent.update`` of one configuration, compiled for random replay
    data of the env's spec. ``overrides``: ``(dotted key, text)`` pairs as experiments.run
    takes them (``("agent.rssm.unroll", "4")``). Returns (env, config, agent, update, (states,
    batch, keys, env_steps), compile_s): ``update(*args)`` runs one update of every seed."""
    env = registry.make(env_name)
    config = agent_config(method, size, task=env_name if has_task_settings(env_name) else None)
    tree = apply_dotted(_AgentTree(config), "agent.precision", precision)
    for key, text in overrides:
        if not key.startswith("agent."):
            raise UsageError(f"override --{key}: only agent.* fields change an update")
        tree = apply_dotted(tree, key, text)
    config = tree.agent
    agent = make_agent(config, env.obs_spec, env.action_spec)
    rng = np.random.default_rng(0)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    states = jax.jit(jax.vmap(agent.init))(keys)
    batch = random_batch(env.obs_spec, env.action_spec,
                         (seeds, config.batch_size, config.batch_length), rng)
    update = jax.jit(jax.vmap(agent.update), donate_argnums=0)
    env_steps = jnp.zeros((seeds,), jnp.int32)
    start = time.perf_counter()
    update = update.lower(states, batch, keys, env_steps).compile()
    compile_s = time.perf_counter() - start
    return env, config, agent, update, (states, batch, keys, env_steps), compile_s


def measure(env_name, method, size, seeds, precision, iters, overrides=()):
    env, config, agent, update, (states, batch, keys, env_steps), compile_s = compiled_update(
        env_name, method, size, seeds, precision, overrides)
    rng = np.random.default_rng(1)
    temp_bytes = compile_parts.temp_bytes(update)

    def run(states):
        return update(states, batch, keys, env_steps)[0]

    def say(message):
        print(f"[agent_update] {message}", file=sys.stderr, flush=True)

    # benchmarks started together on one device (SCAFFOLDER_DEVICE_TURN) compile at once but
    # time one at a time
    with device_turn(say):
        times = []
        start = time.perf_counter()
        states = jax.block_until_ready(run(states))  # warm-up
        compile_s += time.perf_counter() - start
        for _ in range(iters):
            begin = time.perf_counter()
            states = jax.block_until_ready(run(states))
            times.append(time.perf_counter() - begin)
        update_s = statistics.median(times)

        num_envs = task_settings(env_name).num_envs if has_task_settings(env_name) else 4
        obs = random_batch(env.obs_spec, env.action_spec, (seeds, num_envs), rng)["obs"]
        carry = jax.vmap(lambda _: agent.initial_carry(num_envs))(keys)
        first = jnp.ones((seeds, num_envs), bool)
        policy = jnp.zeros((seeds, num_envs), bool)
        act = jax.jit(jax.vmap(agent.act))
        jax.block_until_ready(act(states, carry, obs, first, keys, policy))
        act_s, _ = timed(act, states, carry, obs, first, keys, policy, iters=iters)
        peak_mem_gb = common.peak_memory_gb()
    return {"env": env_name, "method": method, "size": config.size, "seeds": seeds,
            "precision": precision, "compile_s": compile_s, "update_ms": 1e3 * update_s,
            "updates_per_s": 1.0 / update_s, "act_ms": 1e3 * act_s, "act_envs": num_envs,
            "overrides": [f"--{key}={value}" for key, value in overrides],
            "unroll": [resolve_unroll(config.rssm.unroll), resolve_unroll(config.imag_unroll)],
            "peak_mem_gb": peak_mem_gb, "temp_bytes": temp_bytes,
            "batch": [config.batch_size,
                                                              config.batch_length],
            "imag_horizon": config.imag_horizon, "device": jax.devices()[0].device_kind,
            "date": common.utc_date(), "card": common.card_name(), "bench": "agent_update",
            "git_sha": common.git_sha(), "command": common.command_line(),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.agent_update",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for the JSONL records")
    parser.add_argument("--env", default="blind_pick")
    parser.add_argument("--method", default="scaffolder,dreamerv3", help="comma list")
    parser.add_argument("--size", default="", help="comma list (default: the task's size)")
    parser.add_argument("--seeds", default="1", help="comma list")
    parser.add_argument("--precision", default="bfloat16")
    parser.add_argument("--iters", type=int, default=20)
    args, extra = common.parse_with_dotted(parser, argv)
    overrides = [tuple(e[2:].split("=", 1)) for e in extra]
    records = []
    for method in args.method.split(","):
        for size in (args.size.split(",") if args.size else [None]):
            for seeds in (int(s) for s in args.seeds.split(",")):
                record = measure(args.env, method, size, seeds, args.precision, args.iters,
                                 overrides)
                common.append_record(record, common.results_path(args.out))
                records.append(record)
                print(common.markdown_table([record], COLUMNS), flush=True)
    print(common.markdown_table(records, COLUMNS))


if __name__ == "__main__":
    main()
