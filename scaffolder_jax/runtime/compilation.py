"""Ahead-of-time compilation of a run's programs, each compile in its own thread, and the
device-memory plan checked before anything is allocated.
"""

from __future__ import annotations

import concurrent.futures
import os
import pathlib
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from scaffolder_jax.runtime.chunk import make_prefill, make_train_chunk
from scaffolder_jax.runtime.config import RunState, Setup
from scaffolder_jax.runtime.evaluation import make_evaluate, make_render, should_record
from scaffolder_jax.runtime.seeds import jitted_init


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
    plan = {"replay": tree_bytes(abstract_state.replay),  # None, 0 bytes: no replay
            "agent": tree_bytes(abstract_state.agent),
            "state": tree_bytes(abstract_state), "temp": 0}
    if compiled_chunk is not None:
        analysis = compiled_chunk.memory_analysis()
        plan["temp"] = int(getattr(analysis, "temp_size_in_bytes", 0) or 0)
    plan["total"] = plan["state"] + plan["temp"]
    return plan


def with_evaluation(plan: dict, setup: Setup, abstract_state: RunState) -> dict:
    """``plan`` with the evaluation envs' states added (they live beside the run state while an
    evaluation runs): the train envs' bytes scaled to the eval batch, with no extra trace.
    Thousands of eval episodes otherwise pass the plan and fail in the evaluation's compile."""
    env = getattr(abstract_state, "env", None)
    if env is None or not setup.run.num_envs:
        return plan
    eval_envs = setup.eval_env.batch_shape[0]
    extra = tree_bytes(env) * eval_envs // setup.run.num_envs
    return {**plan, "eval": extra, "total": plan["total"] + extra}


def available_host_memory() -> int | None:
    """Bytes of host memory available now (``MemAvailable``), or None where unknown."""
    try:
        for line in pathlib.Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


def device_memory_limit(device=None) -> int | None:
    """Bytes the device may allocate: its own limit, the host's available memory for a CPU
    device (whose arrays live there), or None where neither is known."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise instead of returning None
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    # every CPU device of the process shares the host's memory: each may plan its share
    return (available_host_memory() // max(1, jax.local_device_count())
            if device.platform == "cpu" and available_host_memory() else None)


def check_memory(plan: dict, limit: int | None, fraction: float = 0.9) -> None:
    """Raise MemoryError naming the bytes needed if the planned run does not fit."""
    if limit is None:
        return
    if plan["total"] > fraction * limit:
        rest = plan["state"] - plan["replay"] - plan["agent"]
        raise MemoryError(
            f"the run needs {plan['total']:,} bytes of memory per device (replay "
            f"{plan['replay']:,}, agent {plan['agent']:,}, rest of the state {rest:,}, chunk "
            f"temporaries {plan['temp']:,}, evaluation envs {plan.get('eval', 0):,}) but the "
            f"device allows {limit:,} bytes (x {fraction} "
            f"usable); lower --run.replay_size, --seeds, the model size or --run.num_envs, or "
            f"spread the seeds over more --devices")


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
        lowerings["init"] = lambda: jitted_init(setup).lower(keys)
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
