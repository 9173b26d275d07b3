"""``blind_deaf_piano`` (tasks.md §5.3): the two MJX Shadow Hands and the 44-key piano, on CPU.

One compiled step serves every dynamic test: the task through the training wrappers, two envs
(the same function test_all_envs compiles, so the persistent compilation cache serves both).
Tests that compare two situations put them in the two envs of one batch. Keys are driven
through ``qfrc_applied`` on their hinges (it stays in ``mjx.Data`` from step to step), so the
piano logic is checked without steering a hand onto a key. The reward terms are recomputed
here in NumPy from the recorded physics, by their formulas, not through the task's functions.
"""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import assets, registry
from envs_mjx.core import wrap_for_training
from envs_mjx.tasks import blind_deaf_piano as piano

# with test_all_envs[blind_deaf_piano] on one xdist worker (README runs pytest with --dist
# loadgroup): both compile the same two-env wrapped step
pytestmark = pytest.mark.xdist_group("blind_deaf_piano")

NUM_ENVS = 2
PARITY_STEPS = 5
# MJX in float32 against C MuJoCo in float64 on the same model and controls, largest |qpos|
# difference (m or rad) over 5 control steps (50 physics steps) of contact-free random actions
# from the reset: up to 2.3e-3 over six seeds. Nearly all of it is MJX's line search stopping
# at 8 steps on the friction-loss constraints of the hand joints (with 16 it is below 1e-5).
TOL_QPOS = 5e-3
KEY_TORQUE = 0.5        # N m on a key hinge: 3 times the spring's torque at the key's bottom
LIFT = 1.0              # the forearm_ty action that raises both hands to the top of their slide


@pytest.fixture(scope="module")
def task():
    return registry.make("blind_deaf_piano")


@pytest.fixture(scope="module")
def wrapped(task):
    env = wrap_for_training(task, num_envs=NUM_ENVS)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.key(0))


# --------------------------------------------------------------------------------------------
# Names looked up in the C model, NumPy formulas
# --------------------------------------------------------------------------------------------


def _key_joint(model, key):
    return model.joint(piano.key_name(key))


def _lifted_action(task, batch=NUM_ENVS):
    """Zero action with both forearms raised (the hands keep clear of the keys)."""
    action = np.zeros((batch, task.action_spec.size), np.float32)
    for side in piano.HANDS:
        action[:, _actuator(task, side, "forearm_ty")] = LIFT
    return action


def _half_torque(task, key):
    """The hinge torque whose spring equilibrium is half of the key's travel."""
    bottom = _key_joint(task.mj_model, key).range[1]
    return piano.KEY_STIFFNESS * (bottom / 2 - piano.KEY_SPRINGREF)


def _actuator(task, side, name):
    return task.mj_model.actuator(f"{side}_{name}").id


def _with_key_torques(task, state, torques):
    """``state`` with ``torques[env] = {key: N m}`` on the key hinges (all other keys 0)."""
    dof = {k: _key_joint(task.mj_model, k).dofadr[0] for k in range(22, 66)}
    qfrc = np.zeros(state.physics.qfrc_applied.shape, np.float32)
    for env, per_key in enumerate(torques):
        for key, torque in per_key.items():
            qfrc[env, dof[key]] = torque
    return state.replace(physics=state.physics.replace(qfrc_applied=jnp.asarray(qfrc)))


def _env(tree, i):
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def _tol(x, lower, upper, margin):
    distance = np.maximum(lower - x, 0.0) + np.maximum(x - upper, 0.0)
    return np.where(distance == 0.0, 1.0, 0.1 ** ((distance / margin) ** 2))


def _key_angles(model, qpos):
    """(88,) angle of every key clipped to its range, 0 for the fixed ones; (88,) maxima."""
    angles, maxima = np.zeros(piano.NUM_KEYS), np.zeros(piano.NUM_KEYS)
    for key in range(piano.NUM_KEYS):
        name = piano.key_name(key)
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0:
            joint = model.joint(name)
            maxima[key] = joint.range[1]
            angles[key] = np.clip(qpos[joint.qposadr[0]], 0.0, joint.range[1])
    return angles, maxima


