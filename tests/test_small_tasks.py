"""The pure-JAX small tasks (docs/tasks.md §6): known-answer rewards, terminations and observations,
reset distributions, and the information structure (what the target stream can and cannot see).

Rollouts run on the unwrapped task from a chosen initial state (``reset_to``) with a fixed action
sequence, through one jitted lax.scan per task.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import make
from envs_mjx.tasks import blind_nav, car_flag

NUM_RESETS = 4000


def rollout_fn(env):
    """jit(state, actions (T, A)) -> the T states after each action, stacked."""

    def body(state, action):
        state = env.step(state, action)
        return state, state

    return jax.jit(lambda state, actions: jax.lax.scan(body, state, actions)[1])


def first_true(flags) -> int:
    indices = np.flatnonzero(np.asarray(flags))
    assert indices.size, "the event never happened"
    return int(indices[0])


@pytest.fixture(scope="module")
def nav():
    env = make("blind_nav")
    return env, rollout_fn(env), jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def bumps():
    env = make("bumps_2d")
    return env, rollout_fn(env), jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def car():
    env = make("car_flag")
    return env, rollout_fn(env), jax.jit(jax.vmap(env.reset))


def reset_keys():
    return jax.random.split(jax.random.key(7), NUM_RESETS)


@pytest.mark.parametrize("name, target, privileged, actions, discrete, limit", [
    ("blind_nav", {"agent": 2}, {"goal": 2}, 4, True, 100),
    ("bumps_2d", {"obs": 4}, {"bumps": 4}, 5, True, 100),
    ("car_flag", {"obs": 3}, {"flag_side": 1}, 1, False, 160),
])
def test_specs_follow_tasks_md(name, target, privileged, actions, discrete, limit):
    env = make(name)
    assert {k: s.shape for k, s in env.obs_spec.target.items()} == {k: (n,) for k, n in
                                                                  target.items()}
    assert {k: s.shape for k, s in env.obs_spec.privileged.items()} == {k: (n,) for k, n in
                                                                      privileged.items()}
    assert (env.action_spec.size, env.action_spec.discrete) == (actions, discrete)
    assert env.episode_length == limit


# --------------------------------------------------------------------------------------------
# blind_nav
# --------------------------------------------------------------------------------------------

NAV_STEPS = 40


def nav_actions(indices):
    padded = list(indices) + [0] * (NAV_STEPS - len(indices))
    return jax.nn.one_hot(jnp.array(padded), 4)


def nav_path(start, indices, size=15):
    """Reference cells after each move (a move off the grid is no move)."""
    cells, cell = [], np.array(start)
    for index in indices:
        cell = np.clip(cell + np.asarray(blind_nav.MOVES)[index], 0, size - 1)
        cells.append(cell)
    return np.array(cells)


def test_blind_nav_moves_borders_and_goal(nav):
    env, rollout, _ = nav
    left, right, down = 0, 1, 2   # −x, +x, −y
    states = rollout(env.reset_to((0, 0), (2, 0)), nav_actions([left, down, right, right]))
    agent = np.asarray(states.obs["target"]["agent"][:4]) * 14
    np.testing.assert_allclose(agent, [[0, 0], [0, 0], [1, 0], [2, 0]], atol=1e-5)
    np.testing.assert_array_equal(states.reward[:4], [0, 0, 0, 1])
    np.testing.assert_array_equal(states.terminated[:4], [False, False, False, True])
    np.testing.assert_array_equal(states.metrics["success"][:4], [0, 0, 0, 1])
    np.testing.assert_allclose(states.info["sim_state"][3], np.array([2, 0, 2, 0]) / 14)


def test_blind_nav_target_stream_ignores_the_goal_until_it_is_reached(nav):
    env, rollout, _ = nav
    moves = np.random.default_rng(0).integers(0, 4, NAV_STEPS)
    path = nav_path((7, 7), moves)
    visited = {tuple(c) for c in path} | {(7, 7)}
    free = [(x, y) for x in range(15) for y in range(15) if (x, y) not in visited]
    goal_a, goal_b = free[0], free[-1]
    run_a = rollout(env.reset_to((7, 7), goal_a), nav_actions(moves))
    run_b = rollout(env.reset_to((7, 7), goal_b), nav_actions(moves))
    np.testing.assert_allclose(run_a.obs["target"]["agent"] * 14, path, atol=1e-5)
    np.testing.assert_array_equal(run_a.obs["target"]["agent"], run_b.obs["target"]["agent"])
    np.testing.assert_array_equal(run_a.reward, 0.0)
    # the privileged stream reveals the goal
    np.testing.assert_allclose(run_a.obs["privileged"]["goal"] * 14, [goal_a] * NAV_STEPS,
                               atol=1e-5)
    np.testing.assert_allclose(run_b.obs["privileged"]["goal"] * 14, [goal_b] * NAV_STEPS,
                               atol=1e-5)
    # a goal on the path: same target observations, then +1 and termination on arrival
    goal_c = next(tuple(c) for c in path[len(path) // 2:] if tuple(c) != (7, 7))
    arrival = first_true(np.all(path == goal_c, axis=1))
    run_c = rollout(env.reset_to((7, 7), goal_c), nav_actions(moves))
    np.testing.assert_array_equal(run_c.obs["target"]["agent"][:arrival + 1],
                                  run_a.obs["target"]["agent"][:arrival + 1])
    assert first_true(run_c.reward) == arrival == first_true(run_c.terminated)
    assert float(run_c.reward[arrival]) == 1.0


def test_blind_nav_resets_are_uniform_over_distinct_cells(nav):
    _, _, reset = nav
    states = reset(reset_keys())
    agent = np.rint(np.asarray(states.obs["target"]["agent"]) * 14).astype(int)
    goal = np.rint(np.asarray(states.obs["privileged"]["goal"]) * 14).astype(int)
    assert not np.any(np.all(agent == goal, axis=1))
    for cells in (agent, goal):   # 4000 draws over 225 cells: every cell shows up
        assert len({tuple(c) for c in cells}) == 225
    np.testing.assert_array_equal(states.reward, 0.0)
    assert np.all(states.is_first)


# --------------------------------------------------------------------------------------------
# bumps_2d
# --------------------------------------------------------------------------------------------

BUMPS_STEPS = 40
# docs/tasks.md's action order: left (−x), right (+x), backward (−y), forward (+y), stay
L, R, B, F, S = range(5)


def bumps_actions(indices):
    padded = list(indices) + [S] * (BUMPS_STEPS - len(indices))
    return jax.nn.one_hot(jnp.array(padded), 5)


def test_bumps_2d_touch_table_borders_and_success(bumps):
    env, rollout, _ = bumps
    start = env.reset_to(finger=(3, 0), big=(1, 0), small=(3, 2))
    np.testing.assert_allclose(start.obs["target"]["obs"], [1, 0, 0.5, 1])
    sequence = [R, B, F, F, S, F, B, B, B, L, L, S]
    states = rollout(start, bumps_actions(sequence))
    # (x, y, θ, effective previous action) after each action
    expected = np.array([
        [3, 0, 2, S], [3, 0, 2, S],     # both border moves: stays
        [3, 1, 2, F], [3, 2, 3, F],     # onto the small bump with +y: θ 3
        [3, 2, 3, S], [3, 3, 2, F],     # stay on the small bump: θ 3, no reward
        [3, 2, 1, B],                   # onto the small bump with −y: θ 1
        [3, 1, 2, B], [3, 0, 2, B], [2, 0, 2, L],
        [1, 0, 0, L],                   # onto the big bump with −x: θ 0
        [1, 0, 4, S],                   # stay on the big bump after both: θ 4, success
    ], float) / [3, 3, 4, 4]
    np.testing.assert_allclose(states.obs["target"]["obs"][:12], expected, atol=1e-6)
    np.testing.assert_array_equal(states.reward[:12], [0] * 11 + [1])
    np.testing.assert_array_equal(states.terminated[:12], [False] * 11 + [True])
    np.testing.assert_allclose(states.info["sim_state"][11],
                               [1 / 3, 0, 1 / 3, 0, 1, 2 / 3, 1, 1], atol=1e-6)
    # a border move on the big bump (y = 0, move −y) counts as a stay: success as well
    border = rollout(start, bumps_actions(sequence[:-1] + [B]))
    np.testing.assert_allclose(border.obs["target"]["obs"][11], expected[11], atol=1e-6)
    assert float(border.reward[11]) == 1.0 and bool(border.terminated[11])


def test_bumps_2d_staying_on_the_big_bump_before_the_small_one_pays_nothing(bumps):
    env, rollout, _ = bumps
    states = rollout(env.reset_to(finger=(0, 0), big=(1, 0), small=(3, 3)),
                     bumps_actions([R, S, S]))
    np.testing.assert_allclose(states.obs["target"]["obs"][:3, 2], [1, 1, 1])   # θ 4: big
    np.testing.assert_array_equal(states.reward[:3], 0.0)
    assert not np.any(states.terminated[:3])
    np.testing.assert_array_equal(states.info["sim_state"][2, 6:], [1, 0])   # visited flags


def test_bumps_2d_target_stream_feels_bumps_only_under_the_finger(bumps):
    env, rollout, _ = bumps
    # never forward: the finger stays on row y = 0 (backward there is a border stay)
    moves = np.random.default_rng(1).choice([L, R, B, S], BUMPS_STEPS)
    layouts = [((1, 2), (3, 3)), ((0, 3), (2, 2))]   # no bump on row 0
    runs = [rollout(env.reset_to((0, 0), big, small), bumps_actions(moves))
            for big, small in layouts]
    np.testing.assert_array_equal(runs[0].obs["target"]["obs"], runs[1].obs["target"]["obs"])
    np.testing.assert_allclose(runs[0].obs["target"]["obs"][:, 1:3], [[0, 0.5]] * BUMPS_STEPS)
    np.testing.assert_array_equal(runs[0].reward, 0.0)
    for run, (big, small) in zip(runs, layouts):   # the privileged stream reveals the layout
        np.testing.assert_allclose(run.obs["privileged"]["bumps"],
                                   [np.array(big + small) / 3] * BUMPS_STEPS, atol=1e-6)
    # a big bump on the row: identical until the finger first reaches its cell, then θ differs
    on_row = rollout(env.reset_to((0, 0), (2, 0), (0, 2)), bumps_actions(moves))
    x = np.rint(np.asarray(runs[0].obs["target"]["obs"][:, 0]) * 3)
    touch = first_true(x == 2)
    np.testing.assert_array_equal(on_row.obs["target"]["obs"][:touch],
                                  runs[0].obs["target"]["obs"][:touch])
    assert float(on_row.obs["target"]["obs"][touch, 2]) in (0.0, 1.0)   # θ 0 or 4: big bump


def test_bumps_2d_diagnostic_shows_the_visited_flags_as_privileged_only():
    env = make("bumps_2d", privileged_visited=True)
    assert dict(env.obs_spec.privileged)["visited"].shape == (2,)
    start = env.reset_to(finger=(0, 0), big=(1, 0), small=(3, 0))
    states = rollout_fn(env)(start, bumps_actions([R, R, R, L, L]))
    # (big, small) visited after each move: onto big, off, onto small, off, back onto big
    np.testing.assert_array_equal(states.obs["privileged"]["visited"][:5],
                                  [[1, 0], [1, 0], [1, 1], [1, 1], [1, 1]])
    np.testing.assert_array_equal(states.obs["privileged"]["visited"],
                                  states.info["sim_state"][:, 6:])
    plain = rollout_fn(make("bumps_2d"))(make("bumps_2d").reset_to((0, 0), (1, 0), (3, 0)),
                                         bumps_actions([R, R, R, L, L]))
    np.testing.assert_array_equal(states.obs["target"]["obs"], plain.obs["target"]["obs"])
    assert "visited" not in plain.obs["privileged"]


def test_bumps_2d_resets_follow_the_placement_rules(bumps):
    _, _, reset = bumps
    states = reset(reset_keys())
    cells = np.rint(np.asarray(states.obs["privileged"]["bumps"]) * 3).astype(int)
    big, small = cells[:, :2], cells[:, 2:]
    finger = np.rint(np.asarray(states.obs["target"]["obs"][:, :2]) * 3).astype(int)
    squared = np.sum((big - small) ** 2, axis=1)
    assert np.all(squared > 1) and np.any(squared == 2)   # diagonal neighbours are allowed
    assert not np.any(np.all(finger == big, 1) | np.all(finger == small, 1))
    assert len({tuple(c) for c in big}) == 16 and len({tuple(c) for c in finger}) == 16
    np.testing.assert_allclose(states.obs["target"]["obs"][:, 2:], [[0.5, 1.0]] * NUM_RESETS)


# --------------------------------------------------------------------------------------------
# car_flag
# --------------------------------------------------------------------------------------------

CAR_STEPS = 200


def car_actions(force_by_step):
    return jnp.asarray(force_by_step, jnp.float32).reshape(CAR_STEPS, 1)


def right_then_left(turn_at=20):
    """Full force right for ``turn_at`` steps (into the blue zone), then full force left."""
    return car_actions(np.where(np.arange(CAR_STEPS) < turn_at, 1.0, -1.0))


def test_car_flag_dynamics():
    x, v = car_flag.drive(jnp.float32(0.0), jnp.float32(0.0), jnp.float32(1.0))
    assert (float(x), float(v)) == pytest.approx((0.0015, 0.0015))
    x, v = car_flag.drive(jnp.float32(0.2), jnp.float32(0.069), jnp.float32(1.0))
    assert (float(x), float(v)) == pytest.approx((0.27, 0.07))        # speed limit 0.07
    x, v = car_flag.drive(jnp.float32(-1.09), jnp.float32(-0.02), jnp.float32(-1.0))
    assert (float(x), float(v)) == pytest.approx((-1.1, 0.0))         # stopped at the left edge
    x, v = car_flag.drive(jnp.float32(1.09), jnp.float32(0.02), jnp.float32(1.0))
    assert (float(x), float(v)) == pytest.approx((1.1, 0.0215))       # the right edge does not


def test_car_flag_actions_are_clipped(car):
    env, _, _ = car
    start = env.reset_to(0.0, 1.0)
    pushed = env.step(start, jnp.array([5.0]))
    np.testing.assert_allclose(pushed.obs["target"]["obs"], [0.0015, 0.0015, 0.0], rtol=1e-6)


@pytest.mark.parametrize("flag_side, actions, final_reward, success, failure", [
    (1.0, car_actions([-1.0] * CAR_STEPS), -1.01, 0, 1),    # red, blue zone never seen
    (-1.0, car_actions([-1.0] * CAR_STEPS), -0.01, 0, 0),   # green but blue never visited
    (1.0, car_actions([1.0] * CAR_STEPS), 0.99, 1, 0),      # through the blue zone to green
    (-1.0, right_then_left(), 0.99, 1, 0),                  # blue zone, then back to green
])
def test_car_flag_rewards_and_termination(car, flag_side, actions, final_reward, success,
                                          failure):
    env, rollout, _ = car
    states = rollout(env.reset_to(0.0, flag_side), actions)
    end = first_true(states.terminated)
    x = np.asarray(states.obs["target"]["obs"][:end + 1, 0])
    assert abs(x[end]) >= 1.0 and np.all(np.abs(x[:end]) < 1.0)
    np.testing.assert_allclose(states.reward[:end], -0.01, rtol=1e-6)
    assert float(states.reward[end]) == pytest.approx(final_reward, abs=1e-6)
    assert float(states.metrics["success"][end]) == success
    assert float(states.metrics["failure"][end]) == failure
    np.testing.assert_array_equal(states.metrics["success"][:end], 0.0)


def test_car_flag_target_stream_shows_the_side_only_in_the_blue_zone(car):
    env, rollout, _ = car
    runs = [rollout(env.reset_to(0.0, side), right_then_left()) for side in (1.0, -1.0)]
    end = first_true(runs[1].terminated)
    obs = [np.asarray(run.obs["target"]["obs"][:end + 1]) for run in runs]
    np.testing.assert_array_equal(obs[0][:, :2], obs[1][:, :2])   # same x and v
    x = obs[0][:, 0]
    blue = (x >= 0.3) & (x <= 0.7)
    assert blue.sum() > 5 and not blue.all()
    np.testing.assert_array_equal(obs[0][:, 2], np.where(blue, 1.0, 0.0))
    np.testing.assert_array_equal(obs[1][:, 2], np.where(blue, -1.0, 0.0))
    for run, side in zip(runs, (1.0, -1.0)):   # the privileged stream always shows it
        np.testing.assert_array_equal(run.obs["privileged"]["flag_side"], side)
    # never in the blue zone: identical target observations, though the outcomes differ
    left = [rollout(env.reset_to(0.0, side), car_actions([-1.0] * CAR_STEPS))
            for side in (1.0, -1.0)]
    np.testing.assert_array_equal(left[0].obs["target"]["obs"], left[1].obs["target"]["obs"])
    end = first_true(left[0].terminated)
    assert float(left[0].reward[end]) != float(left[1].reward[end])


def test_car_flag_resets(car):
    _, _, reset = car
    states = reset(reset_keys())
    obs = np.asarray(states.obs["target"]["obs"])
    side = np.asarray(states.obs["privileged"]["flag_side"][:, 0])
    assert np.all(np.abs(obs[:, 0]) <= 0.2) and obs[:, 0].std() > 0.1
    np.testing.assert_array_equal(obs[:, 1:], 0.0)
    assert set(np.unique(side).tolist()) == {-1.0, 1.0}
    assert 0.45 < np.mean(side > 0) < 0.55
    np.testing.assert_allclose(states.info["sim_state"],
                               np.stack([obs[:, 0], obs[:, 1], side, 0 * side], 1))
