"""The reference architecture for comparison, measured in the same run on the same card.

    python -m benchmarks.host_loop --env=blind_cube --method=scaffolder --size=large \
        --train_ratio=16 --num_envs=4 --seconds=60 [--fused] [--configs=debug] \
        [--out benchmarks/results] [--<group>.<field>=V ...]

"Host" is how Dreamer-style agents are usually run: a Python loop steps the envs one batch at a
time (one jitted batched ``env.step`` and one jitted ``agent.act`` per env step, the actions
pulled to the host and handed back), the replay lives in host NumPy (a ring buffer of arrays per
env, uniform windows drawn with NumPy, ``is_first[:, 0] = True``) and every update gets its batch
copied to the device. Updates are the SAME jitted ``Agent.update`` as the fused loop, on the same
schedule (``loop.make_schedule``: every K batched env steps, U updates), so the only difference
from ``make_train_chunk`` is where the loop, the replay and the data live.

The experiment is built through ``experiments.experiment.parse_args`` (with ``--run.train_ratio=`` and
``--run.num_envs=`` overrides and any further dotted override given here), so model and env are
exactly what the fused training run would use; one seed.

Measurement: a random prefill (as the fused loop's, untimed), then ``--warmup_iters`` full
iterations (compiles act, env step and update; ``compile_s`` is the time of the calls that
compiled), then whole iterations until ``--seconds`` of wall time have passed. The measured phase
must not compile anything (checked). ``--fused`` then measures the fused chunk in the same
process with the same setup: AOT compile (``compile_s``), one untimed chunk, then chunks until
``--seconds`` have passed (one host sync per chunk, as in training). Its record carries
``fused_over_host`` = fused env steps/s over host env steps/s.

The host record also carries ``collect_frac`` and ``learn_frac``: the shares of the timed wall
time spent collecting (K acts and env steps with their transfers) and learning (NumPy sampling,
the copy to the device and U updates, waited for at the end of each iteration).

Records (one JSON line each) go to ``<out>/<date>-<card>.jsonl`` (benchmarks.common). The host
record is written before the fused run starts; ``peak_mem_gb`` is the process's device peak so
far, so the fused record's peak covers both phases (the fused one is the larger).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import numpy as np

from benchmarks import common
from experiments import experiment as experiment_lib
from scaffolder_jax.dreamer import replay as replay_lib
from scaffolder_jax.runtime.chunk import full_chunk, host_counters, make_prefill, make_train_chunk
from scaffolder_jax.runtime.config import Setup
from scaffolder_jax.runtime.seeds import init_run_state

TABLE_COLUMNS = ["arch", "env", "method", "size", "train_ratio", "num_envs", "env_steps_per_s",
                 "updates_per_s", "compile_s", "peak_mem_gb", "fused_over_host"]


# --------------------------------------------------------------------------------------------
# Replay in host NumPy
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class HostReplay:
    """Per env a ring buffer of steps: every leaf is a NumPy array (num_envs, capacity, ...)."""

    steps: dict
    cursor: int = 0      # the slot the next insert writes (all envs insert together)
    filled: int = 0      # written slots per env


def host_replay(obs_spec, action_spec, num_envs: int, capacity: int) -> HostReplay:
    """An empty replay storing the same keys and dtypes as ``replay_lib`` (np.zeros is lazy, so
    untouched capacity costs no host memory)."""
    spec = replay_lib.step_spec(obs_spec, action_spec)
    return HostReplay(jax.tree.map(
        lambda s: np.zeros((num_envs, capacity) + tuple(s.shape), s.dtype), spec))


def host_insert(replay: HostReplay, step: dict) -> None:
    """Write one step of every env (leaves (num_envs, ...)) at the cursor; FIFO once full."""
    def write(buffer, value):
        buffer[:, replay.cursor] = value

    jax.tree.map(write, replay.steps, step)
    capacity = jax.tree.leaves(replay.steps)[0].shape[1]
    replay.cursor = (replay.cursor + 1) % capacity
    replay.filled = min(replay.filled + 1, capacity)


def host_sample(replay: HostReplay, rng: np.random.Generator, batch_size: int,
                length: int) -> dict:
    """``batch_size`` uniform windows of ``length`` steps (uniform env, uniform valid start:
    the same distribution as ``replay_lib.sample``), leaves (B, T, ...)."""
    num_envs, capacity = jax.tree.leaves(replay.steps)[0].shape[:2]
    if replay.filled < length:
        raise ValueError(f"the host replay holds {replay.filled} steps per env, fewer than one "
                         f"window of {length}")
    env = rng.integers(0, num_envs, batch_size)
    offset = rng.integers(0, replay.filled - length + 1, batch_size)
    oldest = (replay.cursor - replay.filled) % capacity
    time_index = (oldest + offset[:, None] + np.arange(length)[None, :]) % capacity
    batch = jax.tree.map(lambda buffer: buffer[env[:, None], time_index], replay.steps)
    batch["is_first"][:, 0] = True
    return batch


# --------------------------------------------------------------------------------------------
# The host-driven loop
# --------------------------------------------------------------------------------------------


class CompileTimer:
    """Wraps a jitted function; adds the wall time of every call that compiled to ``seconds``."""

    def __init__(self, jitted):
        self.jitted, self.seconds = jitted, 0.0

    def cache_size(self) -> int:
        return self.jitted._cache_size()

    def __call__(self, *args):
        before, start = self.cache_size(), time.perf_counter()
        out = self.jitted(*args)
        if self.cache_size() > before:
            self.seconds += time.perf_counter() - start
        return out


def _host_functions(setup: Setup) -> dict:
    agent, env = setup.agent, setup.train_env
    num_envs = setup.schedule.num_envs

    def act(agent_state, carry, obs, is_first, key, use_explore, env_step):
        key, act_key = jax.random.split(key)
        carry, action = agent.act(agent_state, carry, obs, is_first, act_key, use_explore,
                                  env_step)
        return carry, action, key

    def random_action(key):
        key, sample_key = jax.random.split(key)
        return env.action_spec.sample(sample_key, (num_envs,)), key

    return {"act": CompileTimer(jax.jit(act)),
            "env_step": CompileTimer(jax.jit(env.step)),
            "random_action": CompileTimer(jax.jit(random_action)),
            "update": CompileTimer(jax.jit(agent.update, donate_argnums=0))}


@dataclasses.dataclass
class HostLoop:
    setup: Setup
    fns: dict
    agent_state: object
    env_state: object
    carry: object
    explore: np.ndarray         # (num_envs,) bool: pi+ drives this env's current episode
    replay: HostReplay
    key: jax.Array              # device rng for acting / random actions
    update_key: jax.Array
    rng: np.random.Generator    # host rng for replay sampling
    env_steps: int = 0
    updates: int = 0


def init_host_loop(setup: Setup, seed: int = 0) -> HostLoop:
    agent_key, env_key, key, update_key = jax.random.split(jax.random.PRNGKey(seed), 4)
    num_envs, explores = setup.schedule.num_envs, setup.agent.has_explore_policy
    return HostLoop(
        setup=setup, fns=_host_functions(setup),
        agent_state=jax.jit(setup.agent.init)(agent_key),
        env_state=jax.jit(setup.train_env.reset)(env_key),
        carry=jax.jit(setup.agent.initial_carry, static_argnums=0)(num_envs),
        explore=(np.arange(num_envs) % 2 == 0) & explores,
        replay=host_replay(setup.task.obs_spec, setup.task.action_spec, num_envs,
                           setup.schedule.capacity),
        key=key, update_key=update_key, rng=np.random.default_rng(seed))


def _pull_transition(setup: Setup, env_state) -> dict:
    """o_t, r_t and the flags of every env, copied to the host in one transfer."""
    host = jax.device_get({"obs": replay_lib.select_stored(setup.task.obs_spec, env_state.obs),
                           "reward": env_state.reward, "is_first": env_state.is_first,
                           "is_terminal": env_state.terminated,
                           "truncated": env_state.truncated})
    host["is_last"] = host["is_terminal"] | host.pop("truncated")
    return host


def collect_step(h: HostLoop, random: bool = False) -> None:
    """One batched env step driven from Python: act (or a random action) on the device, the
    action to the host, the transition into the host replay, the action back to the env."""
    setup, fns = h.setup, h.fns
    transition = _pull_transition(setup, h.env_state)
    if random:
        action, h.key = fns["random_action"](h.key)
        use_explore = None
    else:
        forced = setup.agent.has_explore_policy and h.env_steps < setup.run.expl_until
        use_explore = h.explore | forced
        h.carry, action, h.key = fns["act"](h.agent_state, h.carry, h.env_state.obs,
                                            h.env_state.is_first, h.key, use_explore,
                                            np.int32(h.env_steps))
    action = np.asarray(action)                               # pulled to the host
    is_last = transition["is_last"]
    transition["action"] = np.where(is_last[:, None], 0.0, action).astype(np.float32)
    host_insert(h.replay, transition)
    h.env_state = fns["env_step"](h.env_state, transition["action"])  # copied back
    if use_explore is not None:  # the actor switches at each of this env's episode ends
        h.explore = np.where(is_last, ~h.explore, h.explore) & setup.agent.has_explore_policy
    h.env_steps += setup.schedule.num_envs


def learn_step(h: HostLoop) -> None:
    """One update: a NumPy batch from the host replay, copied to the device, ``agent.update``."""
    schedule = h.setup.schedule
    batch = host_sample(h.replay, h.rng, schedule.batch_size, schedule.batch_length)
    batch = jax.device_put(batch)
    h.update_key, key = jax.random.split(h.update_key)
    h.agent_state, _ = h.fns["update"](h.agent_state, batch, key, np.int32(h.env_steps))
    h.updates += 1


def iteration(h: HostLoop) -> tuple[float, float]:
    """K collection steps, then U updates (loop.make_schedule); returns the seconds of each
    phase (the learn phase waits for its last update)."""
    schedule = h.setup.schedule
    start = time.perf_counter()
    for _ in range(schedule.steps_per_iter):
        collect_step(h)
    middle = time.perf_counter()
    for _ in range(schedule.updates_per_iter):
        learn_step(h)
    jax.block_until_ready(h.agent_state)
    return middle - start, time.perf_counter() - middle


def measure_host(setup: Setup, seconds: float, warmup_iters: int) -> dict:
    """Prefill, warm up, then whole iterations for ``seconds``: rates, compile time, split."""
    h = init_host_loop(setup)
    for _ in range(setup.schedule.prefill_steps):
        collect_step(h, random=True)
    for _ in range(warmup_iters):
        iteration(h)
    compile_s = sum(fn.seconds for fn in h.fns.values())
    compiled = {name: fn.cache_size() for name, fn in h.fns.items()}
    steps0, updates0, collect_s, learn_s = h.env_steps, h.updates, 0.0, 0.0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds or h.updates == updates0:
        collect, learn = iteration(h)
        collect_s, learn_s = collect_s + collect, learn_s + learn
    elapsed = time.perf_counter() - start
    grown = [n for n, fn in h.fns.items() if fn.cache_size() != compiled[n]]
    if grown:
        raise RuntimeError(f"{grown} compiled again while being timed; the host numbers are "
                           f"not clean (raise --warmup_iters)")
    return {"env_steps_per_s": (h.env_steps - steps0) / elapsed,
            "updates_per_s": (h.updates - updates0) / elapsed, "compile_s": compile_s,
            "measured_s": elapsed, "collect_frac": collect_s / elapsed,
            "learn_frac": learn_s / elapsed}


# --------------------------------------------------------------------------------------------
# The fused chunk, same process, same setup
# --------------------------------------------------------------------------------------------


def measure_fused(setup: Setup, seconds: float) -> dict:
    """AOT-compile the chunk, run one untimed chunk, then full chunks for ``seconds``."""
    state = make_prefill(setup)(init_run_state(setup))
    iters = full_chunk(setup)
    start = time.perf_counter()
    chunk = make_train_chunk(setup).lower(state, iters).compile()
    compile_s = time.perf_counter() - start
    state, _ = chunk(state, iters)
    before = host_counters(state)
    start = time.perf_counter()
    chunks = 0
    while time.perf_counter() - start < seconds or chunks == 0:
        state, _ = chunk(state, iters)
        after = host_counters(state)  # the host sync each training chunk also makes
        chunks += 1
    elapsed = time.perf_counter() - start
    env_steps = int(after["env_steps"][0] - before["env_steps"][0])
    updates = int(after["updates"][0] - before["updates"][0])  # counts every update run
    return {"env_steps_per_s": env_steps / elapsed, "updates_per_s": updates / elapsed,
            "compile_s": compile_s, "measured_s": elapsed, "chunks": chunks}


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.host_loop",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--env", required=True, help="task id (experiments.run's --env)")
    parser.add_argument("--method", default="scaffolder", help="method preset")
    parser.add_argument("--size", help="model size (default: the task's)")
    parser.add_argument("--train_ratio", type=float, help="default: the task's")
    parser.add_argument("--num_envs", type=int, help="default: the task's")
    parser.add_argument("--configs", default="", help="config blocks, e.g. debug")
    parser.add_argument("--seconds", type=float, default=60.0, help="timed wall time per arch")
    parser.add_argument("--warmup_iters", type=int, default=2)
    parser.add_argument("--fused", action="store_true",
                        help="also time the fused chunk (make_train_chunk)")
    parser.add_argument("--out", default="benchmarks/results", help="results folder")
    return parser


def experiment_argv(args: argparse.Namespace, dotted: list[str]) -> list[str]:
    """The experiments.run command line that builds the same model and env."""
    argv = [f"--env={args.env}", f"--method={args.method}", f"--configs={args.configs}"]
    if args.size:
        argv.append(f"--size={args.size}")
    if args.train_ratio is not None:
        argv.append(f"--run.train_ratio={args.train_ratio}")
    if args.num_envs is not None:
        argv.append(f"--run.num_envs={args.num_envs}")
    return argv + dotted


def base_record(experiment, setup: Setup, command: str) -> dict:
    schedule = setup.schedule
    return {"date": common.utc_date(), "card": common.card_name(), "bench": "host_loop",
            "env": experiment.env, "method": experiment.method, "size": experiment.size,
            "train_ratio": float(setup.run.train_ratio), "seeds": 1,
            "num_envs": schedule.num_envs, "batch_size": schedule.batch_size,
            "batch_length": schedule.batch_length, "steps_per_iter": schedule.steps_per_iter,
            "updates_per_iter": schedule.updates_per_iter,
            "replayed_ratio": float(schedule.train_ratio),
            "precision": experiment.agent.precision, "tflops": None, "command": command,
            "git_sha": common.git_sha()}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = build_parser()
    args, dotted = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    if args.seconds <= 0 or args.warmup_iters < 1:
        parser.error(f"--seconds must be > 0 and --warmup_iters >= 1, got {args.seconds}, "
                     f"{args.warmup_iters}")
    experiment = experiment_lib.parse_args(experiment_argv(args, dotted))
    if len(experiment.run.seeds) != 1:
        parser.error(f"this benchmark times one seed; got run.seeds={experiment.run.seeds}")
    setup = experiment_lib.build(experiment)
    path = common.results_path(args.out)
    base = base_record(experiment, setup, common.command_line(argv, "benchmarks.host_loop"))
    host = {**base, "arch": "host", **measure_host(setup, args.seconds, args.warmup_iters),
            "peak_mem_gb": common.peak_memory_gb()}
    common.append_record(host, path)
    records = [host]
    if args.fused:
        fused = {**base, "arch": "fused", **measure_fused(setup, args.seconds),
                 "peak_mem_gb": common.peak_memory_gb()}
        fused["fused_over_host"] = fused["env_steps_per_s"] / host["env_steps_per_s"]
        common.append_record(fused, path)
        records.append(fused)
    print(common.markdown_table(records, TABLE_COLUMNS))
    print(f"records appended to {path}")
    return records


if __name__ == "__main__":
    main()
