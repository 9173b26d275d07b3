"""``car_flag``: docs/tasks.md §6.2, "Car-Flag", COSIL's continuous Car-Flag: a car on a line must
reach the green flag, whose side only the blue zone reveals. Target: ``obs`` (position,
velocity, the flag's side while in the blue zone); privileged: ``flag_side``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector

POWER = 0.0015  # velocity change per step at full force
MAX_SPEED = 0.07
MAX_POSITION = 1.1  # the track's end; the flags stand inside it
FLAG_POSITION = 1.0
BLUE_CENTRE, BLUE_RADIUS = 0.5, 0.2
STEP_PENALTY = 0.01
START_RANGE = 0.2  # x ~ U(−START_RANGE, START_RANGE) at reset


@struct.dataclass
class CarPhysics:
    x: jax.Array  # float32 (): position
    v: jax.Array  # float32 (): velocity
    flag_side: jax.Array  # float32 (): +1 or −1, where the green flag stands
    blue_visited: jax.Array  # bool (): the car has been inside the blue zone this episode


def in_blue_zone(x: jax.Array) -> jax.Array:
    return (x >= BLUE_CENTRE - BLUE_RADIUS) & (x <= BLUE_CENTRE + BLUE_RADIUS)


def drive(x: jax.Array, v: jax.Array, force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One step of the car's dynamics (docs/tasks.md §6.2)."""
    v = jnp.clip(v + POWER * force, -MAX_SPEED, MAX_SPEED)
    x = jnp.clip(x + v, -MAX_POSITION, MAX_POSITION)
    v = jnp.where((x <= -MAX_POSITION) & (v < 0), 0.0, v)
    return x, v


def observe(physics: CarPhysics) -> dict:
    direction = jnp.where(in_blue_zone(physics.x), physics.flag_side, 0.0)
    return {"target": {"obs": jnp.stack([physics.x, physics.v, direction]).astype(jnp.float32)},
            "privileged": {"flag_side": physics.flag_side[None].astype(jnp.float32)}}


def sim_state(physics: CarPhysics) -> jax.Array:
    """RMA+'s simulator state: x, v, flag side, blue-visited flag."""
    return jnp.stack([physics.x, physics.v, physics.flag_side,
                      physics.blue_visited.astype(jnp.float32)])


class CarFlag(Env):
    """Drive to the green flag; only the blue zone tells you where it is."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 160

    def __init__(self, config: "CarFlag.Config"):
        if config.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
        self.config = config
        self.episode_length = config.episode_length
        self.obs_spec = ObsSpec.from_keys(obs=vector(3, "target"),
                                          flag_side=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=1)

    def reset_to(self, x: jax.Array, flag_side: jax.Array) -> EnvState:
        """The initial state at rest at ``x`` with green at ``flag_side`` (±1)."""
        physics = CarPhysics(x=jnp.asarray(x, jnp.float32), v=jnp.zeros((), jnp.float32),
                             flag_side=jnp.asarray(flag_side, jnp.float32),
                             blue_visited=in_blue_zone(jnp.asarray(x, jnp.float32)))
        return initial_state(physics, observe(physics), info={"sim_state": sim_state(physics)},
                             metrics={"success": 0.0, "failure": 0.0})

    def _reset(self, key):
        x_key, side_key = jax.random.split(key)
        x = jax.random.uniform(x_key, (), jnp.float32, -START_RANGE, START_RANGE)
        flag_side = jnp.where(jax.random.bernoulli(side_key), 1.0, -1.0)
        return self.reset_to(x, flag_side)

    def _step(self, state, action):
        before = state.physics
        x, v = drive(before.x, before.v, action[0])
        reached_green = before.flag_side * x >= FLAG_POSITION
        reached_red = -before.flag_side * x >= FLAG_POSITION
        success = reached_green & before.blue_visited
        reward = -STEP_PENALTY + success.astype(jnp.float32) - reached_red.astype(jnp.float32)
        physics = before.replace(x=x, v=v, blue_visited=before.blue_visited | in_blue_zone(x))
        return next_state(state, physics, observe(physics), reward=reward,
                          terminated=jnp.abs(x) >= FLAG_POSITION,
                          info={"sim_state": sim_state(physics)},
                          metrics={"success": success, "failure": reached_red})
