"""Throughput of the fused training chunk: env steps/s, updates/s, compile time, memory, TFLOP/s.

    python -m benchmarks.throughput --env=blind_cube --method=scaffolder --size=large \
        --train_ratio=16 --seeds=1 --num_envs=4 [--chunks=3] [--configs=...] [--run.x=... ...]

What is measured, per configuration:
- ``compile_s``: wall time from nothing to the end of the first chunk (compilation of every
  program, initialisation and prefill, which run while the chunk compiles, and the first chunk
  itself): the user's time to first step.
- ``env_steps_per_s`` / ``updates_per_s``: over ``--chunks`` further chunks after that, each
  ending in ``block_until_ready``; aggregates over all seeds (per seed: divide by ``seeds``).
- ``compile_cache_dir``, ``compile_cache_requests``, ``compile_cache_hits``: JAX's persistent
  compilation cache (set with ``JAX_COMPILATION_CACHE_DIR``; none by default) and how many of
  the measurement's compiles consulted it and were answered from it. A warm cache makes
  ``compile_s`` the time to first step of a repeated or resumed run, which skips compiling.
- ``peak_mem_gb``: the device allocator's peak (``memory_stats``), where the backend has one.
- ``tflops``: achieved matmul TFLOP/s. The FLOPs of one training iteration (K batched env steps
  and U updates, for all seeds) are counted analytically from the chunk's jaxpr by
  ``benchmarks.flops``: 2·M·N·K per matrix product and 2·outputs·kernel per convolution,
  forward and backward, with scan bodies multiplied by their lengths; elementwise work is not
  counted. ``update_gflop`` is the same count for one ``Agent.update`` alone.

One JSON record per configuration goes to ``benchmarks/results/<date>-<card>.jsonl``; a markdown
table of this invocation's records is printed at the end. Several configurations can be given
at once with comma lists (``--method=scaffolder,dreamerv3 --seeds=1,8``) so that they are
measured in the same process on the same card.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

import jax
import numpy as np

from benchmarks import common
from benchmarks.flops import count_flops

COLUMNS = ["env", "method", "size", "train_ratio", "seeds", "num_envs", "env_steps_per_s",
           "updates_per_s", "compile_s", "peak_mem_gb", "tflops", "update_gflop"]


def parse(argv):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.throughput",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True)
    parser.add_argument("--method", default="scaffolder", help="comma list")
    parser.add_argument("--size", default=None, help="comma list (default: the task's)")
    parser.add_argument("--train_ratio", default=None, help="comma list (default: the task's)")
    parser.add_argument("--seeds", default="1", help="comma list of seed counts")
    parser.add_argument("--num_envs", default=None, help="comma list (default: the task's)")
    parser.add_argument("--chunks", type=int, default=3, help="timed chunks after the first")
    parser.add_argument("--chunk_steps", type=int, default=None,
                        help="env steps per chunk (default: the run config's)")
    parser.add_argument("--configs", default="")
    parser.add_argument("--out", default="benchmarks/results")
    args, extra = common.parse_with_dotted(parser, argv)
    return args, extra


def _split(text):
    return [None] if text is None else [t.strip() for t in str(text).split(",") if t.strip()]


def experiment_argv(args, method, size, ratio, seeds, num_envs, extra) -> list[str]:
    argv = [f"--env={args.env}", f"--method={method}", f"--seeds={seeds}",
            "--run.video=false", "--run.eval_initial=false"]
    if size:
        argv.append(f"--size={size}")
    if ratio:
        argv.append(f"--run.train_ratio={ratio}")
    if num_envs:
        argv.append(f"--run.num_envs={num_envs}")
    if args.chunk_steps:
        argv.append(f"--run.chunk_steps={args.chunk_steps}")
    if args.configs:
        argv.append(f"--configs={args.configs}")
    return argv + list(extra)


def _block(tree):
    jax.block_until_ready(tree)
    return tree


def replay_batch_shape(setup, replay, key):
    """Shapes of one seed's replay batch (``replay``, ``key``: that seed's, arrays or shapes)."""
    from scaffolder_jax.dreamer import replay as replay_lib

    return jax.eval_shape(lambda r, k: replay_lib.sample(r, k, setup.schedule.batch_size,
                                                         setup.schedule.batch_length),
                          replay, key)


def update_flops(setup, state) -> float:
    """FLOPs of one ``Agent.update`` of one seed on a replay batch of the run's shape."""
    one = jax.tree.map(lambda x: x[0], state)
    batch = replay_batch_shape(setup, one.replay, one.rng)
    return count_flops(lambda s, b, k: setup.agent.update(s, b, k, 0), one.agent, batch, one.rng)


