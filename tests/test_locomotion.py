"""``blind_locomotion`` (tasks.md §5.2): the MJX HalfCheetah with hurdles, on CPU.

One compiled step serves every dynamic test: the task through the training wrappers, two envs
(the same function test_all_envs compiles, so the persistent compilation cache serves both).
Tests that compare two situations put them in the two envs of one batch. The camera is checked
through ``Camera.hits`` (which geom every pixel sees), compiled once.
"""

import importlib.metadata
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import assets, registry
from envs_mjx.core import wrap_for_training
from envs_mjx.tasks import blind_locomotion as loco

# with test_all_envs[blind_locomotion] on one xdist worker (README runs pytest with --dist
# loadgroup): both compile the same two-env wrapped step
pytestmark = pytest.mark.xdist_group("blind_locomotion")

PARITY_STEPS = 20
# MJX in float32 against C MuJoCo in float64 on the same model, largest |qpos| difference (m or
# rad): 5e-5 under random actions over 20 control steps (100 physics steps), 1e-5 pressed against
# a hurdle over 80 steps (seed 0). The tolerances leave a factor of 10 (20 for the contacts).
TOL_FREE = 5e-4
TOL_CONTACT = 2e-4
PUSH_FORCE = 60.0   # N along +x on the torso: just above the floor's sliding friction (~55 N)
PUSH_STEPS = 80     # 4 s
GEAR = (120.0, 90.0, 60.0, 120.0, 60.0, 30.0)


@pytest.fixture(scope="module")
def task():
    return registry.make("blind_locomotion")


@pytest.fixture(scope="module")
def wrapped(task):
    env = wrap_for_training(task, num_envs=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.key(0))


@pytest.fixture(scope="module")
def hits(task):
    return jax.jit(lambda data: task.camera.hits(task.scene.mjx_model, data))


def _env(state, i):
    return jax.tree.map(lambda x: x[i], state)


def _twice(state, i=0):
    """A batch of two copies of env ``i``."""
    return jax.tree.map(lambda x: jnp.stack([x[i], x[i]]), state)


def _place(task, state, hurdles):
    """``state`` (a batch) with hurdles moved: ``hurdles[env] = {index: (x, height)}``, x relative
    to that env's torso."""
    physics = []
    for env, moves in enumerate(hurdles):
        data = _env(state.physics, env)
        x, height = (np.array(v) for v in loco.hurdle_state(task.scene, data))
        for index, (dx, h) in moves.items():
            x[index], height[index] = float(data.qpos[0]) + dx, h
        physics.append(loco.place_hurdles(task.scene, data, jnp.asarray(x, jnp.float32),
                                          jnp.asarray(height, jnp.float32)))
    return state.replace(physics=jax.tree.map(lambda *xs: jnp.stack(xs), *physics))


def _c_data(model, data):
    c = mujoco.MjData(model)
    for field in ("qpos", "qvel", "mocap_pos", "xfrc_applied"):
        getattr(c, field)[:] = np.asarray(getattr(data, field), np.float64)
    return c


def _rollout(step, state, actions):
    states = [state]
    for action in actions:
        states.append(step(states[-1], jnp.asarray(action, jnp.float32)))
    return states


@pytest.fixture(scope="module")
def random_run(wrapped, first):
    """Twenty steps of uniform random actions from the first reset."""
    _, _, step = wrapped
    actions = np.random.default_rng(0).uniform(-1, 1, (PARITY_STEPS, 2, 6)).astype(np.float32)
    return actions, _rollout(step, first, actions)


@pytest.fixture(scope="module")
def pushed_run(task, wrapped, first):
    """Env 0 of the reset pushed along +x (zero action) towards a hurdle of maximum height 0.9 m
    ahead of the torso; in env 1 the same hurdle is sunk below the floor. Every other hurdle is
    moved 20+ m away in both."""
    _, _, step = wrapped
    far = {i: (20.0 + 3 * i, 0.1) for i in range(1, loco.NUM_HURDLES)}
    state = _place(task, _twice(first), [{0: (0.9, loco.HURDLE_HEIGHT[1]), **far},
                                         {0: (0.9, -0.5), **far}])
    physics = state.physics
    force = physics.xfrc_applied.at[:, task.scene.ids.torso, 0].set(PUSH_FORCE)
    state = state.replace(physics=physics.replace(xfrc_applied=force))
    return state, _rollout(step, state, np.zeros((PUSH_STEPS, 2, 6)))


# --------------------------------------------------------------------------------------------
# Model, specs, assets
# --------------------------------------------------------------------------------------------


