"""The loop contract with the real Agent (scaffolder, debug size) on blind_nav: counters, exact
train ratio, replay contents, per-env pi+/pi- alternation, the seed axis and exact resume.

One setup is compiled once for the whole module (chunk + prefill); every test reuses it.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import experiment as experiment_lib
from scaffolder_jax.dreamer import programs as dreamer_programs
from scaffolder_jax.runtime import evaluation
from scaffolder_jax.runtime.checkpoint import Checkpointer
from scaffolder_jax.runtime.chunk import full_chunk, host_counters, make_prefill, make_train_chunk
from scaffolder_jax.runtime.config import COUNTERS, RunConfig
from scaffolder_jax.runtime.evaluation import evaluate_one
from scaffolder_jax.runtime.host_loop import chunk_records
from scaffolder_jax.runtime.seeds import abstract_run_state, init_run_state, over_seeds

NUM_CHUNKS = 4
ARGS = ["--env=blind_nav", "--configs=debug", "--steps=100000", "--seeds=2",
        "--task.episode_length=12", "--task.grid_size=4"]


@pytest.fixture(scope="module")
def setup():
    return experiment_lib.build(experiment_lib.parse_args(ARGS))


@pytest.fixture(scope="module")
def compiled(setup):
    return make_prefill(setup), make_train_chunk(setup)


def fresh_prefilled(setup, compiled):
    prefill, _ = compiled
    return prefill(init_run_state(setup))


@pytest.fixture(scope="module")
def straight_run(setup, compiled):
    """NUM_CHUNKS chunks from a fresh prefilled state: (states after each chunk, outputs)."""
    _, chunk = compiled
    state = fresh_prefilled(setup, compiled)
    after_prefill = host_counters(state)
    outputs = []
    for _ in range(NUM_CHUNKS):
        state, out = chunk(state, full_chunk(setup))
        outputs.append(jax.device_get(out))
    return after_prefill, jax.device_get(state), outputs


def test_schedule_follows_the_spec_examples():
    def schedule(ratio, envs, batch=16, length=64):
        run = RunConfig(train_ratio=ratio, num_envs=envs, chunk_steps=4096)
        return dreamer_programs.make_schedule(run, batch, length)

    assert (schedule(512, 4).steps_per_iter, schedule(512, 4).updates_per_iter) == (1, 2)
    assert (schedule(16, 4).steps_per_iter, schedule(16, 4).updates_per_iter) == (16, 1)
    assert (schedule(16, 1).steps_per_iter, schedule(16, 1).updates_per_iter) == (64, 1)
    assert (schedule(512, 1).steps_per_iter, schedule(512, 1).updates_per_iter) == (2, 1)
    assert (schedule(512, 3).steps_per_iter, schedule(512, 3).updates_per_iter) == (2, 3)
    for ratio, envs in [(512, 4), (16, 4), (16, 1), (512, 3), (100, 4)]:
        assert schedule(ratio, envs).train_ratio == ratio
    # Prefill until B*T = 1024 windows: 4 * (filled - 63) >= 1024 -> 319 steps per env.
    assert schedule(512, 4).prefill_steps == 319
    with pytest.raises(ValueError, match="train_ratio"):
        schedule(0, 4)
    with pytest.raises(ValueError, match="prefill needs"):
        dreamer_programs.make_schedule(RunConfig(replay_size=100, num_envs=4), 16, 64)


def test_counters_and_realised_train_ratio_are_exact(setup, straight_run):
    after_prefill, state, _ = straight_run
    schedule, envs = setup.schedule, setup.schedule.num_envs
    counters = {k: np.asarray(v) for k, v in state.counters.items()}
    prefill = schedule.prefill_steps * envs
    np.testing.assert_array_equal(after_prefill["env_steps"], [prefill] * 2)
    np.testing.assert_array_equal(after_prefill["updates"], [0, 0])
    trained = NUM_CHUNKS * schedule.chunk_env_steps
    np.testing.assert_array_equal(counters["env_steps"], [prefill + trained] * 2)
    np.testing.assert_array_equal(counters["prefill_steps"], [prefill] * 2)
    np.testing.assert_array_equal(counters["updates"], [NUM_CHUNKS * schedule.chunk_updates] * 2)
    np.testing.assert_array_equal(counters["explore_steps"] + counters["target_steps"],
                                  [trained] * 2)
    replayed = counters["updates"] * schedule.batch_size * schedule.batch_length
    realised = replayed / (counters["env_steps"] - counters["prefill_steps"])
    np.testing.assert_array_equal(realised, [setup.run.train_ratio] * 2)
    assert np.all(np.asarray(state.agent.updates) + np.asarray(state.agent.skipped)
                  == counters["updates"])
    assert counters["nonfinite"].sum() == 0


def test_replay_holds_every_transition_in_order(setup, straight_run):
    _, state, _ = straight_run
    schedule = setup.schedule
    total = schedule.prefill_steps + NUM_CHUNKS * schedule.chunk_env_steps // schedule.num_envs
    assert total <= schedule.capacity  # nothing evicted: the buffer is the whole history
    np.testing.assert_array_equal(state.replay.filled, [total] * 2)
    steps = jax.tree.map(lambda x: np.asarray(x)[:, :total], state.replay.steps)
    first, last = steps["is_first"], steps["is_last"]
    action, reward = steps["action"], steps["reward"]
    assert first[:, 0].all()                       # the reset observation
    np.testing.assert_array_equal(first[:, 1:], last[:, :-1])   # delayed auto-reset
    assert np.all(action[last] == 0.0)      # zero action at is_last (docs/algorithm.md §5.1)
    np.testing.assert_allclose(action[~last].sum(-1), 1.0, atol=1e-6)   # one-hot elsewhere
    np.testing.assert_allclose(action[~last].max(-1), 1.0, atol=1e-6)
    assert np.all(reward[first] == 0.0)
    assert np.all(steps["is_terminal"] <= last)
    # blind_nav: reward 1 exactly on reaching the goal, which terminates.
    np.testing.assert_array_equal(reward == 1.0, steps["is_terminal"])
    assert last.sum() > 10 * schedule.num_envs     # many episodes ended


def test_each_env_alternates_policies_at_its_episode_boundaries(setup, straight_run):
    _, state, _ = straight_run
    schedule = setup.schedule
    total = int(np.asarray(state.replay.filled)[0])
    counters = {k: np.asarray(v) for k, v in state.counters.items()}
    last = np.asarray(state.replay.steps["is_last"])[:, schedule.prefill_steps:total]
    initial = np.arange(schedule.num_envs) % 2 == 0          # even envs start with pi+
    for seed in range(2):
        ended = last[seed].sum(0)                              # per env, policy phase
        explore = np.where(initial, (ended + 1) // 2, ended // 2).sum()
        assert counters["explore_episodes"][seed] == explore
        assert counters["target_episodes"][seed] == ended.sum() - explore
        np.testing.assert_array_equal(np.asarray(state.explore)[seed], initial ^ (ended % 2 == 1))
        share = explore / ended.sum()
        assert 0.3 < share < 0.7


def test_seed_axis_leads_every_leaf_and_seeds_differ(straight_run):
    _, state, _ = straight_run
    assert all(np.shape(x)[0] == 2 for x in jax.tree.leaves(state))
    params = jax.tree.leaves(state.agent.params)
    assert any(not np.array_equal(p[0], p[1]) for p in params)


def test_a_single_seed_runs_unbatched_and_several_under_vmap():
    def reduced_shapes(seeds):
        fn = over_seeds(lambda x, scale: jnp.sum(x) * scale, in_axes=(0, None))
        jaxpr = jax.make_jaxpr(fn)(jnp.ones((seeds, 3)), 2.0)
        return [eqn.invars[0].aval.shape for eqn in jaxpr.eqns if eqn.primitive.name ==
                "reduce_sum"]

    assert reduced_shapes(1) == [(3,)]       # one seed: the function sees that seed's slice
    assert reduced_shapes(2) == [(2, 3)]     # several: vmap batches it
    fn = over_seeds(lambda x, scale: (jnp.sum(x) * scale, {"x": x}), in_axes=(0, None))
    for seeds in (1, 2):
        x = jnp.arange(seeds * 3.0).reshape(seeds, 3)
        total, tree = fn(x, 2.0)
        np.testing.assert_array_equal(total, 2.0 * x.sum(axis=1))
        np.testing.assert_array_equal(tree["x"], x)


def test_one_seed_alone_trains_as_that_seed_among_two(straight_run):
    """Seed 0 alone (unbatched programs, over_seeds) against seed 0 of the two-seed run
    (vmapped): the same transitions and counters exactly, the same parameters to float
    rounding. Bit-identity across seed counts never held: XLA orders the reductions of batched
    and unbatched matmuls differently (with vmap at one seed too, 119 of 194 leaves differed
    in their last bits after 4 chunks)."""
    alone = experiment_lib.build(experiment_lib.parse_args([arg for arg in ARGS if not arg.startswith("--seeds")] +
                                     ["--seeds=1"]))
    state = make_prefill(alone)(init_run_state(alone))
    chunk = make_train_chunk(alone)
    for _ in range(NUM_CHUNKS):
        state, _ = chunk(state, full_chunk(alone))
    _, two_seeds, _ = straight_run
    state = jax.device_get(state)
    for part in ("replay", "counters", "env", "explore"):
        for one, two in zip(jax.tree.leaves(getattr(state, part)),
                            jax.tree.leaves(getattr(two_seeds, part))):
            assert one.shape == (1,) + two.shape[1:]
            if np.issubdtype(one.dtype, np.floating):
                np.testing.assert_allclose(one[0], two[0], rtol=1e-5, atol=1e-5)
            else:
                np.testing.assert_array_equal(one[0], two[0])
    for one, two in zip(jax.tree.leaves(state.agent), jax.tree.leaves(two_seeds.agent)):
        np.testing.assert_allclose(one[0], two[0], rtol=1e-4, atol=1e-6)


def test_chunk_outputs_carry_agent_metrics_and_episode_stats(straight_run):
    _, _, outputs = straight_run
    out = outputs[-1]
    assert any(k.startswith("loss/") for k in out)
    assert "nonfinite" in out and np.all(out["nonfinite"] == 0)
    assert all(np.all(np.isfinite(v)) for v in out.values())
    records = chunk_records(out, {k: np.zeros(2, int) for k in COUNTERS})
    assert len(records) == 2 and "train/explore/episodes" in records[0]


def test_resume_from_a_checkpoint_is_bit_identical(setup, compiled, straight_run, tmp_path):
    _, straight_state, straight_outputs = straight_run
    _, chunk = compiled
    state = fresh_prefilled(setup, compiled)
    for _ in range(NUM_CHUNKS // 2):
        state, _ = chunk(state, full_chunk(setup))
    checkpointer = Checkpointer(tmp_path / "ckpt")
    step = int(host_counters(state)["env_steps"][0])
    checkpointer.save(step, state)
    del state
    state = checkpointer.restore(abstract_run_state(setup))
    assert checkpointer.latest_step() == step
    outputs = []
    for _ in range(NUM_CHUNKS - NUM_CHUNKS // 2):
        state, out = chunk(state, full_chunk(setup))
        outputs.append(jax.device_get(out))
    for resumed, straight in zip(outputs, straight_outputs[NUM_CHUNKS // 2:]):
        for key in straight:
            np.testing.assert_array_equal(resumed[key], straight[key], err_msg=key)
    resumed_leaves = jax.tree.leaves(jax.device_get(state))
    straight_leaves = jax.tree.leaves(straight_state)
    assert len(resumed_leaves) == len(straight_leaves)
    for a, b in zip(resumed_leaves, straight_leaves):
        np.testing.assert_array_equal(a, b)
    checkpointer.close()


def test_the_chunk_traces_one_iteration_once(setup, monkeypatch):
    """Tracing the env step and the update is a large part of the time to the first chunk
    (most of it for the hand): the chunk must not trace its iteration twice to learn the
    shapes of its sums."""
    calls = []
    traced = dreamer_programs.iteration

    def counting(*args):
        calls.append(1)
        return traced(*args)

    monkeypatch.setattr(dreamer_programs, "iteration", counting)
    lowered = make_train_chunk(setup).lower(abstract_run_state(setup),
                                                 full_chunk(setup))
    assert len(calls) == 1 and "while" in lowered.as_text()


def test_evaluation_runs_both_policies_in_one_rollout(setup, monkeypatch):
    """pi- on the first eval_episodes envs, pi+ on the rest, and the results split back by
    policy (the env step and the agent are then compiled once, not once per policy)."""
    seen = {}

    def rollout(setup_, agent_state, key, env_step, policy, record):
        seen["policy"] = np.asarray(policy)
        ids = jnp.arange(setup_.eval_env.batch_shape[0], dtype=jnp.float32)
        return {"score": ids, "return": ids + 100, "length": ids}, ("frames", "visible")

    monkeypatch.setattr(evaluation, "eval_rollout", rollout)
    results, _ = evaluate_one(setup, None, jax.random.key(0), 0)
    episodes = setup.run.eval_episodes
    np.testing.assert_array_equal(seen["policy"], [False] * episodes + [True] * episodes)
    np.testing.assert_array_equal(results["target"]["score"], np.arange(episodes))
    np.testing.assert_array_equal(results["explore"]["score"], np.arange(episodes, 2 * episodes))
    np.testing.assert_array_equal(results["explore"]["return"],
                                  100 + np.arange(episodes, 2 * episodes))


def test_evaluation_returns_frames_only_when_recording(setup, monkeypatch):
    """Without videos the evaluation hands back no frames (the loop then renders nothing);
    with them, env 0's states and a visibility mask over the episode. (blind_nav cannot
    render, so recording is switched on by hand: the rollout only records states.)"""

    def frames_of(record):
        monkeypatch.setattr(evaluation, "should_record", lambda _: record)
        agent_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                                   abstract_run_state(setup).agent)  # one seed
        _, frames = jax.eval_shape(functools.partial(evaluate_one, setup), agent_state,
                                   jax.random.key(0), 0)
        return frames

    assert frames_of(False) is None
    states, visible = frames_of(True)
    assert visible.shape == (setup.eval_env.episode_length,)
    assert all(x.shape[0] == setup.eval_env.episode_length for x in jax.tree.leaves(states))
