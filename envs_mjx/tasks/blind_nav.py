"""``blind_nav``: docs/tasks.md §6.3, "Blind Navigation": the paper's blind gridworld, used for
its TD(λ) study. The agent moves on a 15 x 15 grid to a goal cell it cannot see. Target:
``agent`` (its own cell); privileged: ``goal`` (the goal cell).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector

# One row per discrete action: the cell offset (dx, dy).
MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1]], jnp.int32)


@struct.dataclass
class NavPhysics:
    agent: jax.Array  # int32 (2,): the agent's cell (x, y)
    goal: jax.Array  # int32 (2,): the goal's cell (x, y)


def cell_of(index: jax.Array, grid_size: int) -> jax.Array:
    """The cell (x, y) of a flat index x + grid_size * y."""
    return jnp.stack([index % grid_size, index // grid_size]).astype(jnp.int32)


def sample_distinct_cells(key: jax.Array, grid_size: int) -> tuple[jax.Array, jax.Array]:
    """Two different cells, uniform over all ordered pairs of distinct cells."""
    agent_key, goal_key = jax.random.split(key)
    cells = grid_size * grid_size
    agent = jax.random.randint(agent_key, (), 0, cells)
    # Draw one of the (cells - 1) other cells: skip over the agent's index.
    goal = jax.random.randint(goal_key, (), 0, cells - 1)
    goal = goal + (goal >= agent)
    return cell_of(agent, grid_size), cell_of(goal, grid_size)


def observe(physics: NavPhysics, grid_size: int) -> dict:
    scale = 1.0 / (grid_size - 1)
    return {"target": {"agent": physics.agent.astype(jnp.float32) * scale},
            "privileged": {"goal": physics.goal.astype(jnp.float32) * scale}}


def sim_state(physics: NavPhysics, grid_size: int) -> jax.Array:
    """RMA+'s simulator state: agent and goal cells, scaled to [0, 1]."""
    return jnp.concatenate([physics.agent, physics.goal]).astype(jnp.float32) / (grid_size - 1)


def move(agent: jax.Array, action_index: jax.Array, grid_size: int) -> jax.Array:
    """The agent's next cell; a move off the grid is no move."""
    return jnp.clip(agent + MOVES[action_index], 0, grid_size - 1)


class BlindNav(Env):
    """Find an invisible goal on a grid from your own position only."""

    score_name = "success rate"  # the return: 1 on reaching the goal

    @dataclasses.dataclass(frozen=True)
    class Config:
        grid_size: int = 15
        episode_length: int = 100

    def __init__(self, config: "BlindNav.Config"):
        if config.grid_size < 2:
            raise ValueError(f"grid_size must be >= 2 (agent and goal need distinct cells), "
                             f"got {config.grid_size}")
        if config.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
        self.config = config
        self.episode_length = config.episode_length
        self.obs_spec = ObsSpec.from_keys(agent=vector(2, "target"),
                                          goal=vector(2, "privileged"))
        self.action_spec = ActionSpec(size=len(MOVES), discrete=True)

    def reset_to(self, agent: jax.Array, goal: jax.Array) -> EnvState:
        """The initial state with the given cells (``reset`` draws them at random)."""
        physics = NavPhysics(agent=jnp.asarray(agent, jnp.int32),
                             goal=jnp.asarray(goal, jnp.int32))
        size = self.config.grid_size
        return initial_state(physics, observe(physics, size),
                             info={"sim_state": sim_state(physics, size)},
                             metrics={"success": 0.0})

    def _reset(self, key):
        return self.reset_to(*sample_distinct_cells(key, self.config.grid_size))

    def _step(self, state, action):
        size = self.config.grid_size
        agent = move(state.physics.agent, jnp.argmax(action), size)
        physics = state.physics.replace(agent=agent)
        reached = jnp.all(agent == physics.goal)
        return next_state(state, physics, observe(physics, size), reward=reached,
                          terminated=reached, info={"sim_state": sim_state(physics, size)},
                          metrics={"success": reached})