def test_model_is_mjx_ready_with_the_original_cheetah(task):
    m = task.scene.mj_model
    mjx.put_model(m)
    assert (m.nq, m.nv, m.nu, m.nmocap) == (9, 9, 6, loco.NUM_HURDLES)
    assert m.opt.timestep == 0.01 and m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert (m.opt.iterations, m.opt.ls_iterations) == (4, 8)
    assert m.nmat >= 1
    np.testing.assert_array_equal(m.actuator_gear[:, 0], GEAR)
    # collisions: explicit capsule-plane and capsule-box pairs only
    assert not np.any(m.geom_contype | m.geom_conaffinity)
    assert m.npair == 8 * (1 + loco.NUM_HURDLES) and np.all(m.pair_margin == 0)
    types = {tuple(sorted((int(m.geom_type[a]), int(m.geom_type[b]))))
             for a, b in zip(m.pair_geom1, m.pair_geom2)}
    plane, capsule, box = (int(t) for t in (mujoco.mjtGeom.mjGEOM_PLANE,
                                            mujoco.mjtGeom.mjGEOM_CAPSULE,
                                            mujoco.mjtGeom.mjGEOM_BOX))
    assert types == {(plane, capsule), (capsule, box)}
    assert mjx.make_data(task.scene.mjx_model)._impl.contact.dist.shape[0] == 16
    np.testing.assert_array_equal(m.geom_size[list(task.scene.ids.hurdle_geoms)], [
        loco.HURDLE_HALF] * loco.NUM_HURDLES)
    # masses and inertias as the unedited file gives them (settotalmass 14 kg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the file's deprecated settotalmass
        original = mujoco.MjSpec.from_file(str(assets.path(loco.MODEL_FILE))).compile()
    bodies = original.nbody
    np.testing.assert_allclose(m.body_mass[:bodies], original.body_mass, rtol=1e-12)
    np.testing.assert_allclose(m.body_inertia[:bodies], original.body_inertia, rtol=1e-12)
    assert m.body_mass[:bodies].sum() == pytest.approx(14.0)
    np.testing.assert_array_equal(m.body_mass[bodies:], 0.0)   # the hurdles weigh nothing
    np.testing.assert_array_equal(m.jnt_stiffness, original.jnt_stiffness)
    np.testing.assert_array_equal(m.dof_damping, original.dof_damping)


def test_specs(task):
    assert {k: s.shape for k, s in task.obs_spec.target.items()} == {"robot": (17,)}
    assert {k: s.shape for k, s in task.obs_spec.privileged.items()} == {"track": (64, 64, 3)}
    assert task.action_spec.size == 6 and not task.action_spec.discrete
    assert task.episode_length == 1000 and task.can_render
    assert registry.task_class("blind_locomotion") is loco.BlindLocomotion
    with pytest.raises(ValueError, match="image_size"):
        registry.make("blind_locomotion", image_size=0)


def _missing_distribution(name):
    raise importlib.metadata.PackageNotFoundError(name)


def test_exported_assets_hold_the_cheetah(tmp_path, monkeypatch):
    wheel = loco.build_spec().to_xml()
    copied = assets.export(tmp_path / "exported")
    names = {p.relative_to(tmp_path / "exported").as_posix() for p in copied}
    assert {"gymnasium/half_cheetah.xml", assets.GYMNASIUM_LICENSE} <= names
    licence = (tmp_path / "exported" / assets.GYMNASIUM_LICENSE).read_text()
    assert "MIT License" in licence and "Farama Foundation" in licence
    # a host without either wheel reads the exported copy and builds the same model
    monkeypatch.setattr(importlib.metadata, "distribution", _missing_distribution)
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path / "exported"))
    assert loco.build_spec().to_xml() == wheel
    monkeypatch.delenv(assets.ENV_VAR)
    with pytest.raises(FileNotFoundError, match="gymnasium==1.4.0"):
        assets.path(loco.MODEL_FILE)


# --------------------------------------------------------------------------------------------
# Reset
# --------------------------------------------------------------------------------------------


