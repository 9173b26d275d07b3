"""Several devices and several hosts: the device mesh of a run and multi-host start-up.

A run's ``RunState`` has the seed axis first on every leaf, so several devices are a sharding of
that axis: a ``jax.sharding.Mesh`` with axes ``("seeds", "envs")`` of shape
``(devices / env_devices, env_devices)`` and a ``NamedSharding`` per leaf
(``runtime.seeds.state_sharding``).
Seeds never talk to each other, so sharding seeds costs no communication; sharding the env axis
as well (``env_devices > 1``) splits each seed's envs and replay over a group of devices and lets
XLA insert the collectives the updates need (the agent's parameters are replicated inside the
group). Everything goes through jax's own machinery (Mesh, NamedSharding, jit shardings,
``jax.distributed``, ``multihost_utils``); there is no communication code here.

Several hosts: :func:`initialize` starts ``jax.distributed`` when the environment says this is
one of several processes -- either the explicit variables ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, or a multi-task Slurm step / Open MPI job (jax's
own cluster detection fills in the rest). ``jax.devices()`` then lists every host's devices and
the mesh spans them all; host-side reads go through :func:`to_host`, which gathers the shards of
the other processes.
"""

from __future__ import annotations

import os
from typing import Mapping

import jax
import numpy as np

SEEDS, ENVS = "seeds", "envs"     # the mesh's axis names
EXPLICIT_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
# Process-count variables of the clusters jax detects by itself (jax._src.clusters).
CLUSTER_SIZE_VARS = {"SLURM_NTASKS": "SLURM_STEP_NODELIST",
                     "OMPI_COMM_WORLD_SIZE": "OMPI_COMM_WORLD_RANK"}


class DeviceLayoutError(ValueError):
    """The requested devices cannot hold the run (count, or seeds/envs not dividing evenly)."""


# --------------------------------------------------------------------------------------------
# Several hosts
# --------------------------------------------------------------------------------------------


def _int_var(environ: Mapping[str, str], name: str) -> int:
    text = environ[name]
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{name}={text!r} is not an integer") from None


def distributed_settings(environ: Mapping[str, str] | None = None) -> dict | None:
    """Keyword arguments for ``jax.distributed.initialize`` (``{}``: let jax detect the
    cluster), or None when this is the only process."""
    environ = os.environ if environ is None else environ
    given = [name for name in EXPLICIT_VARS if environ.get(name)]
    if given:
        missing = [name for name in EXPLICIT_VARS if not environ.get(name)]
        if missing:
            raise ValueError(f"multi-host start-up needs all of {', '.join(EXPLICIT_VARS)}; "
                             f"{', '.join(given)} set but {', '.join(missing)} missing")
        processes = _int_var(environ, "JAX_NUM_PROCESSES")
        process_id = _int_var(environ, "JAX_PROCESS_ID")
        if processes < 1 or not 0 <= process_id < processes:
            raise ValueError(f"need JAX_NUM_PROCESSES >= 1 and 0 <= JAX_PROCESS_ID < "
                             f"JAX_NUM_PROCESSES, got {processes} and {process_id}")
        if processes == 1:
            return None
        return {"coordinator_address": environ["JAX_COORDINATOR_ADDRESS"],
                "num_processes": processes, "process_id": process_id}
    for size_var, step_var in CLUSTER_SIZE_VARS.items():
        if environ.get(step_var) and _int_var(environ, size_var) > 1:
            return {}
    return None


def initialize(environ: Mapping[str, str] | None = None) -> bool:
    """Start ``jax.distributed`` if the environment names several processes (call before any
    device use). Returns whether it was started by this call."""
    settings = distributed_settings(environ)
    if settings is None or jax.distributed.is_initialized():
        return False
    jax.distributed.initialize(**settings)
    return True


def is_main_process() -> bool:
    """Process 0 writes the logs; every process takes part in computing and checkpointing."""
    return jax.process_index() == 0


def to_host(tree):
    """Numpy copies of ``tree``'s arrays. In a multi-host run an array sharded over several
    hosts is gathered from all of them (every process must call this at the same point)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def addressable(tree):
    """``tree`` itself where this process holds all of it (a single process), else a gathered
    host copy -- for host-side code that indexes or converts arrays."""
    if jax.process_count() == 1:
        return tree
    return to_host(tree)


# --------------------------------------------------------------------------------------------
# The device mesh
# --------------------------------------------------------------------------------------------


def resolve_device_count(devices: int) -> int:
    """``devices`` (0: all visible devices) checked against the visible ones."""
    visible = jax.device_count()
    if devices < 0:
        raise DeviceLayoutError(f"run.devices must be >= 0 (0: all {visible} visible), got "
                                f"{devices}")
    if devices > visible:
        raise DeviceLayoutError(f"--devices={devices} but only {visible} device(s) are visible "
                                f"({jax.devices()[0].platform}); use --devices={visible} or less")
    if jax.process_count() > 1 and devices not in (0, visible):
        raise DeviceLayoutError(f"a multi-host run uses every device: --devices={devices} but "
                                f"{visible} are visible over {jax.process_count()} processes")
    return devices or visible


def make_mesh(devices: int, env_devices: int, num_seeds: int,
              num_envs: int) -> jax.sharding.Mesh | None:
    """The ``("seeds", "envs")`` mesh over the first ``devices`` devices (0: all), or None when
    that is a single device (the run then stays on one device, exactly as without a mesh)."""
    count = resolve_device_count(devices)
    if env_devices < 1 or count % env_devices:
        raise DeviceLayoutError(f"run.env_devices={env_devices} must be >= 1 and divide the "
                                f"{count} device(s) in use")
    seed_devices = count // env_devices
    if num_seeds % seed_devices:
        raise DeviceLayoutError(
            f"{num_seeds} seed(s) do not divide evenly over {seed_devices} device(s) (the "
            f"seed axis of {count} device(s) / env_devices={env_devices}); use a multiple of "
            f"{seed_devices} seeds or --devices=1 (or another divisor of {num_seeds})")
    if num_envs % env_devices:
        raise DeviceLayoutError(f"run.num_envs={num_envs} does not divide evenly over "
                                f"env_devices={env_devices}")
    if count == 1:
        return None
    grid = np.asarray(jax.devices()[:count]).reshape(seed_devices, env_devices)
    return jax.sharding.Mesh(grid, (SEEDS, ENVS))


def seed_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Leading (seed) axis over the mesh's ``seeds`` axis, the rest replicated."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(SEEDS))


def env_sharding(mesh: jax.sharding.Mesh, env_axis: int) -> jax.sharding.NamedSharding:
    """Seed axis over ``seeds`` and axis ``env_axis`` over ``envs``."""
    spec = [SEEDS] + [None] * (env_axis - 1) + [ENVS]
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*spec))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
