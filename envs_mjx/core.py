"""The environment contract shared by every task, and the wrappers that make tasks trainable.

A task is a pure, jittable pair ``reset(key) -> EnvState`` and ``step(state, action) -> EnvState``.
Static things (MuJoCo models, sizes, the observation and action specs) live on the env object;
everything that changes lives in :class:`EnvState`.

Observations are a nested dict with two streams, told apart by structure, never by key names::

    obs = {"target": {...}, "privileged": {...}}

``target`` is o⁻ (what the deployed policy may see), ``privileged`` is oᵖ (training-time-only
sensors). Dreamer bookkeeping (``is_first`` etc.) lives next to ``obs``, not inside it.

Auto-reset is *delayed* (Dreamer's convention, not Brax's): the step that ends an episode returns
the episode's real terminal observation with ``terminated`` / ``truncated`` set, and the next call
to ``step`` ignores its action and returns the first observation of a fresh episode with
``info["is_first"]`` set and zero reward. This way every call yields exactly one transition for
replay, and the terminal frame is never lost. The finished episode's statistics stay in
``info["last_episode"]`` until the next episode ends.

Every task also puts its simulator state (``sim_state``, docs/tasks.md §1: a float32 vector kept for
an RMA+ baseline) in ``info["sim_state"]``, outside ``obs``: Dreamer methods never see it and
replay does not store it.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, Literal, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

STREAMS = ("target", "privileged")
Stream = Literal["target", "privileged"]
Kind = Literal["vector", "image"]


# --------------------------------------------------------------------------------------------
# Specs
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class KeySpec:
    """One observation key: vectors are float32 rank 1, images uint8 H x W x C."""

    shape: tuple[int, ...]
    dtype: Any
    kind: Kind
    stream: Stream

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "dtype", np.dtype(self.dtype))
        if self.stream not in STREAMS:
            raise ValueError(f"stream must be one of {STREAMS}, got {self.stream!r}")
        if self.kind == "vector":
            if len(self.shape) != 1:
                raise ValueError(f"a vector key needs a rank-1 shape, got {self.shape}")
            if self.dtype != np.float32:
                raise ValueError(f"a vector key must be float32, got {self.dtype}")
        elif self.kind == "image":
            if len(self.shape) != 3 or self.shape[-1] not in (1, 3, 4):
                raise ValueError(
                    f"an image key needs shape (H, W, C) with C in (1, 3, 4), got {self.shape}")
            if self.dtype != np.uint8:
                raise ValueError(f"an image key must be uint8, got {self.dtype}")
        else:
            raise ValueError(f"kind must be 'vector' or 'image', got {self.kind!r}")


def vector(size: int, stream: Stream) -> KeySpec:
    return KeySpec((size,), np.float32, "vector", stream)


def image(height: int, width: int, stream: Stream, channels: int = 3) -> KeySpec:
    return KeySpec((height, width, channels), np.uint8, "image", stream)


@dataclasses.dataclass(frozen=True)
class ObsSpec:
    """Specs of every observation key, grouped by stream:
    ``{"target": {...}, "privileged": {...}}``."""

    target: Mapping[str, KeySpec]
    privileged: Mapping[str, KeySpec]

    def __post_init__(self):
        overlap = set(self.target) & set(self.privileged)
        if overlap:
            raise ValueError(f"observation keys appear in both streams: {sorted(overlap)}")
        for stream in STREAMS:
            for key, spec in getattr(self, stream).items():
                if spec.stream != stream:
                    raise ValueError(
                        f"key {key!r} is listed under {stream!r} but its spec says {spec.stream!r}")

    @classmethod
    def from_keys(cls, **keys: KeySpec) -> "ObsSpec":
        return cls(target={k: s for k, s in keys.items() if s.stream == "target"},
                   privileged={k: s for k, s in keys.items() if s.stream == "privileged"})

    def stream(self, name: Stream) -> Mapping[str, KeySpec]:
        if name not in STREAMS:
            raise ValueError(f"unknown stream {name!r}; valid streams are {STREAMS}")
        return getattr(self, name)

    def items(self):
        """(stream, key, spec) for every key, target first."""
        for stream in STREAMS:
            for key, spec in self.stream(stream).items():
                yield stream, key, spec

    def find(self, key: str) -> KeySpec:
        for _, name, spec in self.items():
            if name == key:
                return spec
        raise KeyError(f"observation key {key!r} is in neither stream; target keys: "
                       f"{sorted(self.target)}, privileged keys: {sorted(self.privileged)}")

    def zeros(self, batch_shape: tuple[int, ...] = ()) -> dict:
        return {stream: {k: jnp.zeros(batch_shape + s.shape, s.dtype)
                         for k, s in self.stream(stream).items()} for stream in STREAMS}

    def check(self, obs: Mapping, batch_shape: tuple[int, ...] = ()) -> None:
        """Raise if ``obs`` does not have exactly this spec's structure, shapes and dtypes."""
        if set(obs) != set(STREAMS):
            raise ValueError(f"observation must have streams {STREAMS}, got {sorted(obs)}")
        for stream in STREAMS:
            expected = self.stream(stream)
            if set(obs[stream]) != set(expected):
                raise ValueError(f"{stream} keys {sorted(obs[stream])} != spec {sorted(expected)}")
            for key, spec in expected.items():
                value = obs[stream][key]
                if tuple(value.shape) != batch_shape + spec.shape or value.dtype != spec.dtype:
                    raise ValueError(
                        f"obs[{stream!r}][{key!r}] has {value.dtype}{list(value.shape)}, spec "
                        f"says {spec.dtype}{list(batch_shape + spec.shape)}")


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    """Continuous box actions in [-1, 1]^size, or ``discrete`` actions given one-hot over
    ``size`` choices."""

    size: int
    discrete: bool = False

    @property
    def shape(self) -> tuple[int]:
        return (self.size,)

    def check(self, action: jax.Array, batch_shape: tuple[int, ...] = ()) -> jax.Array:
        """Validate at trace time; clip continuous actions to [-1, 1]."""
        expected = batch_shape + self.shape
        kind = f"one-hot over {self.size} choices" if self.discrete else f"{self.size}-d box"
        if tuple(jnp.shape(action)) != expected:
            raise ValueError(f"action has shape {tuple(jnp.shape(action))}, expected {expected} "
                             f"({kind})")
        if not jnp.issubdtype(jnp.asarray(action).dtype, jnp.floating):
            raise TypeError(f"action has dtype {jnp.asarray(action).dtype}, expected a float "
                            f"dtype ({kind})")
        action = jnp.asarray(action, jnp.float32)
        return action if self.discrete else jnp.clip(action, -1.0, 1.0)

    def sample(self, key: jax.Array, batch_shape: tuple[int, ...] = ()) -> jax.Array:
        """A uniformly random action (used for prefill)."""
        if self.discrete:
            index = jax.random.randint(key, batch_shape, 0, self.size)
            return jax.nn.one_hot(index, self.size, dtype=jnp.float32)
        return jax.random.uniform(key, batch_shape + self.shape, jnp.float32, -1.0, 1.0)