def test_reset(task, first):
    assert np.all(first.is_first) and np.all(first.reward == 0)
    task.obs_spec.check(first.obs, (2,))
    physics = jax.tree.map(np.asarray, first.physics)
    qpos, qvel = physics.qpos, physics.qvel
    np.testing.assert_array_equal(first.obs["target"]["robot"],
                                  np.concatenate([qpos[:, 1:], qvel], axis=1))
    assert np.abs(qpos - task.scene.mj_model.qpos0).max() <= loco.RESET_NOISE
    assert 0 < np.abs(qvel).max() < 5 * loco.RESET_NOISE
    x, height = jax.vmap(lambda d: loco.hurdle_state(task.scene, d))(first.physics)
    x, height = np.asarray(x), np.asarray(height)
    ahead = x[:, 0] - qpos[:, 0]
    assert np.all((ahead >= 2.0) & (ahead <= 4.0))
    gaps = np.diff(x, axis=1)
    assert np.all((gaps >= 2.0) & (gaps <= 4.0))
    assert np.all((height >= 0.05) & (height <= 0.20))
    np.testing.assert_allclose(physics.mocap_pos[:, :, 2], height - 0.15, atol=1e-7)
    np.testing.assert_array_equal(first.info["sim_state"],
                                  np.concatenate([qpos, qvel, x, height], axis=1))
    assert not np.allclose(x[0], x[1]) and not np.allclose(qpos[0], qpos[1])
    # poses and the track camera as C MuJoCo's mj_forward gives them
    model = task.scene.mj_model
    for i in range(2):
        c = _c_data(model, _env(first.physics, i))
        mujoco.mj_forward(model, c)
        for field in ("xpos", "geom_xpos", "geom_xmat", "subtree_com", "cam_xpos", "cam_xmat"):
            actual = np.asarray(getattr(first.physics, field)[i])
            np.testing.assert_allclose(actual.reshape(getattr(c, field).shape),
                                       getattr(c, field), atol=1e-5, err_msg=field)


# --------------------------------------------------------------------------------------------
# Physics and reward
# --------------------------------------------------------------------------------------------


def _c_errors(model, start, actions, states, env):
    """Per control step, the largest |qpos| difference between MJX and C MuJoCo."""
    c = _c_data(model, _env(start.physics, env))
    errors = []
    for action, state in zip(actions, states[1:]):
        c.ctrl[:] = action[env]
        mujoco.mj_step(model, c, nstep=loco.SUBSTEPS)
        errors.append(np.abs(c.qpos - np.asarray(state.physics.qpos[env])).max())
    return np.array(errors)


