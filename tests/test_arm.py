"""The arm tasks (blind_pick, wrist_pick_place, occluded_pick_place): scene, physics against C
MuJoCo, touch, rewards, cameras and the information structure of each task.

Compiled functions are shared: one scripted rollout per physics scene (blind_pick and
pick-and-place; cameras off), one image function per task, and C MuJoCo (mj_forward) for the
physics states the camera tests need.
"""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import make
from envs_mjx.registry import default_config
from envs_mjx.tasks import gripper
from envs_mjx.tasks.blind_pick import GOAL, blind_pick_reward
from envs_mjx.tasks.pick_place import (GOAL_ABOVE_BIN, PICK_PLACE_WRIST_CAMERA_HEIGHT,
                                       WAYPOINT, pick_place_reward)

# Steps per scripted episode; the controller succeeds by step ~23 (blind_pick) / ~39.
STEPS = {False: 32, True: 48}
NUM_SCRIPTED = 20          # random episodes of the scripted controller
# Two "decoy" episodes per task: open-loop actions that take the gripper away from the cube
# (to the workspace's low-x, high-y corner), opening and closing the fingers, while the cube
# sits at two different places (for the information-structure test).
DECOY_CUBES = ((1.24, 0.69), (1.36, 0.81))
DECOY_MOTION = (-0.6, 1.0, -0.2)
# Plain XLA:CPU optimisation takes ~1.6x as long to compile these physics scans and runs them
# no faster at these sizes.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
HOVER_END, CLOSE_END = 8, 20   # controller phases: open + hover until 8, close from 14 to 20


# --------------------------------------------------------------------------------------------
# The scripted controller (it reads the true cube position: proof the tasks are solvable)
# --------------------------------------------------------------------------------------------


def _toward(target, grip):
    """The action that moves the grip site to ``target`` in one step, where in reach."""
    return jnp.clip((target - grip) / gripper.MOVE_SCALE, -1.0, 1.0)


def scripted_action(t, grip, cube, goal, pick_place, use_cube):
    """Open and hover above the cube, descend, close, lift (blind_pick: to the goal; pick and
    place: through the waypoint to just above the goal). ``use_cube=False``: the decoy's
    open-loop actions instead, with the same finger schedule."""
    hover = cube + jnp.array([0.0, 0.0, 0.06])
    phases = [(HOVER_END, hover, 1.0), (14, cube, 1.0), (CLOSE_END, grip, -1.0)]
    if pick_place:
        above_goal = goal.at[2].set(0.60)
        phases += [(30, jnp.asarray(WAYPOINT), -1.0), (38, above_goal, -1.0),
                   (STEPS[True], goal + jnp.array([0.0, 0.0, 0.008]), -1.0)]
    else:
        phases += [(STEPS[False], jnp.asarray(GOAL), -1.0)]
    target, grasp = phases[-1][1], phases[-1][2]
    for end, phase_target, phase_grasp in reversed(phases[:-1]):
        target = jnp.where(t < end, phase_target, target)
        grasp = jnp.where(t < end, phase_grasp, grasp)
    decoy = jnp.append(jnp.asarray(DECOY_MOTION), jnp.where(t < CLOSE_END - 6, 1.0, -1.0))
    return jnp.where(use_cube, jnp.append(_toward(target, grip), grasp), decoy)


def _rollout_fn(env):
    scene = env.scene

    def episode(cube_xy, bin_dy, use_cube):
        first = env.reset_to(cube_xy, bin_dy)

        def body(state, t):
            data = state.physics
            goal = env.goal(data) if env.pick_place else jnp.asarray(GOAL)
            action = scripted_action(t, gripper.grip_position(scene, data),
                                     gripper.cube_position(scene, data), goal, env.pick_place,
                                     use_cube)
            state = env.step(state, action)
            record = {"action": action, "reward": state.reward,
                      "success": state.metrics["success"], "target": state.obs["target"],
                      "qpos": state.physics.qpos, "qvel": state.physics.qvel,
                      "cube": gripper.cube_position(scene, state.physics)}
            if env.pick_place:
                record["latch"] = state.info["latch"]
            return state, record

        _, records = jax.lax.scan(body, first, jnp.arange(STEPS[env.pick_place]))
        return first, records

    return jax.jit(jax.vmap(episode), compiler_options=FAST_COMPILE)


