"""``bumps_2d``: docs/tasks.md §6.1, "Bumps-2D": a finger on a slider finds the larger of two
bumps on a 4 x 4 grid by touch and stays on it once it has felt both. Target: ``obs`` (its cell,
the binned deflection θ, its previous action); privileged: ``bumps`` (the two bump cells). θ
comes from the section's fixed table (``deflection``), not from a simulated finger.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector

LEFT, RIGHT, BACKWARD, FORWARD, STAY = range(5)
# One row per discrete action: the cell offset (dx, dy).
MOVES = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], jnp.int32)
THETA_FLAT, THETA_MAX = 2, 4


@struct.dataclass
class BumpsPhysics:
    finger: jax.Array  # int32 (2,): the finger's cell (x, y)
    big: jax.Array  # int32 (2,): the big bump's cell
    small: jax.Array  # int32 (2,): the small bump's cell
    visited: jax.Array  # bool (2,): the finger has been on (big, small)
    theta: jax.Array  # int32 (): binned finger deflection, 0..4
    prev_action: jax.Array  # int32 (): the last effective action (border moves are stays)


def all_cells(grid_size: int) -> jax.Array:
    """(grid_size², 2) int32 cells (x, y), index = x + grid_size * y."""
    index = jnp.arange(grid_size * grid_size)
    return jnp.stack([index % grid_size, index // grid_size], axis=-1).astype(jnp.int32)


def sample_cell(key: jax.Array, cells: jax.Array, allowed: jax.Array) -> jax.Array:
    """A cell drawn uniformly among the rows of ``cells`` where ``allowed`` holds."""
    index = jax.random.choice(key, cells.shape[0], p=allowed / jnp.sum(allowed))
    return cells[index]


def sample_layout(key: jax.Array, grid_size: int):
    """Big bump anywhere; small bump at squared distance > 1 from it; finger on neither."""
    big_key, small_key, finger_key = jax.random.split(key, 3)
    cells = all_cells(grid_size)
    everywhere = jnp.ones(cells.shape[0], bool)
    big = sample_cell(big_key, cells, everywhere)
    small = sample_cell(small_key, cells, jnp.sum((cells - big) ** 2, axis=-1) > 1)
    free = jnp.any(cells != big, axis=-1) & jnp.any(cells != small, axis=-1)
    finger = sample_cell(finger_key, cells, free)
    return finger, big, small


def deflection(action: jax.Array, on_big: jax.Array, on_small: jax.Array) -> jax.Array:
    """θ from the table of docs/tasks.md §6.1."""
    pushes_negative = (action == LEFT) | (action == BACKWARD)
    big_theta = jnp.where(pushes_negative, 0, 4)
    small_theta = jnp.where(pushes_negative, 1, 3)
    return jnp.where(on_big, big_theta, jnp.where(on_small, small_theta, THETA_FLAT))


def observe(physics: BumpsPhysics, grid_size: int, privileged_visited: bool = False) -> dict:
    scale = 1.0 / (grid_size - 1)
    feel = jnp.stack([physics.theta / THETA_MAX, physics.prev_action / (len(MOVES) - 1)])
    bumps = jnp.concatenate([physics.big, physics.small]) * scale
    privileged = {"bumps": bumps.astype(jnp.float32)}
    if privileged_visited:
        privileged["visited"] = physics.visited.astype(jnp.float32)
    return {"target": {"obs": jnp.concatenate([physics.finger * scale, feel]).astype(jnp.float32)},
            "privileged": privileged}


def sim_state(physics: BumpsPhysics, grid_size: int) -> jax.Array:
    """RMA+'s simulator state: finger and bump cells scaled to [0, 1], then the visited flags."""
    cells = jnp.concatenate([physics.finger, physics.big, physics.small]) / (grid_size - 1)
    return jnp.concatenate([cells, physics.visited]).astype(jnp.float32)


def touch_step(physics: BumpsPhysics, chosen: jax.Array, grid_size: int):
    """Move (or stay), feel, and check success. Returns (physics, success)."""
    target = physics.finger + MOVES[chosen]
    inside = jnp.all((target >= 0) & (target < grid_size))
    action = jnp.where(inside, chosen, STAY)
    finger = jnp.where(inside, target, physics.finger)
    on_big, on_small = jnp.all(finger == physics.big), jnp.all(finger == physics.small)
    visited = physics.visited | jnp.stack([on_big, on_small])
    success = (action == STAY) & on_big & jnp.all(visited)
    physics = physics.replace(finger=finger, visited=visited, prev_action=action.astype(jnp.int32),
                              theta=deflection(action, on_big, on_small).astype(jnp.int32))
    return physics, success


class Bumps2D(Env):
    """Touch both bumps, then stay on the bigger one."""

    score_name = "success rate"  # the return: 1 on success, which ends the episode

    @dataclasses.dataclass(frozen=True)
    class Config:
        grid_size: int = 4
        episode_length: int = 100
        # Diagnostic, not the paper's task: also show the privileged stream the two visited
        # flags, the only part of the reward's condition that o⁺ otherwise leaves to memory.
        privileged_visited: bool = False

    def __init__(self, config: "Bumps2D.Config"):
        if config.grid_size < 2:
            raise ValueError(f"grid_size must be >= 2 (two bumps and a free cell), "
                             f"got {config.grid_size}")
        if config.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {config.episode_length}")
        self.config = config
        self.episode_length = config.episode_length
        privileged = {"bumps": vector(4, "privileged")}
        if config.privileged_visited:
            privileged["visited"] = vector(2, "privileged")
        self.obs_spec = ObsSpec.from_keys(obs=vector(4, "target"), **privileged)
        self.action_spec = ActionSpec(size=len(MOVES), discrete=True)

    def reset_to(self, finger: jax.Array, big: jax.Array, small: jax.Array) -> EnvState:
        """The initial state with the given cells (``reset`` draws them at random); the finger
        starts undeflected with "stay" as its previous action."""
        physics = BumpsPhysics(
            finger=jnp.asarray(finger, jnp.int32), big=jnp.asarray(big, jnp.int32),
            small=jnp.asarray(small, jnp.int32), visited=jnp.zeros(2, bool),
            theta=jnp.asarray(THETA_FLAT, jnp.int32), prev_action=jnp.asarray(STAY, jnp.int32))
        size = self.config.grid_size
        return initial_state(physics, observe(physics, size, self.config.privileged_visited),
                             info={"sim_state": sim_state(physics, size)},
                             metrics={"success": 0.0})

    def _reset(self, key):
        return self.reset_to(*sample_layout(key, self.config.grid_size))

    def _step(self, state, action):
        size = self.config.grid_size
        physics, success = touch_step(state.physics, jnp.argmax(action), size)
        return next_state(state, physics,
                          observe(physics, size, self.config.privileged_visited), reward=success,
                          terminated=success, info={"sim_state": sim_state(physics, size)},
                          metrics={"success": success})
