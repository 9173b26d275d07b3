"""``visual_cube`` and ``visual_pen`` (docs/tasks.md §5.11-§5.13): the camera stream, the
colouring and the information structure, on CPU.

Their physics is the blind tasks' (tests/test_hand.py); here a test only checks that the
colouring leaves it unchanged. Images come from two compiled functions shared by every test:
the cube's training-wrapped reset and step at batch 2 (the program test_all_envs[visual_cube]
compiles, so the persistent compilation cache serves both), and each task's ``start_from``
vmapped over 2 worlds, which renders any state put together by hand.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import registry, render
from envs_mjx.core import wrap_for_training
from envs_mjx.tasks import shadow_hand
from envs_mjx.tasks.blind_cube import BlindCube, z_rotation
from envs_mjx.tasks.blind_pen import BlindPen
from envs_mjx.tasks.visual_hand import IMAGE_KEY, VisualCube, VisualPen

BANK = 16  # as tests/test_hand.py: the small bank is cached on disk and shared with it
pytestmark = pytest.mark.xdist_group("visual_cube")


@pytest.fixture(scope="module")
def cube():
    return VisualCube(VisualCube.Config(reset_bank_size=BANK))


@pytest.fixture(scope="module")
def pen():
    return VisualPen(VisualPen.Config(reset_bank_size=BANK))


@pytest.fixture(scope="module")
def wrapped(cube):
    env = wrap_for_training(cube, num_envs=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.key(0))


_STARTS = {}


def start(env, qpos, goal):
    """Two worlds' first states at these qpos (2, nq) and goals (2, 7): fresh data, as a reset
    builds from its bank, rendered by the task's own start_from (one compile per task)."""
    if env not in _STARTS:
        def one(qpos, goal):
            data = mjx.make_data(env.mjx_model).replace(
                qpos=qpos, ctrl=env.ctrl(jnp.zeros(shadow_hand.ACTUATORS)),
                mocap_pos=(goal[:3] + shadow_hand.GOAL_OFFSET)[None].astype(jnp.float32),
                mocap_quat=goal[None, 3:])
            return env.start_from(data, jnp.zeros(env.obs_spec.privileged["touch"].shape),
                                  goal)
        _STARTS[env] = jax.jit(jax.vmap(one))
    return _STARTS[env](jnp.asarray(qpos, jnp.float32), jnp.asarray(goal, jnp.float32))


def bank_start(env, rows=(0, 1)):
    """qpos and goal (goal = the start orientation) of bank rows ``rows``."""
    qpos = np.array(env.bank_qpos[np.asarray(rows)])
    p = env.layout.object_qpos
    return qpos, qpos[:, p:p + 7].copy()


_CAMERA = {}


def camera_at(env, physics):
    """(images, hit geom ids) of ``camera_hand`` for a batch of physics states, from the
    renderer itself (one compile per task)."""
    if env not in _CAMERA:
        def one(data):
            return (env.camera_hand(env.mjx_model, data),
                    env.camera_hand.hits(env.mjx_model, data).geom_id)
        _CAMERA[env] = jax.jit(jax.vmap(one))
    images, geom_ids = _CAMERA[env](physics)
    return np.asarray(images), np.asarray(geom_ids)


def body_masks(env, state, body):
    """Per world, the pixels of ``camera_hand`` whose ray hits a geom of ``body``."""
    _, geom_ids = camera_at(env, state.physics)
    geom_body = env.mj_model.geom_bodyid[np.maximum(geom_ids, 0)]
    return (geom_ids >= 0) & (geom_body == env.mj_model.body(body).id)


def test_specs_and_registry(cube, pen):
    for env in (cube, pen):
        assert {k: (s.shape, s.dtype) for k, s in env.obs_spec.target.items()} == {
            "observation": ((48,), np.float32), "desired_goal": ((7,), np.float32),
            IMAGE_KEY: ((64, 64, 3), np.uint8)}
        assert {k: s.shape for k, s in env.obs_spec.privileged.items()} == {
            "object": (13,), "touch": (92,)}
        assert env.action_spec.size == 20 and env.episode_length == 100
    assert registry.task_class("visual_cube") is VisualCube
    assert registry.task_class("visual_pen") is VisualPen
    assert registry.make("visual_cube", reset_bank_size=BANK, touch_regions=20).obs_spec \
        .privileged["touch"].shape == (20,)
    with pytest.raises(ValueError, match="image_size"):
        VisualCube(VisualCube.Config(reset_bank_size=BANK, image_size=0))