def _episode_inputs(key, pick_place):
    cube_key, bin_key = jax.random.split(key)
    cube = np.asarray(gripper.CUBE_START_XY) + np.asarray(jax.random.uniform(
        cube_key, (NUM_SCRIPTED, 2), minval=-gripper.CUBE_RANGE, maxval=gripper.CUBE_RANGE))
    cube = np.concatenate([cube, np.asarray(DECOY_CUBES)])
    bin_dy = np.zeros(len(cube))
    if pick_place:
        bin_dy[:NUM_SCRIPTED] = np.asarray(jax.random.uniform(
            bin_key, (NUM_SCRIPTED,), minval=-gripper.BIN_RANGE, maxval=gripper.BIN_RANGE))
    use_cube = np.arange(len(cube)) < NUM_SCRIPTED
    return (jnp.asarray(cube, jnp.float32), jnp.asarray(bin_dy, jnp.float32),
            jnp.asarray(use_cube))




@functools.lru_cache(maxsize=None)
def _scripted_run(name):
    """20 scripted episodes from random resets plus the two decoys, as one vmapped scan."""
    env = make(name, render_cameras=False)
    inputs = _episode_inputs(jax.random.key(1), env.pick_place)
    first, records = _rollout_fn(env)(*inputs)
    return env, jax.tree.map(np.asarray, inputs), first, jax.tree.map(np.asarray, records)


def _shares_scripted_run(name):
    """The tests that read ``_scripted_run(name)`` share its cache: one xdist worker (README
    runs pytest with --dist loadgroup), so each run is compiled and played once."""
    return pytest.mark.xdist_group(f"scripted-{name}")


@pytest.fixture(scope="module", params=[pytest.param(name, marks=_shares_scripted_run(name))
                                        for name in ("blind_pick", "wrist_pick_place")])
def scripted(request):
    return _scripted_run(request.param)


def test_scripted_controller_solves_the_task(scripted):
    env, _, _, records = scripted
    success = records["success"][:NUM_SCRIPTED].max(axis=1)
    assert success.mean() >= 0.8, f"scripted success rate {success.mean():.2f}"
    # the success step pays 300 (and terminates); the shaped reward never comes close
    first_success = records["success"][:NUM_SCRIPTED].argmax(axis=1)
    at_success = records["reward"][np.arange(NUM_SCRIPTED), first_success]
    np.testing.assert_array_equal(at_success[success > 0], 300.0)
    shaped = np.where(records["success"] > 0, 0.0, records["reward"])
    assert shaped.max() < (8.0 if env.pick_place else 2.25)
    # the decoys never lift the cube, so they never succeed
    assert records["success"][NUM_SCRIPTED:].max() == 0


def test_shaped_reward_rises_through_the_stages(scripted):
    """Mean reward per phase: hovering < grasped (lift/mid term) < ... : each stage of the
    controller is paid more than the one before, so the reward points the right way."""
    env, _, _, records = scripted
    ok = records["success"][:NUM_SCRIPTED].max(axis=1) > 0
    reward = records["reward"][:NUM_SCRIPTED][ok]
    hovering = reward[:, 2:HOVER_END].mean()
    grasped = reward[:, CLOSE_END - 3:CLOSE_END].mean()
    assert hovering < grasped
    if env.pick_place:
        latched = records["latch"][:NUM_SCRIPTED][ok]
        # the latch is set only while carrying (after the grasp) and then stays set
        assert not latched[:, :CLOSE_END].any()
        assert np.all(np.diff(latched.astype(int), axis=1) >= 0)
        after_latch = np.where(latched & ~(records["success"][:NUM_SCRIPTED][ok] > 0), reward,
                               np.nan)
        assert np.nanmean(after_latch) > grasped


