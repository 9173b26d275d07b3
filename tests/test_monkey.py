"""``noisy_monkey`` (tasks.md §5.7): the re-authored planar gibbon in MJX, on CPU.

One compiled step serves every dynamic test: the task through the training wrappers, two envs
(the same function test_all_envs compiles, so the persistent compilation cache serves both).
Situations are built in C MuJoCo (a pose, which hands hold where) and put into the two envs of
one batch, usually one case and its control.
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import registry
from envs_mjx.core import wrap_for_training
from envs_mjx.tasks import make_monkey_reference as reference_script
from envs_mjx.tasks import noisy_monkey as nm
from experiments import monkey_controller

# with test_all_envs[noisy_monkey] on one xdist worker: both compile the same two-env step
pytestmark = pytest.mark.xdist_group("noisy_monkey")

PARITY_STEPS = 30
PARITY_OFFSET = 0.3   # random joint offsets in ±0.3 h: a lively swing that rarely meets a limit
# MJX in float32 against C MuJoCo in float64 on the same model and PD torques, largest |qpos|
# difference (m or rad) over 30 control steps (240 physics steps) with the left hand holding.
# Measured: under 1e-3 for several seeds. Offsets of ±1 slam joints into their limits, and
# whether a limit engages one physics step earlier or later in float32 then moves qpos by up
# to 1e-2.
TOL_QPOS = 2e-3
SIGMA = 0.05
NOISE_SAMPLES = 4000
BRIDGE_REACH = 0.43   # shoulder to hand in the bridge pose, just short of full reach (0.44)


@pytest.fixture(scope="module")
def task():
    return registry.make("noisy_monkey")


@pytest.fixture(scope="module")
def wrapped(task):
    env = wrap_for_training(task, num_envs=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.key(0))


def _env(state, i):
    return jax.tree.map(lambda x: x[i], state)


def _stack(*trees):
    """One batch of the trees, as uncommitted arrays like the jitted reset's output: a batch
    committed to a device (mjx.put_data commits) would compile the step a second time."""
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *trees)


def _c_data(model, data):
    c = mujoco.MjData(model)
    for field in ("qpos", "qvel", "mocap_pos"):
        getattr(c, field)[:] = np.asarray(getattr(data, field), np.float64)
    c.eq_active[:] = np.asarray(data.eq_active)
    return c


def _hands(model, c):
    return np.stack([c.xpos[b] + c.xmat[b].reshape(3, 3) @ [0, 0, nm.HAND_OFFSET]
                     for b in (model.body(f"{s}_hand").id for s in nm.HANDS)])


def _physics(task, qpos, qvel=None, hold=(True, False), anchors=None):
    """MJX data of a pose; the holding hands' anchors at their hands (or at ``anchors``)."""
    model = task.scene.mj_model
    c = mujoco.MjData(model)
    c.qpos[:] = qpos
    c.qvel[:] = 0 if qvel is None else qvel
    mujoco.mj_kinematics(model, c)
    c.mocap_pos[:] = _hands(model, c) if anchors is None else anchors
    c.eq_active[:] = hold
    mujoco.mj_forward(model, c)
    return mjx.put_data(model, c)


def _situation(first, physics, **info):
    """The wrapped batch ``first`` with these physics (one per env) and task variables."""
    new_info = dict(first.info)
    for key, values in info.items():
        old = first.info[key]
        new_info[key] = values if key == "rng" else jnp.asarray(values, old.dtype).reshape(
            old.shape)
    return first.replace(physics=_stack(*physics), info=new_info)


def bridge_qpos(k: int, reach: float = BRIDGE_REACH) -> np.ndarray:
    """Upright torso halfway between handholds k−1 and k, the hand that takes k on it and the
    other on k−1 (every angle from the model's inverse kinematics)."""
    depth = math.sqrt(reach ** 2 - (nm.HOLD_SPACING / 2) ** 2)
    root_x = nm.HOLDS[k - 1, 0] + nm.HOLD_SPACING / 2
    root_z = nm.HOLDS[0, 2] - depth - nm.CHEST
    qpos = nm.reset_qpos().copy()
    qpos[:3] = (root_x, root_z, 0.0)
    for hand, dx in ((k % 2, nm.HOLD_SPACING / 2), (1 - k % 2, -nm.HOLD_SPACING / 2)):
        side = nm.HANDS[hand]
        shoulder, elbow = nm.arm_angles_to(dx, depth)
        qpos[nm.ROOT_DOFS + nm.JOINTS.index(f"{side}_shoulder_y")] = shoulder
        qpos[nm.ROOT_DOFS + nm.JOINTS.index(f"{side}_elbow_y")] = elbow
    return qpos


