"""``blind_pick``: docs/tasks.md §5.1, "Blind Pick": find a 5 cm cube on the table by touch, grasp
it and lift it to a fixed goal. Target: ``robot_state`` and the two finger ``touch`` flags;
privileged: three 32 x 32 cameras that show the cube. Scene, gripper and cameras:
:mod:`envs_mjx.tasks.gripper`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs_mjx.core import EnvState
from envs_mjx.tasks import gripper

GOAL = (1.33, 0.75, 0.60)
SUCCESS_RADIUS = 0.05
SUCCESS_REWARD = 300.0
GRASP_BONUS = 0.25


def blind_pick_reward(eef_before: jax.Array, obj: jax.Array, touching: jax.Array,
                      goal: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    """Success (cube within 5 cm of the goal) pays 300 and ends the episode; otherwise reach
    (with p_eef read *before* the physics step, the original's quirk, kept) plus, while both
    fingers touch the cube, 0.25 + 1 - tanh(10 |p_goal - p_obj|)."""
    goal_distance = jnp.linalg.norm(obj - goal)
    success = goal_distance < SUCCESS_RADIUS
    reach = gripper.reach_reward(eef_before, obj)
    grasped = jnp.all(touching > 0)
    lift = jnp.where(grasped, GRASP_BONUS + 1.0 - jnp.tanh(10.0 * goal_distance), 0.0)
    reward = jnp.where(success, SUCCESS_REWARD, reach + lift)
    metrics = {"success": success, "reach": reach, "lift": lift, "grasped": grasped,
               "goal_distance": goal_distance}
    return reward, success, metrics


class BlindPick(gripper.GripperTask):
    """The Fetch gripper must grasp the cube blind and lift it to (1.33, 0.75, 0.60)."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 100     # 4 s at 25 Hz
        image_size: int = 32          # the three privileged cameras, square
        render_cameras: bool = True   # False: zero images, no rendering (tests/debugging only)
        wrist_camera_height: float = gripper.WRIST_CAMERA_HEIGHT   # m above the fingertips

    pick_place = False
    workspace_high = (1.5, 1.05, 0.70)

    def camera_streams(self):
        return (), ("camera_front", "camera_side", gripper.WRIST_CAMERA)

    def initial_metrics(self) -> dict:
        return {k: 0.0 for k in ("success", "reach", "lift", "grasped", "goal_distance")}

    def sim_state(self, data: mjx.Data, info: dict) -> jax.Array:
        """qpos (16), qvel (14), mocap target (3), goal (3)."""
        mocap = data.mocap_pos[self.scene.ids.gripper_mocap]
        return jnp.concatenate([data.qpos, data.qvel, mocap, jnp.asarray(GOAL)]).astype(
            jnp.float32)

    def reward(self, state: EnvState, data: mjx.Data, touching: jax.Array):
        eef_before = gripper.grip_position(self.scene, state.physics)
        obj = gripper.cube_position(self.scene, data)
        reward, success, metrics = blind_pick_reward(eef_before, obj, touching,
                                                     jnp.asarray(GOAL))
        return reward, success, {}, metrics
