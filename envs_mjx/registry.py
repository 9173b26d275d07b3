"""Task registry: ``make(name, **overrides)``, ``list_envs()`` and ``register(name, make_fn)``.

Every task class has a frozen dataclass ``Config`` with its defaults and takes it as its only
constructor argument; overrides replace fields of that config. Tasks are imported lazily so that
listing envs (or making a pure-JAX one) never pays for compiling MuJoCo models.

``register`` adds a task of the user's (docs/own_tasks.md): an ``Env`` subclass with such a
``Config``, or a factory whose keyword parameters (all with defaults) become the fields of a
``Config`` made for it. A registration may carry training settings; this layer keeps them
without looking inside (``experiments.settings`` reads them), so it never imports the layers
above it.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from collections.abc import Callable
from typing import Any

from envs_mjx.core import Env

# name -> (module, class). Keep sorted by suite, then name.
_TASKS: dict[str, tuple[str, str]] = {
    # small pure-JAX tasks
    "blind_nav": ("envs_mjx.tasks.blind_nav", "BlindNav"),
    "bumps_2d": ("envs_mjx.tasks.bumps_2d", "Bumps2D"),
    "car_flag": ("envs_mjx.tasks.car_flag", "CarFlag"),
    # probes with known answers (learning tests)
    "probe_constant": ("envs_mjx.tasks.probes", "ProbeConstant"),
    "probe_sign": ("envs_mjx.tasks.probes", "ProbeSign"),
    "probe_cue": ("envs_mjx.tasks.probes", "ProbeCue"),
    "probe_privileged_cue": ("envs_mjx.tasks.probes", "ProbePrivilegedCue"),
    "probe_look": ("envs_mjx.tasks.probes", "ProbeLook"),
    "blind_cube": ("envs_mjx.tasks.blind_cube", "BlindCube"),
    "blind_deaf_piano": ("envs_mjx.tasks.blind_deaf_piano", "BlindDeafPiano"),
    "blind_locomotion": ("envs_mjx.tasks.blind_locomotion", "BlindLocomotion"),
    "blind_pen": ("envs_mjx.tasks.blind_pen", "BlindPen"),
    "blind_pick": ("envs_mjx.tasks.blind_pick", "BlindPick"),
    "noisy_monkey": ("envs_mjx.tasks.noisy_monkey", "NoisyMonkey"),
    "wrist_pick_place": ("envs_mjx.tasks.pick_place", "WristPickPlace"),
    "occluded_pick_place": ("envs_mjx.tasks.pick_place", "OccludedPickPlace"),
    "visual_cube": ("envs_mjx.tasks.visual_hand", "VisualCube"),
    "visual_pen": ("envs_mjx.tasks.visual_hand", "VisualPen"),
}


# A task name is a flag value, a folder name (logs/<env>/...) and a key in config.yaml.
VALID_NAME = re.compile(r"[a-z][a-z0-9_]*")


@dataclasses.dataclass(frozen=True)
class Registration:
    """A task added with :func:`register`: how to build it from its config, and the settings
    the caller gave (opaque here)."""

    make_fn: Callable[..., Env]
    config_class: type
    settings: Any = None

    def build(self, config) -> Env:
        if isinstance(self.make_fn, type):
            return self.make_fn(config)
        env = self.make_fn(**{f.name: getattr(config, f.name)
                              for f in dataclasses.fields(config)})
        if not isinstance(env, Env):
            raise TypeError(f"the factory {_describe(self.make_fn)} returned a "
                            f"{type(env).__name__}, not an envs_mjx.core.Env")
        return env


_REGISTERED: dict[str, Registration] = {}


def _describe(make_fn) -> str:
    return getattr(make_fn, "__qualname__", None) or repr(make_fn)


def _class_config(cls: type) -> type:
    """The task class's ``Config``: a frozen dataclass whose fields all have defaults."""
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and dataclasses.is_dataclass(config)):
        raise TypeError(f"{_describe(cls)} has no Config dataclass; a task class declares its "
                        f"settings as a nested frozen dataclass Config")
    if not config.__dataclass_params__.frozen:
        raise TypeError(f"{_describe(cls)}.Config must be frozen (@dataclasses.dataclass("
                        f"frozen=True)): runs record it and compare it on resume")
    try:
        config()
    except TypeError as error:
        raise TypeError(f"{_describe(cls)}.Config() needs every field to have a default: "
                        f"{error}") from None
    return config


def _field_type(parameter: inspect.Parameter):
    """The annotation, else the default's type for a scalar: what ``--task.<field>`` parses."""
    if parameter.annotation is not inspect.Parameter.empty:
        return parameter.annotation
    if isinstance(parameter.default, (bool, int, float, str)):
        return type(parameter.default)
    return Any