def test_touch_fires_when_the_fingers_close_on_the_cube(scripted):
    _, _, _, records = scripted
    touch = records["target"]["touch"]
    assert set(np.unique(touch)) <= {0.0, 1.0}
    ok = records["success"][:NUM_SCRIPTED].max(axis=1) > 0
    scripted_touch = touch[:NUM_SCRIPTED][ok]
    np.testing.assert_array_equal(scripted_touch[:, :HOVER_END], 0.0)   # open, above the cube
    np.testing.assert_array_equal(scripted_touch[:, CLOSE_END - 2:CLOSE_END], 1.0)  # closed on it
    # the decoys open and close their fingers too, but never on the cube
    np.testing.assert_array_equal(touch[NUM_SCRIPTED:], 0.0)
    fingers = records["target"]["robot_state"][NUM_SCRIPTED:, :, 6:8]
    assert fingers.max() > 0.04 and fingers[:, -1].max() < 0.005


@_shares_scripted_run("blind_pick")
def test_target_stream_does_not_see_the_cube_in_blind_pick():
    """Two decoy episodes with the cube in two different places and identical actions: every
    target observation is the same, at reset exactly, at every step up to float32 round-off
    (the constraint solver's one line search over all rows couples the cube's contacts with the
    gripper's weld at the level of the last bit; the cubes are 17 cm apart)."""
    env, inputs, first, records = _scripted_run("blind_pick")
    assert not np.allclose(inputs[0][NUM_SCRIPTED], inputs[0][NUM_SCRIPTED + 1])
    np.testing.assert_array_equal(records["action"][NUM_SCRIPTED], records["action"][-1])
    for key in env.obs_spec.target:
        reset_obs = np.asarray(first.obs["target"][key])
        np.testing.assert_array_equal(reset_obs[NUM_SCRIPTED], reset_obs[-1])
        np.testing.assert_allclose(records["target"][key][NUM_SCRIPTED],
                                   records["target"][key][-1], rtol=0, atol=1e-6, err_msg=key)
    # the decoy really moved the gripper and opened and closed the fingers
    robot = records["target"]["robot_state"][NUM_SCRIPTED]
    assert np.linalg.norm(robot[-1, :3] - robot[0, :3]) > 0.2


# --------------------------------------------------------------------------------------------
# MJX against C MuJoCo
# --------------------------------------------------------------------------------------------


def c_start(model, ids, cube_xy, bin_dy=0.0):
    data = mujoco.MjData(model)
    data.qpos[ids.cube_qpos:ids.cube_qpos + 2] = cube_xy
    if ids.bin_mocap is not None:
        data.mocap_pos[ids.bin_mocap, 1] += bin_dy
    mujoco.mj_forward(model, data)
    return data


def c_control_step(model, ids, data, action, high):
    """The control law of docs/tasks.md §5.1, written again in NumPy, then 20 C MuJoCo steps."""
    grip = data.site_xpos[ids.grip_site].copy()
    delta = np.clip(grip + 0.05 * action[:3], (1.1, 0.44, 0.42), high) - grip
    data.mocap_pos[ids.gripper_mocap] = data.xpos[ids.gripper_body] + delta
    data.ctrl[:] = np.clip(data.qpos[list(ids.finger_qpos)] + action[3], 0.0, 0.2)
    mujoco.mj_step(model, data, nstep=20)


def test_rollout_matches_c_mujoco(scripted):
    """Replay the first scripted episode's actions in C MuJoCo: gripper, fingers and cube follow
    the same trajectory (approach, grasp, lift; float32 MJX against float64 C)."""
    env, inputs, _, records = scripted
    model, ids = env.scene.mj_model, env.scene.ids
    data = c_start(model, ids, inputs[0][0], inputs[1][0])
    errors = []
    for t, action in enumerate(records["action"][0]):
        c_control_step(model, ids, data, action, env.workspace_high)
        errors.append(np.abs(data.qpos - records["qpos"][0, t]))
        if t == HOVER_END + 2:   # descending fast, fingers still opening: robot_state by C
            velocity = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, ids.grip_site,
                                     velocity, 0)
            expected = np.concatenate([data.site_xpos[ids.grip_site], velocity[3:] * 0.04,
                                       data.qpos[list(ids.finger_qpos)],
                                       data.qvel[list(ids.finger_dof)] * 0.04])
            np.testing.assert_allclose(records["target"]["robot_state"][0, t], expected,
                                       atol=5e-5)
            assert np.abs(expected[3:6]).max() > 1e-3   # the grip really moves (> 2.5 cm/s)
    errors = np.array(errors).max(axis=1)
    assert errors[:HOVER_END + 4].max() < 5e-5, errors   # free motion: float32 round-off
    assert errors.max() < 2e-3, errors                     # through grasp and lift