# --------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------


@struct.dataclass
class EnvState:
    """Everything about one env (or a batch of envs) that changes from step to step.

    physics: an ``mjx.Data`` or a task's own pytree.
    obs: ``{"target": {...}, "privileged": {...}}``.
    reward: reward received on arriving at ``obs`` (0 on the first step).
    terminated: the episode ended by a success or failure event (``is_terminal``).
    truncated: the episode ended by a time limit only.
    info: rng, step count, ``is_first`` and task variables.
    metrics: named per-step quantities (reward terms, success, ...), all float32 scalars.
    """

    physics: Any
    obs: dict
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    info: dict
    metrics: dict

    @property
    def is_first(self) -> jax.Array:
        return self.info["is_first"]

    @property
    def is_last(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)

    @property
    def is_terminal(self) -> jax.Array:
        return self.terminated


def initial_state(physics, obs, info: dict, metrics: dict) -> EnvState:
    """The state a task's ``reset`` returns: zero reward, not done, ``is_first`` set."""
    return EnvState(physics=physics, obs=obs, reward=jnp.zeros((), jnp.float32),
                    terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
                    info={**info, "is_first": jnp.ones((), bool)},
                    metrics={k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()})


def next_state(state: EnvState, physics, obs, reward, terminated, info: dict | None = None,
               metrics: dict | None = None) -> EnvState:
    """The state a task's ``step`` returns (truncation is the episode wrapper's job)."""
    return state.replace(
        physics=physics, obs=obs, reward=jnp.asarray(reward, jnp.float32),
        terminated=jnp.asarray(terminated, bool), truncated=jnp.zeros((), bool),
        info={**state.info, **(info or {}), "is_first": jnp.zeros((), bool)},
        metrics={k: jnp.asarray(v, jnp.float32) for k, v in (metrics or state.metrics).items()})


# --------------------------------------------------------------------------------------------
# Env base class
# --------------------------------------------------------------------------------------------


