"""Probe tasks: tiny pure-JAX problems whose values and best actions are known in closed form
(docs/tasks.md §7, "Probe tasks", with each probe's streams, reward and analytic answer).

They check that a learner learns (``tests/test_learning.py``), one ingredient at a time, and are
registered envs like any task. Each probe class computes its own answers from its config and the
discount (``value``, ``blind_value``, ``sighted_value``); observations span [0, ``obs_scale``]
(``OBS_SCALE`` says why).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector


# Observations span [0, OBS_SCALE], not [0, 1]. A DreamerV3 decoder is a unit-variance Gaussian
# on symlog(obs): confusing a 0/1 cue costs it under one nat, less than the representation loss
# saves by blurring the posterior, so a small world model keeps its cues ambiguous (at the debug
# size one first-step posterior in nine named the wrong cue, and the constant probe's value
# came out 35% low). At 10 a confusion costs 5.8 nats.
OBS_SCALE = 10.0


@struct.dataclass
class ProbePhysics:
    step: jax.Array  # int32 (): steps taken in this episode
    cue: jax.Array  # int32 (): the probe's random draw (bit or rewarded action), fixed per episode


def _shown_bit(physics: ProbePhysics, scale: float) -> jax.Array:
    """The episode's bit as a 1-d observation: 0 or ``scale``."""
    return scale * physics.cue.astype(jnp.float32)[None]


def _constant() -> jax.Array:
    """A 1-d observation that never changes (a stream with nothing to tell)."""
    return jnp.ones((1,), jnp.float32)


def _sim_state(physics: ProbePhysics) -> jax.Array:
    """RMA+'s simulator state: the step and the episode's draw."""
    return jnp.stack([physics.step, physics.cue]).astype(jnp.float32)


class _Probe(Env):
    """What every probe shares: a per-episode draw ``cue`` and an episode that ends by
    termination after ``episode_length`` steps (1 unless a probe says otherwise)."""

    num_cues: int = 2

    def _observe(self, physics: ProbePhysics) -> dict:
        raise NotImplementedError

    def _reward(self, physics: ProbePhysics, action_index: jax.Array) -> jax.Array:
        raise NotImplementedError

    def _success(self, physics: ProbePhysics, action_index: jax.Array) -> jax.Array:
        del physics, action_index
        return jnp.zeros((), jnp.float32)

    def reset_to(self, cue) -> EnvState:
        physics = ProbePhysics(step=jnp.zeros((), jnp.int32), cue=jnp.asarray(cue, jnp.int32))
        return initial_state(physics, self._observe(physics),
                             info={"sim_state": _sim_state(physics)}, metrics={"success": 0.0})

    def _reset(self, key):
        return self.reset_to(jax.random.randint(key, (), 0, self.num_cues))

    def _step(self, state, action):
        physics = state.physics
        action_index = jnp.argmax(action)
        reward = self._reward(physics, action_index)
        success = self._success(physics, action_index)
        physics = physics.replace(step=physics.step + 1)
        return next_state(state, physics, self._observe(physics), reward=reward,
                          terminated=physics.step >= self.episode_length,
                          info={"sim_state": _sim_state(physics)},
                          metrics={"success": success})


class ProbeConstant(_Probe):
    """Reward 1 on each of ``episode_length`` steps, then termination."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 5
        obs_scale: float = OBS_SCALE

    def __init__(self, config: "ProbeConstant.Config"):
        if config.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
        self.config = config
        self.episode_length = config.episode_length
        self.obs_spec = ObsSpec.from_keys(time_left=vector(1, "target"),
                                          distractor=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=2, discrete=True)

    def _observe(self, physics):
        left = 1.0 - physics.step.astype(jnp.float32) / self.episode_length
        scale = self.config.obs_scale
        return {"target": {"time_left": scale * left[None]},
                "privileged": {"distractor": _shown_bit(physics, scale)}}

    def _reward(self, physics, action_index):
        return jnp.ones((), jnp.float32)

    def value(self, discount: float) -> float:
        """The first state's value: Σ_{k<T} γ^k."""
        return (1.0 - discount ** self.episode_length) / (1.0 - discount)


class ProbeSign(_Probe):
    """One step; reward +1 or −1 by a bit the target stream shows."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        magnitude: float = 1.0   # the reward is ±magnitude
        obs_scale: float = OBS_SCALE

    episode_length = 1

    def __init__(self, config: "ProbeSign.Config"):
        self.config = config
        self.obs_spec = ObsSpec.from_keys(bit=vector(1, "target"),
                                          constant=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=2, discrete=True)

    def _observe(self, physics):
        return {"target": {"bit": _shown_bit(physics, self.config.obs_scale)},
                "privileged": {"constant": _constant()}}

    def _reward(self, physics, action_index):
        return self.config.magnitude * (2.0 * physics.cue.astype(jnp.float32) - 1.0)

    def value(self, bit: int) -> float:
        """The first state's value for the shown bit."""
        return self.config.magnitude if bit else -self.config.magnitude


