"""Train one method on one task: ``python -m experiments.run --env=blind_cube``.

Defaults come from the task's settings (``experiments/settings.py``: model size, train ratio,
budget, replay size, envs, evaluation cadence); ``experiments/experiment.py`` resolves the flags
into one tree of frozen dataclasses (``Experiment``: ``run``, ``agent``, ``task``) and builds
the run's ``Setup`` from it.

The resolved tree is written to ``<logdir>/config.yaml`` and recorded in each checkpoint.
Rerunning the same command (same logdir) resumes from the newest checkpoint, checked against
that record; ``--resume_with_changes`` lets the learning rates, precision and loss scales
differ (``experiments/resume_changes.py``). One process writes a logdir at a time
(``scaffolder_jax/logdir_lock.py``). Bad input exits with code 2 naming the valid choices.

Devices: the seeds are sharded over all visible devices (``--devices=N``: the first N; the seed
count must be a multiple of N), each seed's envs as well over ``--run.env_devices`` of them. The
same command runs on 1 or N devices, and a run may resume on another number of devices. With the
multi-host environment variables set (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``, or a multi-task Slurm/Open MPI job), every host runs the same command and
``jax.distributed`` joins them (``scaffolder_jax.runtime.distributed``).
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before the imports below: a Ctrl-C in them exits quietly
    from . import quiet_interrupt
    quiet_interrupt.install()

import dataclasses
import os
import pathlib
import shlex
import sys
import time

import yaml

from . import console, resume_changes
from .experiment import (RESUMABLE_CHANGES, Experiment, build, build_parser, expand_argv,
                         join_values, parse_args)
from .settings import UsageError
from scaffolder_jax import logdir_lock
from scaffolder_jax.checks import INT32_MAX
from scaffolder_jax.ppo.config import MODEL_FREE_METHODS
from scaffolder_jax.runtime import checkpoint as checkpoint_lib
from scaffolder_jax.runtime import tracking


# --------------------------------------------------------------------------------------------
# Resuming
# --------------------------------------------------------------------------------------------


def to_plain(value):
    """Dataclasses -> dicts, tuples -> lists (YAML-safe)."""
    if dataclasses.is_dataclass(value):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    return value


def _flatten(tree: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def field_default(experiment: Experiment, dotted: str):
    """The declared default of the config field at ``dotted`` (None where it has none). A field
    added after a run began is missing from its config.yaml and ran as this default."""
    *groups, name = dotted.split(".")
    node = experiment
    for group in groups:
        node = getattr(node, group, None)
    if not dataclasses.is_dataclass(node):
        return None
    for field in dataclasses.fields(node):
        if field.name == name and field.default is not dataclasses.MISSING:
            return to_plain(field.default)
    return None


LOG_FILES = ("metrics.jsonl", "scores.jsonl")


def _config_changes(old: dict, new: dict, experiment: Experiment) -> list[str]:
    """The flattened keys whose values differ, except ``RESUMABLE_CHANGES``."""
    return sorted(k for k in set(old) | set(new)
                  if old.get(k, field_default(experiment, k)) != new.get(k)
                  and k not in RESUMABLE_CHANGES)


def _describe(changed: list[str], old: dict, new: dict) -> str:
    return "; ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed[:10])


def check_resume_config(logdir: pathlib.Path, experiment: Experiment,
                        allow_changes: bool = False) -> dict[str, tuple]:
    """A logdir with checkpoints may only be resumed with the config recorded in its newest
    checkpoint (up to ``RESUMABLE_CHANGES``; with ``allow_changes``, also the settings
    ``resume_changes.sound_on_resume`` names, which are returned as ``{key: (old, new)}``).
    One with logs but no checkpoint (a run stopped before its first) starts over only with the
    same config, which writes the same logs again; any other run there would overwrite logs it
    cannot reproduce, so it is refused. A damaged config is one UsageError."""
    try:
        return _check_resume_config(logdir, experiment, allow_changes)
    except resume_changes.ResumeRefused as error:
        raise UsageError(str(error)) from None


def _check_resume_config(logdir: pathlib.Path, experiment: Experiment,
                         allow_changes: bool) -> dict[str, tuple]:
    path = logdir / "config.yaml"
    new = _flatten(to_plain(experiment))
    if not checkpoint_lib.finished_steps(logdir / "checkpoints"):
        logs = [name for name in LOG_FILES
                if (logdir / name).exists() and (logdir / name).stat().st_size > 0]
        if not logs:
            return {}  # nothing there to lose
        old = _flatten(resume_changes.load_config_yaml(logdir)) if path.exists() else None
        changed = _config_changes(old, new, experiment) if old is not None else None
        if changed == [] or (allow_changes and changed
                             and all(map(resume_changes.sound_on_resume, changed))):
            # the same run, stopped before its first checkpoint: it starts over (with the
            # changes asked for), and removes what it logged before
            return {}
        reason = ("no config.yaml says which run wrote them" if old is None
                  else f"they are of a run with another config ({_describe(changed, old, new)})")
        raise UsageError(f"{logdir} holds logs ({', '.join(logs)}) but no checkpoint to "
                         f"resume, and {reason}; a run there would overwrite them. Choose "
                         f"another --logdir, or delete the folder to start over")
    if not path.exists():
        raise UsageError(f"{logdir} holds checkpoints but no config.yaml to check them against; "
                         f"put the run's config.yaml back, or choose another --logdir")
    old_nested, source = resume_changes.trusted_config(logdir)
    old = _flatten(old_nested)
    # config.yaml must still say what the checkpoints hold (up to what may change on resume):
    # an edited one would misstate the run, and a resume never trusts it over the record
    written = _flatten(resume_changes.load_config_yaml(logdir))
    edited = [key for key in _config_changes(old, written, experiment)
              if not resume_changes.sound_on_resume(key)]
    if edited and source != str(path):
        raise UsageError(f"{path} no longer matches the config recorded in the checkpoints "
                         f"({_describe(edited, old, written)}); put the run's config.yaml "
                         f"back, or choose another --logdir")
    changed = _config_changes(old, new, experiment)
    accepted = {k: (old.get(k, field_default(experiment, k)), new.get(k)) for k in changed
                if allow_changes and resume_changes.sound_on_resume(k)}
    refused = [k for k in changed if k not in accepted]
    if refused:
        sound = [k for k in refused if resume_changes.sound_on_resume(k)]
        hint = (f"; {', '.join(sound)} may change with {resume_changes.FLAG}" if sound else "")
        raise UsageError(f"{logdir} holds a run with a different config "
                         f"({_describe(refused, old, new)}); resume with the original flags "
                         f"or choose another --logdir{hint}")
    # The replay holds min(replay_size, steps) steps (docs/algorithm.md §11), so a budget change below the
    # replay size would change the stored arrays' shapes: refuse it with the reason.
    replay_size = new.get("run.replay_size")
    old_steps, new_steps = old.get("run.steps"), new.get("run.steps")
    if (old_steps != new_steps and replay_size is not None and old_steps is not None
            and min(old_steps, replay_size) != min(new_steps, replay_size)):
        raise UsageError(
            f"{logdir}: changing --steps from {old_steps} to {new_steps} would resize the replay "
            f"(it holds min(replay_size={replay_size}, steps) steps); resume with "
            f"--steps={old_steps}, or start the run with --run.replay_size <= both budgets")
    return accepted


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def check_int32_fields(tree: Experiment) -> None:
    """Every integer setting ends up an int32 on the device (a counter, a shape, a step
    bound): one outside that range would fail in a trace or a compile, so it fails here."""
    for key, value in _flatten(to_plain(tree)).items():
        values = value if isinstance(value, list) else [value]
        for item in values:
            if (isinstance(item, int) and not isinstance(item, bool)
                    and not -INT32_MAX - 1 <= item <= INT32_MAX):
                raise UsageError(f"--{key}={item}: out of the int32 range the run computes "
                                 f"in (at most {INT32_MAX:_})")


def check_logdir(logdir: pathlib.Path) -> None:
    """The logdir must be a folder this process can create and write."""
    if logdir.exists() and not logdir.is_dir():
        raise UsageError(f"--logdir={logdir} is a file, not a folder; choose another --logdir")
    try:
        logdir.mkdir(parents=True, exist_ok=True)
        probe = logdir / f".write_test_{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise UsageError(f"--logdir={logdir} cannot be written ({error.strerror or error}); "
                         f"choose a folder you can write") from None


def compile_cache_dir(flag: str | None, environ, already_set: str | None) -> pathlib.Path | None:
    """Where the persistent compilation cache goes, or None for no (new) cache.

    A cache configured before this process parsed its flags (JAX_COMPILATION_CACHE_DIR, a test
    harness) wins; ``--compile_cache=none`` turns it off; the default sits beside the hand
    tasks' reset banks under ``$SCAFFOLDER_CACHE``. Compiling the training chunk takes minutes
    on a GPU, so a killed run's resume would otherwise pay that again."""
    if already_set or environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    if flag is not None and flag.lower() == "none":
        return None
    root = environ.get("SCAFFOLDER_CACHE", "~/.cache/scaffolder_jax")
    return pathlib.Path(flag if flag else pathlib.Path(root) / "xla").expanduser()


