"""What a resume compares itself against, and the settings it may change on request.

A resume must continue the run its checkpoints hold. The config it checks against is the one
recorded inside the newest checkpoint (``checkpoint.RECORD_NAME``), so deleting or editing
``<logdir>/config.yaml`` cannot pass another run off as this one; only checkpoints written
before records were kept fall back to ``config.yaml``.

Some settings may change between the original command and a resume without making the restored
state mean something else: the learning rates, the compute precision (parameters are float32
either way) and the loss scales change what later updates do, not what the state holds. They
change only with ``--resume_with_changes``, which records each change in
``<logdir>/resume_changes.jsonl`` with the step it took effect at, so the logs say which
settings produced which part of the run.
"""

from __future__ import annotations

import json
import pathlib
import re
import time

from . import safe_yaml
from scaffolder_jax.runtime import checkpoint as checkpoint_lib

CHANGES_LOG = "resume_changes.jsonl"
FLAG = "--resume_with_changes"

# Flattened config keys that --resume_with_changes may change (docstring: why these are sound).
_SOUND_ON_RESUME = (
    re.compile(r"agent\.\w*opt\.lr"),       # Dreamer's model/actor/critic optimisers
    re.compile(r"agent\.(adapt_)?lr"),      # the model-free methods' optimisers
    re.compile(r"agent\.precision"),
    re.compile(r"agent\.loss_scales\.\w+"),
)


def sound_on_resume(key: str) -> bool:
    """Whether ``--resume_with_changes`` may change the flattened config key ``key``."""
    return any(pattern.fullmatch(key) for pattern in _SOUND_ON_RESUME)


class ResumeRefused(ValueError):
    """A logdir's config cannot be read or trusted; the message says why and what to do."""


def trusted_config(logdir: pathlib.Path) -> tuple[dict, str]:
    """The config the run in ``logdir`` (which holds checkpoints) ran with, nested, and where
    it came from: the newest checkpoint's record, else ``config.yaml`` (older checkpoints)."""
    record = checkpoint_lib.newest_record(logdir / "checkpoints")
    if record is not None:
        step, text = record
        source = logdir / "checkpoints" / str(step) / checkpoint_lib.RECORD_NAME
        try:
            return safe_yaml.parse_mapping(text), str(source)
        except safe_yaml.DamagedConfig as error:
            raise ResumeRefused(f"{source} {error}; the checkpoint is damaged: restore the "
                                f"logdir from a backup, or choose another --logdir") from None
    return load_config_yaml(logdir), str(logdir / "config.yaml")


def load_config_yaml(logdir: pathlib.Path) -> dict:
    """``<logdir>/config.yaml`` as a mapping; :class:`ResumeRefused` where it is damaged."""
    path = logdir / "config.yaml"
    try:
        return safe_yaml.load_mapping(path)
    except safe_yaml.DamagedConfig as error:
        raise ResumeRefused(f"{path} {error}; it is not a config this program wrote. Put "
                            f"the run's config.yaml back, or choose another --logdir"
                            ) from None


def record_changes(logdir: pathlib.Path, step: int, changes: dict[str, tuple]) -> str:
    """Append the accepted changes to ``CHANGES_LOG``; returns the line to print."""
    entry = {"step": step, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
             "changes": {key: {"from": old, "to": new} for key, (old, new) in changes.items()}}
    with open(logdir / CHANGES_LOG, "a") as f:
        f.write(json.dumps(entry) + "\n")
    described = "; ".join(f"{key}: {old!r} -> {new!r}" for key, (old, new) in changes.items())
    return (f"resuming at env step {step:,} with changed settings ({described}); recorded in "
            f"{logdir / CHANGES_LOG}")


def _without_keys(argv: list[str], keys: set[str]) -> list[str]:
    """``argv`` less the ``--key=value`` items that set one of ``keys`` (and the flag itself)."""
    return [item for item in argv
            if item.split("=", 1)[0].lstrip("-") not in keys and item != FLAG]


def nonfinite_changes(agent, model_free: bool) -> dict[str, str]:
    """The settings to resume with after the non-finite guard stopped a run: float32 where it
    computed in bfloat16 (the likelier cause), else a third of each learning rate."""
    if model_free:
        return {"agent.lr": f"{agent.lr / 3:.3g}"}
    if agent.precision != "float32":
        return {"agent.precision": "float32"}
    return {f"agent.{name}.lr": f"{getattr(agent, name).lr / 3:.3g}"
            for name in ("model_opt", "actor_opt", "critic_opt")}


def nonfinite_advice(argv: list[str], changes: dict[str, str], checkpoint_step: int | None
                     ) -> str:
    """What to run after the non-finite guard stopped a run: the exact command."""
    command = " ".join([f"python -m {__package__}.run", *_without_keys(argv, set(changes)), FLAG,
                        *(f"--{key}={value}" for key, value in changes.items())])
    if checkpoint_step is None:
        return (f"No checkpoint yet, so the run starts over with other settings: {command} "
                f"(or --run.max_nonfinite_streak=0 to never stop)")
    return (f"Resume from the checkpoint at env step {checkpoint_step:,} with other settings: "
            f"{command} (or --run.max_nonfinite_streak=0 to never stop)")
