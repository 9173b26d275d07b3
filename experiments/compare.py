"""Train several methods on one task and compare their target-policy scores.

    python -m experiments.compare --env=blind_nav --methods=scaffolder,dreamerv3,\\
        dreamerv3_privileged --seeds=4 [--steps=80000] [--out=DIR] [--plot_only] [FLAGS ...]

For each method in ``--methods`` this runs ``python -m experiments.run --env=ENV --method=M
--seeds=N --logdir=DIR/runs/M [--steps=S] FLAGS ...`` in a subprocess, one method after the
other, and streams its output prefixed with ``[M]``. Every other flag (``--configs=debug``,
``--eval_every=5000``, ``--size=debug``, ``--run.eval_episodes=32``, ``--task.grid_size=5``, ...)
is passed to each of those runs unchanged. ``DIR`` defaults to ``logs/compare/ENV``: the
committed results under ``experiments/results/`` are written only when ``--out`` names them.
``--import_module=MODULE[,MODULE]`` imports modules that register tasks (``envs_mjx.register``)
here, before ``--env`` is checked, and is passed on to every run.

``--concurrent`` starts every method at once, each with an equal share of the accelerator's
memory. ``--take_turns`` starts them at once too, so that their compiles (minutes each for the
large programs, host work) overlap, but each run waits, once compiled and before it allocates
anything, until no other run of the comparison is training, and then has the whole
accelerator (``scaffolder_jax.runtime.device_turn``): for runs that do not fit on it together.
``--wall_budget`` stops every run, training or waiting, at that many seconds from the start.

Rerunning the same command resumes: each run continues from its newest checkpoint, and a run that
has finished returns at once. A method whose run fails is reported and the others still run; the
command then exits with 1. A usage error of a run (exit code 2) stops everything.

Afterwards (or at once with ``--plot_only``, which trains nothing) it summarises every run folder
under ``DIR/runs`` that has a ``scores.jsonl`` (with ``--plot_only``, ``--methods`` may pick
some of them):

- ``DIR/curves.png``: target-policy score against env steps, one line per method: the median over
  seeds, shaded ± the standard error over seeds; only steps that every seed of a run reached.
- ``DIR/summary.json`` and ``DIR/summary.md``: per method the final score, at the last evaluation
  step that every seed reached: mean, standard error (std with ddof=1 / sqrt(n)), median over the
  seeds' mean episode scores, the seed and episode counts behind it; the normalised score
  (score - dreamerv3) / (dreamerv3_privileged - dreamerv3) where both of those runs exist; whether
  the mean ± SE interval overlaps dreamerv3's; each run's model size and env-step budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import pathlib
import shlex
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.stats

from envs_mjx import registry
from . import safe_yaml, settings
from .summarize import episodes_by_step, read_jsonl, scores_by_step
from scaffolder_jax.runtime.device_turn import TURN_VARIABLE
from scaffolder_jax.runtime.logger import standard_error

LOW, HIGH = "dreamerv3", "dreamerv3_privileged"  # the normalisation's 0 and 1
POLICY = "target"  # the policy a method deploys, so the one compared
# experiments.run flags that this command sets itself for each method (--env, --seeds and --steps
# are its own flags, so they never reach the passthrough).
RESERVED = ("--method", "--logdir")
# Where a comparison goes unless --out says otherwise: beside the run command's default logdirs,
# never into the committed results.
DEFAULT_OUT = pathlib.Path("logs/compare")
TURN_FILE = "device_turn.lock"   # in --out: the lock that runs taking turns share


class UsageError(Exception):
    """Bad command-line input: one ``error:`` line and exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the usage and exit from inside main
        raise UsageError(message)


@dataclasses.dataclass(frozen=True)
class Run:
    name: str
    logdir: pathlib.Path
    config: dict
    seeds: tuple[int, ...]
    scores: dict[int, dict[int, float]]   # step -> seed -> mean episode score
    episodes: dict[int, dict[int, int]]   # step -> seed -> episodes behind that score


# --------------------------------------------------------------------------------------------
# Reading runs
# --------------------------------------------------------------------------------------------