def test_models_compile_for_mjx_with_materials_and_fetch_dimensions():
    dims = gripper.fetch_gripper()
    # numbers from gymnasium-robotics' robot.xml / shared.xml / pick_and_place.xml
    assert dims.finger_half == (0.0385, 0.007, 0.0135)
    assert dims.finger_range == (0.0, 0.05) and dims.finger_kp == 30000.0
    assert dims.grip_site == (0.02, 0.0, 0.0)
    np.testing.assert_allclose(dims.palm_center[0], -0.093, atol=1e-3)   # gripper_link.stl
    for pick_place in (False, True):
        scene = gripper.Scene(pick_place)
        model = scene.mj_model
        assert isinstance(scene.mjx_model, mjx.Model)
        assert model.nmat >= 1
        assert model.npair == (10 if pick_place else 6)
        assert not np.any(model.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
        assert not np.any(model.geom_contype | model.geom_conaffinity)   # explicit pairs only
        # the grip site starts where docs/tasks.md §5.1 says, with the gripper pointing down
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.site_xpos[scene.ids.grip_site], gripper.GRIP_START,
                                   atol=1e-9)
        np.testing.assert_allclose(data.xmat[scene.ids.gripper_body].reshape(3, 3)[:, 0],
                                   (0, 0, -1), atol=1e-6)


def test_reset_state_matches_c_forward():
    """The reset shifts the cube's and bin's world poses instead of running mjx.forward; every
    field the observation and renderer read must equal C MuJoCo's mj_forward."""
    for name, bin_dy in (("blind_pick", 0.0), ("occluded_pick_place", -0.04)):
        env = make(name, render_cameras=False)
        cube_xy = np.array([1.36, 0.70])
        state = jax.jit(env.reset_to)(cube_xy, bin_dy)
        expected = c_start(env.scene.mj_model, env.scene.ids, cube_xy, bin_dy)
        for field in ("qpos", "mocap_pos", "xpos", "xmat", "geom_xpos", "geom_xmat",
                      "site_xpos", "cam_xpos", "cam_xmat"):
            actual = np.asarray(getattr(state.physics, field))
            np.testing.assert_allclose(actual.reshape(getattr(expected, field).shape),
                                       getattr(expected, field), atol=2e-6, err_msg=field)
        np.testing.assert_array_equal(state.obs["target"]["touch"], 0.0)
        np.testing.assert_allclose(state.obs["target"]["robot_state"][:3], gripper.GRIP_START,
                                   atol=1e-6)


# --------------------------------------------------------------------------------------------
# Observation specs and cameras
# --------------------------------------------------------------------------------------------

TASKS = ("blind_pick", "wrist_pick_place", "occluded_pick_place")
SPEC_STREAMS = {   # docs/tasks.md §5.1, §5.9, §5.10: (target images, privileged images, size)
    "blind_pick": ((), ("camera_front", "camera_side", "gripper_camera_rgb"), 32),
    "wrist_pick_place": (("gripper_camera_rgb",), ("camera_behind", "camera_side"), 64),
    "occluded_pick_place": (("camera_front",), ("gripper_camera_rgb", "camera_side"), 64),
}


@pytest.mark.parametrize("name", TASKS)
def test_observation_streams_follow_the_spec(name):
    env = make(name, render_cameras=False)
    target_images, privileged_images, size = SPEC_STREAMS[name]
    assert set(env.obs_spec.target) == {"robot_state", "touch", *target_images}
    assert set(env.obs_spec.privileged) == set(privileged_images)
    assert env.obs_spec.target["robot_state"].shape == (10,)
    assert env.obs_spec.target["touch"].shape == (2,)
    for _, key, spec in env.obs_spec.items():
        if spec.kind == "image":
            assert spec.shape == (size, size, 3) and spec.dtype == np.uint8, key
    assert env.action_spec.shape == (4,) and env.episode_length == 100
    state = env.reset(jax.random.key(0))
    env.obs_spec.check(state.obs)
    assert state.info["sim_state"].shape == ((37,) if env.pick_place else (36,))


