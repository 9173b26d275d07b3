"""Where the time to first step goes: lowering and compiling each part of a run on its own.

    python -m benchmarks.compile_parts --env=blind_cube --method=scaffolder --size=large \
        [--train_ratio=16] [--num_envs=256] [--seeds=1] [--parts=env_step,act,update,chunk] \
        [--configs=...] [--lower_only] [--dump_hlo=DIR] [--agent.rssm.hoist_weight_grads=False ...]

``experiments.run`` compiles three programs before its first chunk (``compilation.compile_run``:
prefill, chunk and evaluation, in parallel threads; a new run's initialiser too). Each holds
the env step, and the chunk also the agent's act and update, so their compile times alone do
not say which piece is expensive.
This script lowers and compiles the pieces one after another, nothing else compiling beside
them, so each time is that piece's own:

- ``env_step``: one batched step of the training env (``num_envs`` envs, auto-reset included);
- ``act``: one acting step of one seed's agent for those envs;
- ``update``: one ``Agent.update`` of one seed on a replay batch of the run's shape;
- ``prefill``, ``chunk``, ``evaluate``, ``init``: the run's own programs
  (``compilation.run_lowerings``, which ``compile_run`` compiles; ``init`` only for a new run);
- ``phase``: a new run's whole compile phase as ``compilation.compile_run`` has it, the four programs
  lowered one after another and compiled in threads beside that: ``lower_s`` is the lowerings'
  sum, ``wall_s`` the time from the first lowering to the last compile's end, ``seconds`` each
  lowering and compile, and ``compile_cache_requests``/``compile_cache_hits`` what the
  persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``) answered: run twice on one
  cache directory, the second is the warm time to the first chunk less running it.

Per part: ``lower_s`` (tracing and lowering to StableHLO, Python-bound), ``compile_s`` (XLA,
with GPU autotuning where it applies; None with ``--lower_only``, which times the lowerings
alone, e.g. of a run whose compiles a warm cache serves) and ``hlo_instructions`` (of the
optimised module: a size that shows what grows the compile). ``XLA_FLAGS`` is recorded, so runs with different
autotuning or Triton settings can be compared. One JSON record per part goes to
``<out>/<date>-<card>.jsonl``; a markdown table is printed at the end.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

import jax
import jax.numpy as jnp

from benchmarks import common

PARTS = ("env_step", "act", "update", "prefill", "chunk", "evaluate", "init", "phase")
COLUMNS = ["env", "method", "size", "part", "lower_s", "compile_s", "hlo_instructions",
           "temp_bytes", "wall_s"]
# an instruction line of HLO text: "  name = type op(...)", the ROOT line included
_INSTRUCTION = re.compile(r"^\s*(ROOT\s+)?[%\w.\-]+\s+=\s", re.MULTILINE)


def parse(argv):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.compile_parts",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True)
    parser.add_argument("--method", default="scaffolder")
    parser.add_argument("--size", default=None, help="default: the task's")
    parser.add_argument("--train_ratio", default=None, help="default: the task's")
    parser.add_argument("--num_envs", default=None, help="default: the task's")
    parser.add_argument("--seeds", default="1", help="seed count of the run's programs")
    parser.add_argument("--chunk_steps", type=int, default=None)
    parser.add_argument("--parts", default=",".join(PARTS),
                        help=f"comma list of {', '.join(PARTS)}")
    parser.add_argument("--configs", default="")
    parser.add_argument("--lower_only", action="store_true",
                        help="lower each part, compile none (compile_s, hlo_instructions: None)")
    parser.add_argument("--dump_hlo", default=None, metavar="DIR",
                        help="write each compiled part's optimised HLO text to DIR/<part>.hlo")
    parser.add_argument("--out", default="benchmarks/results")
    args, extra = common.parse_with_dotted(parser, argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        parser.error(f"--parts: unknown {unknown or 'empty list'}; valid: {', '.join(PARTS)}")
    if "phase" in parts and (args.lower_only or len(parts) > 1):
        # parts lowered earlier in the process would lend the phase their traces
        parser.error("--parts=phase runs alone and compiles: no other part, no --lower_only")
    return args, parts, extra


def optimised_text(compiled) -> str | None:
    """The optimised HLO module's text (None where the backend gives none)."""
    try:
        return compiled.as_text() or None
    except Exception:  # noqa: BLE001 - some backends have no text form; the count is optional
        return None


def hlo_instructions(compiled) -> int | None:
    """Instructions in the optimised HLO module (None where the backend gives no text)."""
    text = optimised_text(compiled)
    return len(_INSTRUCTION.findall(text)) if text else None


def temp_bytes(compiled) -> int | None:
    """The compiled program's temporary buffers in bytes, as XLA's buffer assignment plans
    them (None where the backend gives no memory analysis)."""
    try:
        return int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - the analysis is optional on some backends
        return None


