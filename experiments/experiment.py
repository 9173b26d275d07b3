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
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from typing import Any

from envs_mjx import registry
from experiments import settings
from experiments.settings import UsageError, apply_dotted, parse_int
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
    """The experiment tree from parsed flags and the ``(key, text)`` dotted overrides."""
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


def run_settings_help() -> str:
    """One line per ``RunConfig`` field: name, fallback default, meaning and unit."""
    lines = []
    for field in dataclasses.fields(RunConfig):
        default = field.default
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else f"{default}"
        lines.append(f"  {field.name} (default {shown}): {field.metadata.get('help', '')}")
    return "\n".join(lines)


PROG = "python -m experiments.run"


def build_parser() -> argparse.ArgumentParser:
    envs, methods = registry.list_envs(), list(settings.ALL_METHODS)
    sizes, blocks = list(SIZES), list(BLOCKS)
    epilog = (f"envs: {', '.join(envs)}\nmethods: {', '.join(methods)}\n"
              f"sizes: {', '.join(sizes)}\nconfig blocks: {', '.join(blocks)}\n"
              "dotted overrides: --run.<field>=V, --agent.<group>.<field>=V, --task.<field>=V "
              "(the agent's fields: the dataclasses in scaffolder_jax/dreamer/config.py; a "
              "task's: its Config; a run's defaults come from the task, the values below are the "
              "fallbacks)"
              "\n\nrun settings (--run.<field>=V):\n" + run_settings_help())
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
    parser.add_argument("--logdir", help="output folder (default logs/<env>/<method>-<size>); "
                                         "rerunning with the same one resumes")
    parser.add_argument("--configs", default="", help="comma-separated config blocks")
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


def parse_args(argv: list[str]) -> Experiment:
    import_task_modules(argv)
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.env not in registry.list_envs():
        parser.error(f"argument --env: invalid choice: {args.env!r} (choose from "
                     f"{', '.join(registry.list_envs())}; a task of your own needs "
                     f"{settings.IMPORT_FLAG}=MODULE, the module that registers it)")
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
    try:
        agent = Agent(experiment.agent, task.obs_spec, task.action_spec)
    except ValueError as error:  # settings the task's observations cannot serve (e.g. keys)
        raise UsageError(f"the agent settings (--agent.*) for {experiment.env}: {error}"
                         ) from None
    try:
        return dreamer_programs.make_setup(task, agent, experiment.run, experiment.agent.batch_size,
                               experiment.agent.batch_length)
    except ValueError as error:  # the schedule's check of the run settings (e.g. the budget)
        raise UsageError(f"the run settings (--steps, --run.*): {error}") from None
