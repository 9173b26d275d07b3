"""On-device replay: one ring buffer of steps per env, sampled as fixed-length windows.

docs/algorithm.md §5.4: the reference stores every overlapping window of ``T`` steps (stride 1) and
samples windows uniformly. Storing steps instead of windows and drawing a uniform (env, start) pair
among the starts whose whole window is written gives the same distribution without T-fold
duplication.

Layout: every leaf of ``Replay.steps`` is ``(capacity, num_envs, ...)`` (time-major, so one env
step of all envs is one contiguous row write). All envs insert together, so one ``cursor`` and one
``filled`` count serve every env. The replay is a pytree of arrays and lives inside the run state;
a leading seed axis is added by ``jax.vmap`` like everywhere else.

A stored step is ``{"obs": {"target": {...}, "privileged": {...}}, "action", "reward", "is_first",
"is_last", "is_terminal"}`` with the observation keys of the env's ``ObsSpec`` except ``log_*``
(``sim_state`` lives in the env's info, outside the observations).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.core import STREAMS, ActionSpec, ObsSpec

FLAG_KEYS = ("is_first", "is_last", "is_terminal")


@struct.dataclass
class Replay:
    steps: dict          # leaves (capacity, num_envs, ...)
    cursor: jax.Array    # int32 (): the slot the next insert writes
    filled: jax.Array    # int32 (): written slots per env, <= capacity


def stored_keys(obs_spec: ObsSpec) -> dict[str, tuple[str, ...]]:
    """Per stream, the observation keys the replay stores: every spec key except ``log_*``
    (logging-only keys never reach the agent or the replay, docs/tasks.md §1)."""
    return {stream: tuple(key for key in obs_spec.stream(stream) if not key.startswith("log_"))
            for stream in STREAMS}


def select_stored(obs_spec: ObsSpec, obs: dict) -> dict:
    """The part of an observation dict that the replay stores."""
    return {stream: {key: obs[stream][key] for key in keys}
            for stream, keys in stored_keys(obs_spec).items()}


def step_spec(obs_spec: ObsSpec, action_spec: ActionSpec) -> dict:
    """Shape and dtype of one stored step (no batch axis), as ``jax.ShapeDtypeStruct`` leaves."""
    sds = jax.ShapeDtypeStruct
    obs = {stream: {key: sds(obs_spec.stream(stream)[key].shape,
                             obs_spec.stream(stream)[key].dtype) for key in keys}
           for stream, keys in stored_keys(obs_spec).items()}
    step = {"obs": obs, "action": sds(action_spec.shape, jnp.float32),
            "reward": sds((), jnp.float32)}
    step.update({key: sds((), jnp.bool_) for key in FLAG_KEYS})
    return step


def bytes_per_step(obs_spec: ObsSpec, action_spec: ActionSpec) -> int:
    """Bytes one env step occupies in the replay."""
    leaves = jax.tree.leaves(step_spec(obs_spec, action_spec))
    return int(sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in leaves))


def capacity_per_env(replay_size: int, budget: int, num_envs: int) -> int:
    """docs/algorithm.md §5.4 / §11: the replay never holds more than the budget; the total is split
    over the envs (rounded up, so the total is at least ``min(replay_size, budget)``)."""
    if replay_size < 1 or budget < 1 or num_envs < 1:
        raise ValueError(f"replay_size, budget and num_envs must be >= 1, got {replay_size}, "
                         f"{budget}, {num_envs}")
    return -(-min(int(replay_size), int(budget)) // int(num_envs))


def init(obs_spec: ObsSpec, action_spec: ActionSpec, num_envs: int, capacity: int) -> Replay:
    """An empty replay with ``capacity`` steps per env (all zeros)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1 step per env, got {capacity}")
    steps = jax.tree.map(lambda s: jnp.zeros((capacity, num_envs) + s.shape, s.dtype),
                         step_spec(obs_spec, action_spec))
    zero = jnp.zeros((), jnp.int32)
    return Replay(steps=steps, cursor=zero, filled=zero)


def capacity(replay: Replay) -> int:
    return jax.tree.leaves(replay.steps)[0].shape[0]


def num_envs(replay: Replay) -> int:
    return jax.tree.leaves(replay.steps)[0].shape[1]


def insert(replay: Replay, step: dict) -> Replay:
    """Write one step of every env (leaves ``(num_envs, ...)``) at the cursor, evicting the
    oldest step once full (FIFO)."""
    size = capacity(replay)

    def write(buffer, value):
        value = jnp.asarray(value).astype(buffer.dtype)
        return jax.lax.dynamic_update_index_in_dim(buffer, value, replay.cursor, 0)

    steps = jax.tree.map(write, replay.steps, step)
    return Replay(steps=steps, cursor=(replay.cursor + 1) % size,
                  filled=jnp.minimum(replay.filled + 1, size))


def num_windows(replay: Replay, length: int) -> jax.Array:
    """How many distinct windows of ``length`` steps the replay holds (over all envs)."""
    return jnp.maximum(replay.filled - length + 1, 0) * num_envs(replay)


def window_indices(replay: Replay, key: jax.Array, batch_size: int, length: int):
    """(time index (B, T), env index (B, 1)) of ``batch_size`` uniformly drawn windows.

    A window is valid when all its steps are written and it does not cross the cursor (where the
    newest step meets the oldest one). With ``filled`` written steps per env there are
    ``filled - length + 1`` valid starts per env, counted from the oldest step. Sampling needs
    ``filled >= length``; the loop's prefill guarantees it (checked on the host).
    """
    size = capacity(replay)
    env_key, start_key = jax.random.split(key)
    env = jax.random.randint(env_key, (batch_size,), 0, num_envs(replay))
    starts_per_env = jnp.maximum(replay.filled - length + 1, 1)
    offset = jax.random.randint(start_key, (batch_size,), 0, starts_per_env)
    oldest = (replay.cursor - replay.filled) % size
    time = (oldest + offset[:, None] + jnp.arange(length)[None, :]) % size
    return time, env[:, None]


def sample(replay: Replay, key: jax.Array, batch_size: int, length: int) -> dict:
    """A batch of windows, leaves ``(batch_size, length, ...)``, in the layout
    ``Agent.update`` takes. ``is_first[:, 0]`` is forced True (docs/algorithm.md §5.4)."""
    time, env = window_indices(replay, key, batch_size, length)
    batch = jax.tree.map(lambda buffer: buffer[time, env], replay.steps)
    batch["is_first"] = batch["is_first"].at[:, 0].set(True)
    return batch