def read_run(logdir: pathlib.Path) -> Run | None:
    """One ``experiments.run`` folder, or None where it has no ``scores.jsonl`` yet."""
    scores_path = logdir / "scores.jsonl"
    if not scores_path.exists():
        return None
    config = safe_yaml.load_mapping_or_warn(logdir / "config.yaml",
                                            lambda line: print(line, file=sys.stderr))
    run_config = config.get("run") or {}
    records = read_jsonl(scores_path)
    scores = scores_by_step(records, POLICY)
    # The config names every seed, including one that never got evaluated; without it only the
    # seeds seen can count.
    seeds = run_config.get("seeds") or sorted({s for per_seed in scores.values() for s in per_seed})
    return Run(name=logdir.name, logdir=logdir, config=config,
               seeds=tuple(int(s) for s in seeds), scores=scores,
               episodes=episodes_by_step(records, POLICY, run_config.get("eval_episodes")))


def method_order(name: str) -> tuple[int, str]:
    methods = settings.ALL_METHODS
    return (methods.index(name) if name in methods else len(methods), name)


def read_runs(runs_dir: pathlib.Path) -> list[Run]:
    """Every run under ``runs_dir`` that has scores, in ``settings.ALL_METHODS`` order."""
    if not runs_dir.is_dir():
        return []
    folders = sorted((p for p in runs_dir.iterdir() if p.is_dir()),
                     key=lambda p: method_order(p.name))
    return [run for run in map(read_run, folders) if run is not None]


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


def complete_steps(run: Run) -> list[int]:
    """Evaluation steps that every seed of the run reached: a step some seeds have not reached
    yet would mix seeds and bias the statistic towards the faster ones."""
    return sorted(step for step, per_seed in run.scores.items()
                  if set(run.seeds) <= set(per_seed))


def curve(run: Run) -> tuple[list[int], list[float], list[float]]:
    """(steps, median over seeds, standard error over seeds) at the run's complete steps."""
    steps = complete_steps(run)
    values = [[run.scores[step][seed] for seed in run.seeds] for step in steps]
    return (steps, [statistics.median(v) for v in values], [standard_error(v) for v in values])


CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 10_000
IQM_MIN_SEEDS = 5  # the interquartile mean trims a quarter at each end: too few seeds below this


def iqm(values, axis=-1):
    """Interquartile mean: the mean of the middle half (scipy's 25% trimmed mean)."""
    return scipy.stats.trim_mean(values, 0.25, axis=axis)


def bootstrap_interval(values: list[float], statistic) -> list[float] | None:
    """Percentile bootstrap 95% interval of ``statistic`` over the seeds (scipy.stats.bootstrap,
    a fixed generator so that a summary redrawn from the same runs is the same); None below two
    seeds."""
    if len(values) < 2:
        return None
    result = scipy.stats.bootstrap((np.asarray(values, float),), statistic,
                                   n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE,
                                   method="percentile", rng=np.random.default_rng(0))
    interval = result.confidence_interval
    return [float(interval.low), float(interval.high)]


def permutation_p_value(values: list[float], reference: list[float]) -> float | None:
    """Two-sided permutation test of the difference of the seeds' mean scores (exact where the
    splits are few, as with a handful of seeds per method); None below two seeds a side."""
    if len(values) < 2 or len(reference) < 2:
        return None
    result = scipy.stats.permutation_test(
        (np.asarray(values, float), np.asarray(reference, float)),
        lambda a, b, axis: np.mean(a, axis=axis) - np.mean(b, axis=axis),
        permutation_type="independent", alternative="two-sided", vectorized=True,
        n_resamples=BOOTSTRAP_RESAMPLES, rng=np.random.default_rng(0))
    return float(result.pvalue)


