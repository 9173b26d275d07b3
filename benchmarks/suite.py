"""Every benchmark of the project, declared once in ``BENCHMARKS``, and a runner for them.

    python -m benchmarks.suite --list                     # the table: names, targets, durations
    python -m benchmarks.suite --quick                    # CPU smoke: every CPU-capable script
    python -m benchmarks.suite --gpu [--budget 540]       # the GPU set, most valuable first
    python -m benchmarks.suite --only cube_large,hand_env [--out DIR]

Each benchmark runs as its own subprocess, ``python -m <module> <args> --out DIR``, one after
another: a timed part never shares the card or the host's cores with another benchmark's
compile (on the H100, side-by-side runs halved the hand env's measured speed). A subprocess
that runs past a few times its expected duration is stopped; a failure is reported and the
suite goes on; the exit code is 1 if any benchmark failed or was stopped, 2 for a usage error.

``--budget SECONDS`` never starts a benchmark whose expected duration no longer fits in what is
left of the budget: the suite stops there and names what it skipped, so the benchmarks that
did run are always a prefix of the requested order, the most valuable ones. A running
benchmark's limit is also cut to what is left.

Targets: ``quick`` rows run at the debug size on a CPU in seconds (``--quick``; their records
go to a fresh temporary folder unless ``--out`` is given, since smoke numbers are not
results); ``gpu`` rows are the ``--gpu`` set in the order of their value; ``extra`` rows (XLA
setting studies, variants, the learning comparison) run by name with ``--only``. Expected
durations are for the target: the project's 2-core CPU for ``quick``, one H100 otherwise.

After each benchmark the suite reads the records it appended to ``DIR/<date>-<card>.jsonl``
and checks that each names its date, card, bench, command and git sha and carries the fields
``benchmarks.report`` tabulates for its bench; a benchmark whose records fall short counts as
failed.

This module imports neither JAX nor the benchmark scripts, so on a GPU host the parent process
never takes the card's memory from the benchmarks it starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Callable, Iterable, Sequence

from benchmarks import report

TARGETS = ("quick", "gpu", "extra")
TIMEOUT_FACTOR = 3          # a benchmark is stopped after this many times its expected duration
MIN_TIMEOUT_S = 60.0        # ... but never sooner: a loaded host compiles slower than expected
DEFAULT_CACHE_DIR = os.path.join(tempfile.gettempdir(), "scaffolder_bench_xla_cache")


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """One measurement: ``python -m <module> <args> --out DIR`` (``{out}`` in an argument is
    replaced by DIR too)."""

    name: str
    module: str
    args: tuple[str, ...]
    expected_s: float       # on its target (see the module docstring)
    measures: str           # one line
    targets: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()   # XLA_FLAGS add to the inherited flags
    # "fresh": JAX's persistent compilation cache emptied first (a cold time to first step);
    # "warm": the same cache, as the last "fresh" benchmark left it
    cache: str | None = None
    out_subdir: str = ""    # write under DIR/<out_subdir> (a benchmark with its own layout)

    def command(self, out: pathlib.Path, python: str = sys.executable) -> list[str]:
        out_dir = out / self.out_subdir if self.out_subdir else out
        args = [arg.replace("{out}", str(out)) for arg in self.args]
        return [python, "-m", self.module, *args, "--out", str(out_dir)]

    def timeout_s(self, left_s: float | None = None) -> float:
        """A few times the expected duration, cut to what is left of a budget."""
        limit = max(TIMEOUT_FACTOR * self.expected_s, MIN_TIMEOUT_S)
        return limit if left_s is None else max(min(limit, left_s), 1.0)


# The fused training chunk's configurations (benchmarks.throughput)
CUBE_LARGE = ("--env=blind_cube", "--method=scaffolder", "--train_ratio=16", "--seeds=1",
              "--num_envs=256", "--chunks=3")   # blind_cube's default size: large
CUBE_SMALL = ("--env=blind_cube", "--size=small", "--train_ratio=16", "--num_envs=16",
              "--chunk_steps=1024", "--chunks=2")
PICK_SMALL = ("--env=blind_pick", "--method=scaffolder", "--size=small", "--train_ratio=512",
              "--seeds=1", "--num_envs=64", "--chunk_steps=2048", "--chunks=2")
NAV = ("--env=blind_nav", "--method=scaffolder", "--train_ratio=32", "--seeds=1",
       "--num_envs=16", "--chunk_steps=1024", "--chunks=1")
PROFILE_LARGE = ("--env=blind_cube", "--method=scaffolder", "--size=large", "--iters=5")
PARTS_LARGE = ("--env=blind_cube", "--method=scaffolder", "--size=large", "--train_ratio=16",
               "--num_envs=256", "--parts=env_step,update")
UPDATE_LARGE = ("--env=blind_cube", "--method=scaffolder", "--size=large", "--iters=20")
HAND = ("--steps", "25", "--repeats", "2")
NO_TRITON = (("XLA_FLAGS", "--xla_gpu_enable_triton_gemm=false"),)
NO_AUTOTUNE = (("XLA_FLAGS", "--xla_gpu_autotune_level=0"),)
GRAPHS = (("XLA_FLAGS", "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"),)

BENCHMARKS: tuple[Benchmark, ...] = (
    # ---- quick: the debug size on a CPU, every script that runs there ----------------------
    Benchmark("throughput_quick", "benchmarks.throughput",
              ("--env=blind_nav", "--method=dreamerv3", "--configs=debug", "--chunks=1"),
              40, "fused chunk at debug size", ("quick",)),
    Benchmark("host_loop_quick", "benchmarks.host_loop",
              ("--env=blind_nav", "--configs=debug", "--method=dreamerv3", "--train_ratio=16",
               "--num_envs=2", "--seconds=1", "--warmup_iters=1"),
              30, "host-driven loop at debug size", ("quick",)),
    Benchmark("rssm_step_quick", "benchmarks.rssm_step", ("--sizes=debug", "--repeats=1"),
              50, "RSSM obs/img step latency floor at debug size", ("quick",)),
    Benchmark("compile_parts_quick", "benchmarks.compile_parts",
              ("--env=blind_nav", "--method=dreamerv3", "--configs=debug",
               "--parts=env_step,act", "--dump_hlo={out}/hlo"),
              10, "lowering and compile of the env step and act at debug size", ("quick",)),
    # the programs throughput_quick compiled: with a persistent cache, they load from it
    Benchmark("compile_phase_quick", "benchmarks.compile_parts",
              ("--env=blind_nav", "--method=dreamerv3", "--configs=debug", "--parts=phase"),
              20, "a new run's whole compile phase at debug size", ("quick",)),
    Benchmark("update_flops_quick", "benchmarks.update_flops",
              ("--env=blind_nav", "--method=scaffolder,dreamerv3", "--configs=debug"),
              10, "analytic matmul FLOPs of one update at debug size", ("quick",)),
    Benchmark("update_profile_quick", "benchmarks.update_profile",
              ("--env=blind_nav", "--method=scaffolder", "--size=debug", "--iters=1",
               "--top=5"),
              60, "profiler trace of the debug update, per named scope", ("quick",)),
    Benchmark("agent_update_quick", "benchmarks.agent_update",
              ("--env=blind_nav", "--method=dreamerv3", "--size=debug", "--iters=2"),
              30, "one update and one act step alone at debug size", ("quick",)),
    Benchmark("hand_env_quick", "benchmarks.hand_env",
              ("--envs", "2", "--touch", "92", "--steps", "2", "--repeats", "1"),
              50, "hand env steps/s, 2 envs", ("quick",)),
    Benchmark("task_env_quick", "benchmarks.task_env",
              ("--tasks", "blind_pick", "--envs", "2", "--variants", "physics", "--steps", "2",
               "--repeats", "1"),
              30, "arm env steps/s, 2 envs, no cameras", ("quick",)),
    Benchmark("render_quick", "benchmarks.render_bench",
              ("--scenes", "test", "--envs", "2", "--size", "8", "--repeats", "1",
               "--methods", "primitive"),
              15, "renderer frames/s, built-in test scene, 8x8", ("quick",)),

    # ---- gpu: in the order of their value --------------------------------------------------
    Benchmark("cube_large", "benchmarks.throughput", CUBE_LARGE, 420,
              "headline: scaffolder blind_cube training throughput and cold time to first step",
              ("gpu",), cache="fresh"),
    Benchmark("update_large", "benchmarks.agent_update", UPDATE_LARGE, 150,
              "one large scaffolder update alone, the default scans (unrolled on a GPU)",
              ("gpu",)),
    Benchmark("update_large_rolled", "benchmarks.agent_update",
              (*UPDATE_LARGE, "--agent.rssm.unroll=1", "--agent.imag_unroll=1"), 150,
              "the same with rolled scans: what the GPU unroll default gains", ("gpu",)),
    Benchmark("task_env_counts", "benchmarks.task_env",
              ("--tasks", "visual_cube,visual_pen,blind_locomotion,noisy_monkey,blind_deaf_piano",
               "--envs", "256,1024", "--variants", "cameras", *HAND), 360,
              "visual hand, locomotion, monkey and piano env steps/s at 256 and 1024 envs, "
              "cameras rendered where the task has them",
              ("gpu",)),
    Benchmark("pick_small", "benchmarks.throughput", PICK_SMALL, 300,
              "scaffolder small blind_pick at train ratio 512, three cameras", ("gpu",)),
    Benchmark("cube_small_seeds1", "benchmarks.throughput",
              (*CUBE_SMALL, "--method=scaffolder", "--seeds=1"), 240,
              "scaffolder small blind_cube, 1 seed (the base of the seeds and method ratios)",
              ("gpu",)),
    Benchmark("cube_small_seeds8", "benchmarks.throughput",
              (*CUBE_SMALL, "--method=scaffolder", "--seeds=8"), 300,
              "the same with 8 seeds vmapped: seeds 8 vs 1", ("gpu",)),
    Benchmark("cube_small_dreamerv3", "benchmarks.throughput",
              (*CUBE_SMALL, "--method=dreamerv3", "--seeds=1"), 200,
              "dreamerv3 small blind_cube, 1 seed: dreamerv3 vs scaffolder", ("gpu",)),
    Benchmark("cube_large_dreamerv3", "benchmarks.throughput",
              tuple(a.replace("scaffolder", "dreamerv3") for a in CUBE_LARGE), 360,
              "dreamerv3 at the headline's configuration: the per-update cost ratio", ("gpu",)),
    Benchmark("host_loop", "benchmarks.host_loop",
              ("--env=blind_cube", "--method=scaffolder", "--size=small", "--train_ratio=16",
               "--num_envs=4", "--seconds=15", "--fused"), 300,
              "host-driven loop vs the fused chunk, same process and setup", ("gpu",)),
    Benchmark("profile_large", "benchmarks.update_profile",
              ("--env=blind_cube", "--method=scaffolder,dreamerv3", "--size=large",
               "--iters=5"), 300,
              "where the large update's time goes, per scope, scaffolder and dreamerv3",
              ("gpu",)),
    Benchmark("rssm_large", "benchmarks.rssm_step",
              ("--sizes=large", "--hoist_weight_grads=false,true"), 150,
              "sequential latency floor of the large update, weight gradients in/after the loop",
              ("gpu",)),
    Benchmark("profile_pick", "benchmarks.update_profile",
              ("--env=blind_pick", "--method=scaffolder", "--size=small", "--iters=5"), 150,
              "where the small blind_pick update's time goes", ("gpu",)),
    Benchmark("compile_warm", "benchmarks.throughput", CUBE_LARGE, 200,
              "the headline again on the cache it filled: a repeated run's time to first step",
              ("gpu",), cache="warm"),
    Benchmark("compile_parts", "benchmarks.compile_parts", PARTS_LARGE, 240,
              "GPU lowering and compile of the large env step and update, each alone",
              ("gpu",)),
    Benchmark("hand_env", "benchmarks.hand_env",
              ("--envs", "1024", "--touch", "92,none,20", *HAND), 200,
              "hand env steps/s at 1024 envs, touch sensors 92 / none / 20 regions", ("gpu",)),
    Benchmark("hand_env_counts", "benchmarks.hand_env",
              ("--envs", "256,4096", "--touch", "92", *HAND), 150,
              "hand env steps/s at 256 and 4096 envs", ("gpu",)),
    Benchmark("task_env", "benchmarks.task_env",
              ("--tasks", "blind_pick,wrist_pick_place,occluded_pick_place", "--envs", "1024",
               "--variants", "cameras", *HAND), 150,
              "arm tasks' env steps/s at 1024 envs, cameras rendered", ("gpu",)),
    Benchmark("render", "benchmarks.render_bench",
              ("--envs", "1024", "--size", "64", "--repeats", "10", "--methods",
               "primitive,mjx", "--scenes", "blind_pick"), 60,
              "renderer frames/s, blind_pick scene, 1024 envs, 64x64", ("gpu",)),

    # ---- extra: studies run by name ---------------------------------------------------------
    Benchmark("cube_large_noautotune", "benchmarks.throughput", CUBE_LARGE, 400,
              "the headline without GEMM autotuning", ("extra",), env=NO_AUTOTUNE),
    Benchmark("cube_large_notriton", "benchmarks.throughput", CUBE_LARGE, 400,
              "the headline with cuBLAS for every GEMM (no Triton GEMMs)", ("extra",),
              env=NO_TRITON),
    Benchmark("cube_large_llvm_parallel", "benchmarks.throughput", CUBE_LARGE, 400,
              "the headline with XLA's LLVM modules compiled in parallel threads", ("extra",),
              env=(("XLA_FLAGS", "--xla_gpu_enable_llvm_module_compilation_parallelism=true"),)),
    Benchmark("cube_large_graphs", "benchmarks.throughput", CUBE_LARGE, 420,
              "the headline with while loops and conditionals as CUDA graphs", ("extra",),
              env=GRAPHS),
    Benchmark("cube_large_unroll", "benchmarks.throughput",
              (*CUBE_LARGE, "--agent.rssm.unroll=4", "--agent.imag_unroll=3"), 450,
              "the headline with its scans unrolled (4 observe, 3 imagine steps)", ("extra",)),
    Benchmark("cube_large_nohoist", "benchmarks.throughput",
              (*CUBE_LARGE, "--agent.rssm.hoist_weight_grads=False"), 420,
              "the headline with the observe scan's weight gradients inside its loop",
              ("extra",)),
    Benchmark("cube_small_dreamerv3_seeds8", "benchmarks.throughput",
              (*CUBE_SMALL, "--method=dreamerv3", "--seeds=8"), 260,
              "dreamerv3 small blind_cube with 8 seeds", ("extra",)),
    Benchmark("update_large_imag_remat", "benchmarks.agent_update",
              (*UPDATE_LARGE, "--agent.imag_remat=true"), 150,
              "one large scaffolder update with each imagination step recomputed in the "
              "backward pass: what the memory option costs", ("extra",)),
    Benchmark("visual_update_seeds", "benchmarks.agent_update",
              ("--env=visual_cube", "--method=scaffolder", "--seeds=1,3", "--iters=5",
               "--agent.imag_remat=true", "--agent.cnn_remat=true"), 420,
              "visual_cube's large scaffolder update with both recompute options at 1 and 3 "
              "vmapped seeds: per-seed cost and temporaries of the S3 runs", ("extra",)),
    Benchmark("visual_update_dreamerv3_seeds", "benchmarks.agent_update",
              ("--env=visual_cube", "--method=dreamerv3", "--seeds=1,3", "--iters=5"), 300,
              "the same for dreamerv3, plain", ("extra",)),
    Benchmark("profile_unfused", "benchmarks.update_profile",
              (*PROFILE_LARGE, "--agent.imag_fused=False"), 200,
              "the large profile with the two actors' rollouts in two scans", ("extra",)),
    Benchmark("profile_unroll", "benchmarks.update_profile",
              (*PROFILE_LARGE, "--agent.rssm.unroll=4", "--agent.imag_unroll=3"), 240,
              "the large profile with its scans unrolled", ("extra",)),
    Benchmark("rssm_sizes", "benchmarks.rssm_step", ("--sizes=small,large", "--unroll=1,4"),
              240, "latency floor at small and large, scans unrolled 1 and 4 steps",
              ("extra",)),
    Benchmark("rssm_large_graphs", "benchmarks.rssm_step", ("--sizes=large",), 90,
              "large floor with while loops as CUDA graphs", ("extra",), env=GRAPHS),
    Benchmark("rssm_large_nographs", "benchmarks.rssm_step", ("--sizes=large",), 90,
              "large floor with command buffers off", ("extra",),
              env=(("XLA_FLAGS", "--xla_gpu_enable_command_buffer="),)),
    Benchmark("compile_parts_notriton", "benchmarks.compile_parts", PARTS_LARGE, 220,
              "compile_parts with no Triton GEMMs", ("extra",), env=NO_TRITON),
    Benchmark("compile_parts_noautotune", "benchmarks.compile_parts", PARTS_LARGE, 200,
              "compile_parts without autotuning", ("extra",), env=NO_AUTOTUNE),
    Benchmark("compile_nav", "benchmarks.throughput", NAV, 170,
              "xsmall blind_nav's time to first step, a trivial env", ("extra",)),
    Benchmark("compile_nav_notriton", "benchmarks.throughput", NAV, 170,
              "the same with no Triton GEMMs", ("extra",), env=NO_TRITON),
    Benchmark("compile_nav_noautotune", "benchmarks.throughput", NAV, 170,
              "the same without autotuning", ("extra",), env=NO_AUTOTUNE),
    Benchmark("hand_env_spread", "benchmarks.hand_env",
              ("--envs", "1024", "--touch", "92", *HAND, "--spread"), 90,
              "hand env with out-of-step episodes: auto-resets in rounds", ("extra",)),
    Benchmark("hand_env_spread_whole", "benchmarks.hand_env",
              ("--envs", "1024", "--touch", "92", *HAND, "--spread", "--reset", "whole"), 90,
              "the same with whole-batch resets", ("extra",)),
    Benchmark("task_env_spread", "benchmarks.task_env",
              ("--tasks", "blind_pick", "--envs", "1024", "--variants", "cameras", *HAND,
               "--spread"), 70,
              "blind_pick with out-of-step episodes: auto-resets in rounds", ("extra",)),
    Benchmark("task_env_spread_whole", "benchmarks.task_env",
              ("--tasks", "blind_pick", "--envs", "1024", "--variants", "cameras", *HAND,
               "--spread", "--reset", "whole"), 70,
              "the same with whole-batch resets", ("extra",)),
    Benchmark("agent_update", "benchmarks.agent_update",
              ("--env=blind_cube", "--method=scaffolder,dreamerv3", "--size=small,large",
               "--iters=20"), 400,
              "one update and one act step alone, small and large", ("extra",)),
    Benchmark("update_flops", "benchmarks.update_flops",
              ("--env=blind_cube", "--method=scaffolder,dreamerv3", "--size=large",
               "--train_ratio=16", "--num_envs=256"), 90,
              "analytic matmul FLOPs of the large update, by piece (any machine)", ("extra",)),
    Benchmark("scaling", "benchmarks.scaling",
              ("--env=blind_cube", "--method=scaffolder", "--size=small", "--train_ratio=16",
               "--num_envs=16", "--chunk_steps=1024", "--seeds_per_device=1,8"), 600,
              "1 vs all visible GPUs, seeds sharded: scaling efficiency", ("extra",)),
    Benchmark("learn_blind_nav", "experiments.compare",
              ("--env=blind_nav", "--methods=scaffolder,dreamerv3,dreamerv3_privileged",
               "--seeds=4", "--steps=20000", "--eval_every=5000"), 900,
              "blind_nav learning comparison, three methods (scores, no timing claims)",
              ("extra",), out_subdir="learn-blind_nav"),
)


# --------------------------------------------------------------------------------------------
# Choosing
# --------------------------------------------------------------------------------------------


class UnknownBenchmark(ValueError):
    pass


def by_names(table: Sequence[Benchmark], names: Iterable[str]) -> list[Benchmark]:
    """The named benchmarks in the order given; ``UnknownBenchmark`` lists any unknown name."""
    index = {bench.name: bench for bench in table}
    names = [name.strip() for name in names if name.strip()]
    unknown = [name for name in names if name not in index]
    if unknown or not names:
        raise UnknownBenchmark(
            f"unknown benchmark(s) {', '.join(unknown) or '(none named)'}; valid names: "
            f"{', '.join(index)}")
    return [index[name] for name in names]


def for_target(table: Sequence[Benchmark], target: str) -> list[Benchmark]:
    return [bench for bench in table if target in bench.targets]


def list_table(table: Sequence[Benchmark]) -> str:
    """A readable fixed-width table of every benchmark."""
    rows = [("name", "targets", "expected", "measures"), *(
        (b.name, ",".join(b.targets), f"{b.expected_s:.0f} s", b.measures) for b in table)]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    lines = ["  ".join([*(cell.ljust(w) for cell, w in zip(row[:3], widths)), row[3]])
             for row in rows]
    lines.insert(1, "  ".join("-" * w for w in [*widths, len(rows[0][3])]))
    return "\n".join(line.rstrip() for line in lines)


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Outcome:
    name: str
    status: str             # "ok", "failed", "timed out" or "skipped"
    seconds: float = 0.0    # wall time
    records: int = 0
    detail: str = ""
    cpu_s: float = 0.0      # user + system time of the subprocess and its children


def child_env(bench: Benchmark, cache_dir: pathlib.Path,
              base: dict[str, str] | None = None) -> dict[str, str]:
    """The subprocess's environment: ours, the benchmark's variables (XLA flags added to the
    inherited ones), and the persistent compilation cache of a "fresh"/"warm" benchmark."""
    env = dict(os.environ if base is None else base)
    env["PYTHONUNBUFFERED"] = "1"
    for key, value in bench.env:
        if key == "XLA_FLAGS" and env.get(key):
            value = f"{env[key]} {value}"
        env[key] = value
    if bench.cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
    return env


def _line_counts(out: pathlib.Path) -> dict[pathlib.Path, int]:
    return {path: len(path.read_text().splitlines()) for path in out.glob("*.jsonl")}


def new_records(out: pathlib.Path, before: dict[pathlib.Path, int]) -> list[dict]:
    """The records appended to ``out/*.jsonl`` since ``before`` (``_line_counts``); a line
    that is not JSON (cut short when a benchmark was stopped mid-write) is passed over."""
    records = []
    for path in sorted(out.glob("*.jsonl")):
        for line in path.read_text().splitlines()[before.get(path, 0):]:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def _children_cpu_s() -> float:
    """CPU seconds of every waited-for child process so far (a killed benchmark's children,
    reaped by nobody, are not counted)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _stream(pipe, prefix: str, sink) -> None:
    for line in pipe:
        sink.write(f"{prefix}{line}")
        sink.flush()


def run_one(bench: Benchmark, out: pathlib.Path, timeout_s: float, cache_dir: pathlib.Path,
            sink=sys.stdout) -> Outcome:
    """Run one benchmark's subprocess under ``timeout_s``, its output prefixed by its name;
    check the records it appended."""
    if bench.cache == "fresh":
        shutil.rmtree(cache_dir, ignore_errors=True)
    if bench.cache is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    before = _line_counts(out)
    start, cpu_before = time.monotonic(), _children_cpu_s()
    # its own process group, so a timeout also stops the processes it started
    process = subprocess.Popen(bench.command(out), env=child_env(bench, cache_dir),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               process_group=0)
    reader = threading.Thread(target=_stream, args=(process.stdout, f"[{bench.name}] ", sink))
    reader.start()
    try:
        code = process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        code = None
    reader.join()
    seconds, cpu_s = time.monotonic() - start, _children_cpu_s() - cpu_before
    records = new_records(out, before)
    if code is None:
        status, detail = "timed out", f"stopped after {timeout_s:.0f} s"
    elif code != 0:
        status, detail = "failed", f"exit code {code}"
    else:
        problems = report.record_problems(records)
        status, detail = ("failed", "; ".join(problems[:3])) if problems else ("ok", "")
    return Outcome(bench.name, status, seconds, len(records), detail, cpu_s)


Runner = Callable[[Benchmark, float], Outcome]


def run_all(chosen: Sequence[Benchmark], run: Runner, budget_s: float | None = None,
            say: Callable[[str], None] = print) -> list[Outcome]:
    """Run ``chosen`` in order with ``run(bench, timeout_s)``. With a budget, the time spent
    is the sum of the outcomes' seconds; the first benchmark whose expected duration exceeds
    what is left stops the suite, and it and every later one are reported skipped."""
    outcomes, spent = [], 0.0
    for position, bench in enumerate(chosen):
        left = None if budget_s is None else budget_s - spent
        if left is not None and bench.expected_s > left:
            rest = chosen[position:]
            say(f"budget: {bench.name} expects {bench.expected_s:.0f} s, {max(left, 0):.0f} s "
                f"left; skipped: {', '.join(b.name for b in rest)}")
            outcomes.extend(Outcome(b.name, "skipped", detail="budget") for b in rest)
            break
        timeout_s = bench.timeout_s(left)
        say(f"=== {bench.name}: {bench.measures} (expected {bench.expected_s:.0f} s, "
            f"limit {timeout_s:.0f} s)")
        outcome = run(bench, timeout_s)
        spent += outcome.seconds
        say(f"=== {bench.name}: {outcome.status} in {outcome.seconds:.0f} s, "
            f"{outcome.records} record(s){'; ' + outcome.detail if outcome.detail else ''}")
        outcomes.append(outcome)
    return outcomes


def summary(outcomes: Sequence[Outcome]) -> str:
    rows = [f"| {o.name} | {o.status} | {o.seconds:.0f} | {o.cpu_s:.0f} | {o.records} | "
            f"{o.detail or '-'} |" for o in outcomes]
    return "\n".join(["| benchmark | status | seconds | cpu seconds | records | detail |",
                      "|---|---|---|---|---|---|", *rows])


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.suite",
                                     description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--list", action="store_true", help="print the table of benchmarks")
    what.add_argument("--only", metavar="NAME[,NAME]", help="these benchmarks, in this order")
    what.add_argument("--quick", action="store_true",
                      help="CPU smoke: every CPU-capable benchmark at the debug size")
    what.add_argument("--gpu", action="store_true", help="the GPU set, most valuable first")
    parser.add_argument("--budget", type=float, metavar="SECONDS",
                        help="start no benchmark whose expected duration exceeds what is left")
    parser.add_argument("--out", type=pathlib.Path,
                        help="results folder (default benchmarks/results; --quick: a new "
                             "temporary folder)")
    parser.add_argument("--cache_dir", type=pathlib.Path, default=pathlib.Path(DEFAULT_CACHE_DIR),
                        help="persistent compilation cache of the cold/warm benchmarks "
                             "(emptied by the cold one)")
    return parser


def main(argv: Sequence[str] | None = None, table: Sequence[Benchmark] = BENCHMARKS,
         run: Runner | None = None) -> int:
    """``table`` and ``run`` (``run(bench, timeout_s) -> Outcome``) can be replaced, so the
    selection and budget logic is testable without running anything."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.list:
        print(list_table(table))
        return 0
    if args.budget is not None and args.budget <= 0:
        parser.error(f"--budget must be positive, got {args.budget}")
    if args.only:
        try:
            chosen = by_names(table, args.only.split(","))
        except UnknownBenchmark as error:
            print(f"python -m benchmarks.suite: {error}", file=sys.stderr)
            return 2
    else:
        chosen = for_target(table, "quick" if args.quick else "gpu")
    out = args.out
    if out is None:
        out = (pathlib.Path(tempfile.mkdtemp(prefix="benchmarks_quick_")) if args.quick
               else pathlib.Path("benchmarks/results"))
    if run is None:
        def run(bench, timeout_s):
            return run_one(bench, out, timeout_s, args.cache_dir)
    print(f"records go to {out}", flush=True)
    outcomes = run_all(chosen, run, args.budget, say=lambda line: print(line, flush=True))
    print(summary(outcomes))
    bad = [o.name for o in outcomes if o.status in ("failed", "timed out")]
    if bad:
        print(f"failed: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