def _pressed(angles, maxima):
    return (maxima > 0) & (np.abs(angles - maxima) <= math.radians(0.5))


def _rollout(step, state, actions, torques_of=None):
    states = [state]
    for t, action in enumerate(actions):
        if torques_of is not None:
            states[-1] = torques_of(t, states[-1])
        states.append(step(states[-1], jnp.asarray(action)))
    return states


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def test_the_model_goes_to_mjx_and_has_the_specified_sizes(task):
    model = task.mj_model
    mjx.put_model(model)
    target, privileged = task.obs_spec.target, task.obs_spec.privileged
    assert {k: s.shape[0] for k, s in target.items()} == {"lh_joints_pos": 23,
                                                          "rh_joints_pos": 23}
    assert {k: s.shape[0] for k, s in privileged.items()} == {
        "goal": 979, "fingering": 10, "piano_state": 88, "piano_sustain_state": 1,
        "prev_action": 39, "prev_reward": 1}
    assert sum(s.shape[0] for s in privileged.values()) == 1118
    assert task.action_spec.size == 39 and model.nu == 38
    assert task.episode_length == task.song.length == 158
    hinged = [k for k in range(piano.NUM_KEYS)
              if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, piano.key_name(k)) >= 0]
    assert hinged == list(range(22, 66))       # C3 - 5 .. A5 + 5: 44 keys
    for removed in piano.REMOVED_JOINTS:
        for side in piano.HANDS:
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{side}_{removed}") < 0
    colliding = [model.geom(g).name for g in range(model.ngeom)
                 if model.geom_contype[g] or model.geom_conaffinity[g]]
    tips = [f"{side}_{tip}_tip" for side in piano.HANDS for tip in piano.FINGERTIPS]
    assert sorted(colliding) == sorted(tips + ["rh_forearm_box", "lh_forearm_box"]
                                       + [piano.key_name(k) for k in hinged])
    assert {int(model.geom(name).type[0]) for name in tips} == {int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    assert model.nmesh == 0
    # every fingertip-key pair reaches the narrow phase; only the contacts are capped
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs") < 0
    assert model.numeric("max_contact_points").data[0] == 20
    hand_bodies = [b for b in range(model.nbody) if model.body(b).name[:3] in ("rh_", "lh_")]
    assert len(hand_bodies) > 40 and np.all(model.body_gravcomp[hand_bodies] == 1.0)


def test_the_reset_is_the_rest_pose_with_the_forearms_in_place(task, first):
    data = mujoco.MjData(task.mj_model)
    data.qpos[:] = _env(first.physics, 0).qpos
    mujoco.mj_kinematics(task.mj_model, data)
    for side, y in (("rh", 0.15), ("lh", -0.15)):
        np.testing.assert_allclose(data.body(f"{side}_forearm").xpos, (0.4, y, 0.13), atol=1e-6)
    np.testing.assert_array_equal(first.physics.qpos[0], first.physics.qpos[1])


# --------------------------------------------------------------------------------------------
# Parity with C MuJoCo
# --------------------------------------------------------------------------------------------


def _contact_free_actions(task, rng, steps):
    """Random actions that keep every geom apart: fingers and thumbs near straight (action
    -0.7 ± 0.3), wrists ±0.3 about their centres, forearms raised and held about their reset
    position along the keyboard (the centre of that slide's range would bring the two forearms
    together)."""
    model = task.mj_model
    action = rng.uniform(-0.3, 0.3, (steps, NUM_ENVS, task.action_spec.size)).astype(np.float32)
    for i in range(model.nu):
        name = model.actuator(i).name
        if "_A_" in name and "WRJ" not in name:     # the finger and thumb servos
            action[..., i] -= 0.7
    for side in piano.HANDS:
        action[..., _actuator(task, side, "forearm_ty")] = LIFT
        tx = _actuator(task, side, "forearm_tx")
        action[..., tx] = -task._ctrl_centre[tx] / task._ctrl_half[tx] + action[..., tx] / 3
    return np.clip(action, -1.0, 1.0)


def test_a_short_random_rollout_agrees_with_c_mujoco(task, wrapped, first):
    """Contact-free, so that the comparison is of the joint dynamics (servos, tendon coupling,
    friction loss, limits, gravity compensation, key springs) rather than of where two
    narrow phases put a grazing contact: MJX's capsule-box test misses some contacts that C
    finds where a fingertip's end meets a key's side edge."""
    _, _, step = wrapped
    actions = _contact_free_actions(task, np.random.default_rng(0), PARITY_STEPS)
    states = _rollout(step, first, actions)
    model = task.mj_model
    for env in range(NUM_ENVS):
        start = _env(states[0].physics, env)
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = start.qpos, start.qvel
        worst, contacts = 0.0, 0
        for t in range(PARITY_STEPS):
            data.ctrl[:] = np.asarray(task.ctrl(jnp.asarray(actions[t, env])))
            for _ in range(piano.SUBSTEPS):
                mujoco.mj_step(model, data)
                contacts = max(contacts, data.ncon)
            worst = max(worst, np.abs(data.qpos - _env(states[t + 1].physics, env).qpos).max())
        assert contacts == 0
        assert worst < TOL_QPOS, f"env {env}: largest |qpos| difference {worst:.2e}"
    hands = np.concatenate([states[-1].obs["target"]["rh_joints_pos"],
                            states[-1].obs["target"]["lh_joints_pos"]], axis=-1)
    assert np.abs(hands - np.concatenate([states[0].obs["target"]["rh_joints_pos"],
                                          states[0].obs["target"]["lh_joints_pos"]],
                                         axis=-1)).max() > 0.2   # the hands did move


# --------------------------------------------------------------------------------------------
# Keys and observations
# --------------------------------------------------------------------------------------------


def test_a_key_driven_down_reads_pressed_and_moves_piano_state(task, wrapped, first):
    """Env 0: middle C pushed to its bottom; env 1: the same key pushed towards half travel."""
    _, _, step = wrapped
    key = 39
    state = _with_key_torques(task, first, [{key: KEY_TORQUE}, {key: _half_torque(task, key)}])
    after = step(state, jnp.asarray(_lifted_action(task)))
    piano_state = np.asarray(after.obs["privileged"]["piano_state"])
    joint = _key_joint(task.mj_model, key)
    bottom = joint.range[1]
    angle = np.asarray(after.physics.qpos[:, joint.qposadr[0]])
    # the soft joint limit lets a key driven hard go a little past its bottom; it reads 1
    assert angle[0] >= bottom - math.radians(0.5)
    assert piano_state[0, key] == pytest.approx(1.0, abs=math.radians(0.5) / bottom)
    assert 0.2 < piano_state[1, key] < 0.8 and abs(angle[1] - bottom) > math.radians(0.5)
    others = np.delete(piano_state, key, axis=1)
    assert np.abs(others).max() < 0.05
    # the pure functions read the same key as pressed, and only it
    for env, expected in ((0, True), (1, False)):
        angles = piano.key_angles(task.ids, after.physics.qpos[env])
        pressed = np.asarray(piano.pressed_keys(task.ids, angles))
        assert pressed[key] == expected and pressed.sum() == expected


def test_the_pressed_threshold_is_half_a_degree_of_the_bottom(task):
    key = 41
    joint = _key_joint(task.mj_model, key)
    for below, expected in ((0.49, True), (0.51, False), (0.0, True), (-0.3, True)):
        qpos = np.zeros(task.mj_model.nq, np.float32)
        qpos[joint.qposadr[0]] = joint.range[1] - math.radians(below)
        angles = piano.key_angles(task.ids, jnp.asarray(qpos))
        assert bool(piano.pressed_keys(task.ids, angles)[key]) == expected, below
    assert not np.asarray(piano.pressed_keys(task.ids, piano.key_angles(
        task.ids, jnp.full(task.mj_model.nq, 1.0))))[:22].any()   # fixed keys never press


def _check_rows(task, privileged, t):
    """The goal and fingering observations of one env at song position ``t``."""
    goal, fingers = task.song.goal, task.song.finger_keys
    rows = np.zeros((piano.LOOKAHEAD + 1, piano.NUM_KEYS + 1), np.float32)
    part = goal[t:t + piano.LOOKAHEAD + 1]
    rows[:len(part)] = part
    np.testing.assert_array_equal(privileged["goal"], rows.reshape(-1), err_msg=f"t={t}")
    np.testing.assert_array_equal(privileged["fingering"], (fingers[t] >= 0).astype(np.float32),
                                  err_msg=f"t={t}")


def test_goal_and_fingering_are_the_tables_rows_t_to_t_plus_10(task, wrapped, first):
    _, _, step = wrapped
    for env in range(NUM_ENVS):
        _check_rows(task, _env(first.obs["privileged"], env), 0)
    # env 1 is put near the end of the song, so the rows past it show as zeros; it stops one
    # step short of the end (the wrapper would reset it there)
    start = np.asarray([0, task.song.length - 4], np.int32)
    state = first.replace(info={**first.info, "t": jnp.asarray(start)})
    action = jnp.asarray(_lifted_action(task))
    for k in range(1, 4):
        state = step(state, action)
        for env in range(NUM_ENVS):
            assert int(state.info["t"][env]) == start[env] + k
            _check_rows(task, _env(state.obs["privileged"], env), int(start[env]) + k)


def test_the_target_stream_holds_no_key_goal_or_score_information(task, wrapped, first):
    """Both envs take the same contact-free hand actions; env 1 has another song position and
    another pedal command, and from the third step on its keys are driven down. Its privileged
    observations differ; the target ones are exactly the hands' joint positions. They are equal
    to the bit while only the song and the pedal differ, and within 1e-3 rad once the keys move:
    the keys' limit constraints share one constraint solve with the hands' friction loss, which
    MJX's 8 line-search steps leave short of convergence, so a moving key changes the hands'
    solve by that much (with 16 steps the difference is at float32 rounding)."""
    _, _, step = wrapped
    actions = _contact_free_actions(task, np.random.default_rng(1), 4)
    actions[:, 1] = actions[:, 0]
    actions[:, :, -1] = np.asarray([-1.0, 1.0])[None]
    state = first.replace(info={**first.info, "t": jnp.asarray([0, 60], jnp.int32)})
    for t in range(4):
        keys_driven = t >= 2
        if keys_driven:
            state = _with_key_torques(task, state, [{}, {30 + t: KEY_TORQUE, 50: KEY_TORQUE}])
        state = step(state, jnp.asarray(actions[t]))
        for key, value in state.obs["target"].items():
            np.testing.assert_allclose(value[0], value[1], rtol=0,
                                       atol=1e-3 if keys_driven else 0.0, err_msg=key)
        differing = ["goal", "piano_sustain_state", "prev_action"]
        if keys_driven:
            differing += ["piano_state", "prev_reward"]
        for key in differing:
            value = np.asarray(state.obs["privileged"][key])
            assert not np.array_equal(value[0], value[1]), (t, key)
    assert set(state.obs["target"]) == {"lh_joints_pos", "rh_joints_pos"}
    qpos = np.asarray(state.physics.qpos[0])
    model = task.mj_model
    for side in piano.HANDS:
        addresses = [model.jnt_qposadr[j] for j in range(model.njnt)
                     if model.joint(j).name.startswith(f"{side}_")]
        np.testing.assert_array_equal(state.obs["target"][f"{side}_joints_pos"][0],
                                      qpos[addresses].astype(np.float32))


# --------------------------------------------------------------------------------------------
# Reward terms and F1
# --------------------------------------------------------------------------------------------


def _forearm_overlap_qpos(task, qpos, overlap=0.004):
    """``qpos`` with both forearm_tx slides moved so the forearm boxes overlap by ``overlap`` m
    along the keyboard (world y)."""
    model = task.mj_model
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    box = {side: model.geom(f"{side}_forearm_box").id for side in piano.HANDS}
    half = {side: np.abs(data.geom_xmat[g].reshape(3, 3)[1]) @ model.geom_size[g]
            for side, g in box.items()}
    gap = data.geom_xpos[box["rh"], 1] - data.geom_xpos[box["lh"], 1] - half["rh"] - half["lh"]
    direction = -piano.forearm_axes()[0][1]     # world y per unit of forearm_tx
    shift = (gap + overlap) / 2
    qpos = qpos.copy()
    qpos[model.joint("rh_forearm_tx").qposadr[0]] += -shift / direction
    qpos[model.joint("lh_forearm_tx").qposadr[0]] += shift / direction
    return qpos


@pytest.fixture(scope="module")
def recorded_step(task, wrapped, first):
    """One step from song position 10 with random hand actions. Env 0: a due key held at about
    half travel, pedal down, forearms apart. Env 1: the same key fully down plus a key that is
    not due, pedal up, the forearms overlapping and driven towards each other."""
    _, _, step = wrapped
    t = 10
    due = np.flatnonzero(task.song.goal[t, :piano.NUM_KEYS])
    wrong = int(max(set(range(22, 66)) - set(due)))
    state = first.replace(info={**first.info, "t": jnp.full(NUM_ENVS, t, jnp.int32)})
    qpos = np.asarray(state.physics.qpos).copy()
    qpos[1] = _forearm_overlap_qpos(task, qpos[1])
    state = state.replace(physics=state.physics.replace(qpos=jnp.asarray(qpos)))
    state = _with_key_torques(task, state, [{int(due[0]): _half_torque(task, int(due[0]))},
                                            {int(due[0]): KEY_TORQUE, wrong: KEY_TORQUE}])
    action = np.random.default_rng(2).uniform(-1, 1, (NUM_ENVS, 39)).astype(np.float32)
    action[:, -1] = (0.5, -0.5)
    for side in piano.HANDS:   # env 1's forearm servos push on into each other
        action[1, _actuator(task, side, "forearm_tx")] = 0.0
    return t, action, state, step(state, jnp.asarray(action))


def _expected_terms(task, t, action, physics):
    model = task.mj_model
    goal, finger_keys = task.song.goal[t], task.song.finger_keys[t]
    angles, maxima = _key_angles(model, physics.qpos)
    due = goal[:piano.NUM_KEYS] > 0
    normalized = angles / np.where(maxima > 0, maxima, 1.0)
    key_press = (0.5 * _tol(1.0 - normalized[due], 0.0, 0.05, 0.5).mean()
                 + 0.5 * (not _pressed(angles, maxima)[~due].any()))
    pedal_down = float((action[-1] + 1) / 2 >= 0.5)
    distances = []
    for finger in np.flatnonzero(finger_keys >= 0):
        side, tip = piano.HANDS[finger // 5], piano.FINGERTIPS[finger % 5]
        key_geom = model.geom(piano.key_name(int(finger_keys[finger])))
        size = model.geom_size[key_geom.id]
        point = physics.geom_xpos[key_geom.id] + (0.35 * size[0], 0.0, 0.5 * size[2])
        tip_site = model.site(f"{side}_{tip}_site").id
        distances.append(np.linalg.norm(point - physics.site_xpos[tip_site]))
    fingering = _tol(np.asarray(distances), 0.0, 0.01, 0.1).mean() if distances else 0.0
    data = mujoco.MjData(model)     # forearm contact from C MuJoCo's collision of the state
    data.qpos[:] = physics.qpos
    mujoco.mj_forward(model, data)
    boxes = {model.geom("rh_forearm_box").id, model.geom("lh_forearm_box").id}
    touching = any(set(data.contact.geom[i]) == boxes for i in range(data.ncon))
    return {"key_press_reward": key_press,
            "sustain_reward": float(_tol(goal[-1] - pedal_down, 0.0, 0.05, 0.5)),
            "energy_reward": -0.005 * np.sum(np.abs(physics.actuator_force)
                                             * np.abs(physics._impl.actuator_velocity)),
            "fingering_reward": fingering,
            "forearm_reward": 0.0 if touching else 0.5}


def test_each_reward_term_equals_its_formula_on_a_recorded_step(task, recorded_step):
    t, action, _, after = recorded_step
    for env in range(NUM_ENVS):
        expected = _expected_terms(task, t, action[env], _env(after.physics, env))
        metrics = _env(after.metrics, env)
        for term, value in expected.items():
            assert metrics[term] == pytest.approx(value, rel=1e-4, abs=1e-5), (env, term)
        assert float(after.reward[env]) == pytest.approx(sum(expected.values()), abs=1e-4)
    metrics = jax.tree.map(np.asarray, after.metrics)
    # the cases the step was set up for: partial press / wrong key, pedal, forearm contact
    assert 0.5 < metrics["key_press_reward"][0] < 1.0 and metrics["key_press_reward"][1] < 0.5
    assert metrics["sustain_reward"][0] != metrics["sustain_reward"][1]
    assert tuple(metrics["forearm_reward"]) == (0.5, 0.0)
    assert np.all(metrics["energy_reward"] < 0) and np.all(metrics["fingering_reward"] > 0)
    np.testing.assert_array_equal(after.obs["privileged"]["prev_action"], action)
    np.testing.assert_allclose(after.obs["privileged"]["piano_sustain_state"][:, 0],
                               (action[:, -1] + 1) / 2)


def test_tolerance_is_dm_controls_gaussian():
    x = jnp.asarray([-0.1, 0.0, 0.03, 0.05, 0.1, 0.55])
    np.testing.assert_allclose(piano.tolerance(x, 0.0, 0.05, 0.5),
                               [0.1 ** 0.04, 1, 1, 1, 0.1 ** 0.01, 0.1], rtol=1e-6)


def _goal_pattern(task, skip_every=None, extra_every=None, extra_key=None):
    """(T, 88) key pattern: the goal roll, optionally with a due key left out every
    ``skip_every`` steps and ``extra_key`` added every ``extra_every`` steps."""
    pattern = task.song.goal[:, :piano.NUM_KEYS].astype(bool).copy()
    for t in range(len(pattern)):
        if skip_every and t % skip_every == 0 and pattern[t].any():
            pattern[t, np.flatnonzero(pattern[t])[0]] = False
        if extra_every and t % extra_every == 0:
            pattern[t, extra_key] = True
    return pattern


def test_log_f1_is_1_for_a_perfect_replay_and_the_hand_computed_value_otherwise(task, wrapped,
                                                                                first):
    """Every key is driven down on the steps of a pattern and up otherwise. Env 0 plays the goal
    roll exactly; env 1 leaves out one due key every 7th step and adds a key that is never due
    every 5th."""
    _, _, step = wrapped
    goal = task.song.goal[:, :piano.NUM_KEYS].astype(bool)
    never = int(np.flatnonzero(~goal[:, 22:66].any(axis=0))[0]) + 22
    patterns = [_goal_pattern(task), _goal_pattern(task, skip_every=7, extra_every=5,
                                                   extra_key=never)]

    def torques_of(t, state):
        return _with_key_torques(task, state, [
            {k: KEY_TORQUE if pattern[t, k] else -KEY_TORQUE for k in range(22, 66)}
            for pattern in patterns])

    length = task.song.length
    actions = np.broadcast_to(_lifted_action(task), (length, NUM_ENVS, 39))
    states = _rollout(step, first, actions, torques_of)
    last = states[-1]
    assert bool(np.all(last.is_last)) and not np.any(np.asarray(last.terminated))
    true_positives = (patterns[1] & goal).sum()
    false_positives = (patterns[1] & ~goal).sum()
    false_negatives = (~patterns[1] & goal).sum()
    expected = 2 * true_positives / (2 * true_positives + false_positives + false_negatives)
    f1 = np.asarray(last.metrics["log_f1"])
    assert f1[0] == pytest.approx(1.0) and f1[1] == pytest.approx(expected, abs=1e-6)
    assert expected < 0.95
    # log_f1 is 0 on every earlier step, so its episode sum is the value
    assert all(float(np.abs(s.metrics["log_f1"]).max()) == 0.0 for s in states[1:-1])
    np.testing.assert_allclose(last.info["last_episode"]["sum"]["log_f1"], f1, atol=1e-6)
    # the pressed keys followed the pattern on every step (what the counts relied on)
    for t, state in enumerate(states[1:]):
        for env, pattern in enumerate(patterns):
            angles, maxima = _key_angles(task.mj_model, np.asarray(state.physics.qpos[env]))
            np.testing.assert_array_equal(_pressed(angles, maxima), pattern[t],
                                          err_msg=f"env {env} step {t}")


def test_f1_score_of_counts():
    assert float(piano.f1_score(3, 1, 2)) == pytest.approx(6 / 9)
    assert float(piano.f1_score(0, 0, 0)) == 1.0
    assert float(piano.f1_score(0, 2, 0)) == 0.0


def test_sim_state_is_qpos_qvel_and_the_step_index(task, wrapped, first):
    _, _, step = wrapped
    after = step(first, jnp.asarray(_lifted_action(task)))
    sim_state = np.asarray(after.info["sim_state"])
    nq, nv = task.mj_model.nq, task.mj_model.nv
    assert sim_state.shape == (NUM_ENVS, nq + nv + 1)
    np.testing.assert_array_equal(sim_state[:, :nq], after.physics.qpos)
    np.testing.assert_array_equal(sim_state[:, nq:nq + nv], after.physics.qvel)
    np.testing.assert_array_equal(sim_state[:, -1], 1.0)


def test_the_registry_builds_it_and_rejects_bad_overrides():
    assert registry.task_class("blind_deaf_piano") is piano.BlindDeafPiano
    with pytest.raises(ValueError, match="episode_length"):
        registry.make("blind_deaf_piano", episode_length=1000)
    with pytest.raises(ValueError, match="max_contact_points"):
        registry.make("blind_deaf_piano", max_contact_points=0)
    with pytest.raises(ValueError, match="max_geom_pairs"):
        registry.make("blind_deaf_piano", max_geom_pairs=-1)


def test_exported_assets_hold_the_piano_files(tmp_path, monkeypatch):
    song = piano.load_song()
    copied = assets.export(tmp_path / "exported")
    names = {p.relative_to(tmp_path / "exported").as_posix() for p in copied}
    assert {assets.ROBOPIANIST_PREFIX + f for f in assets.ROBOPIANIST_FILES} <= names
    assert "Apache License" in (tmp_path / "exported/robopianist/LICENSE").read_text()
    # a host pointed at the exported copy reads the piano files from there, unchanged
    monkeypatch.setenv(assets.ENV_VAR, str(tmp_path / "exported"))
    assert assets.path(piano.HAND_FILES["rh"]) == tmp_path / "exported/robopianist/right_hand.xml"
    np.testing.assert_array_equal(np.load(assets.path(piano.GOAL_FILE)), song.goal)
    np.testing.assert_array_equal(np.load(assets.path(piano.FINGERING_FILE)), song.finger_keys)
