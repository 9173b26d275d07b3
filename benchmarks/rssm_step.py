"""The latency floor of one update: the time of one RSSM ``obs_step`` and one ``img_step``.

    python -m benchmarks.rssm_step [--sizes debug,xsmall,small,medium,large,xlarge]
        [--methods scaffolder,dreamerv3] [--unroll 1,2,4,8] [--hoist_weight_grads false,true]
        [--repeats 20]
        [--precision bfloat16] [--out DIR]

One update is sequential in time however wide the card is: the world-model loss observes T steps
(``rssm.observe``, a scan over the batch length), and every imagination rollout scans H steps.
Everything else in an update is batched over B*T. So T * t(obs_step) + H * rollouts *
t(img_step), each forward+backward, is a floor under the update time that no batching removes;
the measured update (benchmarks.throughput, benchmarks.host_loop) can be read against it.

For every model size (config.SIZES) the RSSM module the agent builds (same config, same compute
dtype, bfloat16 by default) is timed on

- ``obs_step`` (reset on is_first, GRU and posterior in the scan; the prior after it, on all
  T x B deters at once) at the training batch B (16): ``rssm.observe`` of T (64) steps, exactly
  the world model's observe, its time divided by T;
- ``img_step`` (GRU and prior sample) at B*T (1024) imagination starts, as a jitted
  ``lax.scan`` of H (15) steps, the length of a rollout;

each forward only (outputs of every step kept, as training keeps them) and forward+backward
(gradient of the summed outputs), each differentiated as the update differentiates it:
obs_step with respect to the params and the per-step float inputs (actions, embeddings), as the
world-model loss does; img_step with respect to the per-step actions only, as a backprop
actor's loss does (it trains the actor alone: the cotangent runs back through every imagined
RSSM step, but the RSSM's weights get no gradient, so the backward pass has no weight-gradient
matmuls). A REINFORCE actor (discrete actions) differentiates no imagined state at all, so for
those tasks the img part of the floor is img_step's forward time and the floor below is an
upper bound. Each scan is AOT-compiled, run once, then timed
``--repeats`` times (``block_until_ready``); the median divided by the scan length is the step
time. Actions come in as inputs, so the actor MLP between imagined steps is not part of the
floor.

Each step also records its matmul GFLOP (``benchmarks.flops``: forward, and forward+backward)
and the TFLOP/s that timing achieves, so the floor can be read against the card's matrix peak:
a step far below it is bound by its elementwise kernels, memory traffic or launches, not by the
matrix units.

``--unroll`` (a comma list, default 1) repeats every measurement per ``lax.scan`` unroll factor
(both scans unroll k steps per loop iteration: the agent's ``rssm.unroll`` and ``imag_unroll``).
On a GPU each scan iteration costs loop overhead on top of its small kernels, so the floor per
unroll factor shows how much of the step time that overhead is; compile time grows with k.

``--hoist_weight_grads`` (a comma list of false/true, default as configured) repeats every
measurement with the observe scan's weight gradients inside its backward loop (false: plain
autodiff) or after it (true: ``rssm.hoist_weight_grads``, one matmul per kernel over all T·B
rows). Only obs_step's forward+backward differs between the two.

Rollouts per update: 2 for presets with pi+ (scaffolder: pi+ in the scaffolded WM and NLI for
pi-), else 1 (dreamerv3). Where both run in one scan (``agent.fuses_actor_steps``: scaffolder
by default), each imagined step is one scaffolded prior step on both rollouts' rows stacked
(2 x B*T), timed as such (``img_pair_step*``), and the floor counts H such steps instead of 2H
single ones (``imag_scans``). NLI's target posterior step and embed head follow the scaffolded
step and are not included, so the floor stays a lower bound. The dual presets'
observe steps both world models as one cell vmapped over a cell axis (``rssm.observe``: one
batched matmul per layer for both); it is timed as such (``obs_pair_step*``) and their floor
uses that time.

Records (one per size, unroll factor, hoisting choice and method, ``"bench": "rssm_step"``) go to
``<out>/<date>-<card>.jsonl``.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import common, flops
from scaffolder_jax.dreamer import config as config_lib
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.agent import fuses_actor_steps
from scaffolder_jax.dreamer.world_model import compute_dtype
from scaffolder_jax.sizes import SIZES

f32 = jnp.float32
DEFAULT_ACTION_SIZE = 20   # the Shadow Hand's actuators (blind_cube, blind_pen)
TABLE_COLUMNS = ["size", "unroll", "hoist_weight_grads", "method", "obs_step_us",
                 "obs_step_fwdbwd_us", "obs_pair_step_fwdbwd_us", "img_step_us",
                 "img_step_fwdbwd_us", "sequential_steps_per_update", "floor_update_ms",
                 "floor_updates_per_s"]


def imag_rollouts(method: config_lib.MethodConfig) -> int:
    """Imagination rollouts per update: pi-'s (NLI or plain), plus pi+'s where pi+ trains."""
    has_explore = method.arch == "dual" and method.full_policy_rollout_every > 0
    return 1 + int(has_explore)


def agent_config(size: str, method: str, precision: str | None,
                 hoist_weight_grads: bool | None = None) -> config_lib.AgentConfig:
    config = config_lib.make_agent_config(method, size)
    if precision is not None:
        config = config_lib.apply_overrides(config, {"precision": precision})
    if hoist_weight_grads is not None:
        config = config_lib.apply_overrides(config,
                                            {"rssm.hoist_weight_grads": hoist_weight_grads})
    return config


def make_rssm(config: config_lib.AgentConfig) -> rssm_lib.RSSM:
    """The RSSM exactly as world_model.WorldModel builds it."""
    r = config.rssm
    return rssm_lib.RSSM(r.deter, r.units, r.stoch, r.classes, r.unimix, r.action_clip,
                         compute_dtype(config.precision))


# --------------------------------------------------------------------------------------------
# The timed scans
# --------------------------------------------------------------------------------------------


def step_inputs(rssm: rssm_lib.RSSM, key, steps: int, batch: int, action_size: int,
                embed_size: int | None) -> tuple[dict, dict]:
    """Per-step inputs (leading axis ``steps``): (differentiable floats, the rest)."""
    keys = jax.random.split(key, 3)
    floats = {"action": jax.random.uniform(keys[0], (steps, batch, action_size), f32, -1, 1)}
    if embed_size is not None:
        floats["embed"] = jax.random.normal(keys[1], (steps, batch, embed_size), f32)
    rest = {"noise": jax.random.uniform(keys[2], (steps, batch, rssm.stoch, rssm.classes), f32,
                                        jnp.finfo(f32).tiny, 1.0)}
    if embed_size is not None:  # the replay forces is_first at the window's first step
        rest["is_first"] = jnp.zeros((steps, batch), bool).at[0].set(True)
    return floats, rest


def obs_scan(rssm: rssm_lib.RSSM, unroll: int = 1, hoist_weight_grads: bool = False,
             cells: int = 1):
    """``rssm.observe`` of ``cells`` cells of this size, exactly as the world-model loss runs
    it (2: Scaffolder's two world models, stepped as one batched cell); inputs time-major like
    ``img_scan``'s. The second cell's params are the first's scaled by 0.9."""
    def run(params, start, floats, rest):
        swap = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  (T, B, ...) -> (B, T, ...)
        every = [params, jax.tree.map(lambda x: 0.9 * x, params)][:cells]
        outputs = rssm_lib.observe([(rssm, p) for p in every], [swap(floats["embed"])] * cells,
                                   swap(floats["action"]), swap(rest["is_first"]),
                                   [swap(rest["noise"])] * cells, [start] * cells,
                                   unroll=unroll, hoist_weight_grads=hoist_weight_grads)
        return None, outputs

    return run


def img_scan(rssm: rssm_lib.RSSM, unroll: int = 1):
    def run(params, start, floats, rest):
        def step(state, x):
            state = rssm_lib.img_step(rssm, params, state, x["action"], x["noise"])
            return state, state

        return jax.lax.scan(step, start, {**floats, **rest}, unroll=unroll)

    return run


def forward_backward(run, with_params: bool):
    """Gradient of the summed per-step outputs w.r.t. the per-step float inputs, and the params
    if ``with_params`` (the world-model loss trains the RSSM; an actor loss does not)."""
    def loss(params, start, floats, rest):
        _, outputs = run(params, start, floats, rest)
        return sum(jnp.sum(leaf.astype(f32)) for leaf in jax.tree.leaves(outputs))

    return jax.grad(loss, argnums=(0, 2) if with_params else 2)


def compile_scan(fn, args: tuple) -> tuple[Any, float]:
    """(the compiled ``fn``, compile seconds)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def time_compiled(compiled, args: tuple, repeats: int) -> float:
    """Median seconds of one call after a warm-up."""
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure_size(config: config_lib.AgentConfig, action_size: int, embed_size: int,
                 repeats: int, unroll: int = 1) -> dict:
    """Per-step microseconds of obs_step (batch B, T steps; ``obs_pair``: two cells as one
    batched cell, Scaffolder's observe) and img_step (B*T, H steps; ``img_pair``: 2 x B*T, the
    two rollouts of one fused scan), all scans unrolling
    ``unroll`` steps per loop iteration, the observe scan's weight gradients placed as
    ``config.rssm.hoist_weight_grads`` says. All eight scans (each forward, and forward+backward)
    compile first, then are timed one after another, so no compile runs beside a timing."""
    rssm = make_rssm(config)
    params = rssm_lib.init_params(rssm, jax.random.PRNGKey(0), action_size, embed_size)
    batch, length, horizon = config.batch_size, config.batch_length, config.imag_horizon
    # (scan, batch, steps, embed size, whether the update differentiates the RSSM's params)
    hoist = config.rssm.hoist_weight_grads
    cases = {"obs": (obs_scan(rssm, unroll, hoist), batch, length, embed_size, True),
             "obs_pair": (obs_scan(rssm, unroll, hoist, cells=2), batch, length, embed_size,
                          True),
             "img": (img_scan(rssm, unroll), batch * length, horizon, None, False),
             "img_pair": (img_scan(rssm, unroll), 2 * batch * length, horizon, None, False)}
    timed, compile_s = [], 0.0
    for name, (run, width, steps, embed, with_params) in cases.items():
        floats, rest = step_inputs(rssm, jax.random.PRNGKey(1), steps, width, action_size, embed)
        start = rssm_lib.initial_state(rssm, params, (width,))
        args = (params, start, floats, rest)
        for suffix, fn in (("", run), ("_fwdbwd", forward_backward(run, with_params))):
            compiled, compiled_in = compile_scan(fn, args)
            gflop = flops.count_flops(fn, *args) / steps / 1e9
            timed.append((f"{name}_step{suffix}", compiled, args, steps, gflop))
            compile_s += compiled_in
    result = {}
    for key, compiled, args, steps, gflop in timed:
        step_us = time_compiled(compiled, args, repeats) / steps * 1e6
        # GFLOP per us: 1e9 FLOP / 1e-6 s = 1e15 FLOP/s = 1e3 TFLOP/s
        result.update({f"{key}_us": step_us, f"{key}_gflop": gflop,
                       f"{key}_tflops": gflop / step_us * 1e3})
    result.update(obs_batch=batch, obs_steps=length, img_batch=batch * length,
                  img_steps=horizon, compile_s=compile_s)
    return result


def observe_cells(method: config_lib.MethodConfig) -> int:
    """World models the observe scan steps: 2 for the dual presets (target and scaffolded)."""
    return 2 if method.arch == "dual" else 1


def floor(config: config_lib.AgentConfig, times: dict) -> dict:
    """Sequential RSSM steps per update and their summed forward+backward time."""
    rollouts, cells = imag_rollouts(config.method), observe_cells(config.method)
    length, horizon = config.batch_length, config.imag_horizon
    obs_us = times["obs_pair_step_fwdbwd_us" if cells == 2 else "obs_step_fwdbwd_us"]
    scans = 1 if fuses_actor_steps(config) else rollouts
    img_us = times["img_pair_step_fwdbwd_us" if scans < rollouts else "img_step_fwdbwd_us"]
    floor_us = length * obs_us + horizon * scans * img_us
    return {"imag_rollouts": rollouts, "imag_scans": scans, "observe_cells": cells,
            "sequential_steps_per_update": length + horizon * scans,
            "floor_update_ms": floor_us / 1e3, "floor_updates_per_s": 1e6 / floor_us}


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _unrolls(text: str, parser) -> list[int]:
    """``--unroll`` as distinct integers >= 1, in the order given."""
    items = [item for item in text.replace(" ", ",").split(",") if item]
    try:
        unrolls = [int(item) for item in items]
    except ValueError:
        unrolls = []
    if not unrolls or min(unrolls) < 1 or len(set(unrolls)) != len(unrolls):
        parser.error(f"--unroll: need a comma list of distinct integers >= 1, got {text!r}")
    return unrolls


def _hoists(text: str | None, parser) -> list[bool | None]:
    """``--hoist_weight_grads`` as distinct booleans in the order given; [None] (as configured)
    when absent."""
    if text is None:
        return [None]
    items = [item.lower() for item in text.replace(" ", ",").split(",") if item]
    values = {"false": False, "true": True}
    if not items or any(item not in values for item in items) or len(set(items)) != len(items):
        parser.error(f"--hoist_weight_grads: need a comma list of distinct false/true, got "
                     f"{text!r}")
    return [values[item] for item in items]


def _choices(text: str, valid, what: str, parser) -> list[str]:
    chosen = [item for item in text.replace(" ", ",").split(",") if item]
    unknown = [item for item in chosen if item not in valid]
    if unknown or not chosen:
        parser.error(f"--{what}: unknown {unknown or 'empty list'}; valid: {', '.join(valid)}")
    return chosen


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.rssm_step",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default=",".join(SIZES),
                        help=f"comma list of {', '.join(SIZES)}")
    parser.add_argument("--methods", default="scaffolder,dreamerv3",
                        help="presets whose floor to report (the RSSM timings are shared)")
    parser.add_argument("--unroll", default="1",
                        help="comma list of lax.scan unroll factors to time (both scans)")
    parser.add_argument("--hoist_weight_grads",
                        help="comma list of false,true (default: as configured)")
    parser.add_argument("--precision", choices=["bfloat16", "float32"],
                        help="default: as configured (bfloat16)")
    parser.add_argument("--action_size", type=int, default=DEFAULT_ACTION_SIZE)
    parser.add_argument("--embed_size", type=int,
                        help="default: the encoder MLP width (a vector-only task's embedding)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", default="benchmarks/results", help="results folder")
    return parser


def main(argv: list[str] | None = None) -> list[dict]:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    sizes = _choices(args.sizes, list(SIZES), "sizes", parser)
    methods = _choices(args.methods, list(config_lib.METHODS), "methods", parser)
    unrolls = _unrolls(args.unroll, parser)
    hoists = _hoists(args.hoist_weight_grads, parser)
    if args.repeats < 1 or args.action_size < 1 or (args.embed_size or 1) < 1:
        parser.error("--repeats, --action_size and --embed_size must be >= 1")
    path, records = common.results_path(args.out), []
    command = common.command_line(argv, "benchmarks.rssm_step")
    for size, unroll, hoist in itertools.product(sizes, unrolls, hoists):
        config = agent_config(size, methods[0], args.precision, hoist)
        embed_size = args.embed_size or config.encoder.mlp_units
        times = measure_size(config, args.action_size, embed_size, args.repeats, unroll)
        r = config.rssm
        for method in methods:
            method_config = agent_config(size, method, args.precision, hoist)
            record = {"date": common.utc_date(), "card": common.card_name(),
                      "bench": "rssm_step", "size": size, "method": method, "unroll": unroll,
                      "hoist_weight_grads": config.rssm.hoist_weight_grads,
                      "precision": config.precision, "deter": r.deter, "units": r.units,
                      "stoch": r.stoch, "classes": r.classes, "action_size": args.action_size,
                      "embed_size": embed_size, **times, **floor(method_config, times),
                      "repeats": args.repeats, "peak_mem_gb": common.peak_memory_gb(),
                      "command": command, "git_sha": common.git_sha(),
                      "xla_flags": os.environ.get("XLA_FLAGS", "")}
            common.append_record(record, path)
            records.append(record)
        print(f"{size} (unroll {unroll}, hoist {config.rssm.hoist_weight_grads}): "
              f"obs_step {times['obs_step_fwdbwd_us']:.1f} us, "
              f"img_step {times['img_step_fwdbwd_us']:.1f} us (fwd+bwd)", file=sys.stderr,
              flush=True)
    print(common.markdown_table(records, TABLE_COLUMNS))
    print(f"records appended to {path}")
    return records


if __name__ == "__main__":
    main()
