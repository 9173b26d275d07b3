"""A task of your own, trained by the run command: a point on a line that must find a goal it
cannot see.

    python -m experiments.run --import_module=examples.my_task --env=point_goal

Importing this module registers the task ``point_goal`` (``envs_mjx.register``); the
``--import_module`` flag does that before the run command checks ``--env``. The task:

- the point starts at 0 on the segment [-1, 1]; each episode draws a goal at a distance of
  0.3 to 1 on a random side;
- target stream (what the deployed policy sees): the point's position;
- privileged stream (training only): the goal's position;
- action: one number in [-1, 1], the move as a fraction of ``max_move``;
- reward 1 on arriving within ``goal_radius`` of the goal, which ends the episode; otherwise 0.

A policy that sees only its position has to sweep one side and then the other; with the goal
in view the task is a straight line. That gap is what privileged sensing is for. See
docs/own_tasks.md for the contract this follows.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx import register
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector
from experiments.settings import TaskSettings


@struct.dataclass
class PointPhysics:
    position: jax.Array  # float32 (): where the point is
    goal: jax.Array      # float32 (): where it must go


def observe(physics: PointPhysics) -> dict:
    """Both streams; each value is a float32 vector, as the ObsSpec below declares."""
    return {"target": {"position": physics.position[None]},
            "privileged": {"goal": physics.goal[None]}}


def sim_state(physics: PointPhysics) -> jax.Array:
    """The whole simulator state as one float32 vector (the RMA+ baseline learns from it)."""
    return jnp.stack([physics.position, physics.goal]).astype(jnp.float32)


def sample_goal(key: jax.Array) -> jax.Array:
    """0.3 to 1 away from the start, on either side: never reached by standing still."""
    side_key, distance_key = jax.random.split(key)
    side = jnp.where(jax.random.bernoulli(side_key), 1.0, -1.0)
    return side * jax.random.uniform(distance_key, (), jnp.float32, 0.3, 1.0)


class PointGoal(Env):
    """Reach a goal on a line that only the privileged stream shows."""

    score_name = "success rate"  # the return: 1 on reaching the goal, else 0

    # Every field needs a default: the run command builds Config() and replaces the fields
    # given as --task.<field>=<value>; frozen, because runs record it and compare it on resume.
    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 50
        max_move: float = 0.1
        goal_radius: float = 0.1

    def __init__(self, config: "PointGoal.Config"):
        if config.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
        if not 0.0 < config.goal_radius < 0.3:
            raise ValueError(f"goal_radius must be in (0, 0.3) (the nearest goal is 0.3 "
                             f"away), got {config.goal_radius}")
        self.config = config
        self.episode_length = config.episode_length
        self.obs_spec = ObsSpec.from_keys(position=vector(1, "target"),
                                          goal=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=1)

    def _reset(self, key: jax.Array) -> EnvState:
        physics = PointPhysics(position=jnp.zeros((), jnp.float32), goal=sample_goal(key))
        return initial_state(physics, observe(physics), info={"sim_state": sim_state(physics)},
                             metrics={"success": 0.0})

    def _step(self, state: EnvState, action: jax.Array) -> EnvState:
        # ``action`` arrives checked and clipped to [-1, 1] (Env.step)
        moved = state.physics.position + self.config.max_move * action[0]
        physics = state.physics.replace(position=jnp.clip(moved, -1.0, 1.0))
        reached = jnp.abs(physics.position - physics.goal) < self.config.goal_radius
        return next_state(state, physics, observe(physics), reward=reached, terminated=reached,
                          info={"sim_state": sim_state(physics)}, metrics={"success": reached})


# The training defaults of ``python -m experiments.run --env=point_goal``: a small model, 512
# replayed steps per env step, a short budget for a task this small, frequent evaluation.
SETTINGS = TaskSettings(size="xsmall", train_ratio=512, budget=50_000, eval_every=5_000)

register("point_goal", PointGoal, settings=SETTINGS)