class Env(abc.ABC):
    """A task. Subclasses set ``obs_spec``, ``action_spec``, ``episode_length`` and implement
    ``_reset`` and ``_step``; ``score`` maps finished-episode statistics to the paper's score."""

    obs_spec: ObsSpec
    action_spec: ActionSpec
    episode_length: int
    batch_shape: tuple[int, ...] = ()
    score_name: str = "return"  # what ``score`` measures, for plots and tables

    def reset(self, key: jax.Array) -> EnvState:
        return self._reset(key)

    def reset_each(self, keys: jax.Array) -> EnvState:
        """Reset every env of the batch from its own key; ``keys`` has shape ``batch_shape``."""
        if self.batch_shape:
            raise NotImplementedError(
                f"{type(self).__name__} has batch shape {self.batch_shape} but no reset_each; "
                f"put batching (VmapWrapper) directly under the wrapper that resets per env")
        return self.reset(keys)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return self._step(state, self.action_spec.check(action, self.batch_shape))

    @abc.abstractmethod
    def _reset(self, key: jax.Array) -> EnvState: ...

    @abc.abstractmethod
    def _step(self, state: EnvState, action: jax.Array) -> EnvState: ...

    def score(self, episode: Mapping[str, Any]) -> jax.Array:
        """The per-episode score (default: the episode return). ``episode`` holds ``return``,
        ``length``, ``sum`` and ``max`` (dicts over metric names) of one finished episode."""
        return episode["return"]

    @property
    def unwrapped(self) -> "Env":
        return self

    def render(self, state: EnvState, **kwargs) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} cannot render")

    @property
    def can_render(self) -> bool:
        return type(self.unwrapped).render is not Env.render


class Wrapper(Env):
    """Delegates everything it does not override to the wrapped env."""

    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    obs_spec = property(lambda self: self.env.obs_spec)
    action_spec = property(lambda self: self.env.action_spec)
    episode_length = property(lambda self: self.env.episode_length)
    batch_shape = property(lambda self: self.env.batch_shape)
    score_name = property(lambda self: self.env.score_name)
    unwrapped = property(lambda self: self.env.unwrapped)

    def _reset(self, key):
        return self.env.reset(key)

    def _step(self, state, action):
        return self.env.step(state, action)

    def score(self, episode):
        return self.env.score(episode)

    def render(self, state, **kwargs):
        return self.env.render(state, **kwargs)


# --------------------------------------------------------------------------------------------
# Wrappers: episode (truncation + statistics), auto-reset, vmap
# --------------------------------------------------------------------------------------------


def _empty_episode(metrics: Mapping[str, jax.Array]) -> dict:
    zeros = {k: jnp.zeros((), jnp.float32) for k in metrics}
    return {"return": jnp.zeros((), jnp.float32), "length": jnp.zeros((), jnp.int32),
            "sum": dict(zeros), "max": {k: jnp.full((), -jnp.inf, jnp.float32) for k in metrics},
            "score": jnp.zeros((), jnp.float32)}


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.ones((), bool)


def traced_once(env: Env, method: str):
    """``jax.jit(env.<method>)``, one per env object and method.

    Inside another program a jitted function is traced once per argument shapes and then
    replayed, so every program and wrapper stack that calls this instead of the method itself
    shares one trace of it: the chunk, the prefill and the evaluation of a run all step the same
    task, and tracing the hand's step is seconds of Python each time (compiled, the inner jit is
    inlined: the program is the same). Kept in the env's own ``__dict__``, not looked up through
    a wrapper's delegation, so a wrapper never picks up the env it wraps. Hence a task's reset
    and step may read only their arguments and what the task was built with: an attribute
    changed after the first trace would not reach programs traced later."""
    jitted = vars(env).setdefault("_traced_once", {})
    if method not in jitted:
        jitted[method] = jax.jit(getattr(env, method))
    return jitted[method]