def _factory_config(make_fn: Callable, name: str) -> type:
    """A frozen ``Config`` dataclass with one field per keyword parameter of ``make_fn``."""
    try:
        signature = inspect.signature(make_fn, eval_str=True)
    except (TypeError, ValueError, NameError) as error:
        raise TypeError(f"cannot read the parameters of {_describe(make_fn)}: {error}") from None
    fields = []
    for parameter in signature.parameters.values():
        if parameter.kind is inspect.Parameter.VAR_KEYWORD:
            continue  # no fixed name: cannot be a config field
        if (parameter.kind in (inspect.Parameter.POSITIONAL_ONLY,
                               inspect.Parameter.VAR_POSITIONAL)
                or parameter.default is inspect.Parameter.empty):
            raise TypeError(f"{_describe(make_fn)}: parameter {parameter.name!r} must be a "
                            f"keyword parameter with a default (each one becomes a "
                            f"--task.<field> setting of {name!r})")
        fields.append((parameter.name, _field_type(parameter),
                       dataclasses.field(default=parameter.default)))
    try:
        return dataclasses.make_dataclass(f"{name}_config", fields, frozen=True)
    except ValueError as error:  # e.g. a list default (mutable)
        raise TypeError(f"{_describe(make_fn)}: {error}") from None


def register(name: str, make_fn: Callable[..., Env], settings: Any = None, *,
             replace: bool = False) -> None:
    """Add the task ``name``: ``make_fn`` is an ``Env`` subclass with a frozen ``Config``
    dataclass (its constructor's one argument), or a factory returning an ``Env`` whose
    parameters all have defaults (they become the task's config fields). ``settings``: its
    training settings (an ``experiments.settings.TaskSettings``; None for the default ones).

    ValueError for a name that is not lowercase letters, digits and underscores starting with
    a letter, or that is taken: a built-in task's always, a registered one's unless
    ``replace``. TypeError for a ``make_fn`` that keeps neither form."""
    if not isinstance(name, str) or not VALID_NAME.fullmatch(name):
        raise ValueError(f"task name {name!r} is not valid: use lowercase letters, digits and "
                         f"underscores, starting with a letter (e.g. 'point_goal')")
    if name in _TASKS:
        raise ValueError(f"task name {name!r} is taken by a built-in task; choose another name")
    if name in _REGISTERED and not replace:
        raise ValueError(f"task name {name!r} is already registered "
                         f"({_describe(_REGISTERED[name].make_fn)}); choose another name, or "
                         f"pass replace=True")
    if isinstance(make_fn, type):
        if not issubclass(make_fn, Env):
            raise TypeError(f"{_describe(make_fn)} is a class but not a subclass of "
                            f"envs_mjx.core.Env")
        config_class = _class_config(make_fn)
    elif callable(make_fn):
        config_class = _factory_config(make_fn, name)
    else:
        raise TypeError(f"make_fn for {name!r} must be an Env subclass or a factory, got "
                        f"{type(make_fn).__name__}")
    # Training settings are a frozen dataclass (TaskSettings) in the layer above; only its
    # shape is checked here, its type where it is read.
    if settings is not None and (isinstance(settings, type)
                                 or not dataclasses.is_dataclass(settings)):
        raise TypeError(f"settings for {name!r} must be an experiments.settings.TaskSettings "
                        f"or None, got {type(settings).__name__}")
    _REGISTERED[name] = Registration(make_fn, config_class, settings)


def unregister(name: str) -> None:
    """Remove a task added with :func:`register` (built-in tasks stay)."""
    if name not in _REGISTERED:
        raise ValueError(f"{name!r} is not a registered task; registered: "
                         f"{', '.join(sorted(_REGISTERED)) or 'none'}")
    del _REGISTERED[name]


def is_registered(name: str) -> bool:
    """Whether ``name`` was added with :func:`register` (not a built-in task)."""
    return name in _REGISTERED


def registered_settings(name: str) -> Any:
    """The settings a registered task was given (None where it was given none)."""
    if name not in _REGISTERED:
        raise ValueError(f"{name!r} is not a registered task")
    return _REGISTERED[name].settings


def list_envs() -> list[str]:
    return sorted({*_TASKS, *_REGISTERED})


def _unknown(name: str) -> ValueError:
    return ValueError(f"unknown env {name!r}; valid envs: {', '.join(list_envs())}")


def task_class(name: str) -> type:
    """The task's class; a factory's task is built once with its defaults to find it."""
    if name in _REGISTERED:
        entry = _REGISTERED[name]
        if isinstance(entry.make_fn, type):
            return entry.make_fn
        return type(entry.build(entry.config_class()))
    if name not in _TASKS:
        raise _unknown(name)
    module, cls = _TASKS[name]
    return getattr(importlib.import_module(module), cls)


def config_class(name: str) -> type:
    if name in _REGISTERED:
        return _REGISTERED[name].config_class
    return task_class(name).Config


def default_config(name: str):
    return config_class(name)()


def _check_override_type(name: str, field: str, default, value) -> None:
    """Scalars must keep their default's type (an int is fine where a float is expected)."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:
        return
    if not ok:
        raise TypeError(f"override {field}={value!r} for env {name!r} has type "
                        f"{type(value).__name__}, expected {type(default).__name__} "
                        f"(default {default!r})")


def make(name: str, **overrides) -> Env:
    """The task ``name`` (unwrapped: no batch axis, truncation or auto-reset; see
    ``envs_mjx.core.wrap_for_training``), with its config fields replaced by ``overrides``."""
    config = default_config(name)
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for env {name!r}; valid: {sorted(fields)}")
    for field, value in overrides.items():
        _check_override_type(name, field, getattr(config, field), value)
    config = dataclasses.replace(config, **overrides)
    if name in _REGISTERED:
        return _REGISTERED[name].build(config)
    return task_class(name)(config)
