"""What the experiments know about tasks and methods, apart from the learners: the per-task
table (docs/algorithm.md §11) and the resolution of a task into its run and agent configs.

The learners know no task names: ``scaffolder_jax.dreamer.config.make_agent_config`` takes the
fields a task sets, ``runtime.config.RunConfig`` the run settings; this module fills both from
the task's settings (:func:`task_settings`: ``TASK_SETTINGS`` for the built-in tasks, the
registration for a task added with ``envs_mjx.register``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib


from envs_mjx import registry
from scaffolder_jax.dreamer.config import METHODS, AgentConfig, make_agent_config
from scaffolder_jax.overrides import parse_typed, replace_dotted
from scaffolder_jax.ppo.config import MODEL_FREE_BUDGET, MODEL_FREE_ENVS, MODEL_FREE_METHODS
from scaffolder_jax.runtime.config import RunConfig

# Every method the run command trains: the DreamerV3 presets, then the model-free baselines.
ALL_METHODS = METHODS + MODEL_FREE_METHODS


@dataclasses.dataclass(frozen=True)
class TaskSettings:
    size: str
    train_ratio: int
    budget: int
    horizon: int = 333
    replay_size: int = 1_000_000
    eval_every: int = 15_000
    eval_episodes: int = 15
    # Parallel envs per seed. The paper collects with ``paper_num_envs``; on an accelerator an
    # MJX task then waits on env latency (every batched step is 20 sequential physics
    # substeps, whatever the batch), so those tasks default to many envs at the same train
    # ratio: the updates per env step are unchanged, only fewer sequential env steps run per
    # update. ``--configs=paper_envs`` restores the paper's count.
    num_envs: int = 4
    paper_num_envs: int = 4
    expl_until: int = 0
    batch_size: int = 16
    batch_length: int = 64
    imag_horizon: int = 15
    encoder_mlp_units: int = 1024   # noisy_monkey: 256 (dual_encoder.mlp_units)

    @property
    def effective_replay_size(self) -> int:
        """The replay never holds more than the budget (docs/algorithm.md §11)."""
        return min(self.replay_size, self.budget)


# MJX tasks: many envs for a train ratio of 16 (one update every 64 env steps), fewer for 512
# (one every 2), so that stepping the env is a small share of each update's time.
WIDE_ENVS = {16: 256, 512: 64}


def mjx_task(size: str, train_ratio: int, budget: int, **settings) -> TaskSettings:
    return TaskSettings(size, train_ratio, budget, num_envs=WIDE_ENVS[train_ratio], **settings)


# The small pure-JAX tasks' settings, and those of a registered task that names none.
SMALL_TASK = TaskSettings("xsmall", 512, 250_000, eval_every=10_000)
DEFAULT_TASK_SETTINGS = SMALL_TASK

TASK_SETTINGS: dict[str, TaskSettings] = {
    "blind_pick": mjx_task("small", 512, 500_000),
    "blind_locomotion": mjx_task("small", 512, 500_000),
    "blind_deaf_piano": mjx_task("large", 512, 500_000, horizon=6),
    "blind_pen": mjx_task("large", 16, 5_000_000),
    "blind_cube": mjx_task("large", 16, 5_000_000),
    "noisy_monkey": mjx_task("large", 16, 5_000_000, paper_num_envs=1, encoder_mlp_units=256),
    "wrist_pick_place": mjx_task("small", 512, 250_000),
    "occluded_pick_place": mjx_task("small", 512, 250_000),
    "visual_pen": mjx_task("large", 16, 1_000_000, replay_size=500_000, expl_until=500_000),
    "visual_cube": mjx_task("large", 16, 1_000_000, replay_size=500_000),
    "blind_nav": SMALL_TASK,
    "bumps_2d": SMALL_TASK,
    "car_flag": SMALL_TASK,
    # Probes (envs_mjx/tasks/probes.py): debug size, a short horizon (γ = 0.9) so that the
    # constant probe's value shows the discount, many evaluation episodes for success rates.
    **{name: TaskSettings("debug", 32, 5_000, horizon=10, eval_every=1_000, eval_episodes=64)
       for name in ("probe_constant", "probe_sign", "probe_cue", "probe_privileged_cue",
                    "probe_look")},
}


def tasks_with_settings() -> list[str]:
    """Every task a run can train: the built-in table's and the registered ones."""
    return [*TASK_SETTINGS, *(name for name in registry.list_envs()
                              if registry.is_registered(name))]


def has_task_settings(task: str) -> bool:
    return task in TASK_SETTINGS or registry.is_registered(task)


