"""The pieces of one Dreamer update that need no agent: its state, optimisers, named scopes,
the finite check, the layout of its one noise draw and the weighted loss totals."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from scaffolder_jax.dreamer.config import OptConfig

f32 = jnp.float32

sg = jax.lax.stop_gradient


# The named scopes of one update, outermost first where they nest: the world-model step
# (encode, observe, the heads' losses, their optimiser steps), each actor step (imagine, then
# the critic's values and the actor loss; "actors" where both share one rollout scan), each
# critic step (that of td_lambda.ProbedAgent's probe critic with its own rollout), and the final
# commit.
UPDATE_PHASES = ("world_models", "encode", "observe", "wm_losses", "full_wm_losses",
                 "actor", "full_actor", "actors", "imagine", "actor_loss", "critic",
                 "full_critic", "probe_critic", "optimizer", "commit")


def phase(name: str):
    """The named scope of one piece of the update (``UPDATE_PHASES``)."""
    if name not in UPDATE_PHASES:
        raise ValueError(f"unknown update phase {name!r}; valid: {', '.join(UPDATE_PHASES)}")
    return jax.named_scope(name)


@struct.dataclass
class TrainState:
    params: dict          # wm, [full_wm], actor, critic, [full_actor, full_critic], [subclasses']
    slow: dict            # slow critics: critic, [full_critic], [subclasses']
    opt: dict             # optax states: model, [full_model], actor, critic, [full_*]
    retnorm: dict         # return normalisers: actor, [full_actor]
    updates: jax.Array    # int32: applied updates
    skipped: jax.Array    # int32: updates discarded because something was non-finite


def make_optimizer(config: OptConfig) -> optax.GradientTransformation:
    """Global-norm clip → Adam(β 0.9, 0.999) → constant learning rate (docs/algorithm.md §3.6)."""
    return optax.chain(optax.clip_by_global_norm(config.clip),
                       optax.adam(config.lr, b1=0.9, b2=0.999, eps=config.eps))


def all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def select_flat(flag, new, old):
    """``new`` where ``flag``, else ``old`` (two pytrees of one structure), chosen on their
    flattened vectors. Where ``new`` is the unravelled output of a step on the flat vector of
    ``old`` (``Agent._apply``), both vectors already exist and the choice fuses into that
    step's kernel."""
    flat_new, unravel = ravel_pytree(new)
    flat_old, _ = ravel_pytree(old)
    return unravel(jnp.where(flag, flat_new, flat_old))


def flatten_starts(tree):
    """(B, T, ...) → (B·T, ...): every replay step is an imagination start
    (docs/algorithm.md §4.1, step 3)."""
    return jax.tree.map(lambda x: sg(x.reshape((-1,) + x.shape[2:])), tree)


def prefixed(metrics: dict, prefix: str) -> dict:
    return {f"{prefix}{k}": v for k, v in metrics.items()}


CRITIC_OF = {"actor": "critic", "full_actor": "full_critic"}


CRITICS = ("critic", "full_critic")  # Agent's own; those that exist carry slow copies


def actor_metrics(name: str, loss, mets: dict) -> dict:
    """An actor step's loss and metrics under its name (loss terms keep theirs)."""
    return {f"loss/{name}": loss,
            **{k if k.startswith("loss/") else f"{name}/{k}": v for k, v in mets.items()}}


@dataclasses.dataclass(frozen=True)
class StepOutput:
    """What one optimiser step of the update changed: its networks' new parameters, optimiser
    states and slow copies, with its metrics and gradient norms. The steps return one and the
    update merges them (``merge_step``), so no step changes what it was given."""

    params: dict
    opt: dict
    grad_norms: dict
    metrics: dict
    slow: dict = dataclasses.field(default_factory=dict)


UPDATE_PARTS = ("params", "opt", "grad_norms", "metrics", "slow")


def merge_step(parts: dict, step: StepOutput) -> dict:
    """The update's ``UPDATE_PARTS`` (name -> dict) after ``step``."""
    return {name: {**parts[name], **getattr(step, name)} for name in UPDATE_PARTS}


def flatten_shapes(shapes: dict) -> dict:
    """Nested {name: shape | {name: shape}} → flat {"a/b": shape} for uniform_noise."""
    flat = {}
    for name, value in shapes.items():
        if isinstance(value, dict):
            flat.update({f"{name}/{k}": v for k, v in value.items()})
        else:
            flat[name] = value
    return flat


def nest_noise(flat: dict) -> dict:
    nested = {}
    for name, value in flat.items():
        head, _, tail = name.partition("/")
        if tail:
            nested.setdefault(head, {})[tail] = value
        else:
            nested[head] = value
    return nested


def weighted_total(losses: dict, scales: dict, prefix: str):
    """mean_{b,t}(Σ scale · loss) and per-term means as metrics."""
    if set(losses) != set(scales):
        raise ValueError(f"loss terms {sorted(losses)} != scales {sorted(scales)}")
    total = jnp.mean(sum(scales[k] * losses[k] for k in losses))
    return total, {f"{prefix}{k}": jnp.mean(v) for k, v in losses.items()}


def commit(old: TrainState, new: TrainState, groups: list[tuple], metrics: dict,
           grads_norms: dict) -> tuple[TrainState, dict]:
    """``new`` (params, slow copies, optimiser and return-normaliser states) if every loss and
    gradient norm is finite, else ``old`` with the update counted as skipped; the metrics gain
    the gradient norms and ``nonfinite``. ``groups``: the network names each optimiser steps on
    one flat vector; params are chosen per group on that vector (``select_flat``), so that the
    choice fuses into the optimiser's own kernel instead of copying every parameter into one
    concatenated vector twice."""
    losses = {k: v for k, v in metrics.items() if k.startswith("loss/")}
    # The barrier makes the check one small kernel whose flag the selects read. Without it XLA
    # copies the check, with the last scalar ops of every loss it reads, into each fusion that
    # selects a parameter leaf, about a third of the update's instructions
    # (benchmarks/results/LEARNED.md).
    finite = jax.lax.optimization_barrier(all_finite((losses, grads_norms)))
    metrics = {**metrics, **{f"grad_norm/{k}": v for k, v in grads_norms.items()},
               "nonfinite": 1.0 - finite.astype(f32)}
    keep = lambda a, b: jnp.where(finite, a, b)  # noqa: E731
    params = {}
    for names in groups:
        params.update(select_flat(finite, {n: new.params[n] for n in names},
                                  {n: old.params[n] for n in names}))
    chosen = TrainState(
        params=params,
        slow={name: select_flat(finite, new.slow[name], old.slow[name]) for name in new.slow},
        opt=jax.tree.map(keep, new.opt, old.opt),   # optax states are flat vectors already
        retnorm=jax.tree.map(keep, new.retnorm, old.retnorm),
        updates=old.updates + finite.astype(jnp.int32),
        skipped=old.skipped + (~finite).astype(jnp.int32))
    return chosen, {k: jnp.asarray(v, f32) for k, v in metrics.items()}