class EpisodeWrapper(Wrapper):
    """Truncates at ``episode_length`` steps and accumulates episode statistics.

    ``info["episode"]`` holds the running episode (return, length, per-metric sum and max);
    ``info["episode_done"]`` is set on the step that ends an episode, and then
    ``info["last_episode"]`` holds that episode's statistics and its ``score``.
    Non-finite observations, rewards or ``info["sim_state"]`` (exploding physics) end the episode
    by truncation, with those zeroed, so one bad world cannot poison a batch or the replay;
    ``info["unstable"]`` flags it and ``info["unstable_count"]`` counts such episodes.
    """

    def __init__(self, env: Env, episode_length: int | None = None):
        super().__init__(env)
        self._length = int(episode_length or env.episode_length)
        if self._length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self._length}")

    episode_length = property(lambda self: self._length)

    def _reset(self, key):
        state = traced_once(self.env, "reset")(key)
        empty = _empty_episode(state.metrics)
        info = {**state.info, "step": jnp.zeros((), jnp.int32), "episode": empty,
                "last_episode": empty, "episode_done": jnp.zeros((), bool),
                "unstable": jnp.zeros((), bool),
                "unstable_count": jnp.zeros((), jnp.int32)}
        return state.replace(info=info)

    def _step(self, state, action):
        nxt = traced_once(self.env, "step")(state, action)
        sim_state = {k: nxt.info[k] for k in ("sim_state",) if k in nxt.info}
        finite = _all_finite((nxt.obs, nxt.reward, sim_state))
        unstable = ~finite

        def zero_if_unstable(x):
            return jnp.where(finite, x, jnp.zeros_like(x))

        obs = jax.tree.map(zero_if_unstable, nxt.obs)
        sim_state = jax.tree.map(zero_if_unstable, sim_state)
        reward = jnp.where(finite, nxt.reward, 0.0)
        metrics = {k: jnp.where(jnp.isfinite(v), v, 0.0) for k, v in nxt.metrics.items()}
        steps = state.info["step"] + 1
        terminated = nxt.terminated & finite
        truncated = (steps >= self._length) & ~terminated | unstable
        done = terminated | truncated
        running = state.info["episode"]
        episode = {
            "return": running["return"] + reward,
            "length": running["length"] + 1,
            "sum": {k: running["sum"][k] + metrics[k] for k in metrics},
            "max": {k: jnp.maximum(running["max"][k], metrics[k]) for k in metrics},
            "score": running["score"],
        }
        episode["score"] = jnp.asarray(self.env.score(episode), jnp.float32)
        last = jax.tree.map(lambda new, old: jnp.where(done, new, old), episode,
                            state.info["last_episode"])
        info = {**nxt.info, **sim_state, "step": steps, "episode": episode, "last_episode": last,
                "episode_done": done, "unstable": unstable,
                "unstable_count": state.info["unstable_count"] + unstable.astype(jnp.int32)}
        return nxt.replace(obs=obs, reward=reward, terminated=terminated, truncated=truncated,
                           info=info, metrics=metrics)


# Info entries that describe the env's history rather than its episode: a fresh episode keeps them.
_KEPT_ACROSS_RESETS = ("last_episode", "unstable_count")


def _keys_for_batch(key: jax.Array, batch_shape: tuple[int, ...]) -> jax.Array:
    """One independent key per env of the batch (``key`` itself when unbatched)."""
    if not batch_shape:
        return key
    keys = jax.random.split(key, int(np.prod(batch_shape)))
    return keys.reshape(batch_shape + keys.shape[1:])   # raw uint32 keys keep their last axis


def _split_each(keys: jax.Array, batch_ndim: int) -> tuple[jax.Array, jax.Array]:
    """Split every key of a batch of keys in two."""
    split = jax.random.split
    for _ in range(batch_ndim):
        split = jax.vmap(split)
    pairs = split(keys)
    batch_index = (slice(None),) * batch_ndim
    return pairs[batch_index + (0,)], pairs[batch_index + (1,)]


def _select_per_env(done: jax.Array, if_done, otherwise):
    """Per env of the batch: the leaves of ``if_done`` where ``done``, else of ``otherwise``."""

    def pick(a, b):
        mask = done.reshape(done.shape + (1,) * (jnp.ndim(a) - done.ndim))
        return jnp.where(mask, a, b)

    return jax.tree.map(pick, if_done, otherwise)