def _action(joints=None, signals=(1.0, 1.0)):
    joints = np.zeros(nm.NUM_JOINTS) if joints is None else joints
    return np.concatenate([joints, signals]).astype(np.float32)


def _rollout(step, state, actions):
    states = [state]
    for action in actions:
        states.append(step(states[-1], jnp.asarray(action, jnp.float32)))
    return states


@pytest.fixture(scope="module")
def random_run(wrapped, first):
    """Thirty steps of random joint offsets from the reset, both grab signals positive (the
    left hand keeps holding; the right one stays far from handhold 1)."""
    _, _, step = wrapped
    rng = np.random.default_rng(0)
    joints = rng.uniform(-PARITY_OFFSET, PARITY_OFFSET, (PARITY_STEPS, 2, nm.NUM_JOINTS))
    actions = np.concatenate([joints, np.ones((PARITY_STEPS, 2, 2))], axis=-1)
    return actions.astype(np.float32), _rollout(step, first, actions)


# --------------------------------------------------------------------------------------------
# Model, specs, reference
# --------------------------------------------------------------------------------------------


def _capsule_mass(length, radius=nm.LIMB_RADIUS):
    return nm.DENSITY * (math.pi * radius ** 2 * length + 4 / 3 * math.pi * radius ** 3)


def test_model_is_mjx_ready_with_the_stated_gibbon(task):
    m = task.scene.mj_model
    mjx.put_model(m)
    assert (m.nq, m.nv, m.nu, m.neq, m.nmocap) == (16, 16, 13, 2, 2)
    assert m.opt.timestep == pytest.approx(1 / 480)
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (m.opt.iterations, m.opt.ls_iterations) == (4, 8) and m.nmat >= 1
    assert not np.any(m.geom_contype | m.geom_conaffinity)
    # planar root, then 13 hinges about y with the stated damping, armature and ranges
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    assert list(m.jnt_type) == [slide, slide] + [hinge] * 14
    np.testing.assert_array_equal(m.jnt_axis[3:], [[0, 1, 0]] * 13)
    np.testing.assert_array_equal(m.dof_damping, [0] * 3 + [0.1] * 13)
    np.testing.assert_array_equal(m.dof_armature, [0] * 3 + [0.01] * 13)
    assert [m.joint(i).name for i in range(3, 16)] == list(nm.JOINTS)
    knee, shoulder = m.joint("left_knee").id, m.joint("right_shoulder_y").id
    np.testing.assert_allclose(m.jnt_range[knee], [0, math.radians(150)], rtol=1e-6)
    assert not m.jnt_limited[shoulder]
    np.testing.assert_allclose(nm.half_ranges()[[0, 2, 3, 7, 9]],
                               np.radians([30, 75, 60, 90, 45]), rtol=1e-6)
    # motors with gear = the PD gains
    np.testing.assert_array_equal(m.actuator_gear[:, 0], nm.GAINS)
    np.testing.assert_array_equal(m.actuator_ctrlrange, [[-1, 1]] * 13)
    # density 700 capsules, 0.4 kg hands of 4 cm, shoulders at y = ±0.16
    assert m.body_mass[m.body("left_thigh").id] == pytest.approx(_capsule_mass(0.12))
    assert m.body_mass[m.body("right_forearm").id] == pytest.approx(_capsule_mass(0.20))
    for side in nm.HANDS:
        assert m.body_mass[m.body(f"{side}_hand").id] == pytest.approx(0.4)
        assert m.geom_size[m.geom(f"{side}_hand").id, 0] == pytest.approx(0.02)
    np.testing.assert_allclose(m.body_pos[m.body("left_upper_arm").id], [0, 0.16, 0.1])
    np.testing.assert_allclose(m.body_pos[m.body("right_upper_arm").id], [0, -0.16, 0.1])
    # 0.63 m tall standing straight (all angles zero)
    c = mujoco.MjData(m)
    mujoco.mj_forward(m, c)
    top = c.geom_xpos[m.geom("head").id, 2] + nm.HEAD_RADIUS
    bottom = c.geom_xpos[m.geom("left_foot").id, 2] - nm.LIMB_RADIUS
    assert top - bottom == pytest.approx(0.63, abs=1e-6)
    # grabs: one connect per hand, pinning the hand centre to its mocap anchor
    assert list(m.eq_type) == [mujoco.mjtEq.mjEQ_CONNECT] * 2 and not np.any(m.eq_active0)
    np.testing.assert_allclose(m.eq_data[:, :6], [[0, 0, 0.04, 0, 0, 0]] * 2)


