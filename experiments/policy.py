"""A trained run's policy, outside training: the run's experiment rebuilt from its logdir, the
agent's part of the newest checkpoint restored alone (replay and env state are never read), and
a callable policy over batches of observations.

    from experiments.policy import load_policy
    policy = load_policy("logs/blind_nav/scaffolder-xsmall")        # the target policy, seed 0
    state = policy.initial_state(batch_size=8)
    action, state = policy(obs, state, jax.random.PRNGKey(0))        # obs: the env's obs, batched

``experiments.evaluate`` scores a run's policies the way its training evaluations did.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from . import resume_changes, safe_yaml
from .experiment import Experiment, build, resolve
from .settings import UsageError
from scaffolder_jax.runtime import checkpoint as checkpoint_lib
from scaffolder_jax.runtime import seeds as seeds_lib

POLICIES = ("target", "explore")   # the deployed policy; π⁺ where the method has one
# The agent's action mode per policy name (Agent.act's ``policy``): what evaluation uses.
ACT_MODE = {"target": "eval", "explore": "explore"}


def from_plain(default, plain):
    """``default`` (a frozen dataclass tree) with the values of ``plain`` (its config.yaml
    form: nested mappings and lists) put in, each converted to the default's kind: a nested
    dataclass from a mapping, a tuple from a list. A field ``plain`` lacks keeps its default
    (it was added after the run was written); a key the tree lacks is an error."""
    if dataclasses.is_dataclass(default):
        if not isinstance(plain, dict):
            raise UsageError(f"expected a mapping of {type(default).__name__}'s fields, got "
                             f"{plain!r}")
        names = {f.name for f in dataclasses.fields(default)}
        unknown = sorted(set(plain) - names)
        if unknown:
            raise UsageError(f"unknown field(s) {', '.join(unknown)} for "
                             f"{type(default).__name__}; valid: {', '.join(sorted(names))}")
        changes = {name: from_plain(getattr(default, name), value)
                   for name, value in plain.items()}
        return dataclasses.replace(default, **changes)
    if isinstance(default, tuple) and isinstance(plain, list):
        return tuple(plain) if not default else tuple(
            from_plain(default[0], item) for item in plain)
    if isinstance(default, float) and isinstance(plain, int) and not isinstance(plain, bool):
        return float(plain)
    return plain


def experiment_of(logdir: str | pathlib.Path) -> Experiment:
    """The experiment a logdir's run trained with: its newest checkpoint's record (else its
    config.yaml) put into the defaults of the same env, method and size."""
    logdir = pathlib.Path(logdir)
    if (checkpoint_lib.newest_record(logdir / "checkpoints") is None
            and not (logdir / "config.yaml").is_file()):
        raise UsageError(f"{logdir} holds no config.yaml: not a run's logdir (a run writes it "
                         f"when it starts)")
    try:
        plain, source = resume_changes.trusted_config(logdir)
    except (resume_changes.ResumeRefused, safe_yaml.DamagedConfig) as error:
        raise UsageError(str(error)) from None
    missing = [key for key in ("env", "method", "size") if key not in plain]
    if missing:
        raise UsageError(f"{source} names no {', '.join(missing)}: not a run config")
    flags = argparse.Namespace(env=plain["env"], method=plain["method"], size=plain["size"],
                               configs=[], logdir=str(logdir), steps=None, eval_every=None,
                               seeds=None, devices=None)
    base = resolve(flags, [])
    return from_plain(base, {**plain, "logdir": str(logdir)})


def agent_target(setup) -> Any:
    """``jax.ShapeDtypeStruct`` leaves of the run state's ``agent`` field, seed axis first."""
    return seeds_lib.abstract_run_state(setup).agent


