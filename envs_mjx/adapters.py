"""Outside environments behind this project's env contract (``envs_mjx.core``).

:class:`BraxAdapter` wraps a brax ``Env`` (``brax.envs``) or a MuJoCo Playground ``MjxEnv``:
both are pure ``reset(rng) -> State`` / ``step(State, action) -> State`` pairs whose ``State``
carries ``obs``, ``reward``, ``done``, ``metrics`` and ``info``. Neither says which of its
observations a deployed policy may see, so the adapter is given that split:

- a flat observation vector (brax, most Playground tasks): ``split`` maps each new key to its
  stream and the indices of the vector it takes, e.g.
  ``{"joints": ("target", slice(0, 8)), "velocities": ("privileged", slice(8, 27))}``;
- a dict observation (Playground's ``{"state": ..., "privileged_state": ...}``): ``split`` maps
  each of its keys to a stream, e.g. ``{"state": "target", "privileged_state": "privileged"}``.

Every element of the observation must land in exactly one key. What the wrapped env reports as
``done`` becomes ``terminated``: the time limit is this project's episode wrapper's
(``core.wrap_for_training``), so pass the env without brax's own episode and auto-reset
wrappers. Actions are the env's box, which for brax and Playground is [-1, 1] already.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import core

Split = Mapping[str, Any]  # key -> (stream, indices) for a vector; key -> stream for a dict


def _indices(selector, size: int) -> np.ndarray:
    """The vector positions a ``slice`` or a sequence of integers takes."""
    if isinstance(selector, slice):
        return np.arange(size)[selector]
    positions = np.asarray(selector, dtype=int).reshape(-1)
    if positions.size and (positions.min() < -size or positions.max() >= size):
        raise ValueError(f"indices {positions.tolist()} are outside an observation of {size}")
    return positions % size


def _vector_split(split: Split, size: int) -> dict[str, tuple[str, np.ndarray]]:
    """Each key's stream and positions, checked to cover the vector exactly once."""
    plan = {}
    for key, entry in split.items():
        if not (isinstance(entry, tuple) and len(entry) == 2):
            raise ValueError(f"split[{key!r}] must be (stream, indices) for a vector "
                             f"observation, got {entry!r}")
        stream, selector = entry
        plan[key] = (stream, _indices(selector, size))
    taken = np.concatenate([positions for _, positions in plan.values()]) if plan else \
        np.zeros(0, int)
    counts = np.bincount(taken, minlength=size)
    if (counts != 1).any():
        missing, twice = np.flatnonzero(counts == 0), np.flatnonzero(counts > 1)
        raise ValueError(f"the split must take every one of the {size} observation elements "
                         f"once: missing {missing.tolist()}, taken twice {twice.tolist()}")
    return plan


def _dict_split(split: Split, keys) -> dict[str, str]:
    if set(split) != set(keys):
        raise ValueError(f"the split must name every observation key once: the env has "
                         f"{sorted(keys)}, the split {sorted(split)}")
    return dict(split)


class BraxAdapter(core.Env):
    """A brax or Playground env as a task of this project (see the module docstring).

    ``episode_length``: the time limit the training wrapper applies (brax's default of 1000
    unless given). ``score``: episode return, as for the project's own tasks by default."""

    def __init__(self, env, split: Split, episode_length: int = 1000):
        self.env = env
        self.episode_length = int(episode_length)
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        self._dict_obs = isinstance(state.obs, Mapping)
        if self._dict_obs:
            self._streams = _dict_split(split, state.obs.keys())
            shapes = {key: state.obs[key].shape for key in self._streams}
        else:
            if len(state.obs.shape) != 1:
                raise ValueError(f"a vector observation must be rank 1, got shape "
                                 f"{state.obs.shape}")
            self._plan = _vector_split(split, state.obs.shape[0])
            shapes = {key: positions.shape for key, (_, positions) in self._plan.items()}
        streams = (self._streams if self._dict_obs
                   else {key: stream for key, (stream, _) in self._plan.items()})
        self.obs_spec = core.ObsSpec.from_keys(**{
            key: core.KeySpec(shapes[key], np.float32, "vector", stream)
            for key, stream in streams.items()})
        self.action_spec = core.ActionSpec(int(env.action_size))

    def _observation(self, raw) -> dict:
        obs = {stream: {} for stream in core.STREAMS}
        if self._dict_obs:
            for key, stream in self._streams.items():
                obs[stream][key] = jnp.asarray(raw[key], jnp.float32).reshape(-1)
        else:
            for key, (stream, positions) in self._plan.items():
                obs[stream][key] = jnp.asarray(raw, jnp.float32)[positions]
        return obs

    @staticmethod
    def _sim_state(state) -> jax.Array:
        """The simulator's generalised positions and velocities, for the RMA+ baseline."""
        physics = getattr(state, "pipeline_state", None) or getattr(state, "data", None)
        for position, velocity in (("q", "qd"), ("qpos", "qvel")):
            if physics is not None and hasattr(physics, position):
                return jnp.concatenate([jnp.ravel(getattr(physics, position)),
                                        jnp.ravel(getattr(physics, velocity))]
                                       ).astype(jnp.float32)
        return jnp.zeros((0,), jnp.float32)

    def _reset(self, key):
        state = self.env.reset(key)
        metrics = {name: jnp.zeros((), jnp.float32) for name in state.metrics}
        return core.initial_state(state, self._observation(state.obs),
                                  {"sim_state": self._sim_state(state)}, metrics)

    def _step(self, state, action):
        inner = self.env.step(state.physics, action)
        return core.next_state(state, inner, self._observation(inner.obs), inner.reward,
                               inner.done > 0.5, {"sim_state": self._sim_state(inner)},
                               {name: jnp.asarray(value, jnp.float32)
                                for name, value in inner.metrics.items()})
