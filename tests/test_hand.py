"""The Shadow Hand tasks ``blind_cube`` and ``blind_pen`` (docs/tasks.md §5.4-§5.6), on CPU.

The hand is slow to compile, so one jitted step function (the training-wrapped cube, batch 2)
serves every dynamic test; touch sensing is checked on C MuJoCo states moved into MJX with
``mjx.put_data``; the rotation maths is checked eagerly against Gymnasium-Robotics' own code.
"""

import importlib.metadata
import importlib.util

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import assets, registry
from envs_mjx.core import wrap_for_training
from envs_mjx.tasks import shadow_hand
from envs_mjx.tasks.blind_cube import BlindCube
from envs_mjx.tasks.blind_pen import BlindPen

BANK = 16  # a small reset bank: settling 16 starts in C MuJoCo takes well under a second
PARITY_STEPS, LONG_STEPS = 20, 100
# MJX runs in float32 with capped contacts and 10 solver iterations, C MuJoCo in float64: over
# 20 control steps (400 physics steps, the cube resting on the palm under small random targets)
# the two drift apart by a few mrad / mm; over 100 steps against the original 20 iterations the
# cube's orientation drifts by up to ~0.04 (seed 0).
# with test_all_envs[blind_cube] on one xdist worker (README runs pytest with --dist
# loadgroup): both compile the same two-env wrapped step, so the persistent compilation
# cache serves the second
pytestmark = pytest.mark.xdist_group("blind_cube")
TOL_ROBOT = 0.03  # rad, any of the 24 hand joints
TOL_OBJECT_POS = 0.005  # m
TOL_OBJECT_QUAT = 0.05  # any quaternion component
TOL_LONG_QUAT = 0.1
TOL_FIRST_STEP = 1e-3  # any qpos entry after the first control step


@pytest.fixture(scope="module")
def cube():
    return BlindCube(BlindCube.Config(reset_bank_size=BANK))


@pytest.fixture(scope="module")
def cube20():
    return BlindCube(BlindCube.Config(reset_bank_size=BANK, touch_regions=20))


@pytest.fixture(scope="module")
def pen():
    return BlindPen(BlindPen.Config(reset_bank_size=BANK))


@pytest.fixture(scope="module")
def wrapped(cube):
    """The one compiled step: the cube through the training wrappers, two envs."""
    env = wrap_for_training(cube, num_envs=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.key(0))


def _env(state, i):
    """Env ``i`` of a batched state."""
    return jax.tree.map(lambda x: x[i], state)


def _with_physics(state, **fields):
    """``state`` with physics fields replaced (batched arrays, same dtypes)."""
    physics = state.physics.replace(**{k: jnp.asarray(v, getattr(state.physics, k).dtype)
                                       for k, v in fields.items()})
    return state.replace(physics=physics)


# --------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------


def test_models_are_mjx_ready(cube, cube20, pen):
    pen20 = BlindPen(BlindPen.Config(reset_bank_size=BANK, touch_regions=20))
    for env, touch in ((cube, 92), (cube20, 20), (pen, 92), (pen20, 20)):
        m = env.mj_model
        mjx.put_model(m)
        assert (m.nq, m.nv, m.nu, m.ntendon, m.nmocap) == (31, 30, 20, 44, 1)
        assert m.opt.timestep == 0.002 and m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
        assert (m.opt.iterations, m.opt.ls_iterations) == (10, 10)
        types = set(m.geom_type)
        assert not types & {mujoco.mjtGeom.mjGEOM_MESH, mujoco.mjtGeom.mjGEOM_CYLINDER}
        # every collision is an explicit pair: 21 object pairs + the model's 19 hand pairs
        assert not np.any(m.geom_contype | m.geom_conaffinity)
        assert m.npair == 40 and np.all(m.pair_margin == 0)
        object_id = m.geom("object").id
        object_pairs = (m.pair_geom1 == object_id) | (m.pair_geom2 == object_id)
        assert object_pairs.sum() == 21 and np.all(m.pair_dim[object_pairs] == 4)
        assert np.all(m.pair_dim[~object_pairs] == 1)
        assert mjx.make_data(env.mjx_model)._impl.contact.dist.shape[0] <= 64
        assert m.nsensor == touch and np.all(m.sensor_type == mujoco.mjtSensor.mjSENS_TOUCH)
        assert m.nmat >= 1 and m.camera(shadow_hand.CAMERA).id >= 0