def test_specs_and_config_errors(task):
    assert {k: s.shape for k, s in task.obs_spec.target.items()} == {"noisy_state": (71,)}
    assert {k: s.shape for k, s in task.obs_spec.privileged.items()} == {"state": (71,)}
    assert task.action_spec.size == 15 and not task.action_spec.discrete
    assert task.episode_length == 1000 and task.can_render
    assert registry.task_class("noisy_monkey") is nm.NoisyMonkey
    with pytest.raises(ValueError, match="noise_std"):
        registry.make("noisy_monkey", noise_std=-0.1)
    with pytest.raises(ValueError, match="episode_length"):
        registry.make("noisy_monkey", episode_length=0)
    assert float(task.score({"max": {"max_handholds_grabbed": jnp.float32(4.0)}})) == 4.0


def test_shipped_reference_is_what_the_script_generates():
    shipped = reference_script.load_shipped()
    np.testing.assert_array_equal(shipped, reference_script.reference())
    assert shipped.shape == (478, 3) and shipped.dtype == np.float32
    np.testing.assert_allclose(shipped[0], [0, 0, 0.6], atol=1e-7)
    np.testing.assert_array_equal(shipped[:, 1], 0.0)
    # always 0.5 m from a handhold (its pivot), never closer to any
    distance = np.linalg.norm(shipped[:, None, [0, 2]] - nm.HOLDS[None, :, [0, 2]], axis=-1)
    np.testing.assert_allclose(distance.min(axis=1), 0.5, atol=1e-5)
    # energy conserved: the turning points are halfway between handholds, all at one height
    theta0 = math.asin(0.65 / 1.0)
    assert shipped[:, 2].max() == pytest.approx(1.1 - 0.5 * math.cos(theta0), abs=2e-4)
    assert shipped[:, 2].min() == pytest.approx(0.6, abs=1e-4)
    speed = np.linalg.norm(np.diff(shipped.astype(np.float64), axis=0), axis=1) * 60
    assert speed.max() == pytest.approx(math.sqrt(2 * 9.81 * 0.5 * (1 - math.cos(theta0))),
                                        rel=0.01)
    assert shipped[-61, 0] == pytest.approx(9.5 * 0.65, abs=0.02)   # last swing ends halfway


# --------------------------------------------------------------------------------------------
# Reset and observations
# --------------------------------------------------------------------------------------------