def test_colouring_changes_no_physics(cube, pen):
    """The added geoms have no mass and no collisions: C MuJoCo steps the visual and the blind
    models identically, and both tasks draw their starts from one bank."""
    for visual, blind_cls in ((cube, BlindCube), (pen, BlindPen)):
        blind = blind_cls(blind_cls.Config(reset_bank_size=BANK))
        mv, mb = visual.mj_model, blind.mj_model
        blind_names = {mb.geom(i).name for i in range(mb.ngeom)}
        added = np.array([i for i in range(mv.ngeom) if mv.geom(i).name not in blind_names])
        # 6 face plates and 6 markers, or 2 pen ends, on the object and on its goal copy
        assert added.size == mv.ngeom - mb.ngeom == (12 if visual is cube else 2) * 2
        assert not np.any(mv.geom_contype[added] | mv.geom_conaffinity[added])
        np.testing.assert_array_equal(mv.body_mass, mb.body_mass)
        np.testing.assert_array_equal(mv.body_inertia, mb.body_inertia)
        np.testing.assert_array_equal(visual.bank_qpos, blind.bank_qpos)
        dv, db = mujoco.MjData(mv), mujoco.MjData(mb)
        for model, data in ((mv, dv), (mb, db)):
            data.qpos[:] = np.asarray(visual.bank_qpos[0], np.float64)
            data.ctrl[:] = 0.3 * model.actuator_ctrlrange[:, 1]
            mujoco.mj_step(model, data, nstep=100)
        np.testing.assert_array_equal(dv.qpos, db.qpos)
        np.testing.assert_array_equal(dv.sensordata, db.sensordata)


def test_reset_image_shows_the_object_and_its_goal_copy_apart(cube, first):
    """At reset (bank state on fresh data) the image is drawn from computed kinematics: it
    equals the image of C MuJoCo's mj_forward of the same state, and shows the cube and, 0.1 m
    to its +x side, the goal copy, each in its face colours."""
    m = cube.mj_model
    forwarded = []
    for world in range(2):
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(first.physics.qpos[world], np.float64)
        d.mocap_pos[:] = np.asarray(first.physics.mocap_pos[world], np.float64)
        d.mocap_quat[:] = np.asarray(first.physics.mocap_quat[world], np.float64)
        mujoco.mj_forward(m, d)
        forwarded.append(mjx.put_data(m, d))
    # the same pytree structure as the env's physics, so that camera_at compiles once
    forwarded = jax.tree.map(lambda x, like: jnp.asarray(x, like.dtype),
                             jax.tree.map(lambda *xs: np.stack(xs), *forwarded), first.physics)
    references, _ = camera_at(cube, forwarded)
    objects, goals = (body_masks(cube, first, b) for b in ("object", "target"))
    for world in range(2):
        image = np.asarray(first.obs["target"][IMAGE_KEY][world])
        mismatched = np.any(image != references[world], axis=-1).mean()
        assert mismatched < 0.01, mismatched  # float32 vs float64 at a few edge pixels
        obj, goal = objects[world], goals[world]
        assert obj.sum() > 40 and goal.sum() > 40, (obj.sum(), goal.sum())
        columns = np.arange(64)
        # the image's right is world +x (top-down camera, image up = world +y)
        gap = (goal * columns).sum() / goal.sum() - (obj * columns).sum() / obj.sum()
        assert 10 < gap < 45, gap
        # the masked pixels carry a face colour: shaded, so the hue's strongest channel wins
        for mask in (obj, goal):
            pixels = image[mask].astype(float)
            saturated = pixels.max(-1) - pixels.min(-1) > 60
            assert saturated.mean() > 0.5


def test_moving_the_object_changes_only_the_camera_and_the_object_pose(cube):
    qpos, goal = bank_start(cube, (0, 0))
    p = cube.layout.object_qpos
    qpos[1, p:p + 2] += (0.02, -0.015)  # world 1: the cube moved within its plane
    obs = start(cube, qpos, goal).obs
    target_equal = {k: bool(np.array_equal(v[0], v[1])) for k, v in obs["target"].items()}
    assert target_equal == {"observation": True, "desired_goal": True, IMAGE_KEY: False}
    moved = np.asarray(obs["privileged"]["object"])
    np.testing.assert_allclose(moved[1, 6:8] - moved[0, 6:8], [0.02, -0.015], atol=1e-6)
    changed = np.any(np.asarray(obs["target"][IMAGE_KEY][0] != obs["target"][IMAGE_KEY][1]),
                     axis=-1)
    assert changed.sum() > 20


