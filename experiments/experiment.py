"""One experiment: the resolved configuration tree of a run and the static ``Setup`` built from
it. The run command (``experiments.run``), the comparisons and the benchmarks all start here.

The tree is frozen dataclasses (:class:`Experiment`): ``run`` (the runtime's ``RunConfig``),
``agent`` (the method's config) and ``task`` (the env's own ``Config``). ``--import_module``
first imports the user's modules that register tasks (``envs_mjx.register``). On top of the
task's defaults (``settings.task_settings``), in order:

1. ``--configs=a,b``: named blocks (:data:`BLOCKS`, e.g. ``debug``), applied left to right;
2. ``--<group>.<field>=<value>`` dotted overrides, e.g. ``--agent.actor_opt.lr=1e-4``,
   ``--run.num_envs=8``, ``--task.episode_length=50``, each parsed by its field's type;
3. the plain flags ``--steps``, ``--eval_every``, ``--seeds``, ``--devices``.

A dotted override may also be written ``--agent.actor_opt.lr 1e-4``; ``--config FILE.yaml``
gives overrides and plain flags as one nested mapping, under those on the command line.
Without ``--logdir`` a run's folder names the settings that differ from its defaults
(:func:`default_logdir`), so that each variation is its own run.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import re
import sys
import typing
from typing import Any

from envs_mjx import registry
from scaffolder_jax.overrides import parse_int

from . import safe_yaml, settings
from .settings import UsageError, apply_dotted
from scaffolder_jax.dreamer import config as agent_config_lib
from scaffolder_jax.ppo import config as ppo_config_lib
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
    "paper_envs": {"run.num_envs": lambda env: settings.task_settings(env).paper_num_envs},
}


# What a block sets for the model-free methods (AAC, RMA+) in place of its agent.* keys (their
# run.* keys apply as they are, then these).
MODEL_FREE_BLOCKS: dict[str, dict[str, Any]] = {
    "debug": {"run.num_envs": 8, "run.chunk_steps": 256, "agent.rollout_length": 16,
              "agent.epochs": 2, "agent.minibatches": 4},
}


@dataclasses.dataclass(frozen=True)
class Experiment:
    env: str
    method: str
    size: str
    logdir: str
    run: RunConfig
    agent: Any      # scaffolder_jax.dreamer.config.AgentConfig
    task: Any       # the env's own Config dataclass


def count_flag(text: str) -> int:
    """An argparse type for the integer flags: argparse names the flag, this says what is valid."""
    try:
        return parse_int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer (e.g. 50000 or 5e4)") from None


# Seeds train together as one batch on each device: far fewer than this fit any device, and a
# count is checked before its range is built (--seeds=1e12 would not fit in the host's memory).
MAX_SEEDS = 4096


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds=4`` means seeds 0..3; ``--seeds=3,7`` means exactly those."""
    try:
        if "," in text:
            seeds = tuple(parse_int(s) for s in text.split(",") if s.strip())
        else:
            count = parse_int(text)
            if count > MAX_SEEDS:
                raise UsageError(f"--seeds={text}: at most {MAX_SEEDS} seeds train together")
            seeds = tuple(range(count))
    except ValueError:
        raise UsageError(f"--seeds={text}: give a count (4) or a comma list (0,3,7)") from None
    if len(seeds) > MAX_SEEDS:
        raise UsageError(f"--seeds={text}: at most {MAX_SEEDS} seeds train together")
    if not seeds or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds={text}: need at least one seed and no repeats")
    return seeds


def resolve(args: argparse.Namespace, dotted: list[tuple[str, str]]) -> Experiment:
    """The experiment tree from parsed flags and the ``(key, text)`` dotted overrides; without
    ``--logdir``, its logdir is :func:`default_logdir`'s."""
    tree = _resolve_tree(args, dotted)
    if args.logdir is not None:
        return tree
    defaults = _resolve_tree(choices_only(args), [])
    changes = changed_settings(defaults, tree, getattr(args, "resume_with_changes", False))
    return dataclasses.replace(tree, logdir=default_logdir(tree, args.configs, changes))


def choices_only(args: argparse.Namespace) -> argparse.Namespace:
    """``args`` with only the top-level choices (env, method, size, config blocks): what a
    run's defaults depend on."""
    return argparse.Namespace(**{**vars(args), "steps": None, "eval_every": None,
                                 "seeds": None, "devices": None, "logdir": None})