def test_occluded_flag_drops_the_side_camera_and_bad_configs_are_refused():
    env = make("occluded_pick_place", privileged_side_camera=False, render_cameras=False)
    assert set(env.obs_spec.privileged) == {"gripper_camera_rgb"}
    with pytest.raises(ValueError, match="image_size"):
        make("blind_pick", image_size=0)
    with pytest.raises(ValueError, match="wrist_camera_height"):
        make("wrist_pick_place", wrist_camera_height=0.05)


def c_data(env, cube, fingers=0.0, bin_dy=0.0) -> mjx.Data:
    """An MJX state made by C mj_forward: gripper at its start pose, fingers at ``fingers``,
    the cube's centre at ``cube`` (anywhere; nothing is simulated)."""
    model, ids = env.scene.mj_model, env.scene.ids
    data = c_start(model, ids, cube[:2], bin_dy)
    data.qpos[ids.cube_qpos:ids.cube_qpos + 3] = cube
    data.qpos[list(ids.finger_qpos)] = fingers
    mujoco.mj_forward(model, data)
    return mjx.put_data(model, data)


def _stack(states):
    return jax.tree.map(lambda *leaves: np.stack(leaves), *states)


def _shares_images_fn(name):
    """The tests that read ``_images_fn(name)`` share its cache: one xdist worker."""
    return pytest.mark.xdist_group(f"images-{name}")


@functools.lru_cache(maxsize=None)
def _images_fn(name):
    env = make(name)
    return env, jax.jit(jax.vmap(env.images))


# Cube placements for the camera tests: two on the table, two under the opened gripper (in the
# wrist camera's view), two in the air beside the gripper, above the wall (in the front view).
CUBE_PAIRS = {"table": ((1.25, 0.71, 0.425), (1.35, 0.79, 0.425)),
              "under_gripper": ((1.342, 0.749, 0.425), (1.342, 0.78, 0.425)),
              "lifted": ((1.35, 0.62, 0.58), (1.35, 0.66, 0.58))}


def _placement(name, camera):
    if camera == gripper.WRIST_CAMERA:
        return "under_gripper"
    if name != "blind_pick" and camera == "camera_front":
        return "lifted"   # the wall hides the cube on the table (next test)
    return "table"


@pytest.mark.parametrize("name", [pytest.param(name, marks=_shares_images_fn(name))
                                  for name in TASKS])
def test_every_camera_image_has_its_shape_and_shows_the_cube(name):
    env, images_fn = _images_fn(name)
    states = [c_data(env, cube, fingers=0.05) for pair in CUBE_PAIRS.values() for cube in pair]
    images = jax.tree.map(np.asarray, images_fn(_stack(states)))
    size = SPEC_STREAMS[name][2]
    assert set(images) == set(SPEC_STREAMS[name][0]) | set(SPEC_STREAMS[name][1])
    for camera, batch in images.items():
        assert batch.shape == (len(states), size, size, 3) and batch.dtype == np.uint8, camera
        for image in batch:
            assert len(np.unique(image.reshape(-1, 3), axis=0)) > 3, f"{camera} is flat"
        index = 2 * list(CUBE_PAIRS).index(_placement(name, camera))
        assert np.any(batch[index] != batch[index + 1]), f"{camera} does not see the cube move"


@_shares_images_fn("occluded_pick_place")
def test_occluded_front_camera_sees_the_bin_but_never_the_cube_on_the_table():
    env, images_fn = _images_fn("occluded_pick_place")
    camera = env.cameras["camera_front"]
    r = gripper.CUBE_RANGE
    corners = [(dx, dy) for dx in (-r, 0.0, r) for dy in (-r, 0.0, r)]
    cube_xy = np.asarray(gripper.CUBE_START_XY) + np.array(corners * 3)
    bin_dy = np.repeat([-gripper.BIN_RANGE, 0.0, gripper.BIN_RANGE], len(corners))
    data = jax.jit(jax.vmap(lambda xy, dy: gripper.initial_data(env.scene, xy, dy)))(
        jnp.asarray(cube_xy, jnp.float32), jnp.asarray(bin_dy, jnp.float32))
    geom_ids = np.asarray(jax.jit(jax.vmap(
        lambda d: camera.hits(env.scene.mjx_model, d).geom_id))(data))
    model = env.scene.mj_model
    assert not np.any(geom_ids == model.geom("cube").id), "camera_front sees the cube at reset"
    assert np.all(np.any(geom_ids == model.geom("bin").id, axis=(1, 2))), "bin not in view"
    front = np.asarray(images_fn(data)["camera_front"]).reshape(3, len(corners), -1)
    for per_bin in front:   # the cube moves behind the wall: not one pixel changes
        np.testing.assert_array_equal(per_bin, per_bin[:1].repeat(len(corners), 0))
    assert np.any(front[0, 0] != front[2, 0]), "moving the bin does not change camera_front"
    # the unoccluded cameras do see the cube move
    side = np.asarray(images_fn(data)["camera_side"])
    assert np.any(side[0] != side[2])