def test_colouring_tells_a_quarter_turn_about_z(cube):
    """The blind task's plain cube looks the same after a 90° turn about z; the coloured one
    does not: its top face's white marker moves (and the sides seen in perspective change
    colour)."""
    qpos, goal = bank_start(cube, (0, 0))
    p = cube.layout.object_qpos
    qpos[:, p + 3:p + 7] = [[1.0, 0, 0, 0], z_rotation(np.pi / 2)]
    state = start(cube, qpos, goal)
    images = np.asarray(state.obs["target"][IMAGE_KEY])
    differ = np.any(images[0] != images[1], axis=-1)
    assert differ.sum() > 15, differ.sum()
    # the top marker goes from the face's +x+y corner to its -x+y corner: 2 cm to the image's
    # left (about 6 pixels at the cube's depth)
    marker = np.all(images > 200, axis=-1) & body_masks(cube, state, "object")
    columns = [np.nonzero(marker[world])[1] for world in range(2)]
    assert min(len(c) for c in columns) > 3
    shift = columns[0].mean() - columns[1].mean()
    assert 3 < shift < 10, shift

    blind = BlindCube(BlindCube.Config(reset_bank_size=BANK))
    plain = render.Camera(blind.mj_model, cube.camera_hand.config)

    def plain_image(qpos, mocap_pos, mocap_quat):
        data = mjx.make_data(blind.mjx_model).replace(qpos=qpos, mocap_pos=mocap_pos,
                                                      mocap_quat=mocap_quat)
        data = mjx.camlight(blind.mjx_model, mjx.kinematics(blind.mjx_model, data))
        return plain(blind.mjx_model, data)

    physics = start(cube, qpos, goal).physics
    plain_images = np.asarray(jax.jit(jax.vmap(plain_image))(
        physics.qpos, physics.mocap_pos, physics.mocap_quat))
    # the same box after a quarter turn: equal up to float rounding on a pixel or two at edges
    assert np.any(plain_images[0] != plain_images[1], axis=-1).sum() <= 2


def test_pen_ends_have_different_colours(pen):
    """Turning the pen end over end (180° about x) swaps the two end colours in the image;
    each end's colour is in the image at reset, for the pen and for its goal copy."""
    qpos, goal = bank_start(pen, (0, 0))
    p = pen.layout.object_qpos
    flipped = np.zeros(4)
    mujoco.mju_mulQuat(flipped, qpos[1, p + 3:p + 7], np.array([0.0, 1.0, 0.0, 0.0]))
    qpos[1, p + 3:p + 7] = flipped
    state = start(pen, qpos, goal)
    images = np.asarray(state.obs["target"][IMAGE_KEY]).astype(int)
    red = (images[..., 0] > 120) & (images[..., 2] < 80)
    blue = (images[..., 2] > 120) & (images[..., 0] < 80)
    masks = {body: body_masks(pen, state, body) for body in ("object", "target")}
    for world in range(2):
        assert red[world].sum() > 5 and blue[world].sum() > 5
        for body, mask in masks.items():
            assert (mask[world] & red[world]).any() and (mask[world] & blue[world]).any(), body
    obj = masks["object"][0]
    assert not np.array_equal(red[0] & obj, red[1] & obj)


def test_step_renders_every_world(wrapped, first, cube):
    """After a step each world's image is the render of its own physics (the last substep's
    poses), and the two worlds' images differ where their objects and goals do."""
    _, _, step = wrapped
    state = step(first, jnp.zeros((2, 20)))
    images = np.asarray(state.obs["target"][IMAGE_KEY])
    np.testing.assert_array_equal(images, camera_at(cube, state.physics)[0])
    assert np.any(images[0] != images[1])
    assert state.obs["target"]["observation"].shape == (2, 48)
    assert not np.any(np.asarray(state.info["unstable"]))
    # a blown-up world is still caught through the float keys, and its image is zeroed
    qvel = np.array(state.physics.qvel)
    qvel[1, :] = 1e6
    blown = step(state.replace(physics=state.physics.replace(qvel=jnp.asarray(qvel))),
                 jnp.zeros((2, 20)))
    np.testing.assert_array_equal(blown.info["unstable"], [False, True])
    np.testing.assert_array_equal(np.asarray(blown.obs["target"][IMAGE_KEY][1]), 0)
    assert np.any(np.asarray(blown.obs["target"][IMAGE_KEY][0]))
