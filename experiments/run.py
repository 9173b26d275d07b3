"""Train one method on one task: ``python -m experiments.run --env=blind_cube``.

Defaults come from the task's settings (``config.TASK_SETTINGS``: model size, train ratio, budget,
replay size, envs, evaluation cadence). The resolved configuration is one tree of frozen
dataclasses (:class:`Experiment`): ``run`` (the loop's :class:`RunConfig`), ``agent`` (the
agent's ``AgentConfig``) and ``task`` (the env's own ``Config``). On top of the defaults, in
order:

1. ``--configs=a,b``: named blocks (:data:`BLOCKS`, e.g. ``debug``), applied left to right;
2. ``--<group>.<field>=<value>`` dotted overrides, e.g. ``--agent.actor_opt.lr=1e-4``,
   ``--run.num_envs=8``, ``--task.episode_length=50``, each parsed by its field's type;
3. the plain flags ``--steps``, ``--eval_every``, ``--seeds``, ``--devices``.

The resolved tree is written to ``<logdir>/config.yaml``. Rerunning the same command (same
logdir) resumes from the newest checkpoint. Bad input exits with code 2 naming the valid choices.

Devices: the seeds are sharded over all visible devices (``--devices=N``: the first N; the seed
count must be a multiple of N), each seed's envs as well over ``--run.env_devices`` of them. The
same command runs on 1 or N devices, and a run may resume on another number of devices. With the
multi-host environment variables set (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``, or a multi-task Slurm/Open MPI job), every host runs the same command and
``jax.distributed`` joins them (``scaffolder_jax.runtime.distributed``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import sys
import types
import typing
from typing import Any

import yaml

from envs_mjx import registry
from experiments import settings
from scaffolder_jax.dreamer import config as agent_config_lib
from scaffolder_jax.ppo import config as ppo_config_lib
from scaffolder_jax.runtime import checkpoint as checkpoint_lib
from scaffolder_jax.runtime.config import RunConfig
from scaffolder_jax.sizes import SIZES

# Named config blocks: top-level keys ("size", "method") and dotted overrides (values as text,
# typed, or a function of the env name). ``debug`` makes everything tiny, for CPU smoke runs.
BLOCKS: dict[str, dict[str, Any]] = {
    "debug": {
        "size": "debug",
        "run.num_envs": 2, "run.train_ratio": 32, "run.replay_size": 2_000,
        "run.eval_episodes": 2, "run.eval_every": 1_000, "run.chunk_steps": 32,
        "run.save_every": 60.0,
        "agent.batch_size": 4, "agent.batch_length": 8, "agent.imag_horizon": 4,
        "agent.precision": "float32",
    },
    # Many parallel envs at the same train ratio: fewer sequential env steps per update (the
    # MJX tasks' default for a train ratio of 16).
    "wide": {"run.num_envs": 256},
    # The paper's data collection: 4 envs (noisy_monkey: 1).
    "paper_envs": {"run.num_envs": lambda env: agent_config_lib.TASK_SETTINGS[env].paper_num_envs},
}
# What a block sets for the model-free methods (AAC, RMA+) in place of its agent.* keys (their
# run.* keys apply as they are, then these).
MODEL_FREE_BLOCKS: dict[str, dict[str, Any]] = {
    "debug": {"run.num_envs": 8, "run.chunk_steps": 256, "agent.rollout_length": 16,
              "agent.epochs": 2, "agent.minibatches": 4},
}
# Fields that may change between the original command and a resume of it.
RESUMABLE_CHANGES = ("run.steps", "run.save_every", "run.save_every_steps", "run.eval_every",
                     "run.video", "run.video_fps", "run.max_nonfinite_streak", "run.memory_fraction",
                     "run.devices", "run.env_devices", "agent.budget", "logdir",
                     # scan unrolling changes how an update compiles, not what it computes
                     "agent.rssm.unroll", "agent.imag_unroll")


class UsageError(Exception):
    """Bad command-line input; reported with exit code 2."""


@dataclasses.dataclass(frozen=True)
class Experiment:
    env: str
    method: str
    size: str
    logdir: str
    run: RunConfig
    agent: Any      # scaffolder_jax.dreamer.config.AgentConfig
    task: Any       # the env's own Config dataclass


# --------------------------------------------------------------------------------------------
# Dotted overrides, parsed by field type
# --------------------------------------------------------------------------------------------


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{text!r} is not a bool (use true/false)")


def _parse_int(text: str) -> int:
    try:
        return int(text.replace("_", ""))
    except ValueError:
        pass
    try:
        value = float(text)            # accept 1e6
    except ValueError:
        value = math.nan
    if not value.is_integer():
        raise ValueError(f"{text!r} is not an integer")
    return int(value)


def _count_flag(text: str) -> int:
    """An argparse type for the integer flags: argparse names the flag, this says what is valid."""
    try:
        return _parse_int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (e.g. 50000 or 5e4)") from None


def parse_typed(text: str, hint):
    """Parse ``text`` as a value of type ``hint`` (a resolved annotation)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.strip().lower() in ("none", "null"):
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return parse_typed(text, option)
            except (ValueError, TypeError) as error:
                errors.append(str(error))
        raise ValueError(f"{text!r} matches none of {hint}: {'; '.join(errors)}")
    if origin is typing.Literal:
        if text not in [str(a) for a in args]:
            raise ValueError(f"{text!r} is not one of {list(args)}")
        return next(a for a in args if str(a) == text)
    if origin is tuple or hint is tuple:
        items = [item.strip() for item in text.split(",") if item.strip()]
        element = args[0] if args else None
        return tuple(parse_typed(item, element) if element else yaml.safe_load(item)
                     for item in items)
    if hint is bool:
        return _parse_bool(text)
    if hint is int:
        return _parse_int(text)
    if hint is float:
        return float(text)
    if hint is str:
        return text
    if hint is Any or hint is None:
        # Untyped fields (e.g. key selections "target"/"full" or a list of keys): YAML.
        return yaml.safe_load(text) if isinstance(text, str) else text
    raise TypeError(f"cannot parse a value of type {hint}")