def _progress(message: str) -> None:
    """A line on stderr as each phase ends, so a run stopped at its time limit still says where
    its time went."""
    print(f"[throughput {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def measure(setup, num_chunks: int) -> dict:
    """Compile as ``experiments.run`` does for a new run (evaluation and initialiser
    included), initialise and prefill while the chunk compiles, then one untimed chunk and
    ``num_chunks`` timed ones. ``compile_s`` is the time to the end of the first chunk."""
    from scaffolder_jax.runtime.chunk import full_chunk, make_train_chunk
    from scaffolder_jax.runtime.compilation import compile_run
    from scaffolder_jax.runtime.seeds import abstract_run_state, init_run_state

    start = time.perf_counter()
    compiled = compile_run(setup, abstract_run_state(setup), report=_progress,
                                fresh=True)
    state = _block(compiled.prefill(init_run_state(setup, init=compiled.init)))
    chunk_fn = make_train_chunk(setup)
    full = full_chunk(setup)
    # every program, the evaluation's too, before any timing: no compile (nor its GEMM
    # autotuning on the card) runs beside a timed chunk
    _progress("compiled " + ", ".join(f"{k} {v:.1f} s" for k, v in compiled.seconds.items()))
    chunk = compiled.chunk
    seeds = len(setup.run.seeds)
    schedule = setup.schedule
    state, _ = _block(chunk(state, full))
    compile_s = time.perf_counter() - start
    _progress(f"first chunk done, time to first step {compile_s:.1f} s")
    timed = time.perf_counter()
    for index in range(num_chunks):
        state, outputs = chunk(state, full)
        _block((state, outputs))
        _progress(f"timed chunk {index + 1}/{num_chunks}: "
                  f"{(index + 1) * schedule.chunk_updates * seeds / (time.perf_counter() - timed):.1f}"
                  f" updates/s so far")
    seconds = time.perf_counter() - timed
    iteration_flops = count_flops(chunk_fn, state, np.int32(1))
    one_update = update_flops(setup, state)
    env_steps = schedule.chunk_env_steps * seeds * num_chunks
    updates = schedule.chunk_updates * seeds * num_chunks
    flops = iteration_flops * schedule.iters_per_chunk * num_chunks
    return {"env_steps_per_s": env_steps / seconds, "updates_per_s": updates / seconds,
            "compile_s": compile_s, "compile_parts_s": compiled.seconds,
            "peak_mem_gb": common.peak_memory_gb(),
            "tflops": flops / seconds / 1e12, "update_gflop": one_update / 1e9,
            "chunk_env_steps": schedule.chunk_env_steps, "chunk_updates": schedule.chunk_updates,
            "timed_s": seconds}


def main(argv=None) -> int:
    from experiments import experiment as experiment_lib

    argv = sys.argv[1:] if argv is None else argv
    args, extra = parse(argv)
    records = []
    grid = itertools.product(_split(args.method), _split(args.size), _split(args.train_ratio),
                             _split(args.seeds), _split(args.num_envs))
    for method, size, ratio, seeds, num_envs in grid:
        experiment = experiment_lib.parse_args(
            experiment_argv(args, method, size, ratio, seeds, num_envs, extra))
        setup = experiment_lib.build(experiment)
        with common.compile_cache_counts() as cache:
            result = measure(setup, args.chunks)
        record = {
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "card": common.card_name(),
            "env": args.env, "method": method, "size": experiment.size,
            "train_ratio": float(setup.run.train_ratio), "seeds": len(setup.run.seeds),
            "num_envs": setup.run.num_envs, **result, **cache,
            "command": common.command_line(), "git_sha": common.git_sha(),
            "bench": "throughput", "configs": args.configs, "overrides": list(extra),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}
        common.append_record(record, common.results_path(args.out))
        records.append(record)
        print(common.markdown_table([record], COLUMNS), flush=True)
    print(common.markdown_table(records, COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
