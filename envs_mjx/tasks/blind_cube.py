"""``blind_cube``: docs/tasks.md §5.6, "Blind & Numb Cube" (original
``PrivilegedHandManipulateBlockRotateZ_BooleanTouchSensorsDense-v1``).

Rotate a 5 cm cube about z in the Shadow Hand to a goal orientation. Target: proprioception, the
cube's state at the first observation and the goal; privileged: the current cube state and
touch. The hand, the reward and the reset bank: :mod:`envs_mjx.tasks.shadow_hand` (§5.4).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx.tasks import shadow_hand


def z_rotation(angle) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


class BlindCube(shadow_hand.ShadowHandTask):
    """Spin the cube about z to the goal, without seeing it or feeling it."""

    scene_file = "hand/manipulate_block_touch_sensors.xml"
    camera = ((1.03, 0.9, 0.3), (1.03, 0.9, 0.15))  # visual_cube's top-down view

    @dataclasses.dataclass(frozen=True)
    class Config(shadow_hand.HandConfig):
        pass

    @staticmethod
    def start_rotation(rng: np.random.Generator, quat0: np.ndarray) -> np.ndarray:
        rotated = np.zeros(4)
        mujoco.mju_mulQuat(rotated, quat0, z_rotation(rng.uniform(-np.pi, np.pi)))
        return rotated

    def sample_goal_quat(self, key: jax.Array) -> jax.Array:
        angle = jax.random.uniform(key, (), jnp.float32, -jnp.pi, jnp.pi)
        return shadow_hand.quat_from_axis_angle(jnp.array([0.0, 0.0, 1.0]), angle)

    def rotation_distance(self, q_object, q_goal):
        return shadow_hand.rotation_angle(q_object, q_goal)