def grasp_fingers() -> float:
    """Finger position at which both fingers' inner faces touch a cube centred between them."""
    g = gripper.fetch_gripper()
    return gripper.CUBE_HALF - (g.finger_body_y - g.finger_geom_y - g.finger_half[1])


def c_carrying(env, grip, bin_dy) -> mjx.Data:
    """An MJX state made by C mj_forward: the gripper (pointing down, as at reset) with its grip
    site at ``grip`` and its fingers closed on the cube centred there (where the scripted
    controller holds it), the bin shifted by ``bin_dy``; nothing is simulated."""
    model, ids = env.scene.mj_model, env.scene.ids
    data = c_start(model, ids, np.asarray(grip[:2]), bin_dy)
    root = model.jnt_qposadr[model.joint("gripper").id]
    data.qpos[root:root + 3] += np.asarray(grip) - gripper.GRIP_START
    data.qpos[ids.cube_qpos:ids.cube_qpos + 3] = grip
    data.qpos[list(ids.finger_qpos)] = grasp_fingers()
    mujoco.mj_forward(model, data)
    return mjx.put_data(model, data)


def carry_grips(bin_dy):
    """Two carry poses of the grip site: at the waypoint (8 cm short of the bin, carry height)
    and releasing (the scripted controller's last target: the cube 5 mm above the bin)."""
    goal = np.asarray(gripper.BIN_CENTER) + (0.0, bin_dy, GOAL_ABOVE_BIN)
    return np.asarray(WAYPOINT), goal + (0.0, 0.0, 0.008)


# Fraction of the wrist image that must show the bin while carrying. Measured at the default
# 0.14 m mount: 0.11 at the waypoint and 0.16-0.19 releasing, for every bin offset; at 0.12 m the
# waypoint view gives 0.07 and at 0.10 m the grasped cube fills the image (0). 0.08 (330 of 4096
# pixels) is well clear of float round-off and still fails any mount at 0.12 m or lower.
WRIST_BIN_FRACTION = 0.08


@_shares_images_fn("wrist_pick_place")
def test_wrist_camera_shows_the_bin_while_carrying_the_cube():
    """wrist_pick_place's target stream sees the scene only from the wrist (docs/tasks.md §5.9), so
    with the cube grasped its wrist view must show the bin it is carried to; at blind_pick's 0.10 m
    mount it does not, which is why the pick-and-place tasks deviate."""
    assert default_config("blind_pick").wrist_camera_height == gripper.WRIST_CAMERA_HEIGHT
    for name in ("wrist_pick_place", "occluded_pick_place"):
        assert default_config(name).wrist_camera_height == PICK_PLACE_WRIST_CAMERA_HEIGHT
    env, _ = _images_fn("wrist_pick_place")
    spec_mount = make("wrist_pick_place", render_cameras=False,
                      wrist_camera_height=gripper.WRIST_CAMERA_HEIGHT)
    poses = [(grip, dy) for dy in (-gripper.BIN_RANGE, gripper.BIN_RANGE)
             for grip in carry_grips(dy)]
    states = [c_carrying(e, grip, dy) for e in (env, spec_mount) for grip, dy in poses]
    # One compiled camera for both mounts: the camera's pose is read from the state, which
    # mj_forward computed with each env's own model; geoms and rays are the same.
    camera = env.cameras[gripper.WRIST_CAMERA]
    geom_ids = np.asarray(jax.jit(jax.vmap(
        lambda d: camera.hits(env.scene.mjx_model, d).geom_id))(_stack(states)))
    model = env.scene.mj_model
    bin_fraction = (geom_ids == model.geom("bin").id).mean(axis=(1, 2)).reshape(2, -1)
    cube_fraction = (geom_ids == model.geom("cube").id).mean(axis=(1, 2)).reshape(2, -1)
    assert np.all(bin_fraction[0] > WRIST_BIN_FRACTION), bin_fraction
    assert np.all(cube_fraction[0] > 0.2)   # the grasped cube is in view too
    np.testing.assert_array_equal(bin_fraction[1], 0.0)    # blind_pick's mount: no bin ...
    np.testing.assert_array_equal(cube_fraction[1], 1.0)   # ... only the cube