def test_reset_is_the_deterministic_hanging_pose(task, first):
    assert np.all(first.is_first) and np.all(first.reward == 0)
    task.obs_spec.check(first.obs, (2,))
    qpos = np.asarray(first.physics.qpos)
    np.testing.assert_array_equal(qpos[0], qpos[1])
    np.testing.assert_allclose(qpos[0, :3], [0, 0.6, 0])
    np.testing.assert_allclose(np.degrees(qpos[0, [5, 8]]), [110, 110], rtol=1e-5)
    np.testing.assert_array_equal(first.physics.eq_active, [[True, False]] * 2)
    hands = np.asarray(jax.vmap(lambda d: nm.hand_positions(task.scene, d))(first.physics))
    np.testing.assert_allclose(hands[:, 0], [nm.HOLDS[0]] * 2, atol=1e-6)
    np.testing.assert_allclose(first.physics.mocap_pos[:, 0], hands[:, 0])
    state = np.asarray(first.obs["privileged"]["state"][0])
    assert state[0] == pytest.approx(0.5, abs=1e-5)          # both hands 0.5 m above the torso
    np.testing.assert_array_equal(state[1:4], 0.0)
    np.testing.assert_array_equal(state[45:47], [1.0, 0.0])
    np.testing.assert_allclose(state[47:53], [0, 0.16, 0.5, 0.65, -0.16, 0.5], atol=1e-5)
    reference = reference_script.load_shipped()
    np.testing.assert_allclose(state[53:56], reference[1] - [0, 0, 0.6], atol=1e-6)
    np.testing.assert_allclose(state[68:71], reference[26] - [0, 0, 0.6], atol=1e-6)
    # the clean state is the same in both envs, the noise is not
    np.testing.assert_array_equal(first.obs["privileged"]["state"][1], state)
    noisy = np.asarray(first.obs["target"]["noisy_state"])
    assert not np.array_equal(noisy[0], noisy[1])
    np.testing.assert_array_equal(first.info["next_hold"], [1, 1])
    np.testing.assert_array_equal(first.info["sim_state"][0, :16], qpos[0])
    assert first.info["sim_state"].shape == (2, 44)


@pytest.fixture(scope="module")
def noise_samples(task, first):
    raw = nm.raw_quantities(task.scene, _env(first.physics, 0), jnp.int32(0), jnp.int32(1))
    keys = jax.random.split(jax.random.key(7), NOISE_SAMPLES)
    noisy = jax.jit(jax.vmap(lambda key: nm.observe(raw, key, SIGMA)))(keys)
    return raw, noisy


def test_noise_has_the_stated_standard_deviation_per_component(noise_samples):
    raw, obs = noise_samples
    clean = np.asarray(obs["privileged"]["state"][0])
    diff = np.asarray(obs["target"]["noisy_state"]) - clean
    std = diff.std(axis=0)
    # components that are a raw quantity plus its noise: σ exactly
    for block in (slice(1, 4), slice(4, 6), slice(32, 45)):
        np.testing.assert_allclose(std[block], SIGMA, rtol=0.05)
        np.testing.assert_allclose(diff[:, block].mean(axis=0), 0.0, atol=0.005)
    np.testing.assert_array_equal(diff[:, 45:47], 0.0)            # grab flags stay clean
    # the others, to first order: σ times the norm of the feature's gradient in the raw values
    # (e.g. σ√2 for the hand height, σ|cos q| for sin q); sin and cos at q = 0 are second-order
    noised = [f for f in nm.Raw._fields if f != "grab"]

    def features(values):
        return nm.state_features(raw._replace(**dict(zip(noised, values))))

    jacobian = jax.jacfwd(features)([getattr(raw, f) for f in noised])
    gain = np.sqrt(sum(np.square(np.asarray(j).reshape(71, -1)).sum(1) for j in jacobian))
    expected = SIGMA * gain
    # [0] at the reset, both hands at one height: the larger of two N(0, σ²) draws, variance
    # σ²(1 − 1/π), minus the torso's: σ√(2 − 1/π) (no first-order answer at the tie)
    assert std[0] == pytest.approx(SIGMA * math.sqrt(2 - 1 / math.pi), rel=0.05)
    expected[0] = 0.0
    first_order = expected > 0.01
    assert first_order.sum() > 50
    np.testing.assert_allclose(std[first_order], expected[first_order], rtol=0.08)