def task_settings(task: str) -> TaskSettings:
    """The one lookup of a task's settings: the table's for a built-in task, the registration's
    for one added with ``envs_mjx.register`` (:data:`DEFAULT_TASK_SETTINGS` where it gave
    none). ValueError for a task with neither."""
    if task in TASK_SETTINGS:
        return TASK_SETTINGS[task]
    if not registry.is_registered(task):
        raise ValueError(f"unknown task {task!r}; valid tasks: "
                         f"{', '.join(tasks_with_settings())}")
    settings = registry.registered_settings(task)
    if settings is None:
        return DEFAULT_TASK_SETTINGS
    if not isinstance(settings, TaskSettings):
        raise ValueError(f"task {task!r} was registered with settings of type "
                         f"{type(settings).__name__} (of {type(settings).__module__}); give a "
                         f"{__name__}.TaskSettings")
    return settings


def task_settings_for(task: str | None, **overrides) -> TaskSettings | None:
    """The task's settings with ``overrides`` (fields of :class:`TaskSettings`); None without a
    task."""
    if task is None:
        if overrides:
            raise ValueError(f"task settings {sorted(overrides)} given without a task")
        return None
    settings = task_settings(task)
    fields = {f.name for f in dataclasses.fields(settings)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown task setting(s) {unknown}; valid: {sorted(fields)}")
    return dataclasses.replace(settings, **overrides)


def agent_config(method: str, size: str | None = None, task: str | None = None,
                 **task_settings) -> AgentConfig:
    """The AgentConfig of a DreamerV3 ``method`` at model ``size`` (None: the task's size) for
    ``task``; ``task_settings`` override fields of its :class:`TaskSettings` (``horizon=6``)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    settings = task_settings_for(task, **task_settings)
    if settings is None:
        return make_agent_config(method, size)
    return make_agent_config(
        method, size or settings.size, horizon=settings.horizon,
        imag_horizon=settings.imag_horizon, batch_size=settings.batch_size,
        batch_length=settings.batch_length, budget=settings.budget,
        encoder_mlp_units=settings.encoder_mlp_units)


def run_config(task: str, model_free: bool = False) -> RunConfig:
    """The task's run settings; a model-free method runs the paper's 100M env steps over 128
    envs instead (evaluated every 1% of that budget; train_ratio and replay_size are unused)."""
    settings = task_settings(task)
    config = RunConfig(steps=settings.budget, num_envs=settings.num_envs,
                       train_ratio=float(settings.train_ratio), replay_size=settings.replay_size,
                       expl_until=settings.expl_until, eval_every=settings.eval_every,
                       eval_episodes=settings.eval_episodes)
    if not model_free:
        return config
    return dataclasses.replace(config, steps=MODEL_FREE_BUDGET, num_envs=MODEL_FREE_ENVS,
                               expl_until=0,
                               eval_every=max(settings.eval_every, MODEL_FREE_BUDGET // 100))


# --------------------------------------------------------------------------------------------
# Dotted overrides (``agent.actor_opt.lr=1e-4``), parsed by field type: the one parser the run
# command, the comparisons and the benchmarks share
# --------------------------------------------------------------------------------------------


class UsageError(Exception):
    """Bad command-line input; reported with exit code 2."""





def apply_dotted(tree, dotted: str, value):
    """``tree`` with the field at ``dotted`` (e.g. ``agent.actor_opt.lr``) replaced: the one
    override parser (``scaffolder_jax.overrides``), its errors as command-line input errors. A
    string value is parsed by the field's type; other values are used as they are."""
    try:
        return replace_dotted(tree, dotted, value, parse=parse_typed, label=f"--{dotted}")
    except ValueError as error:
        raise UsageError(str(error)) from None


# --------------------------------------------------------------------------------------------
# Modules that register tasks (``--import_module``): imported before ``--env`` is checked
# --------------------------------------------------------------------------------------------

IMPORT_FLAG = "--import_module"


def import_module_flag(argv: list[str]) -> str:
    """The ``--import_module`` value in ``argv`` ("" without one), read ahead of the full
    parse: the modules must be imported before the parser lists and checks the envs."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    parser.add_argument(IMPORT_FLAG, default="")
    try:
        return parser.parse_known_args(argv)[0].import_module
    except argparse.ArgumentError:  # the flag without a value: the full parse says so
        return ""


def import_modules(text: str) -> tuple[str, ...]:
    """Import each module of the comma list ``text`` (for the tasks it registers); returns
    their names. A module that fails to import is one UsageError naming it and the error."""
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as error:  # anything the user's module raises, reported in one line
            message = " ".join(str(error).split()) or "(no message)"
            raise UsageError(f"{IMPORT_FLAG}={name}: importing {name} failed: "
                             f"{type(error).__name__}: {message}") from None
    return names
