"""The seed axis and its layout: several seeds as the leading axis of every leaf of the run
state, run by ``jax.vmap`` (one seed unbatched), and sharded over the ``seeds`` axis of a
mesh (``distributed``); a family may also lay each seed's envs over the ``envs`` axis.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.config import RunState, Setup

SEED_AXIS = "seeds"   # the name of the vmapped seed axis inside the per-seed programs


def over_seeds(fn, in_axes=0):
    """``jax.vmap(fn, in_axes)`` over the leading seed axis, but a single seed runs ``fn`` on its
    slice and gets the axis put back. The same computation, to float rounding (XLA may order a
    batched and an unbatched reduction differently, as it does for different seed counts). It
    lowers faster, since vmap's batching rules run for every traced primitive even at size 1
    (benchmarks/results/LEARNED.md, compile time), and lowering is on the path to the
    first step: the chunk's compile starts when its lowering ends, and with a warm compilation
    cache the lowerings are the whole compile phase. Decided from the argument shapes at trace
    time, so one function serves any seed count."""
    vmapped = jax.vmap(fn, in_axes=in_axes, axis_name=SEED_AXIS)

    def over_seeds(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        sizes = {x.shape[0] for arg, axis in zip(args, axes) if axis == 0
                 for x in jax.tree.leaves(arg)}
        if sizes != {1}:
            return vmapped(*args)
        one = [jax.tree.map(lambda x: x[0], arg) if axis == 0 else arg
               for arg, axis in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*one))

    return over_seeds


def max_over_seeds(x: jax.Array) -> jax.Array:
    """The maximum of ``x`` over the seeds, inside a per-seed program (``x`` itself where one
    seed runs unbatched). A branch chosen on it is one branch for every seed, so under vmap a
    ``lax.cond`` on it stays a conditional; on a per-seed predicate vmap turns it into a
    select that runs both branches. Meant for values the seeds share (they step together)."""
    try:
        return jax.lax.pmax(x, SEED_AXIS)
    except NameError:  # no seed axis: one seed, unbatched
        return x


def seed_keys(seeds) -> jax.Array:
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def state_shapes(setup: Setup, seeds=None):
    keys = seed_keys(setup.run.seeds if seeds is None else seeds)
    return jax.eval_shape(over_seeds(functools.partial(setup.programs.init_one, setup)), keys)


@functools.lru_cache(maxsize=8)
def state_sharding(setup: Setup):
    """A ``NamedSharding`` per leaf of the run state (None without a mesh): every leaf's seed
    axis over the mesh's ``seeds`` axis; with ``run.env_devices > 1`` the family's
    ``shard_envs`` also lays the env axis of its per-env leaves over ``envs``."""
    if setup.mesh is None:
        return None
    shapes = state_shapes(setup)
    shardings = jax.tree.map(lambda _: distributed.seed_sharding(setup.mesh), shapes)
    if setup.run.env_devices == 1:
        return shardings
    if setup.programs.shard_envs is None:
        raise distributed.DeviceLayoutError(
            f"{setup.programs.name} runs each seed on one device: use --run.env_devices=1")
    return setup.programs.shard_envs(setup, shapes, shardings)


def seeds_sharding(setup: Setup):
    """The layout of per-seed values (chunk outputs, evaluation keys and results)."""
    return None if setup.mesh is None else distributed.seed_sharding(setup.mesh)


def replicated(setup: Setup):
    return None if setup.mesh is None else distributed.replicated(setup.mesh)


@functools.lru_cache(maxsize=8)
def jitted_init(setup: Setup):
    init = over_seeds(functools.partial(setup.programs.init_one, setup))
    if setup.mesh is None:
        return jax.jit(init)
    # Created in place, shard by shard: the whole state never has to fit on one device.
    return jax.jit(init, in_shardings=replicated(setup), out_shardings=state_sharding(setup))


def init_run_state(setup: Setup, seeds=None, sharding=None, init=None) -> RunState:
    """A fresh ``RunState`` with a leading seed axis (default: ``setup.run.seeds``).

    Its arrays are committed to ``sharding`` (default: the setup's layout, ``state_sharding``,
    or the first device without a mesh), exactly like a state restored from a checkpoint, so
    fresh and restored states hit the same compiled chunk. ``init``: the initialiser compiled
    ahead of time for ``setup.run.seeds`` (``Compiled.init``), else it is jitted here."""
    keys = np.asarray(seed_keys(setup.run.seeds if seeds is None else seeds))
    state = (init or jitted_init(setup))(keys)
    if sharding is None and setup.mesh is not None:
        return state
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.device_put(state, sharding)


def abstract_run_state(setup: Setup, seeds=None):
    """``jax.ShapeDtypeStruct`` leaves of the run state, with the setup's shardings where it
    has a mesh (the target of compilation and of a checkpoint restore)."""
    shapes = state_shapes(setup, seeds)
    if setup.mesh is None:
        return shapes
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s),
                        shapes, state_sharding(setup))