def test_render_gives_overview_frames_for_any_batch():
    env = make("blind_pick", render_cameras=False)
    state = env.reset(jax.random.key(3))
    frame = np.asarray(env.render(state, height=24, width=40))
    assert frame.shape == (24, 40, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    frames = np.asarray(env.render(batch, height=24, width=40))
    assert frames.shape == (2, 24, 40, 3)
    np.testing.assert_array_equal(frames[0], frame)


# --------------------------------------------------------------------------------------------
# Rewards (known answers)
# --------------------------------------------------------------------------------------------


def _f(*values):
    return jnp.asarray(values, jnp.float32)


def test_blind_pick_reward_known_answers():
    goal, obj = _f(*GOAL), _f(1.30, 0.75, 0.425)
    eef = _f(1.30, 0.75, 0.50)
    reach = 1 - np.tanh(10 * 0.075)
    lift = 0.25 + 1 - np.tanh(10 * np.hypot(0.03, 0.175))
    for touching, expected in ((_f(0, 0), reach), (_f(1, 0), reach), (_f(1, 1), reach + lift)):
        reward, done, metrics = blind_pick_reward(eef, obj, touching, goal)
        np.testing.assert_allclose(reward, expected, rtol=1e-5)
        assert not done and metrics["grasped"] == (expected != reach)
    near_goal = goal + _f(0.03, 0.0, -0.03)   # 4.2 cm away: success, touching or not
    reward, done, _ = blind_pick_reward(eef, near_goal, _f(0, 0), goal)
    assert reward == 300.0 and done
    reward, done, _ = blind_pick_reward(eef, goal + _f(0.04, 0.0, -0.04), _f(1, 1), goal)
    assert reward < 300.0 and not done


def test_pick_place_reward_stages_and_latch():
    goal = _f(1.5, 0.78, 0.528)
    waypoint = _f(*WAYPOINT)
    no, yes, both, one = jnp.zeros((), bool), jnp.ones((), bool), _f(1, 1), _f(0, 1)

    def terms(eef, obj):
        reach = 1 - np.tanh(10 * np.linalg.norm(eef - obj))
        mid = reach + 3 * (1 - np.tanh(10 * np.linalg.norm(obj - waypoint)))
        return reach, mid, mid + 4 * (1 - np.tanh(10 * np.linalg.norm(obj - goal)))

    at_waypoint = waypoint + _f(0.02, -0.03, -0.05)   # xy within 5 cm of the waypoint
    away = _f(1.30, 0.75, 0.50)
    eef = away + _f(0.0, 0.0, 0.01)
    cases = [  # (obj, touching, latch before, expected stage, latch after)
        (at_waypoint, one, no, 0, False),    # one finger: reach only, no latch
        (away, both, no, 1, False),          # grasped, not near the waypoint: mid
        (at_waypoint, both, no, 2, True),    # grasped at the waypoint: latch set, bin term
        (away, both, yes, 2, True),          # the latch persists: bin term while grasped
        (away, one, yes, 0, True),           # dropped: back to reach, latch kept
    ]
    for obj, touching, latch, stage, latch_after in cases:
        reward, done, new_latch, _ = pick_place_reward(eef, obj, touching, goal, latch)
        np.testing.assert_allclose(reward, terms(eef, obj)[stage], rtol=1e-5)
        assert bool(new_latch) == latch_after and not done
    for offset, success in (((0.03, -0.02, 0.025), True), ((0.03, 0.03, 0.0), False),
                            ((0.0, 0.0, -0.035), False)):
        reward, done, _, _ = pick_place_reward(eef, goal + _f(*offset), _f(0, 0), goal, no)
        assert bool(done) == success and (reward == 300.0) == success, offset