def _field_hints(node) -> dict:
    return typing.get_type_hints(type(node))


def apply_dotted(tree, dotted: str, value):
    """``tree`` with the field at ``dotted`` (e.g. ``agent.actor_opt.lr``) replaced. A string
    value is parsed by the field's type; other values are used as they are."""
    path = dotted.split(".")
    node, nodes = tree, []
    for depth, name in enumerate(path):
        if not dataclasses.is_dataclass(node):
            where = ".".join(path[:depth])
            raise UsageError(f"override --{dotted}: {where} is a value, not a group of fields")
        names = [f.name for f in dataclasses.fields(node)]
        if name not in names:
            where = ".".join(path[:depth]) or "the top level"
            raise UsageError(f"override --{dotted}: unknown field {name!r} in {where}; valid "
                             f"fields: {', '.join(names)}")
        nodes.append(node)
        node = getattr(node, name)
    if dataclasses.is_dataclass(node):
        names = ", ".join(f.name for f in dataclasses.fields(node))
        raise UsageError(f"override --{dotted}: a group of fields, set one of: {names}")
    if isinstance(value, str):
        hint = _field_hints(nodes[-1])[path[-1]]
        try:
            value = parse_typed(value, hint)
        except (ValueError, TypeError) as error:
            raise UsageError(f"override --{dotted}={value}: {error}") from None
    try:
        for parent, name in zip(reversed(nodes), reversed(path)):
            value = dataclasses.replace(parent, **{name: value})
    except ValueError as error:  # a config's own validation (e.g. unroll >= 1)
        raise UsageError(f"override --{dotted}: {error}") from None
    return value


# --------------------------------------------------------------------------------------------
# Resolving the experiment
# --------------------------------------------------------------------------------------------


