"""``wrist_pick_place`` and ``occluded_pick_place``: docs/tasks.md §5.8-§5.10, "Pick-and-place
tasks: what they share", "Wrist-Camera Pick-and-Place" and "Occluded Pick-and-Place": pick the
cube and place it in a bin standing on a wall at the table's far edge. Target: ``robot_state``,
``touch`` and one 64 x 64 camera; privileged: two others (which ones is all the two tasks differ
in). Scene, gripper and cameras: :mod:`envs_mjx.tasks.gripper`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs_mjx.core import EnvState
from envs_mjx.tasks import gripper

WAYPOINT = (1.42, 0.75, 0.6)
WAYPOINT_RADIUS = 0.05         # xy distance that sets the latch
GOAL_ABOVE_BIN = 0.025         # goal = bin position + (0, 0, 0.025)
SUCCESS_XY, SUCCESS_Z = 0.04, 0.03
SUCCESS_REWARD = 300.0
MID_SCALE, BIN_SCALE = 3.0, 4.0
METRICS = ("success", "reach", "mid", "bin", "grasped", "latch", "goal_distance")

# Deviation from blind_pick's wrist camera, 0.10 m above the fingertips
# (gripper.WRIST_CAMERA_HEIGHT): there a grasped cube fills the whole 64x64 image, so
# wrist_pick_place, whose target stream sees the scene only from the wrist (docs/tasks.md
# §5.9), could never see the bin while carrying. Fractions of the wrist image (bin / cube /
# fingers; the rest is table, wall and floor), on the scripted controller's states of
# tests/test_arm.py:
#   mount height (m)                   0.10      0.12        0.14        0.18        0.22
#   carrying, at the waypoint (z 0.60) 0 / 1 / 0 .07/.60/.12 .11/.38/.18 .13/.19/.14 .14/.12/.07
#   carrying, straight over the bin    0 / 1 / 0 0  /.60/.12 0  /.38/.18 .02/.19/.14 .03/.12/.07
#   releasing, cube 4 mm above the bin 0 / 1 / 0 .15/.60/.12 .19/.38/.18 .15/.19/.14 .12/.11/.07
#   open at reset, cube under the grip   .14       .10         .08         .06         .05
#   open at reset, farthest reset cube   .004      .02         .03         .04         .04
# (cube fraction only in the last two rows; 0.26 m: .13, .05, .08 bin, .04 cube at reset; bin
# offsets -5, 0, +5 cm agree to 0.02.) 0.14 is the lowest height at which the bin fills
# >= 10% of the image on the way to it and while releasing, and the cube stays visible before
# the grasp. Straight over the bin no height helps much: the 10 cm bin lies 7 cm below the 5 cm
# cube's underside, which hides it up to 0.16 m and leaves a <= 5% rim above that; 1-3 cm off
# centre the bin shows again (1-9% at 0.14), so the view still tells when the cube is centred.
PICK_PLACE_WRIST_CAMERA_HEIGHT = 0.14


def pick_place_reward(eef: jax.Array, obj: jax.Array, touching: jax.Array, goal: jax.Array,
                      latch: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, dict]:
    """The staged reward of docs/tasks.md §5.8: reach; while both fingers touch the cube,
    mid = reach + 3 (1 - tanh(10 |p_obj - waypoint|)), and the latch is set once the cube's xy is
    within 5 cm of the waypoint; while both touch and the latch is on, bin = mid + 4 (1 - tanh(10
    |p_obj - goal|)). r = the largest term that applies (the terms only add non-negative parts).
    Success (cube xy within 4 cm of the goal, |dz| < 3 cm) pays 300 and ends the episode.
    Returns (reward, success, new latch, metrics)."""
    waypoint = jnp.asarray(WAYPOINT)
    grasped = jnp.all(touching > 0)
    reach = gripper.reach_reward(eef, obj)
    mid = reach + MID_SCALE * (1.0 - jnp.tanh(10.0 * jnp.linalg.norm(obj - waypoint)))
    near_waypoint = jnp.linalg.norm(obj[:2] - waypoint[:2]) < WAYPOINT_RADIUS
    latch = latch | (grasped & near_waypoint)
    goal_distance = jnp.linalg.norm(obj - goal)
    bin_term = mid + BIN_SCALE * (1.0 - jnp.tanh(10.0 * goal_distance))
    shaped = jnp.where(grasped & latch, bin_term, jnp.where(grasped, mid, reach))
    success = ((jnp.linalg.norm(obj[:2] - goal[:2]) < SUCCESS_XY)
               & (jnp.abs(obj[2] - goal[2]) < SUCCESS_Z))
    reward = jnp.where(success, SUCCESS_REWARD, shaped)
    metrics = {"success": success, "reach": reach, "mid": jnp.where(grasped, mid, 0.0),
               "bin": jnp.where(grasped & latch, bin_term, 0.0), "grasped": grasped,
               "latch": latch, "goal_distance": goal_distance}
    return reward, success, latch, metrics


class PickPlace(gripper.GripperTask):
    """Shared by both pick-and-place tasks; subclasses choose the camera streams."""

    pick_place = True
    workspace_high = (1.6, 1.05, 0.70)

    def bin_position(self, data: mjx.Data) -> jax.Array:
        return data.mocap_pos[self.scene.ids.bin_mocap]

    def goal(self, data: mjx.Data) -> jax.Array:
        return self.bin_position(data) + jnp.array([0.0, 0.0, GOAL_ABOVE_BIN])

    def task_info(self, data: mjx.Data) -> dict:
        return {"latch": jnp.zeros((), bool)}

    def initial_metrics(self) -> dict:
        return {k: 0.0 for k in METRICS}

    def sim_state(self, data: mjx.Data, info: dict) -> jax.Array:
        """qpos (16), qvel (14), mocap target (3), bin position (3), latch (1)."""
        mocap = data.mocap_pos[self.scene.ids.gripper_mocap]
        return jnp.concatenate([data.qpos, data.qvel, mocap, self.bin_position(data),
                                info["latch"][None].astype(jnp.float32)]).astype(jnp.float32)

    def reward(self, state: EnvState, data: mjx.Data, touching: jax.Array):
        eef = gripper.grip_position(self.scene, data)
        obj = gripper.cube_position(self.scene, data)
        reward, success, latch, metrics = pick_place_reward(
            eef, obj, touching, self.goal(data), state.info["latch"])
        return reward, success, {"latch": latch}, metrics


class WristPickPlace(PickPlace):
    """The target stream sees the scene only through the wrist camera."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 100     # 4 s at 25 Hz
        image_size: int = 64
        render_cameras: bool = True   # False: zero images, no rendering (tests/debugging only)
        wrist_camera_height: float = PICK_PLACE_WRIST_CAMERA_HEIGHT   # m above the fingertips

    def camera_streams(self):
        return (gripper.WRIST_CAMERA,), ("camera_behind", "camera_side")


class OccludedPickPlace(PickPlace):
    """The target stream's front camera looks over the wall, which hides the cube on the table
    (but not the bin on top of it, nor the cube once lifted)."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 100     # 4 s at 25 Hz
        image_size: int = 64
        render_cameras: bool = True   # False: zero images, no rendering (tests/debugging only)
        wrist_camera_height: float = PICK_PLACE_WRIST_CAMERA_HEIGHT   # m above the fingertips
        privileged_side_camera: bool = True   # False: only the wrist camera is privileged, as
                                              # in the reference env (the paper adds the side)

    def camera_streams(self):
        privileged = (gripper.WRIST_CAMERA,)
        if self.config.privileged_side_camera:
            privileged += ("camera_side",)
        return ("camera_front",), privileged