def prepare(experiment: Experiment, argv: list[str], command: str | None = None):
    """Everything before training: the compilation cache (``--compile_cache`` in ``argv``), the
    resume check, the setup, ``<logdir>/config.yaml`` and a line of ``launches.jsonl`` (the
    ``command``, by default this one's with ``argv``). Returns the setup, or None after
    printing the error where the input is bad (exit code 2). Other commands that train the one
    way (experiments/td_lambda.py) start here too."""
    import jax

    from scaffolder_jax.runtime import distributed

    flags = build_parser().parse_known_args(expand_argv(argv))[0]
    cache = compile_cache_dir(flags.compile_cache, os.environ,
                              jax.config.jax_compilation_cache_dir)
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(cache))
    logdir = pathlib.Path(experiment.logdir)
    try:
        check_int32_fields(experiment)
        if distributed.is_main_process():
            check_logdir(logdir)
            # held until the process ends (main releases it earlier): the resume check, the
            # config.yaml below and every log line are this process's alone
            logdir_lock.acquire(logdir)
            tracking.require_wandb(experiment.run.wandb)
        changes = check_resume_config(logdir, experiment, flags.resume_with_changes)
        setup = build(experiment)
    except (UsageError, distributed.DeviceLayoutError, logdir_lock.LogdirLocked,
            tracking.TrackerUnavailable) as error:
        print(f"error: {error}", file=sys.stderr)
        return None
    if changes and distributed.is_main_process():
        step = checkpoint_lib.finished_steps(logdir / "checkpoints")[-1]
        print(resume_changes.record_changes(logdir, step, changes), flush=True)
    if distributed.is_main_process():
        # whole or not at all: a resume refuses a damaged config.yaml, so a signal in the
        # middle of this write must not leave one
        written = logdir / f"config.yaml.{os.getpid()}.tmp"
        written.write_text(yaml.safe_dump(to_plain(experiment), sort_keys=False))
        written.replace(logdir / "config.yaml")
        steps = checkpoint_lib.finished_steps(logdir / "checkpoints")
        tracking.record_launch(logdir, command or shlex.join(["python", "-m", f"{__package__}.run",
                                                              *argv]), steps[-1] if steps else None)
    return setup


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 training diverged (too many non-finite updates in a row), 2 bad
    input (one message, no traceback), 128 + the signal number after SIGINT (130) or SIGTERM
    (143) stopped the run with a checkpoint."""
    from scaffolder_jax.runtime import distributed

    distributed.initialize()  # several hosts: join them before anything touches a device
    argv = sys.argv[1:] if argv is None else argv
    experiment = parse_args(argv)
    argv = join_values(argv)  # so that the advice after a divergence can drop a dotted flag
    try:
        return _prepare_and_train(experiment, argv)
    finally:
        logdir_lock.release(experiment.logdir)


def _prepare_and_train(experiment: Experiment, argv: list[str]) -> int:
    started = time.monotonic()
    setup = prepare(experiment, argv)
    if setup is None:
        return 2
    import jax

    from scaffolder_jax.runtime import host_loop
    from scaffolder_jax.runtime.logger import Logger

    logdir = pathlib.Path(experiment.logdir)
    logger = Logger(host_loop.process_logdir(logdir), setup.run.seeds,
                    tracker=tracking.make_tracker(setup.run.wandb, logdir))
    try:
        for line in console.start_banner(experiment.env, experiment.method, experiment.size,
                                         logdir, setup.run, setup.schedule.num_envs,
                                         jax.devices()):
            logger.print(line)
        code, outcome = _train(experiment, setup, logger, argv)
        if outcome is not None:
            for line in console.end_summary(logger.logdir, time.monotonic() - started, outcome):
                logger.print(line)
        return code
    finally:
        logger.close()


def _train(experiment: Experiment, setup, logger, argv: list[str]) -> tuple[int, str | None]:
    """Train; (the exit code, how the run ended for the summary, None after an error)."""
    from scaffolder_jax.runtime import host_loop
    from scaffolder_jax.runtime.signals import RunStopped

    logdir = pathlib.Path(experiment.logdir)
    try:
        final_state = host_loop.train(setup, logdir, logger=logger)
    except RunStopped as stopped:   # already reported by the loop's logger
        return stopped.exit_code, f"stopped at env step {stopped.step:,}, resumable"
    except (checkpoint_lib.CheckpointError, MemoryError) as error:  # the message says what
        print(f"error: {error}", file=sys.stderr)
        return 2, None
    except FloatingPointError as error:   # the loop's non-finite guard: a reason, not a bug
        steps = checkpoint_lib.finished_steps(logdir / "checkpoints")
        changes = resume_changes.nonfinite_changes(
            experiment.agent, experiment.method in MODEL_FREE_METHODS)
        advice = resume_changes.nonfinite_advice(argv, changes, steps[-1] if steps else None)
        print(f"error: {error} {advice}", file=sys.stderr)
        return 1, None
    return 0, "finished" if final_state is not None else "nothing to train"


if __name__ == "__main__":
    sys.exit(main())