def test_rollout_matches_c_mujoco(task, random_run, pushed_run):
    model = task.scene.mj_model
    actions, states = random_run
    for env in range(2):
        errors = _c_errors(model, states[0], actions, states, env)
        assert errors.max() < TOL_FREE, errors
    # pressed against the hurdle: cheetah-hurdle contacts are part of the dynamics
    start, pushed = pushed_run
    errors = _c_errors(model, start, np.zeros((PUSH_STEPS, 2, 6)), pushed, 0)
    assert errors.max() < TOL_CONTACT, errors
    c = _c_data(model, _env(pushed[PUSH_STEPS // 2].physics, 0))
    mujoco.mj_forward(model, c)
    hurdle = task.scene.ids.hurdle_geoms[0]
    assert any(hurdle in (con.geom1, con.geom2) for con in c.contact[:c.ncon])


def test_reward_is_forward_velocity_minus_control_cost(random_run):
    actions, states = random_run
    for k in (0, 7, PARITY_STEPS - 1):
        before = np.asarray(states[k].physics.qpos[:, 0], np.float64)
        after = np.asarray(states[k + 1].physics.qpos[:, 0], np.float64)
        expected = (after - before) / 0.05 - 0.1 * np.sum(np.square(actions[k]), axis=1)
        np.testing.assert_allclose(states[k + 1].reward, expected, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(states[k + 1].metrics["x_velocity"],
                                   (after - before) / 0.05, rtol=1e-5, atol=1e-4)
    rewards = np.array([s.reward for s in states[1:]])
    assert np.abs(rewards).max() > 0.1 and not np.any([s.is_last for s in states[1:]])


def test_a_hurdle_of_maximum_height_blocks_a_pushed_cheetah(task, pushed_run):
    start, states = pushed_run
    hurdle_x = np.asarray(start.physics.mocap_pos[:, 0, 0])
    torso_x = np.array([np.asarray(s.physics.qpos[:, 0]) for s in states])
    # env 0 stops short: the torso stays more than 0.3 m before the hurdle's centre
    assert torso_x[:, 0].max() < hurdle_x[0] - 0.3
    assert torso_x[-1, 0] > torso_x[0, 0] + 0.2          # it did move up to the hurdle
    # env 1 (hurdle sunk) is pushed well past the same place
    assert torso_x[-1, 1] > hurdle_x[1] + 2.0
    assert not np.any([s.info["unstable"] for s in states])


# --------------------------------------------------------------------------------------------
# Hurdles and information structure
# --------------------------------------------------------------------------------------------


def test_moving_a_hurdle_changes_only_the_privileged_stream(task, wrapped, first):
    """Two copies of one state, a hurdle moved in the second, the same action: ``robot`` is the
    same; the track image differs when the hurdle moves within view, and not when it moves far
    ahead; the simulator state differs either way."""
    _, _, step = wrapped
    action = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (1, 6)).repeat(2, 0),
                         jnp.float32)
    height = float(loco.hurdle_state(task.scene, _env(first.physics, 0))[1][0])
    last = loco.NUM_HURDLES - 1
    last_ahead = float(first.physics.mocap_pos[0, last, 0] - first.physics.qpos[0, 0])
    for moves, in_view in (({0: (1.2, height)}, True), ({last: (last_ahead + 1.0, 0.2)}, False)):
        state = step(_place(task, _twice(first), [{}, moves]), action)
        np.testing.assert_array_equal(state.obs["target"]["robot"][0],
                                      state.obs["target"]["robot"][1])
        track = np.asarray(state.obs["privileged"]["track"])
        changed = np.any(track[0] != track[1], axis=-1).sum()
        assert (changed > 20) if in_view else (changed == 0), changed
        sim_state = np.asarray(state.info["sim_state"])
        assert not np.array_equal(sim_state[0], sim_state[1])


def _hurdle_pixels(task, hits, data, index):
    return int((np.asarray(hits(data).geom_id) == task.scene.ids.hurdle_geoms[index]).sum())


def test_a_hurdle_enters_the_track_image_over_a_metre_ahead_of_the_torso(task, first, hits):
    """The lowest hurdle with its near face 1 m ahead of the torso is in view; 1.6 m ahead (past
    the edge of the view) it is not."""
    data = _env(first.physics, 0)
    x, height = (np.array(v) for v in loco.hurdle_state(task.scene, data))
    torso = float(data.qpos[0])
    for ahead, visible in ((1.0 + loco.HURDLE_HALF[0], True), (1.6, False)):
        x[0], height[0] = torso + ahead, loco.HURDLE_HEIGHT[0]
        moved = loco.place_hurdles(task.scene, data, jnp.asarray(x), jnp.asarray(height))
        pixels = _hurdle_pixels(task, hits, moved, 0)
        assert (pixels >= 10) if visible else (pixels == 0), (ahead, pixels)


def test_a_passed_hurdle_reappears_ahead_with_a_new_gap(task, wrapped, first):
    """Hurdle 2 placed 3.5 m behind the torso (env 0) or 2.5 m (env 1): after one step env 0's
    moved to the front of the line, a gap of 2-4 m past the farthest, with a new height; env 1's
    stays. Nothing else moves."""
    _, _, step = wrapped
    before = _place(task, _twice(first), [{2: (-3.5, 0.1)}, {2: (-2.5, 0.1)}])
    after = step(before, jnp.zeros((2, 6)))
    x0, h0 = (np.asarray(v) for v in jax.vmap(
        lambda d: loco.hurdle_state(task.scene, d))(before.physics))
    x1, h1 = (np.asarray(v) for v in jax.vmap(
        lambda d: loco.hurdle_state(task.scene, d))(after.physics))
    others = [i for i in range(loco.NUM_HURDLES) if i != 2]
    np.testing.assert_array_equal(x1[:, others], x0[:, others])
    np.testing.assert_array_equal(h1[:, others], h0[:, others])
    gap = x1[0, 2] - x0[0, others].max()
    assert 2.0 <= gap <= 4.0 and 0.05 <= h1[0, 2] <= 0.20 and h1[0, 2] != 0.1
    assert (x1[1, 2], h1[1, 2]) == (x0[1, 2], h0[1, 2])
    np.testing.assert_array_equal(after.metrics["hurdles_passed"], [1.0, 0.0])
    # the image and sim_state show it where it now is
    np.testing.assert_array_equal(after.physics.geom_xpos[0, task.scene.ids.hurdle_geoms[2]],
                                  after.physics.mocap_pos[0, 2])
    np.testing.assert_allclose(after.info["sim_state"][0, 18 + 2], x1[0, 2])


def test_hurdles_passed_together_line_up_one_after_the_other():
    x = jnp.array([5.0, 6.5, 12.0, 15.0, 18.0, 21.0])
    height = jnp.full(6, 0.1)
    key = jax.random.key(3)
    new_x, new_height, moved = loco.respawn_passed(key, jnp.float32(10.0), x, height)
    gaps = jax.random.uniform(jax.random.split(key)[0], (6,), jnp.float32, 2.0, 4.0)
    np.testing.assert_allclose(new_x, [21.0 + gaps[0], 21.0 + gaps[0] + gaps[1], 12.0, 15.0,
                                       18.0, 21.0], rtol=1e-6)
    assert int(moved) == 2
    np.testing.assert_array_equal(new_height[2:], np.float32(0.1))
    assert np.all((new_height[:2] >= 0.05) & (new_height[:2] <= 0.2))


def test_render_gives_video_frames_from_the_track_camera(task, first):
    frames = np.asarray(task.render(first, 32, 32))
    assert frames.shape == (2, 32, 32, 3) and frames.dtype == np.uint8
    assert frames.std() > 10   # sky, floor and cheetah, not one colour
    assert not np.array_equal(frames[0], frames[1])
