"""``blind_pen``: docs/tasks.md §5.5, "Blind & Numb Pen" (original
``PrivilegedHandManipulatePenRotate_BooleanTouchSensorsDense-v1``).

Rotate a pen in the Shadow Hand to a goal orientation, a spin about its own axis being free
(:func:`shadow_hand.rotation_angle_ignoring_z`). Streams as ``blind_cube``: proprioception, the
pen's initial state and the goal as target; its current state and touch privileged. The hand:
:mod:`envs_mjx.tasks.shadow_hand` (§5.4).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.tasks import shadow_hand


class BlindPen(shadow_hand.ShadowHandTask):
    """Point the pen at the goal, without seeing it or feeling it."""

    scene_file = "hand/manipulate_pen_touch_sensors.xml"
    camera = ((1.0, 0.9, 0.3), (1.05, 0.9, 0.15))  # visual_pen's view

    @dataclasses.dataclass(frozen=True)
    class Config(shadow_hand.HandConfig):
        pass

    @staticmethod
    def start_rotation(rng: np.random.Generator, quat0: np.ndarray) -> np.ndarray:
        return quat0

    def sample_goal_quat(self, key: jax.Array) -> jax.Array:
        axis_key, angle_key = jax.random.split(key)
        axis = jax.random.uniform(axis_key, (3,), jnp.float32, -1.0, 1.0)
        angle = jax.random.uniform(angle_key, (), jnp.float32, -jnp.pi, jnp.pi)
        return shadow_hand.quat_from_axis_angle(axis, angle)

    def rotation_distance(self, q_object, q_goal):
        return shadow_hand.rotation_angle_ignoring_z(q_object, q_goal)