class ProbeCue(_Probe):
    """One step; the target stream shows which of ``num_actions`` actions is rewarded."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        num_actions: int = 4
        obs_scale: float = OBS_SCALE

    episode_length = 1

    def __init__(self, config: "ProbeCue.Config"):
        if config.num_actions < 2:
            raise ValueError(f"num_actions must be >= 2, got {config.num_actions}")
        self.config = config
        self.num_cues = config.num_actions
        self.obs_spec = ObsSpec.from_keys(cue=vector(config.num_actions, "target"),
                                          constant=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=config.num_actions, discrete=True)

    def _observe(self, physics):
        cue = self.config.obs_scale * jax.nn.one_hot(physics.cue, self.num_cues)
        return {"target": {"cue": cue}, "privileged": {"constant": _constant()}}

    def _reward(self, physics, action_index):
        return self._success(physics, action_index)

    def _success(self, physics, action_index):
        return (action_index == physics.cue).astype(jnp.float32)

    score_name = "success rate"

    def score(self, episode):
        return episode["sum"]["success"]


class ProbePrivilegedCue(_Probe):
    """One step, two actions; the rewarded one is a bit only the privileged stream shows."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        bonus: float = 1.0   # paid when the bit is 1, whatever the action
        obs_scale: float = OBS_SCALE

    episode_length = 1

    def __init__(self, config: "ProbePrivilegedCue.Config"):
        self.config = config
        self.obs_spec = ObsSpec.from_keys(constant=vector(1, "target"),
                                          bit=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=2, discrete=True)

    def _observe(self, physics):
        return {"target": {"constant": _constant()},
                "privileged": {"bit": _shown_bit(physics, self.config.obs_scale)}}

    def _reward(self, physics, action_index):
        return ((action_index == physics.cue).astype(jnp.float32)
                + self.config.bonus * physics.cue)

    def _success(self, physics, action_index):
        return (action_index == physics.cue).astype(jnp.float32)

    score_name = "success rate"

    def score(self, episode):
        return episode["sum"]["success"]

    def blind_value(self, bit: int, prob_action_one: float) -> float:
        """The first state's value given the bit, for a policy blind to it that picks action 1
        with probability ``prob_action_one``."""
        return self.config.bonus + prob_action_one if bit else 1.0 - prob_action_one

    def sighted_value(self, bit: int) -> float:
        """The first state's value given the bit, for a policy that follows it."""
        return 1.0 + self.config.bonus * bit


@struct.dataclass
class LookPhysics:
    step: jax.Array    # int32 (): 0 before the first action, 1 before the second, 2 at the end
    cue: jax.Array     # int32 (): the rewarded second action, fixed per episode
    looked: jax.Array  # bool (): whether the first action was "look"


class ProbeLook(_Probe):
    """Two steps. First action: look (0) or not (1); second: pick the rewarded action, a bit
    the privileged stream always shows and the target stream shows at the second step only
    if the agent looked. A blind policy that looks and then follows the cue succeeds always; one
    that looks with probability q succeeds with probability q + (1 − q) / 2.

    Looking costs ``look_cost`` (a reward of −0.1 by default) and pays only through what the
    agent will see next, so a target policy learns it only by imagining the view it would get:
    in Scaffolder, nested latent imagination, where the target posterior steps on target
    embeddings predicted from the scaffolded state. The cost makes not looking the answer of
    any learner that does not value that view: without it, a π⁻ whose imagined chain never
    sees the view (the prior in its place) still drifted to looking; with it, π⁻ does not learn
    to look when the embedding predictor is untrained, the target posterior is replaced by the
    prior, or π⁻'s gradient is zeroed (tests/test_learning.py, tests/test_broken_learners.py)."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        obs_scale: float = OBS_SCALE
        look_cost: float = 0.1

    episode_length = 2
    LOOK = 0
    score_name = "success rate"

    def __init__(self, config: "ProbeLook.Config"):
        self.config = config
        self.obs_spec = ObsSpec.from_keys(phase=vector(2, "target"), view=vector(2, "target"),
                                          cue=vector(2, "privileged"))
        self.action_spec = ActionSpec(size=2, discrete=True)

    def _observe(self, physics: LookPhysics) -> dict:
        scale = self.config.obs_scale
        cue = scale * jax.nn.one_hot(physics.cue, 2)
        seen = jnp.logical_and(physics.looked, physics.step == 1)
        return {"target": {"phase": scale * jax.nn.one_hot(physics.step, 2),
                           "view": jnp.where(seen, cue, jnp.zeros_like(cue))},
                "privileged": {"cue": cue}}

    def reset_to(self, cue) -> EnvState:
        physics = LookPhysics(step=jnp.zeros((), jnp.int32), cue=jnp.asarray(cue, jnp.int32),
                              looked=jnp.zeros((), bool))
        return initial_state(physics, self._observe(physics),
                             info={"sim_state": self._sim_state(physics)},
                             metrics={"success": 0.0, "looked": 0.0})

    def _reset(self, key):
        return self.reset_to(jax.random.randint(key, (), 0, 2))

    @staticmethod
    def _sim_state(physics: LookPhysics) -> jax.Array:
        return jnp.stack([physics.step, physics.cue, physics.looked]).astype(jnp.float32)

    def _step(self, state, action):
        physics = state.physics
        choice = jnp.argmax(action)
        first = physics.step == 0
        success = jnp.logical_and(~first, choice == physics.cue).astype(jnp.float32)
        looked = jnp.where(first, choice == self.LOOK, physics.looked)
        cost = jnp.where(jnp.logical_and(first, looked), self.config.look_cost, 0.0)
        physics = physics.replace(step=physics.step + 1, looked=looked)
        return next_state(state, physics, self._observe(physics), reward=success - cost,
                          terminated=physics.step >= self.episode_length,
                          info={"sim_state": self._sim_state(physics)},
                          metrics={"success": success,
                                   "looked": jnp.where(first, looked, 0.0).astype(jnp.float32)})

    def score(self, episode):
        return episode["sum"]["success"]