def _resolve_tree(args: argparse.Namespace, dotted: list[tuple[str, str]]) -> Experiment:
    if not settings.has_task_settings(args.env):
        raise UsageError(f"env {args.env!r} has no task settings in experiments/settings.py; "
                         f"envs with settings: {', '.join(settings.tasks_with_settings())}")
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
                                         settings.task_settings(args.env).size)
    try:
        agent = (ppo_config_lib.make_ppo_config(method, size) if model_free else
                 settings.agent_config(method, size, task=args.env))
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.logdir is not None and not args.logdir.strip():
        raise UsageError("--logdir is empty; name a folder, or leave the flag out for the "
                         f"default logs/{args.env}/{method}-{size}")
    logdir = args.logdir or f"logs/{args.env}/{method}-{size}"
    tree = Experiment(env=args.env, method=method, size=size, logdir=logdir,
                      run=settings.run_config(args.env, model_free), agent=agent,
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
    if tree.agent.method.name != method:  # config.yaml would say both
        raise UsageError(f"--agent.method.name={tree.agent.method.name} contradicts "
                         f"--method={method}; give --method only")
    try:
        agent_config_lib.validate_method(tree.agent.method)
        agent_config_lib.validate_td_probe(tree.agent)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return tree


# --------------------------------------------------------------------------------------------
# Default logdirs: one per variation of a command
# --------------------------------------------------------------------------------------------

# Fields that may change between the original command and a resume of it (experiments/run.py
# refuses a change of any other): since they continue a run, they name no other one.
RESUMABLE_CHANGES = ("run.steps", "run.save_every", "run.save_every_steps", "run.eval_every",
                     "run.video", "run.video_fps", "run.max_nonfinite_streak", "run.memory_fraction",
                     "run.devices", "run.env_devices", "run.wandb", "agent.budget", "logdir",
                     # scan unrolling changes how an update compiles, not what it computes
                     "agent.rssm.unroll", "agent.imag_unroll")

GROUPS = ("run", "agent", "task")
# A value in a folder name: no path separator, nothing a shell must quote, and no "=" (so that
# "key=value,key=value" reads one way). Other values, or too many, are named by a hash.
_NAME_VALUE = re.compile(r"[A-Za-z0-9._,+-]*")
MAX_NAME_CHARS = 120


def value_text(value) -> str:
    """A setting's value as the command line writes it (``--run.seeds=0,3``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, (tuple, list)):
        return ",".join(value_text(item) for item in value)
    return repr(value) if isinstance(value, float) else str(value)


def leaf_fields(node, prefix: str):
    """``(dotted key, field, type, value)`` of every setting in the dataclass ``node``, its
    groups flattened (``agent.rssm.deter``)."""
    hints = typing.get_type_hints(type(node))
    for field in dataclasses.fields(node):
        key, value = f"{prefix}{field.name}", getattr(node, field.name)
        if dataclasses.is_dataclass(value):
            yield from leaf_fields(value, f"{key}.")
        else:
            yield key, field, hints[field.name], value


def settings_of(tree: Experiment) -> dict[str, Any]:
    """Every ``run.*``, ``agent.*`` and ``task.*`` setting of ``tree`` by its dotted key."""
    return {key: value for group in GROUPS
            for key, _, _, value in leaf_fields(getattr(tree, group), f"{group}.")}


def changed_settings(defaults: Experiment, tree: Experiment,
                     resume_with_changes: bool = False) -> list[tuple[str, Any]]:
    """The ``(key, value)`` settings of ``tree`` that differ from ``defaults``, sorted by key,
    less those a resume may change: ``--steps`` extends a run instead of starting another, and
    with ``--resume_with_changes`` so do the settings that flag lets change."""
    from . import resume_changes  # imports the checkpoint library: only when needed

    old, new = settings_of(defaults), settings_of(tree)
    return [(key, value) for key, value in sorted(new.items())
            if value != old.get(key) and key not in RESUMABLE_CHANGES
            and not (resume_with_changes and resume_changes.sound_on_resume(key))]


def default_logdir(tree: Experiment, configs: list[str], changes: list[tuple[str, Any]]) -> str:
    """``logs/<env>/<method>-<size>``, then ``+<block>`` per ``--configs`` block and
    ``,<key>=<value>`` per changed setting: the same command names the same folder (and so
    resumes), a different setting another folder. Settings that make no short, plain name are
    named by their count and a hash instead (``config.yaml`` holds every value)."""
    name = f"logs/{tree.env}/{tree.method}-{tree.size}" + "".join(f"+{c}" for c in configs)
    if not changes:
        return name
    text = ",".join(f"{key}={value_text(value)}" for key, value in changes)
    if (len(text) > MAX_NAME_CHARS
            or not all(_NAME_VALUE.fullmatch(value_text(value)) for _, value in changes)):
        canonical = json.dumps([[key, value] for key, value in changes], default=str)
        text = f"{len(changes)}-changes-{hashlib.sha256(canonical.encode()).hexdigest()[:10]}"
    return f"{name},{text}"


# --------------------------------------------------------------------------------------------
# The command line's other forms: --key value, --config FILE.yaml, --help-all
# --------------------------------------------------------------------------------------------

# The plain flags a --config file may set (the others say how to run, not what).
FILE_FLAGS = ("env", "method", "size", "configs", "seeds", "steps", "eval_every", "devices",
              "logdir")
HELP_ALL = "--help-all"
HELP_ENV = "blind_cube"   # whose defaults --help-all shows without --env


def join_values(argv: list[str]) -> list[str]:
    """``argv`` with each ``--group.field value`` written ``--group.field=value``: argparse
    knows no dotted key, so it would leave the value behind as a stray argument. A value may
    start with "-" (``--agent.x -1``) but not with "--", which starts the next flag."""
    joined, index = [], 0
    while index < len(argv):
        item = argv[index]
        if item.startswith("--") and "=" not in item and "." in item:
            if index + 1 == len(argv) or argv[index + 1].startswith("--"):
                raise UsageError(f"{item} has no value; give {item}=V or {item} V")
            item = f"{item}={argv[index + 1]}"
            index += 1
        joined.append(item)
        index += 1
    return joined


def _dotted_items(mapping: dict, prefix: str):
    for key, value in mapping.items():
        if isinstance(value, dict):
            yield from _dotted_items(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _file_value_text(value) -> str:
    # A list as a YAML flow list, which a tuple field and an untyped one (key selections) both
    # parse as a list; the command line's "a,b" would be one string to an untyped field.
    if isinstance(value, list):
        return json.dumps(value, default=str)
    return value_text(value)


def config_file_argv(path: str) -> list[str]:
    """The flags a ``--config`` YAML file stands for: ``agent: {actor_opt: {lr: 1.0e-4}}`` is
    ``--agent.actor_opt.lr=0.0001``, ``steps: 50000`` is ``--steps=50000``."""
    example = "e.g. 'agent: {actor_opt: {lr: 1.0e-4}}'"
    try:
        mapping = safe_yaml.load_mapping(path)
    except safe_yaml.DamagedConfig as error:
        # --config=debug once abbreviated --configs=debug
        hint = f" (for the config block: --configs={path})" if path in BLOCKS else ""
        raise UsageError(f"--config={path} {error}; a config file is a YAML mapping, "
                         f"{example}{hint}") from None
    valid = f"valid keys: {', '.join(GROUPS)} (each a mapping of its settings) and " \
            f"{', '.join(FILE_FLAGS)}"
    flags = []
    for key, value in mapping.items():
        if key in GROUPS:
            if value is not None and not isinstance(value, dict):
                raise UsageError(f"--config={path}: {key} is {value!r}, not a mapping of "
                                 f"{key}.* settings; {example}")
            flags += [f"--{dotted}={_file_value_text(item)}"
                      for dotted, item in _dotted_items(value or {}, f"{key}.")]
        elif key in FILE_FLAGS and not isinstance(value, dict):
            flags.append(f"--{key}={value_text(value)}")
        elif key in FILE_FLAGS:
            raise UsageError(f"--config={path}: {key} is a mapping, not a value like --{key}'s")
        else:
            raise UsageError(f"--config={path}: unknown key {key!r}; {valid}")
    return flags


def expand_argv(argv: list[str]) -> list[str]:
    """The command line as the parser reads it: dotted values joined (:func:`join_values`) and
    each ``--config`` file's flags first, so that the command line's own win (argparse keeps
    a flag's last value, and a later override replaces an earlier one)."""
    argv = join_values(argv)
    files, rest, index = [], [], 0
    while index < len(argv):
        item = argv[index]
        if item == "--config":
            if index + 1 == len(argv) or argv[index + 1].startswith("--"):
                raise UsageError("--config has no file; give --config=FILE.yaml")
            files.append(argv[index + 1])
            index += 1
        elif item.startswith("--config="):
            files.append(item.split("=", 1)[1])
        else:
            rest.append(item)
        index += 1
    return [flag for path in files for flag in config_file_argv(path)] + rest


def type_text(hint) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def help_all(tree: Experiment, configs: list[str], env_given: bool) -> str:
    """Every ``run.*``, ``agent.*`` and ``task.*`` setting with its type and its default in
    ``tree`` (the defaults of the command's top-level choices)."""
    choices = f"--env={tree.env} --method={tree.method} --size={tree.size}" + (
        f" --configs={','.join(configs)}" if configs else "")
    lines = [
        f"Every setting of {PROG}, with its type and default for {choices}"
        + ("" if env_given else f" (no --env given: {HELP_ENV}'s)") + ".",
        "The defaults depend on --env, --method, --size and --configs: give those with "
        f"{HELP_ALL} to see theirs.",
        "Set one with --<key>=V or --<key> V, or in a --config FILE.yaml that nests the keys "
        "(agent: {actor_opt: {lr: 1.0e-4}}) and may also set "
        f"{', '.join(FILE_FLAGS)}; the command line wins over the file."]
    for group in GROUPS:
        lines += ["", f"{group} settings (--{group}.<field>):"]
        for key, field, hint, value in leaf_fields(getattr(tree, group), f"{group}."):
            meaning = field.metadata.get("help")
            lines.append(f"  {key}: {type_text(hint)} = {value_text(value)}"
                         + (f"  ({meaning})" if meaning else ""))
    return "\n".join(lines)


def run_settings_help() -> str:
    """One line per ``RunConfig`` field: name, fallback default, meaning and unit."""
    lines = []
    for field in dataclasses.fields(RunConfig):
        default = field.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else f"{default}"
        shown = shown if shown else "''"
        lines.append(f"  {field.name} (default {shown}): {field.metadata.get('help', '')}")
    return "\n".join(lines)


PROG = f"python -m {__package__}.run"


def build_parser() -> argparse.ArgumentParser:
    envs, methods = registry.list_envs(), list(settings.ALL_METHODS)
    sizes, blocks = list(SIZES), list(BLOCKS)
    epilog = (f"envs: {', '.join(envs)}\nmethods: {', '.join(methods)}\n"
              f"sizes: {', '.join(sizes)}\nconfig blocks: {', '.join(blocks)}\n"
              "dotted overrides: --run.<field>=V, --agent.<group>.<field>=V, --task.<field>=V "
              "(the agent's fields: the dataclasses in scaffolder_jax/dreamer/config.py; a "
              "task's: its Config; a run's defaults come from the task, the values below are the "
              "fallbacks)"
              "\n\nrun settings (--run.<field>=V):\n" + run_settings_help()
              + f"\n\n{HELP_ALL} lists every run.*, agent.* and task.* setting with its type "
                "and default.")
    parser = argparse.ArgumentParser(
        prog=PROG, description="Train one method on one task.",
        epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    # Checked in parse_args rather than by choices=: the error can then name --import_module.
    parser.add_argument("--env", required=True, metavar="ENV",
                        help="task id (listed below, with those the --import_module modules "
                             "register)")
    parser.add_argument(settings.IMPORT_FLAG, default="", metavar="MODULE[,MODULE]",
                        help="modules to import first, for the tasks they add with "
                             "envs_mjx.register (e.g. examples.my_task)")
    parser.add_argument("--method", choices=methods, metavar="METHOD",
                        help="method preset (default scaffolder)")
    parser.add_argument("--size", choices=sizes, metavar="SIZE",
                        help="model size (default: the task's)")
    parser.add_argument("--seeds", help="number of seeds (4 = seeds 0..3) or a list (0,3,7)")
    parser.add_argument("--devices", type=count_flag,
                        help="devices to shard the seeds over (default: all visible; the seed "
                             "count must divide evenly over them)")
    parser.add_argument("--steps", type=count_flag, help="env-step budget (default: the task's)")
    parser.add_argument("--eval_every", type=count_flag, help="env steps between evaluations")
    parser.add_argument("--logdir", help="output folder (default logs/<env>/<method>-<size>, "
                                         "then +<block> per config block and ,<key>=<value> "
                                         "per setting that differs from the defaults); "
                                         "rerunning with the same one resumes")
    parser.add_argument("--configs", default="", help="comma-separated config blocks")
    parser.add_argument("--config", metavar="FILE.yaml",
                        help="settings from a YAML file: nested run/agent/task mappings and the "
                             "plain flags (env, method, seeds, steps, ...); flags win over it")
    parser.add_argument(HELP_ALL, action="store_true",
                        help="list every run.*, agent.* and task.* setting and exit")
    parser.add_argument("--resume_with_changes", action="store_true",
                        help="resume even though some of these settings differ from the "
                             "run's: the learning rates (agent.*_opt.lr, agent.lr, "
                             "agent.adapt_lr), agent.precision and agent.loss_scales.* (each "
                             "change is recorded in <logdir>/resume_changes.jsonl)")
    parser.add_argument("--compile_cache", default=None, metavar="DIR",
                        help="persistent XLA compilation cache, so a resumed or repeated run "
                             "skips compiling (default $SCAFFOLDER_CACHE/xla, i.e. "
                             "~/.cache/scaffolder_jax/xla; 'none' turns it off; a cache already "
                             "set through JAX_COMPILATION_CACHE_DIR is left alone)")
    return parser


def import_task_modules(argv: list[str]) -> None:
    """Import the ``--import_module`` modules of ``argv``, so that the parser built next lists
    and accepts the envs they register. One that fails exits 2 with one line naming it (its
    traceback would bury the cause, which is the module's, not the flags')."""
    try:
        settings.import_modules(settings.import_module_flag(argv))
    except UsageError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


def config_blocks(parser: argparse.ArgumentParser, text: str) -> list[str]:
    blocks = [c for c in text.replace(" ", ",").split(",") if c]
    unknown_blocks = [c for c in blocks if c not in BLOCKS]
    if unknown_blocks:
        parser.error(f"unknown config block(s) {unknown_blocks}; valid: {', '.join(BLOCKS)}")
    return blocks


def print_help_all(parser: argparse.ArgumentParser, argv: list[str]):
    """``--help-all``: print every setting and exit 0, as ``--help`` does."""
    # --env is required; without one, the listing shows HELP_ENV's defaults
    args, _ = parser.parse_known_args([f"--env={HELP_ENV}", *argv])
    args.configs = config_blocks(parser, args.configs)
    try:
        tree = _resolve_tree(choices_only(args), [])
    except UsageError as error:
        parser.error(str(error))
    env_given = any(item == "--env" or item.startswith("--env=") for item in argv)
    print(help_all(tree, args.configs, env_given))
    parser.exit(0)


def parse_args(argv: list[str]) -> Experiment:
    import_task_modules(argv)
    parser = build_parser()
    try:
        argv = expand_argv(argv)
    except UsageError as error:
        parser.error(str(error))
    if HELP_ALL in argv:
        print_help_all(parser, argv)
    args, rest = parser.parse_known_args(argv)
    if args.env not in registry.list_envs():
        parser.error(f"argument --env: invalid choice: {args.env!r} (choose from "
                     f"{', '.join(registry.list_envs())}; a task of your own needs "
                     f"{settings.IMPORT_FLAG}=MODULE, the module that registers it)")
    args.configs = config_blocks(parser, args.configs)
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
    from scaffolder_jax.dreamer.agent import make_agent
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
    try:
        agent = make_agent(experiment.agent, task.obs_spec, task.action_spec)
    except ValueError as error:  # settings the task's observations cannot serve (e.g. keys)
        raise UsageError(f"the agent settings (--agent.*) for {experiment.env}: {error}"
                         ) from None
    try:
        return dreamer_programs.make_setup(task, agent, experiment.run, experiment.agent.batch_size,
                               experiment.agent.batch_length)
    except ValueError as error:  # the schedule's check of the run settings (e.g. the budget)
        raise UsageError(f"the run settings (--steps, --run.*): {error}") from None