def test_noisy_state_is_the_clean_features_of_noised_raw_values(task, wrapped, first):
    """Information structure: two envs with the same rng, env 1's torso moved 10 cm: after a
    step each noisy state is the features of that env's own raw values plus one and the same
    noise draw, so the privileged change reaches the target stream only as itself."""
    _, _, step = wrapped
    qpos = nm.reset_qpos()
    moved = qpos.copy()
    moved[0] += 0.1
    state = _situation(first, [_physics(task, qpos), _physics(task, moved)],
                       rng=jnp.stack([first.info["rng"][0]] * 2))
    after = step(state, jnp.asarray(np.stack([_action()] * 2)))
    noise_key = jax.random.split(state.info["rng"][0])[0]
    draws = []
    for i in range(2):
        data = _env(after.physics, i)
        raw = nm.raw_quantities(task.scene, data, after.info["t"][i], after.info["next_hold"][i])
        np.testing.assert_allclose(after.obs["privileged"]["state"][i], nm.state_features(raw),
                                   atol=1e-6)
        draw = nm.noise_draw(noise_key, raw, SIGMA)
        np.testing.assert_allclose(after.obs["target"]["noisy_state"][i],
                                   nm.state_features(nm.add(raw, draw)), atol=1e-6)
        draws.append(draw)
    for a, b in zip(draws[0], draws[1]):
        np.testing.assert_array_equal(a, b)
    clean = np.asarray(after.obs["privileged"]["state"])
    noisy = np.asarray(after.obs["target"]["noisy_state"])
    assert np.abs(clean[0, 47:] - clean[1, 47:]).max() > 0.05      # the offsets changed
    np.testing.assert_allclose(noisy[0, 1:4] - clean[0, 1:4], noisy[1, 1:4] - clean[1, 1:4],
                               atol=1e-6)


# --------------------------------------------------------------------------------------------
# Physics and reward
# --------------------------------------------------------------------------------------------


def _c_replay(task, start, actions, env):
    """C MuJoCo from env ``env`` of ``start``, the same PD torques on each substep: per control
    step the qpos and the last substep's PD error."""
    model = task.scene.mj_model
    c = _c_data(model, _env(start.physics, env))
    half = nm.half_ranges().astype(np.float64)
    qpos, errors = [], []
    for action in actions:
        target = c.qpos[3:] + action[env, :13] * half
        for _ in range(nm.SUBSTEPS):
            c.ctrl[:] = np.clip(target - c.qpos[3:] - 0.1 * c.qvel[3:], -1, 1)
            mujoco.mj_step(model, c)
        qpos.append(c.qpos.copy())
        errors.append(c.ctrl.copy())
    return np.array(qpos), np.array(errors)


def test_rollout_matches_c_mujoco(task, random_run):
    actions, states = random_run
    for env in range(2):
        c_qpos, _ = _c_replay(task, states[0], actions, env)
        mjx_qpos = np.array([np.asarray(s.physics.qpos[env]) for s in states[1:]])
        errors = np.abs(c_qpos - mjx_qpos).max(axis=1)
        assert errors.max() < TOL_QPOS, errors
    # it did move, and the left hand stayed on its handhold throughout
    assert np.abs(mjx_qpos[-1] - mjx_qpos[0]).max() > 0.3
    hands = np.array([np.asarray(nm.hand_positions(task.scene, _env(s.physics, 0)))
                      for s in states[1:]])
    assert np.linalg.norm(hands[:, 0] - nm.HOLDS[0], axis=1).max() < 0.01
    for s in states[1:]:
        np.testing.assert_array_equal(s.physics.eq_active, [[True, False]] * 2)


def _expected_reward(task, state, error):
    """The reward formula (docs/tasks.md §5.7) in numpy from one env's state after a step."""
    model = task.scene.mj_model
    data = state.physics
    qpos, qvel = np.asarray(data.qpos, np.float64), np.asarray(data.qvel, np.float64)
    c = mujoco.MjData(model)
    c.qpos[:] = qpos
    mujoco.mj_kinematics(model, c)
    torso, hands = c.xpos[model.body("torso").id], _hands(model, c)
    t, k = int(state.info["t"]), int(state.info["next_hold"])
    hold = np.asarray(data.eq_active)
    flying = k % 2
    tracking = -4 * np.sum((torso - reference_script.load_shipped()[t]) ** 2)
    in_flight = not hold[flying]
    reaching = -0.1 * np.sum((hands[flying] - nm.HOLDS[k]) ** 2) if in_flight else 0.0
    pitch = abs(qpos[2])
    posture = 0.7 - pitch if pitch >= 0.7 else 0.0
    shoulder = qvel[3 + nm.JOINTS.index(f"{nm.HANDS[flying]}_shoulder_y")]
    arm_speed = -0.1 * abs(shoulder) if in_flight else 0.0
    knees = qpos[3 + np.array(nm.KNEES)]
    knee = -0.1 * np.sum(np.abs(knees - math.radians(110)))
    speeds = np.clip(0.1 * qvel[3:], -5, 5)
    action = -0.01 * (np.sum(error ** 2) + np.sum(np.abs(speeds)))
    return math.exp(tracking + reaching + posture + arm_speed + knee + action)