def test_specs(cube, cube20):
    for env, touch in ((cube, 92), (cube20, 20)):
        assert {k: s.shape for k, s in env.obs_spec.target.items()} == {
            "observation": (61,), "desired_goal": (7,)}
        assert {k: s.shape for k, s in env.obs_spec.privileged.items()} == {
            "object": (13,), "touch": (touch,)}
        assert env.action_spec.size == 20 and not env.action_spec.discrete
        assert env.episode_length == 100
    assert registry.task_class("blind_cube") is BlindCube
    assert registry.task_class("blind_pen") is BlindPen
    assert cube.can_render


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match=r"touch_regions must be one of \(92, 20\)"):
        BlindCube(BlindCube.Config(touch_regions=50))
    with pytest.raises(ValueError, match="reset_bank_size"):
        BlindPen(BlindPen.Config(reset_bank_size=0))


# --------------------------------------------------------------------------------------------
# Assets
# --------------------------------------------------------------------------------------------


def test_exported_assets_give_the_same_model(tmp_path, monkeypatch):
    wheel = shadow_hand.build_spec(BlindPen.scene_file, 20, BlindPen.Config(), BlindPen.camera)
    copied = assets.export(tmp_path / "exported")
    names = {p.relative_to(tmp_path / "exported").as_posix() for p in copied}
    assert {"LICENSE.md", assets.PACKAGE_LICENSE, assets.MANIFEST,
            "hand/shared_touch_sensors_92.xml"} <= names
    assert not any(n.startswith("stls/hand") for n in names)  # hand meshes are never read
    assert sum(p.stat().st_size for p in copied) < 5e6
    # a host without the wheel: only the exported folder
    monkeypatch.setattr(importlib.metadata, "distribution", _missing_distribution)
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path / "exported"))
    exported = shadow_hand.build_spec(BlindPen.scene_file, 20, BlindPen.Config(), BlindPen.camera)
    assert exported.to_xml() == wheel.to_xml()
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="not an exported asset folder"):
        assets.path("hand/shared.xml")


def _missing_distribution(name):
    raise importlib.metadata.PackageNotFoundError(name)


def test_missing_wheel_says_how_to_get_the_assets(monkeypatch):
    monkeypatch.delenv(assets.ENV_VAR, raising=False)
    monkeypatch.setattr(importlib.metadata, "distribution", _missing_distribution)
    with pytest.raises(FileNotFoundError, match="python -m envs_mjx.assets export DIR"):
        assets.path("hand/shared.xml")


# --------------------------------------------------------------------------------------------
# Resets
# --------------------------------------------------------------------------------------------


def test_reset_bank_is_settled_deterministic_and_cached(tmp_path, monkeypatch, cube):
    monkeypatch.setenv("SCAFFOLDER_CACHE", str(tmp_path))
    model = shadow_hand.build_spec(BlindCube.scene_file, 0, cube.config, BlindCube.camera)
    xml = model.to_xml()
    model = model.compile()
    bank = shadow_hand.cached_reset_bank(model, xml, BlindCube.start_rotation, 4, 7, "test")
    assert len(list((tmp_path / "reset_banks").glob("test-*.npz"))) == 1
    again = shadow_hand.cached_reset_bank(model, xml, BlindCube.start_rotation, 4, 7, "test")
    fresh = shadow_hand.build_reset_bank(model, BlindCube.start_rotation, 4, 7)
    for other in (again, fresh):
        np.testing.assert_array_equal(other.qpos, bank.qpos)
        np.testing.assert_array_equal(other.qvel, bank.qvel)
    assert np.all(bank.qpos[:, 26] > shadow_hand.ON_PALM_HEIGHT)
    # starts differ in their rotation about z only (up to settling): quaternions are not equal
    assert len({tuple(np.round(q, 3)) for q in bank.qpos[:, 27:31]}) == 4
    assert np.all(np.asarray(cube.bank_qpos[:, 26]) > shadow_hand.ON_PALM_HEIGHT)