def restore_agent(logdir: str | pathlib.Path, setup) -> tuple[Any, int]:
    """(the agent state of every seed, the env step) of the newest checkpoint that loads; only
    the agent's arrays are read. :class:`UsageError` where the logdir has no checkpoint."""
    directory = pathlib.Path(logdir) / "checkpoints"
    steps = checkpoint_lib.finished_steps(directory)
    if not steps:
        raise UsageError(f"{logdir} holds no finished checkpoint (checkpoints/<step>/): a run "
                         f"writes one every --run.save_every chunks and at its end")
    target = checkpoint_lib.abstract_like(agent_target(setup))
    stored = checkpoint_lib.without_empty_arrays({"agent": target})
    restore_args = ocp.checkpoint_utils.construct_restore_args(stored)
    reader = ocp.PyTreeCheckpointer()
    failures = []
    for step in reversed(steps):
        try:
            with checkpoint_lib.stderr_held_back():
                restored = reader.restore(directory / str(step) / "default",
                                          args=ocp.args.PyTreeRestore(
                                              item=stored, restore_args=restore_args,
                                              partial_restore=True))
            restored = checkpoint_lib.with_empty_arrays(restored, {"agent": target})
            return restored["agent"], step
        except Exception as error:  # noqa: BLE001 - any read failure: try an older one
            failures.append(f"step {step}: {checkpoint_lib.first_line(error)}")
    raise UsageError(f"no checkpoint in {directory} could be read ({'; '.join(failures)})")


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    experiment: Experiment   # as evaluated (with ``run_changes``)
    trained: Experiment      # as the run trained
    setup: Any            # the run's Setup (env, agent, schedule), built as training built it
    agent_states: Any     # the agent state of every seed (leading seed axis)
    step: int             # the env step of the checkpoint

    def policies(self) -> tuple[str, ...]:
        return POLICIES if self.setup.agent.has_explore_policy else POLICIES[:1]


def load_run(logdir: str | pathlib.Path, **run_changes) -> LoadedRun:
    """A run's experiment, its Setup and the agent states of its newest checkpoint.
    ``run_changes``: run settings to change first (``eval_episodes=30``)."""
    trained = experiment_of(logdir)
    experiment = dataclasses.replace(trained, run=dataclasses.replace(trained.run, **run_changes))
    setup = build(experiment)
    agent_states, step = restore_agent(logdir, setup)
    return LoadedRun(experiment, trained, setup, agent_states, step)


class Policy:
    """One seed's policy of a trained run, acting on batches of observations.

    ``state = policy.initial_state(n)`` starts n episodes; ``action, state = policy(obs, state,
    key)`` acts on the obs of n envs (each leaf with a leading axis n, as the env returns them).
    Pass ``is_first`` (bool, (n,)) where an env began a new episode; the first call after
    ``initial_state`` treats every env as new."""

    def __init__(self, agent, agent_state, mode: str, env_step: int):
        self.agent, self.agent_state, self.env_step = agent, agent_state, env_step
        self._act = jax.jit(lambda params, carry, obs, first, key: agent.act(
            params, carry, obs, first, key, mode, env_step))

    def initial_state(self, batch_size: int) -> dict:
        return {"carry": self.agent.initial_carry(batch_size),
                "first": jnp.ones((batch_size,), bool)}

    def __call__(self, obs, state: dict, key, is_first=None):
        first = state["first"] if is_first is None else state["first"] | jnp.asarray(is_first)
        carry, action = self._act(self.agent_state, state["carry"], obs, first, key)
        return action, {"carry": carry, "first": jnp.zeros_like(first)}


def load_policy(logdir: str | pathlib.Path, policy: str = "target", seed_index: int = 0
                ) -> Policy:
    """The ``policy`` ("target": the deployed π⁻; "explore": π⁺ where the method has one) of
    seed ``seed_index`` (a position in the run's seeds) of the run in ``logdir``, as of its
    newest checkpoint."""
    if policy not in POLICIES:
        raise UsageError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)}")
    run = load_run(logdir)
    if policy not in run.policies():
        raise UsageError(f"the {run.experiment.method} run in {logdir} has no {policy} policy; "
                         f"valid: {', '.join(run.policies())}")
    seeds = run.experiment.run.seeds
    if not 0 <= seed_index < len(seeds):
        raise UsageError(f"seed_index {seed_index} is outside the run's {len(seeds)} seed(s) "
                         f"({', '.join(map(str, seeds))}); valid: 0..{len(seeds) - 1}")
    one_seed = jax.tree.map(lambda x: np.asarray(x)[seed_index], run.agent_states)
    return Policy(run.setup.agent, one_seed, ACT_MODE[policy], run.step)