def test_reward_equals_the_formula(task, random_run):
    actions, states = random_run
    _, errors = _c_replay(task, states[0], actions, 0)
    for step in (4, 17, PARITY_STEPS - 1):
        after = _env(states[step + 1], 0)
        expected = _expected_reward(task, after, errors[step])
        assert float(after.reward) == pytest.approx(expected, rel=2e-3, abs=1e-6)
    rewards = np.array([float(s.reward[0]) for s in states[1:]])
    assert rewards.max() > 0.1 and np.ptp(rewards) > 0.05   # not a constant


# --------------------------------------------------------------------------------------------
# Grabs, progress and endings
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bridge_run(task, wrapped, first):
    """The bridge pose at handholds 0 and 1, the left hand holding 0 (held 20 steps), the right
    hand on 1. Env 0: the right hand grabs (signal +), then signals release at once while the
    left keeps holding. Env 1: the right hand's signal is negative: no grab. 40 steps."""
    _, _, step = wrapped
    physics = _physics(task, bridge_qpos(1))
    state = _situation(first, [physics, physics], t=[100, 100], next_hold=[1, 1],
                       hold_steps=[[20, 0], [20, 0]])
    actions = [np.stack([_action(signals=(1, 1)), _action(signals=(1, -1))])]
    actions += [np.stack([_action(signals=(1, -1)), _action(signals=(1, -1))])] * 39
    return state, _rollout(step, state, actions)


def test_a_grab_attaches_the_hand_and_a_release_frees_it(task, bridge_run):
    start, states = bridge_run
    hold = np.array([np.asarray(s.physics.eq_active) for s in states])
    hands = np.array([np.asarray(jax.vmap(lambda d: nm.hand_positions(task.scene, d))(
        s.physics)) for s in states])
    # env 0: grabbed on the first step, the anchor where the hand was
    assert hold[1, 0].tolist() == [True, True]
    np.testing.assert_allclose(states[1].physics.mocap_pos[0, 1], hands[1, 0, 1], atol=1e-6)
    assert np.linalg.norm(hands[1, 0, 1] - nm.HOLDS[1]) < 0.05
    # held for exactly 15 steps despite the release signal, then let go
    assert np.all(hold[1:16, 0, 1]) and not np.any(hold[16:, 0, 1])
    np.testing.assert_array_equal(states[15].info["hold_steps"][0], [35, 14])
    anchor = np.asarray(states[1].physics.mocap_pos[0, 1])
    attached = np.linalg.norm(hands[1:16, 0, 1] - anchor, axis=1)
    assert attached.max() < 0.01, attached                  # it follows its anchor
    assert np.linalg.norm(hands[-1, 0, 1] - anchor) > 0.1   # free, it swings away
    # env 1 never grabbed, but the progress counted all the same
    assert not np.any(hold[:, 1, 1])
    np.testing.assert_array_equal(states[1].info["next_hold"], [2, 2])
    np.testing.assert_array_equal(states[1].metrics["handhold_reached"], [1, 1])
    assert np.all(states[1].reward > 10) and np.all(states[1].reward <= 11)
    assert not np.any([s.metrics["handhold_reached"] for s in states[2:]])
    # the left hand let go neither: it holds handhold 0 throughout
    assert np.all(hold[:, :, 0])