def final_result(run: Run) -> dict:
    """The run's score at its last complete evaluation step (null fields where it has none)."""
    config_run = run.config.get("run") or {}
    result = {"logdir": str(run.logdir), "size": run.config.get("size"),
              "run_steps": config_run.get("steps"), "seeds": len(run.seeds), "step": None,
              "mean": None, "se": None, "median": None, "mean_ci": None, "median_ci": None,
              "iqm": None, "iqm_ci": None, "per_seed": {},
              "episodes_per_seed": {}, "episodes": None}
    steps = complete_steps(run)
    if not steps:
        return result
    step = steps[-1]
    values = [run.scores[step][seed] for seed in run.seeds]
    episodes = {seed: run.episodes.get(step, {}).get(seed) for seed in run.seeds}
    known = [count for count in episodes.values() if count is not None]
    enough_for_iqm = len(values) >= IQM_MIN_SEEDS
    result.update(step=step, mean=statistics.fmean(values), se=standard_error(values),
                  median=statistics.median(values),
                  mean_ci=bootstrap_interval(values, np.mean),
                  median_ci=bootstrap_interval(values, np.median),
                  iqm=float(iqm(values)) if enough_for_iqm else None,
                  iqm_ci=bootstrap_interval(values, iqm) if enough_for_iqm else None,
                  per_seed={seed: run.scores[step][seed] for seed in run.seeds},
                  episodes_per_seed=episodes,
                  episodes=sum(known) if len(known) == len(episodes) else None)
    return result


def normalise(value: float | None, low: float | None, high: float | None) -> float | None:
    """(value - low) / (high - low); None where a value is missing or high equals low."""
    if value is None or low is None or high is None or high == low:
        return None
    return (value - low) / (high - low) + 0.0  # + 0.0: no -0.0 when high < low


def intervals_overlap(a: dict, b: dict) -> bool | None:
    """Whether the mean ± SE intervals of two final results overlap (touching counts)."""
    if a["mean"] is None or b["mean"] is None:
        return None
    return a["mean"] - a["se"] <= b["mean"] + b["se"] and b["mean"] - b["se"] <= a["mean"] + a["se"]


def summarise(runs: list[Run]) -> dict[str, dict]:
    """method -> final result with ``normalised``, ``normalised_median`` and
    ``overlaps_dreamerv3`` (null where the reference runs are missing)."""
    results = {run.name: final_result(run) for run in runs}
    low, high = results.get(LOW), results.get(HIGH)
    for name, result in results.items():
        both = low is not None and high is not None
        result["normalised"] = (normalise(result["mean"], low["mean"], high["mean"])
                                if both else None)
        result["normalised_median"] = (normalise(result["median"], low["median"],
                                                 high["median"]) if both else None)
        result["overlaps_dreamerv3"] = (intervals_overlap(result, low)
                                        if low is not None and name != LOW else None)
        result["p_vs_dreamerv3"] = (
            permutation_p_value(list(result["per_seed"].values()),
                                list(low["per_seed"].values()))
            if low is not None and name != LOW else None)
    return results


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


