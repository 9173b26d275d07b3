"""The host loop: start or resume a run, then chunks until the budget, with logs, evaluations
and checkpoints between them; no host sync happens inside a chunk.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Callable

import jax
import numpy as np

from scaffolder_jax.runtime import distributed, tracking
from scaffolder_jax.runtime.checkpoint import Checkpointer
from scaffolder_jax.runtime.chunk import host_counters
from scaffolder_jax.runtime.compilation import (
    Compiled,
    check_memory,
    compile_run,
    device_memory_limit,
    memory_plan,
    with_evaluation,
)
from scaffolder_jax.runtime.config import POLICIES, RunConfig, RunState, Setup
from scaffolder_jax.runtime.evaluation import run_evaluation
from scaffolder_jax.runtime.logger import Logger, eta_seconds, losses_line, progress_line
from scaffolder_jax.runtime.seeds import abstract_run_state, init_run_state
from scaffolder_jax.runtime.device_turn import StoppedWhileWaiting, device_turn, turn_file
from scaffolder_jax.runtime.signals import RunStopped, StopRequest, handle_stop_signals


def process_logdir(logdir: pathlib.Path) -> pathlib.Path:
    """Where this process logs: the logdir for process 0, ``logdir/process_<i>`` for the other
    processes of a multi-host run (they compute the same records; only one copy is the run's)."""
    if distributed.is_main_process():
        return logdir
    return logdir / f"process_{jax.process_index()}"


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
            f"stopping (a lower learning rate or float32 precision may help).")