def test_progress_needs_the_hand_within_five_centimetres(task, wrapped, first):
    """The bridge with the right hand 4 cm (env 0) or 7 cm (env 1) short of handhold 1."""
    _, _, step = wrapped
    physics = []
    for short in (0.04, 0.07):
        qpos = bridge_qpos(1)
        qpos[0] -= short   # torso and hands move back; the left hand's anchor follows
        physics.append(_physics(task, qpos))
    state = _situation(first, physics, next_hold=[1, 1])
    after = step(state, jnp.asarray(np.stack([_action(signals=(1, 1))] * 2)))
    np.testing.assert_array_equal(after.info["next_hold"], [2, 1])
    np.testing.assert_array_equal(after.physics.eq_active[:, 1], [True, False])


def test_forced_release_after_240_steps(task, wrapped, first):
    """The left hand has held 238 steps (env 0) or 100 (env 1); the signals say hold on."""
    _, _, step = wrapped
    physics = _physics(task, nm.reset_qpos())
    state = _situation(first, [physics, physics], hold_steps=[[238, 0], [100, 0]])
    action = jnp.asarray(np.stack([_action(signals=(1, 1))] * 2))
    once = step(state, action)
    twice = step(once, action)
    np.testing.assert_array_equal(once.physics.eq_active[:, 0], [True, True])
    np.testing.assert_array_equal(once.info["hold_steps"][:, 0], [239, 101])
    np.testing.assert_array_equal(twice.physics.eq_active[:, 0], [False, True])


def test_each_ending_sets_is_terminal(task, wrapped, first):
    _, _, step = wrapped
    length = reference_script.load_shipped().shape[0]
    hang = _physics(task, nm.reset_qpos())
    action = jnp.asarray(np.stack([_action()] * 2))
    # the reference runs out: t reaches L − 30 (env 0), one step before that (env 1)
    state = step(_situation(first, [hang, hang], t=[length - 31, length - 32]), action)
    np.testing.assert_array_equal(state.terminated, [True, False])
    # the last handhold reached: the left hand onto handhold 10 (env 0), onto 9 (env 1)
    physics = [_physics(task, bridge_qpos(10), hold=(False, True)),
               _physics(task, bridge_qpos(9), hold=(True, False))]
    state = step(_situation(first, physics, next_hold=[10, 9], t=[300, 300]), action)
    np.testing.assert_array_equal(state.info["next_hold"], [11, 10])
    np.testing.assert_array_equal(state.terminated, [True, False])
    # falling free more than 0.6 m below the next handhold (env 0); the same pose holding on
    low = nm.reset_qpos().copy()
    low[1] = 0.3
    falling = np.zeros(16)
    falling[1] = -1.0
    physics = [_physics(task, low, falling, hold=(False, False)),
               _physics(task, low, falling, hold=(True, False))]
    state = step(_situation(first, physics), action)
    np.testing.assert_array_equal(state.terminated, [True, False])
    assert np.all(state.is_last == state.terminated)


# --------------------------------------------------------------------------------------------
# Solvability and video
# --------------------------------------------------------------------------------------------


def test_the_scripted_controller_reaches_three_handholds(task, wrapped, first):
    """experiments.monkey_controller's tuned controller (on the clean state) through the task,
    until its episode ends; the episode's score is the handholds reached."""
    _, _, step = wrapped
    act = jax.jit(jax.vmap(lambda data, k: monkey_controller.act(
        task.scene, data, k, jnp.asarray(monkey_controller.TUNED))))
    state, score = first, None
    for _ in range(task.scene.reference_length):
        state = step(state, act(state.physics, state.info["next_hold"]))
        if bool(state.info["episode_done"][0]):
            score = float(state.info["last_episode"]["score"][0])
            reached = int(state.info["next_hold"][0])
            break
    assert score is not None and score == reached
    assert reached >= 3, reached


def test_render_gives_side_view_frames(task, first):
    frames = np.asarray(task.render(first, 64, 64))
    assert frames.shape == (2, 64, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 10
    hold = np.array(nm.COLORS["hold"][:3]) * 255
    body = np.array(nm.COLORS["body"][:3]) * 255
    for colour in (hold, body):   # shaded by at most the headlight: same hue, darker
        direction = colour / np.linalg.norm(colour)
        pixels = frames[0].reshape(-1, 3).astype(float)
        cosine = pixels @ direction / (np.linalg.norm(pixels, axis=1) + 1e-9)
        assert (cosine > 0.999).sum() >= 2