def _number(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _episodes_cell(result: dict) -> str:
    counts = list(result["episodes_per_seed"].values())
    if not counts or None in counts:
        return "-"
    per_seed = str(counts[0]) if len(set(counts)) == 1 else ", ".join(map(str, counts))
    return f"{per_seed} / {result['episodes']:,}"


def _interval(interval: list[float] | None) -> str:
    return "" if interval is None else f" [{interval[0]:.3f}, {interval[1]:.3f}]"


def summary_markdown(env: str, command: str, results: dict[str, dict]) -> str:
    lines = [f"# {env}: final target-policy scores", "", "Produced by:", "",
             f"    {command}", "",
             "| method | size | env steps per run | final step | seeds | episodes per seed / "
             "total | median [95% CI] | normalised (median) | mean ± SE [95% CI] | "
             "normalised (mean) | IQM [95% CI] | p vs dreamerv3 | overlaps dreamerv3 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        steps = "-" if r["run_steps"] is None else f"{r['run_steps']:,}"
        final = "-" if r["step"] is None else f"{r['step']:,}"
        mean = ("-" if r["mean"] is None
                else f"{r['mean']:.3f} ± {r['se']:.3f}{_interval(r.get('mean_ci'))}")
        median = ("-" if r["median"] is None
                  else f"{r['median']:.3f}{_interval(r.get('median_ci'))}")
        middle = ("-" if r.get("iqm") is None
                  else f"{r['iqm']:.3f}{_interval(r.get('iqm_ci'))}")
        overlap = {True: "yes", False: "no", None: "-"}[r["overlaps_dreamerv3"]]
        lines.append(f"| {name} | {r['size'] or '-'} | {steps} | {final} | {r['seeds']} | "
                     f"{_episodes_cell(r)} | {median} | {_number(r['normalised_median'])} | "
                     f"{mean} | {_number(r['normalised'])} | {middle} | "
                     f"{_number(r.get('p_vs_dreamerv3'))} | {overlap} |")
    low, high = results.get(LOW), results.get(HIGH)
    if low and high and low["median"] is not None and high["median"] is not None and (
            high["median"] <= low["median"] or intervals_overlap(high, low)):
        lines += ["", f"**Warning**: the upper bound is not clearly above the lower bound "
                      f"({HIGH} median {high['median']:.3f}, mean {high['mean']:.3f} ± "
                      f"{high['se']:.3f}; {LOW} median {low['median']:.3f}, mean "
                      f"{low['mean']:.3f} ± {low['se']:.3f}), so the normalised scores, which "
                      f"divide by their gap, measure little."]
    lines += ["",
              f"Scores are the env's {score_name(env)}. Each seed's score is its mean episode "
              "score at the final step, the last "
              "evaluation step that every seed of the run reached; median, mean, standard error "
              "(std with ddof=1 / sqrt(n)) and interquartile mean (IQM, from "
              f"{IQM_MIN_SEEDS} seeds) are over seeds, with percentile-bootstrap 95% "
              f"confidence intervals ({BOOTSTRAP_RESAMPLES:,} resamples of the seeds). "
              f"Normalised: (score - {LOW}) / ({HIGH} - {LOW}), from the medians (the paper's "
              "measure) or the means, where both of those runs exist. p vs "
              f"{LOW}: two-sided permutation test of the difference of mean seed scores. "
              f"Overlaps {LOW}: whether the mean ± SE intervals overlap.", ""]
    return "\n".join(lines)


def summary_json(env: str, command: str, results: dict[str, dict]) -> str:
    return json.dumps({"env": env, "command": command, "policy": POLICY, "methods": results},
                      indent=2) + "\n"


def score_name(env: str) -> str:
    """What the env's score measures ("success rate", "return", ...)."""
    try:
        return registry.task_class(env).score_name
    except ValueError:  # an env this checkout does not know
        return "score"


def explore_curve(run: Run) -> tuple[list[int], list[float]]:
    """π⁺'s median over seeds at the steps where every seed evaluated it (none for methods
    without a privileged policy)."""
    records = read_jsonl(run.logdir / "scores.jsonl") if run.logdir.exists() else []
    scores = scores_by_step(records, "explore")
    steps = sorted(step for step, per_seed in scores.items() if set(run.seeds) <= set(per_seed))
    return steps, [statistics.median(scores[step][seed] for seed in run.seeds) for step in steps]


LOG_AXIS_RATIO = 10  # runs whose budgets differ this much share a log x-axis


def needs_log_axis(last_steps: list[int]) -> bool:
    """Whether the runs' final steps differ by ``LOG_AXIS_RATIO`` or more."""
    positive = [step for step in last_steps if step > 0]
    return bool(positive) and max(positive) >= LOG_AXIS_RATIO * min(positive)


def plot_curves(runs: list[Run], env: str, path: pathlib.Path,
                references: tuple[tuple[str, float], ...] = ()):
    """``curves.png``; ``references``: (label, score) pairs drawn as dotted horizontal lines,
    (a task's optimum, a random policy's score). Returns the figure."""
    # Figure with the Agg canvas directly: no pyplot, so no global backend or figure state.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4.5), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    last_steps = []
    for run in runs:
        steps, medians, errors = curve(run)
        if not steps:
            continue
        last_steps.append(steps[-1])
        line, = axes.plot(steps, medians, marker="o", markersize=3,
                          label=f"{run.name} (n={len(run.seeds)})")
        axes.fill_between(steps, [m - e for m, e in zip(medians, errors)],
                          [m + e for m, e in zip(medians, errors)], color=line.get_color(),
                          alpha=0.2, linewidth=0)
        explore_steps, explore_medians = explore_curve(run)
        if explore_steps:
            axes.plot(explore_steps, explore_medians, linestyle="--", color=line.get_color(),
                      label=f"{run.name} π⁺ (privileged, not deployed)")
    for (label, value), style in zip(references, itertools.cycle([":", "-.", (0, (1, 4))])):
        axes.axhline(value, linestyle=style, color="0.3", linewidth=1.2,
                     label=f"{label} ({value:g})")
    if needs_log_axis(last_steps):
        axes.set_xscale("symlog", linthresh=min(s for s in last_steps if s > 0) / 10)
    axes.set_title(f"{env}: median over seeds ± standard error")
    axes.set_xlabel("env steps")
    axes.set_ylabel(f"{score_name(env)} (target policy unless marked)")
    if axes.lines:
        axes.legend(fontsize="small")
    axes.grid(alpha=0.3)
    figure.savefig(path, dpi=120)
    return figure


def write_summary(runs: list[Run], env: str, command: str, out: pathlib.Path,
                  references: tuple[tuple[str, float], ...] = ()) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = summarise(runs)
    plot_curves(runs, env, out / "curves.png", references)
    (out / "summary.json").write_text(summary_json(env, command, results))
    (out / "summary.md").write_text(summary_markdown(env, command, results))
    return results


# --------------------------------------------------------------------------------------------
# Running the methods
# --------------------------------------------------------------------------------------------

# How a stopped child ends: experiments.run writes a checkpoint and exits 128 + the signal.
STOPPED_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM)
POLL_S = 0.5


class Process(Protocol):
    """What the scheduler needs of a started run (``subprocess.Popen`` has it)."""

    def poll(self) -> int | None: ...
    def wait(self) -> int: ...
    def send_signal(self, signum: int) -> None: ...
    def kill(self) -> None: ...


Launcher = Callable[[str, list[str], dict[str, str]], Process]


def child_command(env: str, method: str, seeds: str, logdir: pathlib.Path, steps: str | None,
                  passthrough: list[str], import_module: str = "") -> list[str]:
    command = [sys.executable, "-m", f"{__package__}.run", f"--env={env}", f"--method={method}",
               f"--seeds={seeds}", f"--logdir={logdir}"]
    if import_module:  # a registered task exists in the run's process only once imported there
        command.append(f"{settings.IMPORT_FLAG}={import_module}")
    if steps is not None:
        command.append(f"--steps={steps}")
    return command + list(passthrough)


def child_environment(concurrent_runs: int, turn_file: pathlib.Path | None = None
                      ) -> dict[str, str]:
    """Variables a run gets on top of ours. Runs sharing one accelerator must not each take
    JAX's default 75% of its memory up front: each gets an equal share of 90% unless the
    user set the share. Runs taking turns (``turn_file``) hold the device one at a time, so
    each may use 90% of it, but none may take memory before its turn."""
    extra = {"PYTHONUNBUFFERED": "1"}  # progress lines arrive as they are printed
    if turn_file is not None:
        extra[TURN_VARIABLE] = str(turn_file)
        if "XLA_PYTHON_CLIENT_PREALLOCATE" not in os.environ:
            extra["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
        if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in os.environ:
            extra["XLA_PYTHON_CLIENT_MEM_FRACTION"] = "0.900"   # JAX's default is 75%
    elif concurrent_runs > 1 and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in os.environ:
        extra["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 / concurrent_runs:.3f}"
    return extra


_print_lock = threading.Lock()


def _stream(method: str, lines) -> None:
    for line in lines:
        with _print_lock:
            print(f"[{method}] {line.rstrip()}", flush=True)


def start_method(method: str, command: list[str], extra_env: dict[str, str]) -> Process:
    """Start one method's training command; a thread streams its output prefixed with
    ``[method]``. The returned process's ``wait`` also waits for the last line."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, bufsize=1, env={**os.environ, **extra_env})
    thread = threading.Thread(target=_stream, args=(method, process.stdout), daemon=True)
    thread.start()
    wait = process.wait

    def wait_for_output(*args, **kwargs):
        code = wait(*args, **kwargs)
        thread.join()
        return code

    process.wait = wait_for_output
    return process


def run_method(method: str, command: list[str]) -> int:
    """Run one method's training command, streaming its output; its exit code."""
    return start_method(method, command, child_environment(1)).wait()


@dataclasses.dataclass
class Schedule:
    """How the methods' runs share the machine and the clock."""

    parallel: int                  # runs at a time (1: one after the other)
    deadline: float | None         # time.monotonic() at which every run is stopped
    grace_s: float                 # after the stop signal, before a run is killed
    summary_every_s: float         # between summaries written while runs train
    write_summary: Callable[[], None]
    turn_file: pathlib.Path | None = None   # runs started together train one at a time


@dataclasses.dataclass
class Outcome:
    codes: dict[str, int]          # method -> exit code, for the runs that started
    stopped: list[str]             # stopped by the wall-clock budget (resumable)
    skipped: list[str]             # never started: the budget ran out first
    usage_error: str | None = None  # the method whose run rejected its arguments


class _Scheduler:
    """The state of :func:`run_methods`: runs waiting, runs live, and when they are stopped."""

    def __init__(self, jobs: list[tuple[str, list[str]]], schedule: Schedule, launch: Launcher):
        self.jobs, self.schedule, self.launch = jobs, schedule, launch
        self.pending, self.live = list(jobs), {}
        self.outcome = Outcome(codes={}, stopped=[], skipped=[])
        self.extra_env = child_environment(min(schedule.parallel, len(jobs)),
                                           schedule.turn_file)
        self.kill_at: float | None = None
        self.next_summary = time.monotonic() + schedule.summary_every_s
        self.terminated = threading.Event()   # SIGTERM reached this command

    def stop_all(self, now: float) -> None:
        self.kill_at = now + self.schedule.grace_s
        self.outcome.skipped.extend(method for method, _ in self.pending)
        self.pending.clear()
        for method, process in self.live.items():
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                self.outcome.stopped.append(method)

    def step(self) -> None:
        now = time.monotonic()
        deadline = self.schedule.deadline
        if self.kill_at is None and ((deadline is not None and now >= deadline)
                                     or self.terminated.is_set()):
            reason = ("terminated" if self.terminated.is_set()
                      else "the wall-clock budget is spent")
            print(f"== {reason}: stopping every run (each writes a checkpoint; rerun the same "
                  f"command to resume)", flush=True)
            self.stop_all(now)
        while self.pending and len(self.live) < self.schedule.parallel:
            method, command = self.pending.pop(0)
            print(f"== method {len(self.jobs) - len(self.pending)}/{len(self.jobs)}: {method} "
                  f"-> {_logdir_of(command)}", flush=True)
            self.live[method] = self.launch(method, command, self.extra_env)
        for method, process in list(self.live.items()):
            if process.poll() is None:
                continue
            code = self.outcome.codes[method] = process.wait()
            del self.live[method]
            if code == 2 and self.outcome.usage_error is None:
                self.outcome.usage_error = method
                if self.kill_at is None:
                    self.stop_all(now)
        if self.kill_at is not None and now >= self.kill_at:
            for process in self.live.values():
                process.kill()
        if self.live and now >= self.next_summary:
            self.schedule.write_summary()
            self.next_summary = now + self.schedule.summary_every_s
        if self.live:
            time.sleep(POLL_S)

    def wait_for_live(self) -> None:
        """After Ctrl-C, which reached the runs too (one process group): they are writing
        their checkpoints, so wait for them; a second Ctrl-C ends this command at once."""
        print("== interrupted: waiting for the runs to write their checkpoints", flush=True)
        self.outcome.skipped.extend(method for method, _ in self.pending)
        self.pending.clear()
        for method, process in list(self.live.items()):
            self.outcome.codes[method] = process.wait()
            self.outcome.stopped.append(method)
            del self.live[method]


def run_methods(jobs: list[tuple[str, list[str]]], schedule: Schedule,
                launch: Launcher = start_method) -> Outcome:
    """Run ``jobs`` (method, command), ``schedule.parallel`` at a time, until each has ended.

    At the deadline (or on SIGTERM) every live run gets SIGTERM: it finishes its chunk,
    writes a checkpoint and exits 143, so rerunning the command resumes it; it is killed
    ``grace_s`` later if it is still there, and jobs not yet started are skipped. A run that
    rejects its arguments (exit 2) stops the others the same way. Summaries are written every
    ``summary_every_s`` while runs train, so a machine that goes away still leaves curves up
    to the last evaluation."""
    scheduler = _Scheduler(jobs, schedule, launch)
    in_main_thread = threading.current_thread() is threading.main_thread()
    if in_main_thread:
        previous = signal.signal(signal.SIGTERM, lambda *_: scheduler.terminated.set())
    try:
        while scheduler.pending or scheduler.live:
            try:
                scheduler.step()
            except KeyboardInterrupt:
                scheduler.wait_for_live()
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
    outcome = scheduler.outcome
    # a run that ended on its own before the signal reached it was not stopped
    outcome.stopped = [method for method in outcome.stopped
                       if outcome.codes.get(method) in STOPPED_CODES
                       or outcome.codes.get(method, 0) < 0]
    return outcome


def _logdir_of(command: list[str]) -> str:
    return next(a.split("=", 1)[1] for a in command if a.startswith("--logdir="))


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def valid_envs() -> list[str]:
    return [env for env in registry.list_envs() if settings.has_task_settings(env)]


def build_parser() -> argparse.ArgumentParser:
    # No abbreviations: a passthrough flag such as --step or --method must not be taken for one
    # of ours.
    parser = _Parser(prog=f"python -m {__package__}.compare", allow_abbrev=False,
                     description=__doc__.split("\n\n")[0],
                     epilog=f"Other flags are passed to every {__package__}.run call.")
    parser.add_argument("--env", required=True, help=f"task ({', '.join(valid_envs())})")
    parser.add_argument(settings.IMPORT_FLAG, default="", metavar="MODULE[,MODULE]",
                        help="modules to import first (here and in every run), for the tasks "
                             "they add with envs_mjx.register")
    parser.add_argument("--methods", default="",
                        help="comma-separated methods "
                             f"({', '.join(settings.ALL_METHODS)})")
    parser.add_argument("--seeds", help="seeds per method: a count (4) or a list (0,3,7)")
    parser.add_argument("--steps", help="env-step budget of each run (default: the task's)")
    parser.add_argument("--out", type=pathlib.Path,
                        help="output folder (default logs/compare/<env>)")
    parser.add_argument("--plot_only", action="store_true",
                        help="train nothing; summarise the runs under <out>/runs")
    parser.add_argument("--concurrent", action="store_true",
                        help="train every method at once, as parallel processes on the same "
                             "machine (each with an equal share of the accelerator's memory)")
    parser.add_argument("--reference", default="", metavar="LABEL=SCORE[,LABEL=SCORE]",
                        help="dotted horizontal lines on curves.png, e.g. 'blind optimum=0.833,"
                             "random walk=0.326'")
    parser.add_argument("--take_turns", action="store_true",
                        help="start every method at once so that their compiles overlap, but "
                             "let them train one at a time, each with the whole accelerator "
                             "(for runs that do not fit its memory together)")
    parser.add_argument("--wall_budget", type=float, default=0.0,
                        help="seconds from the start after which every run is stopped with a "
                             "checkpoint and the summary written (0: no limit); rerunning the "
                             "command resumes")
    parser.add_argument("--grace", type=float, default=300.0,
                        help="seconds a stopped run gets to write its checkpoint before it is "
                             "killed")
    parser.add_argument("--summary_every", type=float, default=120.0,
                        help="seconds between the curves and summaries written while runs train")
    return parser


def parse_methods(text: str) -> list[str]:
    names = list(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    unknown = [m for m in names if m not in settings.ALL_METHODS]
    if unknown:
        raise UsageError(f"--methods: unknown method(s) {', '.join(unknown)}; valid methods: "
                         f"{', '.join(settings.ALL_METHODS)}")
    return names


def parse_references(text: str) -> tuple[tuple[str, float], ...]:
    """``LABEL=SCORE[,LABEL=SCORE]`` → ((label, score), ...)."""
    references = []
    for item in (part.strip() for part in text.split(",") if part.strip()):
        label, _, value = item.rpartition("=")
        try:
            score = float(value)
        except ValueError:
            score = math.nan
        if not label.strip() or not math.isfinite(score):
            raise UsageError(f"--reference: {item!r} is not LABEL=SCORE (a label and a finite "
                             f"number), e.g. --reference='blind optimum=0.833,random walk=0.326'")
        references.append((label.strip(), score))
    return tuple(references)


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    try:  # before the parser is built: its help and the --env check list registered tasks
        settings.import_modules(settings.import_module_flag(argv))
    except settings.UsageError as error:
        raise UsageError(str(error)) from None
    args, passthrough = build_parser().parse_known_args(argv)
    if args.env not in valid_envs():
        raise UsageError(f"--env={args.env}: unknown env; valid envs: {', '.join(valid_envs())}")
    args.methods = parse_methods(args.methods)
    args.reference = parse_references(args.reference)
    if not args.plot_only:
        if not args.methods:
            raise UsageError("--methods: name at least one method; valid methods: "
                             f"{', '.join(settings.ALL_METHODS)}")
        if args.seeds is None:
            raise UsageError("--seeds: required unless --plot_only, e.g. --seeds=4")
    for item in passthrough:
        if item.split("=")[0] in RESERVED:
            raise UsageError(f"{item.split('=')[0]}: set by this command for each method "
                             f"(use --out for the output folder)")
    for name in ("wall_budget", "grace", "summary_every"):
        value = getattr(args, name)
        if not math.isfinite(value) or value < 0 or (name == "summary_every" and value == 0):
            valid = "a number of seconds > 0" if name == "summary_every" else \
                "a number of seconds >= 0"
            raise UsageError(f"--{name}={value:g}: must be {valid}")
    args.out = args.out or DEFAULT_OUT / args.env
    return args, passthrough


def main(argv: list[str] | None = None, launch: Launcher = start_method) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    started = time.monotonic()
    try:
        args, passthrough = parse(argv)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    runs_dir = args.out / "runs"
    command = shlex.join(["python", "-m", f"{__package__}.compare", *argv])

    def summarise_runs(final: bool) -> list[Run]:
        runs = read_runs(runs_dir)
        if args.plot_only and args.methods:
            runs = [run for run in runs if run.name in args.methods]
        other_env = [run.name for run in runs if run.config.get("env", args.env) != args.env]
        if other_env and final:
            print(f"note: left out runs of another env than {args.env}: {', '.join(other_env)}")
        runs = [run for run in runs if run.name not in other_env]
        if runs:
            write_summary(runs, args.env, command, args.out, args.reference)
        return runs

    outcome = Outcome(codes={}, stopped=[], skipped=[])
    if not args.plot_only:
        jobs = [(method, child_command(args.env, method, args.seeds, runs_dir / method,
                                       args.steps, passthrough, args.import_module))
                for method in args.methods]
        turn_file = None
        if args.take_turns:
            args.out.mkdir(parents=True, exist_ok=True)
            turn_file = args.out / TURN_FILE
        schedule = Schedule(parallel=len(jobs) if args.concurrent or args.take_turns else 1,
                            deadline=started + args.wall_budget if args.wall_budget else None,
                            grace_s=args.grace, summary_every_s=args.summary_every,
                            write_summary=lambda: summarise_runs(final=False),
                            turn_file=turn_file)
        outcome = run_methods(jobs, schedule, launch)
        if outcome.usage_error is not None:
            print(f"error: {__package__}.run rejected the arguments for {outcome.usage_error} "
                  f"(exit code 2; its message is above)", file=sys.stderr)
            return 2
    failed = [(method, code) for method, code in outcome.codes.items()
              if code != 0 and method not in outcome.stopped]
    for method, code in failed:
        print(f"== {method} failed with exit code {code}", flush=True)
    if outcome.stopped or outcome.skipped:
        stopped = ", ".join(outcome.stopped) or "none"
        skipped = ", ".join(outcome.skipped) or "none"
        print(f"== stopped at the wall-clock budget: {stopped}; not started: {skipped}. The "
              f"summary covers what was evaluated; rerun the same command to resume.",
              flush=True)
    runs = summarise_runs(final=True)
    if runs:
        print(f"== wrote {args.out / 'curves.png'}, {args.out / 'summary.json'}, "
              f"{args.out / 'summary.md'}\n")
        print((args.out / "summary.md").read_text(), flush=True)
    else:
        print(f"error: no run folder with a scores.jsonl under {runs_dir}"
              + ("; train first (without --plot_only)" if args.plot_only else ""),
              file=sys.stderr)
    if failed:
        details = ", ".join(f"{method} (exit code {code})" for method, code in failed)
        print(f"error: failed: {details}", file=sys.stderr)
        return 1
    return 0 if runs else (2 if args.plot_only else 1)


if __name__ == "__main__":
    raise SystemExit(main())
