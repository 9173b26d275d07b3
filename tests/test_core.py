"""The env contract and its wrappers, checked on a tiny counting env with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs_mjx.core import (ActionSpec, AutoResetWrapper, Env, EpisodeWrapper, KeySpec, ObsSpec,
                           VmapWrapper, image, initial_state, next_state, reset_round_size, vector,
                           wrap_for_training)


@struct.dataclass
class Counter:
    count: jax.Array  # int32: steps taken this episode
    start: jax.Array  # float32: a random label drawn at reset


class CountingEnv(Env):
    """Reward = the new step count; terminates when the count reaches ``terminate_at``.
    An action above 0.5 makes the world blow up (NaN observation, reward and metric)."""

    def __init__(self, terminate_at: int = 3, episode_length: int = 10):
        self.terminate_at = terminate_at
        self.episode_length = episode_length
        self.obs_spec = ObsSpec.from_keys(count=vector(1, "target"),
                                          start=vector(1, "privileged"))
        self.action_spec = ActionSpec(size=1)

    @staticmethod
    def _obs(physics):
        return {"target": {"count": physics.count[None].astype(jnp.float32)},
                "privileged": {"start": physics.start[None]}}

    @staticmethod
    def _sim_state(physics):
        return jnp.stack([physics.count.astype(jnp.float32), physics.start])

    def _reset(self, key):
        start = jax.random.uniform(key, (), jnp.float32, 0, 1e3)
        physics = Counter(jnp.zeros((), jnp.int32), start)
        return initial_state(physics, self._obs(physics),
                             info={"sim_state": self._sim_state(physics)}, metrics={"at_two": 0.0})

    def _step(self, state, action):
        physics = state.physics.replace(count=state.physics.count + 1)
        blow_up = action[0] > 0.5

        def poison(x):
            return jnp.where(blow_up, jnp.nan, x)

        obs = jax.tree.map(poison, self._obs(physics))
        return next_state(state, physics, obs, reward=poison(physics.count.astype(jnp.float32)),
                          terminated=physics.count >= self.terminate_at,
                          info={"sim_state": poison(self._sim_state(physics))},
                          metrics={"at_two": poison((physics.count == 2).astype(jnp.float32))})


def rollout_fn(env):
    """jit(key, actions) -> (first state, stacked states); actions: (steps, *batch, 1)."""

    def body(state, action):
        state = env.step(state, action)
        return state, state

    def rollout(key, actions):
        first = env.reset(key)
        return first, jax.lax.scan(body, first, actions)[1]

    return jax.jit(rollout)


KEY = jax.random.key(0)


@pytest.fixture(scope="module")
def single():
    """One counting env (terminate at 3, limit 10), rolled out for 12 steps of zero action."""
    env = wrap_for_training(CountingEnv(terminate_at=3, episode_length=10))
    return rollout_fn(env)(KEY, jnp.zeros((12, 1)))


def test_terminal_observation_is_kept_then_a_fresh_episode_starts(single):
    first, states = single
    third = jax.tree.map(lambda x: x[2], states)   # the step that terminates
    assert float(third.obs["target"]["count"][0]) == 3.0   # the real terminal frame
    assert bool(third.terminated) and not bool(third.truncated) and bool(third.is_last)
    assert float(third.reward) == 3.0 and bool(third.info["episode_done"])
    after = jax.tree.map(lambda x: x[3], states)    # next call: action ignored, fresh episode
    assert bool(after.is_first) and not bool(after.is_last)
    assert float(after.reward) == 0.0 and float(after.obs["target"]["count"][0]) == 0.0
    # a fresh random reset, not the first one replayed
    assert float(after.obs["privileged"]["start"][0]) != float(first.obs["privileged"]["start"][0])
    # the finished episode's statistics survive into the next episode
    assert float(after.info["last_episode"]["return"]) == 6.0
    assert not bool(after.info["episode_done"])


def test_episode_statistics_are_reported_once_per_episode(single):
    _, states = single
    done = np.asarray(states.info["episode_done"])
    # calls 1..12: steps 1,2,3(end), fresh, 1,2,3(end), fresh, 1,2,3(end), fresh
    np.testing.assert_array_equal(np.flatnonzero(done), [2, 6, 10])
    np.testing.assert_array_equal(np.flatnonzero(states.is_first), [3, 7, 11])
    last = states.info["last_episode"]
    np.testing.assert_array_equal(np.asarray(last["return"])[done], 6.0)
    np.testing.assert_array_equal(np.asarray(last["length"])[done], 3)
    np.testing.assert_array_equal(np.asarray(last["score"])[done], 6.0)   # default score = return
    np.testing.assert_array_equal(np.asarray(last["sum"]["at_two"])[done], 1.0)
    np.testing.assert_array_equal(np.asarray(last["max"]["at_two"])[done], 1.0)
    # the running episode restarts from zero at each fresh episode
    np.testing.assert_array_equal(np.asarray(states.info["episode"]["return"])[[3, 7, 11]], 0.0)


@pytest.mark.parametrize("terminate_at, limit, terminated, truncated", [
    (100, 4, False, True),   # time limit only: truncation
    (4, 4, True, False),     # both at once: a real termination wins
])
def test_termination_is_told_apart_from_truncation(terminate_at, limit, terminated, truncated):
    env = wrap_for_training(CountingEnv(terminate_at=terminate_at, episode_length=limit))
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(KEY)
    for _ in range(3):
        state = step(state, jnp.zeros(1))
        assert not bool(state.is_last)
    state = step(state, jnp.zeros(1))
    assert (bool(state.terminated), bool(state.truncated)) == (terminated, truncated)
    assert bool(state.info["episode_done"]) and int(state.info["last_episode"]["length"]) == 4


def episode_starts(cached_reset):
    env = wrap_for_training(CountingEnv(terminate_at=2, episode_length=10), num_envs=2,
                            cached_reset=cached_reset)
    first, states = rollout_fn(env)(KEY, jnp.zeros((12, 2, 1)))
    start = np.asarray(states.obs["privileged"]["start"][..., 0])
    first_start = np.asarray(first.obs["privileged"]["start"][:, 0])
    is_first = np.asarray(states.is_first)
    assert is_first.sum() == 2 * 4   # episodes of 2 steps + 1 reset call, 12 calls, 2 envs
    return first_start, [start[is_first[:, e], e] for e in range(2)]


def test_auto_reset_draws_a_fresh_random_start_by_default():
    first_start, starts = episode_starts(cached_reset=False)
    assert first_start[0] != first_start[1]          # envs of a batch differ
    for env_index, later in enumerate(starts):
        every = np.concatenate([[first_start[env_index]], later])
        assert len(set(every.tolist())) == len(every)   # every episode starts anew


def test_cached_reset_is_opt_in_and_repeats_the_first_start():
    first_start, starts = episode_starts(cached_reset=True)
    for env_index, later in enumerate(starts):
        np.testing.assert_array_equal(later, first_start[env_index])


def test_batch_level_auto_reset_equals_per_env_auto_reset_under_vmap():
    """wrap_for_training resets finished envs of the batch behind one lax.cond; vmapping the
    single-env wrapper instead must give the very same trajectories (keys included)."""
    def inner():
        return EpisodeWrapper(CountingEnv(terminate_at=2, episode_length=3))

    per_env = VmapWrapper(AutoResetWrapper(inner()), 3)
    batch_level = AutoResetWrapper(VmapWrapper(inner(), 3))
    actions = jnp.zeros((9, 3, 1)).at[3, 1].set(1.0)   # env 1 blows up at its 2nd episode
    key = jax.random.PRNGKey(1)   # a raw uint32 key (the other tests use typed keys)
    expected = rollout_fn(per_env)(key, actions)
    got = rollout_fn(batch_level)(key, actions)
    assert jax.tree.structure(got) == jax.tree.structure(expected)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected)):
        np.testing.assert_array_equal(a, b)
    # resets did happen, and not in step across the batch (calls 3, 6, 9 vs 3, 5, 8)
    np.testing.assert_array_equal(np.flatnonzero(got[1].is_first[:, 0]), [2, 5, 8])
    np.testing.assert_array_equal(np.flatnonzero(got[1].is_first[:, 1]), [2, 4, 7])
    np.testing.assert_array_equal(got[1].info["unstable_count"][-1], [0, 1, 0])


@pytest.mark.parametrize("num_envs", [17, 40])
def test_resets_in_rounds_equal_per_env_resets(num_envs):
    """More envs finish at once than one reset round holds (17 and 40 envs: rounds of 2 and 3):
    the rounds must still reset every finished env, and each with its own key."""
    def inner():
        return EpisodeWrapper(CountingEnv(terminate_at=2, episode_length=3))

    assert reset_round_size(num_envs) < num_envs
    per_env = VmapWrapper(AutoResetWrapper(inner()), num_envs)
    batch_level = AutoResetWrapper(VmapWrapper(inner(), num_envs))
    # a few envs blow up early, so later episodes end out of step across the batch
    actions = jnp.zeros((10, num_envs, 1)).at[3, ::5].set(1.0)
    key = jax.random.PRNGKey(2)   # raw uint32 keys compare as arrays
    expected = rollout_fn(per_env)(key, actions)
    got = rollout_fn(batch_level)(key, actions)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected)):
        np.testing.assert_array_equal(a, b)
    assert int(got[1].is_first[2].sum()) == num_envs      # every env finished at call 2


def test_a_reset_round_computes_its_rows_once():
    """The rows a reset round gathers and scatters are computed once, not copied by XLA into
    the fusion of every state leaf (AutoResetWrapper's barrier): nonzero's index arithmetic
    (floor_divide, remainder) appears in at most two of the compiled step's computations."""
    env = wrap_for_training(CountingEnv(terminate_at=2, episode_length=3), num_envs=17)
    state = env.reset(KEY)
    text = jax.jit(env.step).lower(state, jnp.zeros((17, 1))).compile().as_text()
    leaves = len(jax.tree.leaves(state))
    computations, current = set(), None
    for line in text.splitlines():
        if not line.startswith(" ") and line.rstrip().endswith("{"):
            current = line.split(" ")[0]
        elif "jit(remainder)" in line or "jit(floor_divide)" in line:
            computations.add(current)
    assert leaves > 10 and 1 <= len(computations) <= 2, (leaves, sorted(computations))


class TraceCountingEnv(CountingEnv):
    """Counts how often reset and step are traced (Python runs once per trace)."""

    def __init__(self):
        super().__init__()
        self.traces = {"reset": 0, "step": 0}

    def _reset(self, key):
        self.traces["reset"] += 1
        return super()._reset(key)

    def _step(self, state, action):
        self.traces["step"] += 1
        return super()._step(state, action)


@pytest.mark.parametrize("cached_reset", [False, True])
def test_a_wrapped_step_traces_the_task_step_and_reset_once(cached_reset):
    task = TraceCountingEnv()
    env = wrap_for_training(task, num_envs=2, cached_reset=cached_reset)
    state = jax.eval_shape(env.reset, KEY)
    assert task.traces == {"reset": 1, "step": 0}
    # the step's auto-reset replays the reset traced above (at one env, as the step does)
    jax.jit(env.step).lower(state, jnp.zeros((2, 1)))
    assert task.traces == {"reset": 1, "step": 1}


def test_every_batch_and_program_of_one_task_shares_one_trace_of_its_step():
    """A run steps its task in the chunk, the prefill (same batch) and the evaluation (its own
    batch size): the task's Python reset and step run once for all of them. Another task object
    is traced on its own, never served a trace of the task it resembles."""
    task = TraceCountingEnv()
    train, evaluation = wrap_for_training(task, num_envs=4), wrap_for_training(task, num_envs=2)

    def steps(env, num_envs):
        def program(key):
            state = env.reset(key)
            return jax.lax.scan(lambda s, a: (env.step(s, a), s.reward), state,
                                jnp.zeros((3, num_envs, 1)))
        return program

    for env, num_envs in ((train, 4), (train, 4), (evaluation, 2)):  # chunk, prefill, evaluation
        jax.jit(steps(env, num_envs)).lower(KEY)
    assert task.traces == {"reset": 1, "step": 1}
    np.testing.assert_array_equal(jax.jit(steps(evaluation, 2))(KEY)[1][:, 0], [0.0, 1.0, 2.0])
    other = TraceCountingEnv()
    jax.jit(steps(wrap_for_training(other, num_envs=4), 4)).lower(KEY)
    assert other.traces == {"reset": 1, "step": 1}


def test_wrong_action_shape_is_rejected_at_trace_time_naming_both_shapes():
    env = wrap_for_training(CountingEnv())
    state = env.reset(KEY)
    with pytest.raises(ValueError, match=r"shape \(2,\), expected \(1,\)"):
        jax.jit(env.step)(state, jnp.zeros(2))
    batched = wrap_for_training(CountingEnv(), num_envs=4)
    states = batched.reset(KEY)
    with pytest.raises(ValueError, match=r"shape \(4,\), expected \(4, 1\)"):
        jax.jit(batched.step)(states, jnp.zeros(4))


def test_wrong_action_dtype_and_discrete_shape_are_rejected():
    env = wrap_for_training(CountingEnv())
    with pytest.raises(TypeError, match="int32.*float"):
        jax.jit(env.step)(env.reset(KEY), jnp.zeros(1, jnp.int32))
    discrete = ActionSpec(size=5, discrete=True)
    with pytest.raises(ValueError, match=r"expected \(5,\) \(one-hot over 5 choices\)"):
        discrete.check(jnp.zeros(()))


def test_continuous_actions_are_clipped_and_discrete_samples_are_one_hot():
    np.testing.assert_array_equal(ActionSpec(2).check(jnp.array([3.0, -0.5])), [1.0, -0.5])
    sample = ActionSpec(size=5, discrete=True).sample(KEY, (64,))
    np.testing.assert_array_equal(sample.sum(-1), 1.0)
    assert set(np.unique(sample).tolist()) == {0.0, 1.0}
    assert len(set(np.argmax(sample, -1).tolist())) > 1


def test_unstable_world_is_zeroed_truncated_flagged_counted_and_isolated():
    env = wrap_for_training(CountingEnv(terminate_at=5, episode_length=10), num_envs=2)
    actions = jnp.array([[[1.0], [0.0]], [[0.0], [0.0]]])   # env 0 blows up at step 1
    _, states = rollout_fn(env)(KEY, actions)
    bad, good = (jax.tree.map(lambda x, e=e: x[0, e], states) for e in (0, 1))
    assert float(bad.obs["target"]["count"][0]) == 0.0 and float(bad.reward) == 0.0
    assert float(bad.obs["privileged"]["start"][0]) == 0.0
    np.testing.assert_array_equal(bad.info["sim_state"], 0.0)
    assert bool(bad.truncated) and not bool(bad.terminated)
    assert bool(bad.info["unstable"]) and int(bad.info["unstable_count"]) == 1
    assert float(bad.metrics["at_two"]) == 0.0
    assert float(bad.info["last_episode"]["return"]) == 0.0 and bool(bad.info["episode_done"])
    # the other env of the batch carries on untouched
    assert float(good.obs["target"]["count"][0]) == 1.0 and float(good.reward) == 1.0
    assert float(good.info["sim_state"][0]) == 1.0
    assert not bool(good.info["unstable"]) and int(good.info["unstable_count"]) == 0
    assert not bool(good.is_last)
    # next call: the bad env starts over, keeping its count of unstable episodes
    bad_next = jax.tree.map(lambda x: x[1, 0], states)
    assert bool(bad_next.is_first) and not bool(bad_next.info["unstable"])
    assert int(bad_next.info["unstable_count"]) == 1
    assert float(states.obs["target"]["count"][1, 1, 0]) == 2.0


def test_key_spec_validation_names_the_problem():
    with pytest.raises(ValueError, match=r"image key needs shape \(H, W, C\).*\(64, 64\)"):
        KeySpec((64, 64), np.uint8, "image", "target")
    with pytest.raises(ValueError, match="must be uint8"):
        KeySpec((8, 8, 3), np.float32, "image", "target")
    with pytest.raises(ValueError, match="rank-1"):
        KeySpec((2, 2), np.float32, "vector", "target")
    with pytest.raises(ValueError, match="float32"):
        KeySpec((2,), np.int32, "vector", "target")
    with pytest.raises(ValueError, match="stream must be one of"):
        vector(3, "scaffold")
    assert image(32, 16, "privileged").shape == (32, 16, 3)


def test_obs_spec_validation_names_the_problem():
    with pytest.raises(ValueError, match=r"both streams: \['pos'\]"):
        ObsSpec(target={"pos": vector(2, "target")}, privileged={"pos": vector(2, "privileged")})
    with pytest.raises(ValueError, match="'cam' is listed under 'target'"):
        ObsSpec(target={"cam": image(8, 8, "privileged")}, privileged={})
    spec = ObsSpec.from_keys(pos=vector(2, "target"), cam=image(8, 8, "privileged"))
    assert set(spec.target) == {"pos"} and set(spec.privileged) == {"cam"}
    good = spec.zeros((3,))
    spec.check(good, (3,))
    bad = {**good, "target": {"pos": jnp.zeros((3, 5))}}
    with pytest.raises(ValueError, match=r"obs\['target'\]\['pos'\] has float32\[3, 5\]"):
        spec.check(bad, (3,))
    with pytest.raises(KeyError, match="neither stream"):
        spec.find("goal")


def test_vmap_wrapper_batches_score_and_rejects_empty_batch():
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        VmapWrapper(CountingEnv(), 0)
    env = wrap_for_training(CountingEnv(), num_envs=3)
    assert env.batch_shape == (3,) and env.episode_length == 10
    episode = {"return": jnp.arange(3.0)}
    np.testing.assert_array_equal(env.score(episode), [0.0, 1.0, 2.0])