def time_part(lower, compile_too: bool = True, dump_to: str | None = None) -> dict:
    """Lower (``lower()`` returns a ``jax.stages.Lowered``), then compile, each timed;
    ``dump_to``: a file for the optimised HLO text."""
    start = time.perf_counter()
    lowered = lower()
    lowered_at = time.perf_counter()
    if not compile_too:
        return {"lower_s": lowered_at - start, "compile_s": None, "hlo_instructions": None,
                "temp_bytes": None}
    compiled = lowered.compile()
    compiled_at = time.perf_counter()
    if dump_to is not None:
        os.makedirs(os.path.dirname(dump_to) or ".", exist_ok=True)
        with open(dump_to, "w") as file:
            file.write(optimised_text(compiled) or "")
    return {"lower_s": lowered_at - start, "compile_s": compiled_at - lowered_at,
            "hlo_instructions": hlo_instructions(compiled), "temp_bytes": temp_bytes(compiled)}


def time_compile_phase(setup) -> dict:
    """The ``phase`` part (see the module docstring)."""
    from scaffolder_jax.runtime import compilation
    from scaffolder_jax.runtime.seeds import abstract_run_state

    with common.compile_cache_counts() as counts:
        compiled = compilation.compile_run(setup, abstract_run_state(setup), fresh=True)
        seconds = compiled.seconds   # waits for every compile
    lower_s = sum(v for k, v in seconds.items() if k.startswith("lower_"))
    return {"lower_s": lower_s, "compile_s": None, "hlo_instructions": None,
            "wall_s": seconds["wall"], "seconds": seconds, **counts}


def part_lowerings(setup) -> dict:
    """name -> a function lowering that part at the run's abstract shapes."""
    from benchmarks.throughput import replay_batch_shape
    from scaffolder_jax.runtime.compilation import run_lowerings
    from scaffolder_jax.runtime.seeds import abstract_run_state

    state = abstract_run_state(setup)
    one = common.first_seed_shapes(state)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    step = jax.ShapeDtypeStruct((), jnp.int32)
    action = jax.eval_shape(
        lambda k: setup.task.action_spec.sample(k, (setup.schedule.num_envs,)), key)
    batch = replay_batch_shape(setup, one.replay, key)

    def act(agent_state, carry, env_state, explore, act_key, env_step):
        return setup.agent.act(agent_state, carry, env_state.obs, env_state.is_first, act_key,
                               explore, env_step)

    return {
        "env_step": lambda: jax.jit(setup.train_env.step).lower(one.env, action),
        "act": lambda: jax.jit(act).lower(one.agent, one.carry, one.env, one.explore, key, step),
        "update": lambda: jax.jit(setup.agent.update).lower(one.agent, batch, key, step),
        **run_lowerings(setup, state, fresh=True),  # as compile_run has them
    }


def main(argv=None) -> int:
    from benchmarks.throughput import experiment_argv
    from experiments import experiment as experiment_lib

    argv = sys.argv[1:] if argv is None else argv
    args, parts, extra = parse(argv)
    experiment = experiment_lib.parse_args(experiment_argv(
        args, args.method, args.size, args.train_ratio, args.seeds, args.num_envs, extra))
    setup = experiment_lib.build(experiment)
    lowerings = part_lowerings(setup)
    records = []
    for part in parts:
        dump_to = os.path.join(args.dump_hlo, f"{part}.hlo") if args.dump_hlo else None
        result = (time_compile_phase(setup) if part == "phase"
                  else time_part(lowerings[part], compile_too=not args.lower_only,
                                 dump_to=dump_to))
        record = {
            "date": common.utc_date(), "card": common.card_name(),
            "bench": "compile_parts", "env": args.env, "method": args.method,
            "size": experiment.size, "part": part, **result,
            "train_ratio": float(setup.run.train_ratio), "seeds": len(setup.run.seeds),
            "num_envs": setup.run.num_envs, "overrides": list(extra), "configs": args.configs,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "command": common.command_line(),
            "git_sha": common.git_sha()}
        common.append_record(record, common.results_path(args.out))
        records.append(record)
        if part == "phase":
            compiled = (f", whole phase {result['wall_s']:.1f} s, cache hits "
                        f"{result['compile_cache_hits']} of {result['compile_cache_requests']}")
        elif args.lower_only:
            compiled = ""
        else:
            compiled = (f", compiled {result['compile_s']:.1f} s, "
                        f"{result['hlo_instructions']} HLO instructions, "
                        f"temporaries {result['temp_bytes']} B")
        print(f"[compile_parts] {part}: lowered {result['lower_s']:.1f} s{compiled}",
              file=sys.stderr, flush=True)
    print(common.markdown_table(records, COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