def reset_round_size(num_envs: int) -> int:
    """Envs reset together in one round of the batch-level auto-reset: 1/16 of the batch.

    With desynchronised episodes of ~100 steps about 1% of the envs finish per step, so one round
    nearly always suffices, and a reset costs 1/16 of a whole-batch reset (camera tasks render
    every reset's first frame). All envs finishing at once take 16 rounds of the same total work."""
    return max(1, -(-num_envs // 16))


def _gather(tree, index):
    return jax.tree.map(lambda leaf: leaf[index], tree)


def _scatter(tree, index, values):
    """``tree`` with rows ``index`` replaced by ``values``; an index equal to the batch size
    (a padding slot) writes nothing."""
    return jax.tree.map(lambda leaf, value: leaf.at[index].set(value, mode="drop"), tree, values)


class AutoResetWrapper(Wrapper):
    """Delayed auto-reset (see the module docstring), for a single env or a batch of envs.

    By default each reset draws a fresh random initial state from the per-env key carried in
    ``info["reset_key"]``. ``cached=True`` instead restores the very first initial state of each
    env (cheaper for expensive resets, but every episode then starts the same way: opt-in only).

    Wrap the *batched* env (``wrap_for_training`` does): only the finished envs are reset, in
    rounds of ``reset_round_size`` envs gathered from the batch (a ``lax.while_loop`` that runs
    no round on the many steps where no env has finished), instead of resetting every env on
    every step as a vmapped per-env wrapper would. Rows are gathered and scattered back, so each
    env's trajectory is what a per-env auto-reset gives. (If the whole step is itself vmapped,
    e.g. over seeds, the loop runs as many rounds as the busiest seed needs.)
    """

    def __init__(self, env: Env, cached: bool = False):
        super().__init__(env)
        self.cached = cached

    def _reset(self, key):
        batch_shape = self.env.batch_shape
        carry_keys, reset_keys = _split_each(_keys_for_batch(key, batch_shape), len(batch_shape))
        state = self.env.reset_each(reset_keys)
        info = {**state.info, "reset_key": carry_keys}
        if self.cached:
            info["cached_first"] = state
        return state.replace(info=info)

    def _step(self, state, action):
        carry_keys, reset_keys = _split_each(state.info["reset_key"], len(self.env.batch_shape))
        extra = {"reset_key": carry_keys}
        if self.cached:
            extra["cached_first"] = state.info["cached_first"]
        done = state.is_last
        # Every env steps (a finished env's result is then discarded: its action is ignored);
        # the step sits outside the cond so that it is traced and compiled once.
        stepped = self.env.step(state, action)
        stepped = stepped.replace(info={**stepped.info, **extra})

        kept = {k: state.info[k] for k in _KEPT_ACROSS_RESETS if k in state.info}

        def with_kept_info(fresh, kept_rows, extra_rows):
            return fresh.replace(info={**fresh.info, **kept_rows, **extra_rows})

        if self.cached or len(self.env.batch_shape) != 1:
            def reset_finished(stepped):
                fresh = (state.info["cached_first"] if self.cached
                         else self.env.reset_each(reset_keys))
                return _select_per_env(done, with_kept_info(fresh, kept, extra), stepped)

            return jax.lax.cond(jnp.any(done), reset_finished, lambda stepped: stepped, stepped)

        num_envs = self.env.batch_shape[0]
        size = reset_round_size(num_envs)

        def one_round(carry):
            pending, stepped = carry
            rows = jnp.nonzero(pending, size=size, fill_value=num_envs)[0]
            valid_rows = jnp.minimum(rows, num_envs - 1)   # padding slots read row n-1, write none
            # Computed once: without the barrier XLA copies nonzero's index arithmetic into
            # the gather or scatter fusion of every state leaf (10% of the hand's optimised
            # step at 16 envs, whose rounds are one env each; 1.5% at 256).
            rows, valid_rows = jax.lax.optimization_barrier((rows, valid_rows))
            fresh = self.env.reset_each(reset_keys[valid_rows])
            fresh = with_kept_info(fresh, _gather(kept, valid_rows), _gather(extra, valid_rows))
            return pending.at[rows].set(False, mode="drop"), _scatter(stepped, rows, fresh)

        _, stepped = jax.lax.while_loop(lambda carry: jnp.any(carry[0]), one_round,
                                        (done, stepped))
        return stepped


class VmapWrapper(Wrapper):
    """A batch of ``num_envs`` independent envs with a leading batch axis on every leaf."""

    def __init__(self, env: Env, num_envs: int):
        super().__init__(env)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)

    batch_shape = property(lambda self: (self.num_envs,) + self.env.batch_shape)

    def _reset(self, key):
        return self.reset_each(_keys_for_batch(key, (self.num_envs,)))

    def reset_each(self, keys):
        return jax.vmap(self.env.reset_each)(keys)

    def step(self, state, action):
        action = self.action_spec.check(action, self.batch_shape)
        return jax.vmap(self.env.step)(state, action)

    def score(self, episode):
        return jax.vmap(self.env.score)(episode)


def wrap_for_training(env: Env, num_envs: int | None = None, episode_length: int | None = None,
                      cached_reset: bool = False) -> Env:
    """Episode statistics + truncation, an optional batch axis, then delayed auto-reset."""
    episodic = EpisodeWrapper(env, episode_length)
    batched = VmapWrapper(episodic, num_envs) if num_envs is not None else episodic
    return AutoResetWrapper(batched, cached=cached_reset)