def iterations_until(setup: Setup, step: int, target: int) -> int:
    """Iterations (each K batched env steps) needed to reach ``target`` env steps."""
    per_iter = setup.schedule.steps_per_iter * setup.schedule.num_envs
    return max(1, -(-(target - step) // per_iter))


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


LOSSES_EVERY = 5   # chunks between two console lines of the main losses (the first chunk has one)


@dataclasses.dataclass
class Pace:
    """The wall clock of this process's training, for the progress lines: ``started`` when
    ``train`` began (the compile included), and the step and time of the first timed chunk,
    from which the ETA takes its pace."""

    started: float
    first_step: int | None = None
    first_at: float | None = None
    chunks: int = 0

    def begin(self, step: int) -> None:
        if self.first_step is None:
            self.first_step, self.first_at = step, time.monotonic()

    def times(self, step: int, budget: int) -> tuple[float, float | None]:
        """(seconds since ``train`` began, seconds left at the pace so far)."""
        now = time.monotonic()
        return now - self.started, eta_seconds(step, budget, self.first_step, now - self.first_at)


def save_checkpoint(checkpointer: Checkpointer, step: int, state: RunState, logger) -> None:
    """Write the checkpoint at ``step`` and say so: where it went and how long it took."""
    began = time.monotonic()
    checkpointer.save(step, state)
    logger.print(f"checkpoint at env step {step:,} written in {time.monotonic() - began:.1f} s: "
                 f"{shown_path(checkpointer.directory / str(step))}")


def shown_path(path: pathlib.Path) -> str:
    """``path`` relative to the working directory where it lies below it, else absolute."""
    try:
        return str(path.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return str(path)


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


def _start_compiles(setup: Setup, checkpointer, logger) -> tuple[Compiled, RunState]:
    """Check that the run state fits the device, then start compiling (in threads); returns the
    programs and the abstract run state."""
    abstract = abstract_run_state(setup)
    # the state alone, before anything compiles or is allocated; the chunk's temporaries once
    # it has compiled
    check_memory(with_evaluation(memory_plan(abstract), setup, abstract), device_memory_limit(),
                 setup.run.memory_fraction)
    fresh = checkpointer.latest_step() is None  # a resumed run needs no initialiser
    compiled = compile_run(setup, abstract, report=logger.print, fresh=fresh)
    if turn_file() is not None:
        compiled.seconds   # runs taking turns compile every program before the device is theirs
    return compiled, abstract


def _await_compiled(setup: Setup, compiled: Compiled, state: RunState, logger) -> None:
    """Wait for every program, log their times, check the chunk's memory plan."""
    logger.print("compile seconds (time to first chunk): " + ", ".join(
        f"{k} {v:.1f}" for k, v in compiled.seconds.items()))
    plan = memory_plan(state, compiled.chunk)
    check_memory(plan, device_memory_limit(), setup.run.memory_fraction)
    logger.print(f"device memory plan: state {plan['state']:,} B (replay {plan['replay']:,} B), "
                 f"chunk temporaries {plan['temp']:,} B; {setup.schedule}")


def _train_chunk(setup: Setup, compiled: Compiled, state: RunState, num_iters: int,
                 logger, pace: Pace) -> tuple[RunState, dict]:
    """One chunk of ``num_iters`` iterations, then its metrics, a progress line and, every
    ``LOSSES_EVERY`` chunks, a line of the main losses. The rates
    time the chunk alone: the executable is fetched and the input state is ready before the
    clock starts, so neither a compile nor earlier device work is counted."""
    schedule = setup.schedule
    chunk = compiled.chunk
    counters = host_counters(state)   # also waits for the state to be computed
    before = counters["nonfinite"]
    pace.begin(int(counters["env_steps"][0]))
    start = time.perf_counter()
    state, outputs = chunk(state, np.int32(num_iters))
    counters = host_counters(state)  # waits for the chunk
    seconds = time.perf_counter() - start
    step = int(counters["env_steps"][0])
    env_rate = num_iters * schedule.steps_per_iter * schedule.num_envs / seconds
    update_rate = num_iters * schedule.updates_per_iter / seconds
    rates = {"perf/env_steps_per_s": env_rate, "perf/updates_per_s": update_rate}
    records = chunk_records(outputs, counters)
    logger.write_metrics(step, [{**r, **rates} for r in records])
    elapsed, eta = pace.times(step, setup.run.steps)
    logger.print(progress_line(step, setup.run.steps, int(counters["updates"][0]), env_rate,
                               update_rate, len(setup.run.seeds),
                               {"nonfinite": int(counters["nonfinite"].sum())}, elapsed, eta))
    if pace.chunks % LOSSES_EVERY == 0 and (line := losses_line(records)) is not None:
        logger.print(line)
    pace.chunks += 1
    check_nonfinite(counters, setup.run, logger, before)
    return state, counters


def run_record(logdir: pathlib.Path) -> str | None:
    """What each checkpoint records of the run: the config.yaml the command wrote before
    training (None where there is none, or on a process other than the first)."""
    path = logdir / "config.yaml"
    if not distributed.is_main_process() or not path.is_file():
        return None
    return path.read_text()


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
    pace = Pace(started=time.monotonic())
    logdir = pathlib.Path(logdir)
    checkpointer = Checkpointer(logdir / "checkpoints", record=run_record(logdir))
    latest = checkpointer.latest_step()
    if latest is not None and latest >= run.steps:
        (logger or Logger(process_logdir(logdir), run.seeds, tensorboard=False)).print(
            f"the run in {logdir} is already complete ({latest:,} env steps)")
        checkpointer.close()
        return None
    own_logger, logger = logger is None, logger or Logger(
        process_logdir(logdir), run.seeds, tracker=tracking.make_tracker(run.wandb, logdir))
    request = stop or StopRequest(logger.stream)
    try:
        with handle_stop_signals(request):
            return _train_until(setup, logdir, checkpointer, logger, after_evaluation, request,
                                pace)
    finally:
        logger.flush()
        if own_logger:
            logger.close()
        checkpointer.close()


def _train_until(setup: Setup, logdir: pathlib.Path, checkpointer, logger, after_evaluation,
                 request: StopRequest, pace: Pace) -> RunState:
    """``train``'s body: compile, then, with the device (:mod:`device_turn`), restore or
    initialise (while the chunk still compiles) and train."""
    compiled, abstract = _start_compiles(setup, checkpointer, logger)
    try:
        with device_turn(logger.print, lambda: request.requested):
            state = _restore_or_init(setup, checkpointer, abstract, logger, compiled.init)
            return _train_chunks(setup, logdir, checkpointer, logger, after_evaluation, request,
                                 pace, compiled, state)
    except StoppedWhileWaiting:
        stopped = RunStopped(request.signum, checkpointer.latest_step() or 0, logdir, waiting=True)
        logger.print(str(stopped))
        raise stopped from None


def _train_chunks(setup: Setup, logdir: pathlib.Path, checkpointer, logger, after_evaluation,
                  request: StopRequest, pace: Pace, compiled: Compiled,
                  state: RunState) -> RunState:
    """Chunks from ``state`` until the budget, with evaluations and checkpoints."""
    run = setup.run
    saved_step, saved_at = checkpointer.latest_step(), time.monotonic()

    def evaluate(state: RunState, step: int) -> None:
        run_evaluation(setup, compiled, state, logger)
        if after_evaluation is not None:
            after_evaluation(state, step)

    counters = host_counters(state)
    step = evaluated_at = int(counters["env_steps"][0])
    if distributed.is_main_process():   # the config and the launch, at the step it starts from
        logger.write_start(step, run_record(logdir), tracking.last_launch(logdir))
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
                save_checkpoint(checkpointer, step, state, logger)
            stopped = RunStopped(request.signum, step, logdir)
            logger.print(str(stopped))
            raise stopped
        num_iters = min(setup.schedule.iters_per_chunk, iterations_until(setup, step, next_eval),
                        iterations_until(setup, step, run.steps))
        state, counters = _train_chunk(setup, compiled, state, num_iters, logger, pace)
        step = int(counters["env_steps"][0])
        if step >= next_eval:
            evaluate(state, step)
            evaluated_at, next_eval = step, (step // run.eval_every + 1) * run.eval_every
        if step < run.steps and checkpoint_due(run, step, saved_step, saved_at,
                                               time.monotonic()):
            save_checkpoint(checkpointer, step, state, logger)
            saved_step, saved_at = step, time.monotonic()
    if evaluated_at != step:
        evaluate(state, step)
    if checkpointer.latest_step() != step:
        save_checkpoint(checkpointer, step, state, logger)
    return state
