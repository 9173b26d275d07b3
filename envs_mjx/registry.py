"""Task registry: ``make(name, **overrides)`` and ``list_envs()``.

Every task class has a frozen dataclass ``Config`` with its defaults and takes it as its only
constructor argument; overrides replace fields of that config. Tasks are imported lazily so that
listing envs (or making a pure-JAX one) never pays for compiling MuJoCo models.
"""

from __future__ import annotations

import dataclasses
import importlib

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


def list_envs() -> list[str]:
    return sorted(_TASKS)


def task_class(name: str) -> type:
    if name not in _TASKS:
        raise ValueError(f"unknown env {name!r}; valid envs: {', '.join(list_envs())}")
    module, cls = _TASKS[name]
    return getattr(importlib.import_module(module), cls)


def default_config(name: str):
    return task_class(name).Config()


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
    cls = task_class(name)
    config = cls.Config()
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for env {name!r}; valid: {sorted(fields)}")
    for field, value in overrides.items():
        _check_override_type(name, field, getattr(config, field), value)
    return cls(dataclasses.replace(config, **overrides))