def _task_run_config(env: str, model_free: bool = False) -> RunConfig:
    """The task's run settings; a model-free method runs the paper's 100M env steps over 128
    envs instead (evaluated every 1% of that budget; train_ratio and replay_size are unused)."""
    settings = agent_config_lib.TASK_SETTINGS[env]
    config = RunConfig(steps=settings.budget, num_envs=settings.num_envs,
                       train_ratio=float(settings.train_ratio), replay_size=settings.replay_size,
                       expl_until=settings.expl_until, eval_every=settings.eval_every,
                       eval_episodes=settings.eval_episodes)
    if not model_free:
        return config
    budget = ppo_config_lib.MODEL_FREE_BUDGET
    return dataclasses.replace(config, steps=budget, num_envs=ppo_config_lib.MODEL_FREE_ENVS,
                               expl_until=0, eval_every=max(settings.eval_every, budget // 100))


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds=4`` means seeds 0..3; ``--seeds=3,7`` means exactly those."""
    try:
        if "," in text:
            seeds = tuple(_parse_int(s) for s in text.split(",") if s.strip())
        else:
            seeds = tuple(range(_parse_int(text)))
    except ValueError:
        raise UsageError(f"--seeds={text}: give a count (4) or a comma list (0,3,7)") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds={text}: need at least one seed and no repeats")
    return seeds


def resolve(args: argparse.Namespace, dotted: list[tuple[str, str]]) -> Experiment:
    """The experiment tree from parsed flags and the ``(key, text)`` dotted overrides."""
    if args.env not in agent_config_lib.TASK_SETTINGS:
        raise UsageError(f"env {args.env!r} has no task settings in scaffolder_jax.dreamer.config; "
                         f"envs with settings: {', '.join(agent_config_lib.TASK_SETTINGS)}")
    overrides: list[tuple[str, Any]] = []
    top = {"size": None, "method": "scaffolder"}
    for name in args.configs:
        top.update({key: value for key, value in BLOCKS[name].items() if key in top})
    method = args.method or top["method"]
    model_free = method in ppo_config_lib.MODEL_FREE_METHODS
    for name in args.configs:
        # A model-free method has no Dreamer agent settings: its block says its own.
        overrides += [(key, value(args.env) if callable(value) else value)
                      for key, value in BLOCKS[name].items()
                      if key not in top and not (model_free and key.startswith("agent."))]
        if model_free:
            overrides += list(MODEL_FREE_BLOCKS.get(name, {}).items())
    overrides += dotted
    size = args.size or top["size"] or (ppo_config_lib.MODEL_FREE_SIZE if model_free else
                                         agent_config_lib.TASK_SETTINGS[args.env].size)
    try:
        agent = (ppo_config_lib.make_ppo_config(method, size) if model_free else
                 agent_config_lib.make_agent_config(method, size, task=args.env))
    except ValueError as error:
        raise UsageError(str(error)) from None
    logdir = args.logdir or f"logs/{args.env}/{method}-{size}"
    tree = Experiment(env=args.env, method=method, size=size, logdir=logdir,
                      run=_task_run_config(args.env, model_free), agent=agent,
                      task=registry.default_config(args.env))
    for key, value in overrides:
        if key.split(".")[0] not in ("run", "agent", "task"):
            raise UsageError(f"override --{key}: overrides start with run., agent. or task.; "
                             f"use --env/--method/--size/--logdir for the top-level choices")
        tree = apply_dotted(tree, key, value)
    plain = {"run.steps": args.steps, "run.eval_every": args.eval_every,
             "run.seeds": parse_seeds(args.seeds) if args.seeds else None,
             "run.devices": args.devices}
    for key, value in plain.items():
        if value is not None:
            tree = apply_dotted(tree, key, value)
    if not any(key == "agent.budget" for key, _ in overrides):
        tree = apply_dotted(tree, "agent.budget", tree.run.steps)
    if model_free:
        if tree.agent.method != method:
            raise UsageError(f"--agent.method={tree.agent.method} contradicts --method={method}; "
                             f"give --method only")
        return tree
    try:
        agent_config_lib.validate_method(tree.agent.method)
        agent_config_lib.validate_td_probe(tree.agent)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return tree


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


def check_resume_config(logdir: pathlib.Path, experiment: Experiment) -> None:
    """A logdir with checkpoints may only be resumed with the same config (up to
    ``RESUMABLE_CHANGES``). One with logs but no checkpoint (a run stopped before its first)
    starts over only with the same config, which writes the same logs again; any other run
    there would overwrite logs it cannot reproduce, so it is refused."""
    path = logdir / "config.yaml"
    new = _flatten(to_plain(experiment))
    if not checkpoint_lib.finished_steps(logdir / "checkpoints"):
        logs = [name for name in LOG_FILES
                if (logdir / name).exists() and (logdir / name).stat().st_size > 0]
        if not logs:
            return  # nothing there to lose
        old = _flatten(yaml.safe_load(path.read_text()) or {}) if path.exists() else None
        changed = _config_changes(old, new, experiment) if old is not None else None
        if changed == []:
            return  # the same run, stopped before its first checkpoint: it starts over
        reason = ("no config.yaml says which run wrote them" if old is None
                  else f"they are of a run with another config ({_describe(changed, old, new)})")
        raise UsageError(f"{logdir} holds logs ({', '.join(logs)}) but no checkpoint to "
                         f"resume, and {reason}; a run there would overwrite them. Choose "
                         f"another --logdir, or delete the folder to start over")
    if not path.exists():
        raise UsageError(f"{logdir} holds checkpoints but no config.yaml to check them against; "
                         f"put the run's config.yaml back, or choose another --logdir")
    old = _flatten(yaml.safe_load(path.read_text()) or {})
    changed = _config_changes(old, new, experiment)
    if changed:
        raise UsageError(f"{logdir} holds a run with a different config "
                         f"({_describe(changed, old, new)}); resume with the original flags "
                         f"or choose another --logdir")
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


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def run_settings_help() -> str:
    """One line per ``RunConfig`` field: name, fallback default, meaning and unit."""
    lines = []
    for field in dataclasses.fields(RunConfig):
        default = field.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else f"{default}"
        lines.append(f"  {field.name} (default {shown}): {field.metadata.get('help', '')}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    envs, methods = registry.list_envs(), list(settings.ALL_METHODS)
    sizes, blocks = list(SIZES), list(BLOCKS)
    epilog = (f"envs: {', '.join(envs)}\nmethods: {', '.join(methods)}\n"
              f"sizes: {', '.join(sizes)}\nconfig blocks: {', '.join(blocks)}\n"
              "dotted overrides: --run.<field>=V, --agent.<group>.<field>=V, --task.<field>=V "
              "(the agent's fields: the dataclasses in scaffolder_jax/config.py; a task's: its "
              "Config; a run's defaults come from the task, the values below are the fallbacks)"
              "\n\nrun settings (--run.<field>=V):\n" + run_settings_help())
    parser = argparse.ArgumentParser(
        prog="python -m experiments.run", description="Train one method on one task.",
        epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, choices=envs, metavar="ENV",
                        help="task id (listed below)")
    parser.add_argument("--method", choices=methods, metavar="METHOD",
                        help="method preset (default scaffolder)")
    parser.add_argument("--size", choices=sizes, metavar="SIZE",
                        help="model size (default: the task's)")
    parser.add_argument("--seeds", help="number of seeds (4 = seeds 0..3) or a list (0,3,7)")
    parser.add_argument("--devices", type=_count_flag,
                        help="devices to shard the seeds over (default: all visible; the seed "
                             "count must divide evenly over them)")
    parser.add_argument("--steps", type=_count_flag, help="env-step budget (default: the task's)")
    parser.add_argument("--eval_every", type=_count_flag, help="env steps between evaluations")
    parser.add_argument("--logdir", help="output folder (default logs/<env>/<method>-<size>); "
                                         "rerunning with the same one resumes")
    parser.add_argument("--configs", default="", help="comma-separated config blocks")
    parser.add_argument("--compile_cache", default=None, metavar="DIR",
                        help="persistent XLA compilation cache, so a resumed or repeated run "
                             "skips compiling (default $SCAFFOLDER_CACHE/xla, i.e. "
                             "~/.cache/scaffolder_jax/xla; 'none' turns it off; a cache already "
                             "set through JAX_COMPILATION_CACHE_DIR is left alone)")
    return parser


def parse_args(argv: list[str]) -> Experiment:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    args.configs = [c for c in args.configs.replace(" ", ",").split(",") if c]
    unknown_blocks = [c for c in args.configs if c not in BLOCKS]
    if unknown_blocks:
        parser.error(f"unknown config block(s) {unknown_blocks}; valid: {', '.join(BLOCKS)}")
    dotted = []
    for item in rest:
        if not item.startswith("--") or "=" not in item or "." not in item.split("=")[0]:
            parser.error(f"unrecognised argument {item!r}; dotted overrides look like "
                         f"--agent.actor_opt.lr=1e-4")
        key, value = item[2:].split("=", 1)
        dotted.append((key, value))
    try:
        return resolve(args, dotted)
    except UsageError as error:
        parser.error(str(error))


def build(experiment: Experiment):
    """The loop's ``Setup`` for a resolved experiment (env, agent, schedule). A task or run
    setting that the task or the schedule refuses, and missing asset files, are UsageErrors."""
    import envs_mjx
    from envs_mjx import assets
    from envs_mjx.assets import AssetError
    from scaffolder_jax.dreamer import programs as dreamer_programs
    from scaffolder_jax.dreamer.agent import Agent
    from scaffolder_jax.ppo import programs as ppo_programs

    settings = {f.name: getattr(experiment.task, f.name)
                for f in dataclasses.fields(experiment.task)}
    try:
        # A folder the user names is checked whole, up front: a task may build its model from
        # a copy cached earlier in the process and never read the folder.
        if os.environ.get(assets.ENV_VAR):
            assets.root()
        task = envs_mjx.make(experiment.env, **settings)
    except AssetError as error:
        raise UsageError(f"the {experiment.env} task's asset files: {error}") from None
    except ValueError as error:  # the task's own check of its Config
        raise UsageError(f"a --task.<field> setting of {experiment.env}: {error} (its "
                         f"settings: {', '.join(f'{k}={v}' for k, v in settings.items())})"
                         ) from None
    if experiment.method in ppo_config_lib.MODEL_FREE_METHODS:
        try:
            return ppo_programs.make_ppo_setup(task, experiment.agent, experiment.run)
        except ValueError as error:  # the rollout must split into whole minibatches
            raise UsageError(f"the PPO settings (--run.num_envs, --agent.*): {error}") from None
    agent = Agent(experiment.agent, task.obs_spec, task.action_spec)
    try:
        return dreamer_programs.make_setup(task, agent, experiment.run, experiment.agent.batch_size,
                               experiment.agent.batch_length)
    except ValueError as error:  # the schedule's check of the run settings (e.g. the budget)
        raise UsageError(f"the run settings (--steps, --run.*): {error}") from None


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


def prepare(experiment: Experiment, argv: list[str]):
    """Everything before training: the compilation cache (``--compile_cache`` in ``argv``), the
    resume check, the setup, ``<logdir>/config.yaml``. Returns the setup, or None after
    printing the error where the input is bad (exit code 2). Other commands that train the one
    way (experiments/td_lambda.py) start here too."""
    import jax

    from scaffolder_jax.runtime import distributed

    cache = compile_cache_dir(build_parser().parse_known_args(argv)[0].compile_cache, os.environ,
                              jax.config.jax_compilation_cache_dir)
    if cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(cache))
    logdir = pathlib.Path(experiment.logdir)
    try:
        if distributed.is_main_process():
            check_logdir(logdir)
        check_resume_config(logdir, experiment)
        setup = build(experiment)
    except (UsageError, distributed.DeviceLayoutError) as error:
        print(f"error: {error}", file=sys.stderr)
        return None
    if distributed.is_main_process():
        (logdir / "config.yaml").write_text(yaml.safe_dump(to_plain(experiment),
                                                           sort_keys=False))
    return setup


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 training diverged (too many non-finite updates in a row), 2 bad
    input (one message, no traceback), 128 + the signal number after SIGINT (130) or SIGTERM
    (143) stopped the run with a checkpoint."""
    from scaffolder_jax.runtime import distributed

    distributed.initialize()  # several hosts: join them before anything touches a device
    argv = sys.argv[1:] if argv is None else argv
    experiment = parse_args(argv)
    setup = prepare(experiment, argv)
    if setup is None:
        return 2
    from scaffolder_jax.runtime import host_loop
    from scaffolder_jax.runtime.signals import RunStopped

    try:
        host_loop.train(setup, pathlib.Path(experiment.logdir))
    except RunStopped as stopped:   # already reported by the loop's logger
        return stopped.exit_code
    except checkpoint_lib.CheckpointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except FloatingPointError as error:   # the loop's non-finite guard: a reason, not a bug
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