def test_reset(first, cube):
    assert np.all(first.is_first) and np.all(first.reward == 0)
    cube.obs_spec.check(first.obs, (2,))
    info = {k: np.asarray(first.info[k]) for k in ("goal", "initial_object")}
    obs, physics = jax.tree.map(np.asarray, (first.obs, first.physics))
    current = obs["privileged"]["object"]
    np.testing.assert_array_equal(obs["target"]["observation"][:, 48:], current)
    np.testing.assert_array_equal(info["initial_object"], current)
    np.testing.assert_array_equal(obs["target"]["desired_goal"], info["goal"])
    np.testing.assert_allclose(info["goal"][:, :3], current[:, 6:9])  # goal position = start
    goal_quat = info["goal"][:, 3:]
    np.testing.assert_allclose(jnp.linalg.norm(goal_quat, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(goal_quat[:, 1:3], 0.0)  # a rotation about z
    np.testing.assert_allclose(physics.mocap_pos[:, 0], info["goal"][:, :3] + [0.1, 0.0, 0.0],
                               atol=1e-6)
    np.testing.assert_array_equal(physics.mocap_quat[:, 0], goal_quat)
    banked = np.asarray(cube.bank_qpos)
    for qpos in np.asarray(physics.qpos):
        assert np.any(np.all(banked == qpos, axis=1))
    assert set(np.unique(obs["privileged"]["touch"])) <= {0.0, 1.0}
    assert obs["privileged"]["touch"].sum() > 0  # the cube rests on the palm


# --------------------------------------------------------------------------------------------
# Physics and touch
# --------------------------------------------------------------------------------------------


def _c_data(model, state):
    data = mujoco.MjData(model)
    for field in ("qpos", "qvel", "mocap_pos", "mocap_quat"):
        getattr(data, field)[:] = np.asarray(getattr(state.physics, field), np.float64)
    return data


def test_physics_matches_c_mujoco(wrapped, first, cube):
    """MJX against C MuJoCo on the same model for 20 control steps, and against C MuJoCo at the
    original solver settings (20 iterations, 50 line-search steps) for a 100-step episode."""
    _, _, step = wrapped
    model = cube.mj_model
    original = shadow_hand.build_spec(BlindCube.scene_file, 92, BlindCube.Config(
        solver_iterations=20, ls_iterations=50), BlindCube.camera).compile()
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (LONG_STEPS, 2, 20))
    same = [_c_data(model, _env(first, i)) for i in range(2)]
    reference = [_c_data(original, _env(first, i)) for i in range(2)]
    for d in same:
        mujoco.mj_forward(model, d)
        geoms = [(c.geom1, c.geom2) for c in d.contact[:d.ncon]]
        assert any(model.geom("object").id in g for g in geoms), "no hand-object contact"
    state, errors, agree = first, {"same": [], "original": []}, []
    for k in range(LONG_STEPS):
        state = step(state, jnp.asarray(actions[k], jnp.float32))
        assert not np.any(state.terminated)
        qpos = np.asarray(state.physics.qpos, np.float64)
        for i in range(2):
            ctrl = np.asarray(cube.ctrl(jnp.asarray(actions[k, i], jnp.float32)))
            for name, (m, d) in (("same", (model, same[i])), ("original", (original,
                                                                          reference[i]))):
                d.ctrl[:] = ctrl
                mujoco.mj_step(m, d, nstep=shadow_hand.SUBSTEPS)
                errors[name].append(np.abs(qpos[i] - d.qpos))
            if k < PARITY_STEPS:
                agree.append(np.asarray(state.obs["privileged"]["touch"][i])
                             == (same[i].sensordata > 0))
    same_errors = np.array(errors["same"])[:2 * PARITY_STEPS]
    assert same_errors[:2].max() < TOL_FIRST_STEP
    assert same_errors[:, :24].max() < TOL_ROBOT
    assert same_errors[:, 24:27].max() < TOL_OBJECT_POS
    assert same_errors[:, 27:31].max() < TOL_OBJECT_QUAT
    assert np.mean(agree) > 0.95  # boolean touch, differing only at the edges of contact
    long_errors = np.array(errors["original"])
    assert long_errors[:, :24].max() < TOL_ROBOT
    assert long_errors[:, 24:27].max() < TOL_OBJECT_POS
    assert long_errors[:, 27:31].max() < TOL_LONG_QUAT


def _pressed_fingertip(model):
    """A C state with the cube's face pushed 0.5 mm onto the end of the straight index finger,
    the cube shifted outwards (away from the middle finger) so that nothing else touches it."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    tip = model.geom("robot0:C_ffdistal")
    frame = data.geom_xmat[tip.id].reshape(3, 3)
    reach = tip.size[1] + tip.size[0] + 0.025 - 0.0005  # half-length + radius + half cube
    obj = model.joint("object:joint").qposadr[0]
    data.qpos[obj:obj + 3] = data.geom_xpos[tip.id] + reach * frame[:, 2] + 0.02 * frame[:, 0]
    mujoco.mj_forward(model, data)
    return data


def test_touch_fires_on_a_pressed_fingertip_and_is_silent_in_free_air(cube, cube20):
    for env in (cube, cube20):
        model, touch = env.mj_model, jax.jit(env.touch)
        pressed = _pressed_fingertip(model)
        reading = np.asarray(touch(mjx.put_data(model, pressed)))
        fired = {model.sensor(i).name for i in np.flatnonzero(reading)}
        np.testing.assert_array_equal(reading, pressed.sensordata > 0)  # MJX = C MuJoCo
        if env.config.touch_regions == 92:
            assert fired and all(n.startswith("robot0:TS_fftip_") for n in fired), fired
        else:
            assert fired == {"region_touch:fftip"}
        free = _pressed_fingertip(model)
        free.qpos[model.joint("object:joint").qposadr[0] + 2] += 0.3  # lift the cube away
        mujoco.mj_forward(model, free)
        assert free.ncon == 0
        np.testing.assert_array_equal(touch(mjx.put_data(model, free)), 0.0)


def test_touch_regions_cover_their_sites(cube20):
    spec = shadow_hand.build_spec(BlindCube.scene_file, 92, cube20.config, BlindCube.camera)
    for name, patterns in shadow_hand.TOUCH_REGIONS:
        region = cube20.mj_model.site(f"region:{name}")
        members = [s for s in spec.sites if s.name.startswith("robot0:T_") and any(
            s.name.removeprefix("robot0:T_").startswith(p.rstrip("*")) for p in patterns)]
        assert members, name
        for site in members:
            half = site.size if site.type == mujoco.mjtGeom.mjGEOM_BOX else site.size[[0, 0, 0]]
            assert np.all(site.pos - half >= region.pos - region.size - 1e-9), site.name
            assert np.all(site.pos + half <= region.pos + region.size + 1e-9), site.name
    assert len(shadow_hand.TOUCH_REGIONS) == 20


# --------------------------------------------------------------------------------------------
# Information structure, reward, termination, instability
# --------------------------------------------------------------------------------------------


def test_target_stream_ignores_the_current_object_and_touch(first, cube):
    state = _env(first, 0)
    layout, info = cube.layout, state.info
    qpos, qvel = state.physics.qpos, state.physics.qvel
    touch = state.obs["privileged"]["touch"]

    def observe(qpos, qvel, touch):
        return shadow_hand.observe(layout, qpos, qvel, touch, info["initial_object"],
                                   info["goal"])

    p, v = layout.object_qpos, layout.object_qvel
    moved_qpos = qpos.at[p:p + 3].add(jnp.array([0.05, -0.03, 0.02]))
    moved_qpos = moved_qpos.at[p + 3:p + 7].set(jnp.array([0.5, 0.5, -0.5, 0.5]))
    moved_qvel = qvel.at[v:v + 6].set(jnp.arange(1.0, 7.0))
    before, after = observe(qpos, qvel, touch), observe(moved_qpos, moved_qvel, 1.0 - touch)
    for key in before["target"]:
        np.testing.assert_array_equal(before["target"][key], after["target"][key])
    assert not np.allclose(before["privileged"]["object"], after["privileged"]["object"])
    np.testing.assert_array_equal(after["privileged"]["object"][6:9], moved_qpos[p:p + 3])
    # as a function: d(target)/d(object state, touch) = 0, d(target)/d(hand joints) != 0
    jac_qpos, jac_qvel, jac_touch = jax.jacobian(
        lambda *a: observe(*a)["target"]["observation"], argnums=(0, 1, 2))(qpos, qvel, touch)
    assert np.all(jac_qpos[:, p:p + 7] == 0) and np.all(jac_qvel[:, v:v + 6] == 0)
    assert np.all(jac_touch == 0)
    np.testing.assert_array_equal(jac_qpos[:24, layout.robot_qpos], np.eye(24))


def test_goal_orientation_succeeds_and_a_drop_terminates(wrapped, first, cube):
    _, _, step = wrapped
    obj = cube.layout.object_qpos
    qpos = np.array(first.physics.qpos)
    goal = np.array(first.info["goal"])
    goal[0, 3:] = qpos[0, obj + 3:obj + 7]  # env 0: the goal is where the cube already is
    qpos[1, obj:obj + 3] = [1.0, 0.7, 0.045]  # env 1: the cube in free air, below the hand
    state = _with_physics(first, qpos=qpos)
    state = state.replace(info={**state.info, "goal": jnp.asarray(goal)})
    state = step(state, jnp.zeros((2, 20)))
    np.testing.assert_array_equal(state.metrics["is_success"], [1.0, 0.0])
    np.testing.assert_array_equal(state.metrics["dropped"], [0.0, 1.0])
    assert 9.9 < float(state.reward[0]) <= 10.0  # -d_rot + 10 with d_rot < 0.1
    assert float(state.reward[1]) == shadow_hand.DROP_REWARD
    np.testing.assert_array_equal(state.terminated, [False, True])
    np.testing.assert_array_equal(state.truncated, [False, False])
    state = step(state, jnp.zeros((2, 20)))
    np.testing.assert_array_equal(state.is_first, [False, True])  # the dropped env restarted
    np.testing.assert_array_equal(state.info["episode"]["score"][0], 1.0)  # max is_success
    np.testing.assert_array_equal(state.info["last_episode"]["score"][1], 0.0)
    assert float(cube.score({"max": {"is_success": jnp.float32(1.0)}})) == 1.0


def test_a_blown_up_world_is_reset_without_touching_the_other(wrapped, first, cube):
    _, _, step = wrapped
    qvel = np.array(first.physics.qvel)
    qvel[1] = np.nan
    state = step(_with_physics(first, qvel=qvel), jnp.zeros((2, 20)))
    np.testing.assert_array_equal(state.info["unstable"], [False, True])
    np.testing.assert_array_equal(state.metrics["physics_unstable"], [0.0, 1.0])
    np.testing.assert_array_equal(state.truncated, [False, True])
    for leaf in jax.tree.leaves(_env(state, 1).obs):
        np.testing.assert_array_equal(leaf, 0.0)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(_env(state, 0).obs))
    # next step: the broken world restarts from the bank; now env 0 explodes (finite but fast)
    qvel = np.array(state.physics.qvel)
    qvel[0, cube.layout.object_qvel:] = 1e5
    state = step(_with_physics(state, qvel=qvel), jnp.zeros((2, 20)))
    np.testing.assert_array_equal(state.is_first, [False, True])
    physics = _env(state, 1).physics
    assert np.any(np.all(np.asarray(cube.bank_qpos) == np.asarray(physics.qpos), axis=1))
    np.testing.assert_array_equal(state.info["unstable"], [True, False])
    np.testing.assert_array_equal(state.info["unstable_count"], [1, 1])
    state = step(state, jnp.zeros((2, 20)))
    np.testing.assert_array_equal(state.is_first, [True, False])
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.obs))


# --------------------------------------------------------------------------------------------
# Rotations and goals (eager, no physics)
# --------------------------------------------------------------------------------------------


def _gymnasium_rotations():
    """Gymnasium-Robotics' rotation utilities, loaded from the wheel's file (the package itself
    is never imported)."""
    file = importlib.metadata.distribution("gymnasium-robotics").locate_file(
        "gymnasium_robotics/utils/rotations.py")
    spec = importlib.util.spec_from_file_location("gymnasium_rotations", file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _random_quats(n, seed):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_rotation_distance_known_values():
    identity = jnp.array([1.0, 0.0, 0.0, 0.0])
    quarter_z = jnp.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    assert float(shadow_hand.rotation_angle(identity, identity)) == 0.0
    np.testing.assert_allclose(shadow_hand.rotation_angle(quarter_z, identity), np.pi / 2,
                               rtol=1e-6)
    np.testing.assert_allclose(shadow_hand.rotation_angle(-quarter_z, quarter_z), 0.0, atol=1e-3)
    # spinning the pen about its own (local z) axis costs nothing; tilting it does
    pen = jnp.asarray(_random_quats(1, 3)[0], jnp.float32)
    spun = shadow_hand.quat_mul(pen, quarter_z)
    np.testing.assert_allclose(shadow_hand.rotation_angle_ignoring_z(spun, pen), 0.0, atol=2e-3)
    tilted = shadow_hand.quat_mul(pen, jnp.array([np.cos(0.3), np.sin(0.3), 0.0, 0.0]))
    assert float(shadow_hand.rotation_angle_ignoring_z(tilted, pen)) > 0.5  # tilt: 0.6 rad


def test_euler_and_pen_distance_follow_gymnasium_robotics():
    rotations = _gymnasium_rotations()
    q_object, q_goal = _random_quats(64, 0), _random_quats(64, 1)
    np.testing.assert_allclose(shadow_hand.quat_to_euler(jnp.asarray(q_object)),
                               rotations.quat2euler(q_object), atol=2e-5)
    euler = rotations.quat2euler(q_goal)
    np.testing.assert_allclose(shadow_hand.euler_to_quat(jnp.asarray(euler)),
                               rotations.euler2quat(euler), atol=2e-6)
    # the original's _goal_distance with ignore_z_target_rotation (object takes the goal's z),
    # taken with |w| as docs/tasks.md §5.4's d_rot
    euler_a, euler_b = rotations.quat2euler(q_object), rotations.quat2euler(q_goal)
    euler_a[:, 2] = euler_b[:, 2]
    diff = rotations.quat_mul(rotations.euler2quat(euler_a), rotations.quat_conjugate(q_goal))
    expected = 2 * np.arccos(np.clip(np.abs(diff[:, 0]), 0.0, 1.0))
    got = shadow_hand.rotation_angle_ignoring_z(jnp.asarray(q_object), jnp.asarray(q_goal))
    np.testing.assert_allclose(got, expected, atol=2e-3)


def test_goal_samplers(cube, pen):
    keys = jax.random.split(jax.random.key(3), 64)
    cube_goals = np.asarray(jax.vmap(cube.sample_goal_quat)(keys))
    pen_goals = np.asarray(jax.vmap(pen.sample_goal_quat)(keys))
    for goals in (cube_goals, pen_goals):
        np.testing.assert_allclose(np.linalg.norm(goals, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(cube_goals[:, 1:3], 0.0)
    angles = 2 * np.arctan2(cube_goals[:, 3], cube_goals[:, 0])
    assert angles.min() < -2.5 and angles.max() > 2.5  # uniform over (-pi, pi)
    assert np.all(np.abs(pen_goals[:, 1:]).max(axis=0) > 0.3)  # axes in every direction


def test_reward_terms():
    reward, done, metrics = shadow_hand.reward_and_done(jnp.array([0.05, 0.2, 0.05]),
                                                        jnp.array([0.15, 0.15, 0.04]))
    np.testing.assert_allclose(reward, [9.95, -0.2, -1000.0], rtol=1e-6)
    np.testing.assert_array_equal(done, [False, False, True])
    np.testing.assert_array_equal(metrics["is_success"], [True, False, True])


def test_render(first, cube):
    image = np.asarray(jax.jit(lambda s: cube.render(s, height=24, width=32))(first))
    assert image.shape == (2, 24, 32, 3) and image.dtype == np.uint8
    background = np.round(np.array(cube._camera(24, 32).config.background) * 255)
    is_background = np.all(np.abs(image[0].astype(int) - background) <= 1, axis=-1)
    assert 0.05 < is_background.mean() < 0.95  # the hand and cube fill part of the view
