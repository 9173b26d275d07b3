"""Small stand-ins for the loop tests: a tiny pure-JAX env and an agent with the Agent API.

``FakeAgent`` offers the interface the loop relies on (``scaffolder_jax/agent.py``'s module
docstring: init / initial_carry / act / update / has_explore_policy) with linear policies and one
Adam step on a regression loss, so the loop's bookkeeping (counters, replay, alternation,
resume) can be tested cheaply and exactly.
``TinyEnv`` has both streams (a vector target key, a vector and a uint8 image privileged key),
terminations and truncations, and can render.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_mjx import core


class TinyEnv(core.Env):
    """A point on a line chasing a hidden goal; terminates when it gets close."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 12
        goal_radius: float = 0.15

    def __init__(self, config: "TinyEnv.Config" = Config()):
        self.config = config
        self.episode_length = config.episode_length
        self.obs_spec = core.ObsSpec.from_keys(
            pos=core.vector(1, "target"), goal=core.vector(1, "privileged"),
            view=core.image(4, 4, "privileged", channels=1))
        self.action_spec = core.ActionSpec(1)

    def _obs(self, pos, goal):
        view = jnp.full((4, 4, 1), (pos[0] + 1.0) * 100.0).astype(jnp.uint8)
        return {"target": {"pos": pos}, "privileged": {"goal": goal, "view": view}}

    def _reset(self, key):
        pos_key, goal_key = jax.random.split(key)
        pos = jax.random.uniform(pos_key, (1,), minval=-1.0, maxval=1.0)
        goal = jax.random.uniform(goal_key, (1,), minval=-1.0, maxval=1.0)
        return core.initial_state({"pos": pos, "goal": goal}, self._obs(pos, goal), {},
                                  {"distance": jnp.abs(pos - goal)[0]})

    def _step(self, state, action):
        goal = state.physics["goal"]
        pos = jnp.clip(state.physics["pos"] + 0.3 * action, -1.0, 1.0)
        distance = jnp.abs(pos - goal)[0]
        return core.next_state(state, {"pos": pos, "goal": goal}, self._obs(pos, goal),
                               -distance, distance < self.config.goal_radius,
                               metrics={"distance": distance})

    def render(self, state, **kwargs):
        column = ((state.physics["pos"][0] + 1.0) * 3.5).astype(jnp.int32)
        frame = jnp.zeros((8, 8, 3), jnp.uint8)
        return frame.at[:, column].set(255)


@dataclasses.dataclass(frozen=True)
class FakeAgentConfig:
    batch_size: int = 2
    batch_length: int = 4
    precision: str = "float32"
    lr: float = 1e-2
    explore: bool = True
    nonfinite_from: int = -1     # updates >= this report nonfinite (and do not apply); -1: never


@struct.dataclass
class FakeTrainState:
    params: dict
    opt_state: optax.OptState
    updates: jax.Array


class FakeAgent:
    guided = False

    def __init__(self, config: FakeAgentConfig, obs_spec: core.ObsSpec,
                 action_spec: core.ActionSpec):
        self.config = config
        self.obs_spec = obs_spec
        self.action_spec = action_spec
        self.optimizer = optax.adam(config.lr)

    @property
    def has_explore_policy(self) -> bool:
        return self.config.explore

    def _features(self, obs, streams):
        parts = [obs[s][k] for s in streams for k, spec in self.obs_spec.stream(s).items()
                 if spec.kind == "vector"]
        return jnp.concatenate(parts, -1)

    def init(self, key):
        dim_target = sum(s.shape[0] for s in self.obs_spec.target.values())
        dim_full = dim_target + sum(s.shape[0] for s in self.obs_spec.privileged.values()
                                    if s.kind == "vector")
        k1, k2 = jax.random.split(key)
        size = self.action_spec.size
        params = {"actor": 0.1 * jax.random.normal(k1, (dim_target, size)),
                  "explore": 0.1 * jax.random.normal(k2, (dim_full, size))}
        return FakeTrainState(params, self.optimizer.init(params), jnp.zeros((), jnp.int32))

    def initial_carry(self, batch_size):
        return {"prev_action": jnp.zeros((batch_size, self.action_spec.size)),
                "age": jnp.zeros((batch_size,), jnp.int32)}

    def act(self, train_state, carry, obs, is_first, key, policy, env_step=0):
        age = jnp.where(is_first, 0, carry["age"] + 1)
        params = train_state.params
        mean_target = self._features(obs, ("target",)) @ params["actor"]
        mean_full = self._features(obs, ("target", "privileged")) @ params["explore"]
        batch = is_first.shape[0]
        if isinstance(policy, str):
            use_explore = jnp.full((batch,), policy == "explore")
        else:
            use_explore = jnp.asarray(policy, bool)
        use_explore = use_explore & self.has_explore_policy
        mean = jnp.where(use_explore[:, None], mean_full, mean_target)
        action = jnp.tanh(mean + 0.5 * jax.random.normal(key, mean.shape))
        return {"prev_action": action, "age": age}, action

    def update(self, train_state, batch, key, env_step=0):
        def loss_fn(params):
            pred = (self._features(batch["obs"], ("target",)) @ params["actor"])[..., 0]
            return jnp.mean((pred - batch["reward"]) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(train_state.params)
        nonfinite = ~jnp.isfinite(loss)
        if self.config.nonfinite_from >= 0:
            nonfinite |= train_state.updates >= self.config.nonfinite_from
        deltas, opt_state = self.optimizer.update(grads, train_state.opt_state)
        params = optax.apply_updates(train_state.params, deltas)
        keep = lambda new, old: jnp.where(nonfinite, old, new)  # noqa: E731
        new_state = FakeTrainState(jax.tree.map(keep, params, train_state.params),
                                   jax.tree.map(keep, opt_state, train_state.opt_state),
                                   train_state.updates + 1)
        metrics = {"loss/fake": loss, "nonfinite": nonfinite.astype(jnp.float32),
                   "batch/first_frac": jnp.mean(batch["is_first"].astype(jnp.float32))}
        return new_state, metrics
