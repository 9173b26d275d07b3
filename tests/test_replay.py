"""The on-device replay: contents, valid windows, is_first, uniform coverage, sizes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import core
from scaffolder_jax.dreamer import replay as replay_lib

OBS_SPEC = core.ObsSpec.from_keys(pos=core.vector(2, "target"),
                                  view=core.image(2, 2, "privileged", channels=1))
ACTION_SPEC = core.ActionSpec(3)
NUM_ENVS, CAPACITY, LENGTH = 3, 16, 4
EPISODE = 5  # in the synthetic stream every 5th step starts an episode


def synthetic_step(index: int) -> dict:
    """Step ``index`` (from 1) of every env; every field encodes (index, env) so a read-back
    step can be traced to the exact insert it came from."""
    env = np.arange(NUM_ENVS)
    ident = (100 * index + env).astype(np.float32)
    return {
        "obs": {"target": {"pos": np.stack([ident, -ident], -1)},
                "privileged": {"view": np.broadcast_to(
                    ((index % 250) + 1 + 0 * env)[:, None, None, None], (NUM_ENVS, 2, 2, 1)
                ).astype(np.uint8)}},
        "action": np.broadcast_to(ident[:, None], (NUM_ENVS, 3)),
        "reward": ident / 7.0,
        "is_first": np.full(NUM_ENVS, index % EPISODE == 1),
        "is_last": np.full(NUM_ENVS, index % EPISODE == 0),
        "is_terminal": np.full(NUM_ENVS, index % (2 * EPISODE) == 0),
    }


_insert = jax.jit(replay_lib.insert)


@functools.lru_cache(maxsize=None)
def filled_replay(num_steps: int) -> replay_lib.Replay:
    replay = replay_lib.init(OBS_SPEC, ACTION_SPEC, NUM_ENVS, CAPACITY)
    for index in range(1, num_steps + 1):
        replay = _insert(replay, synthetic_step(index))
    return replay


@functools.partial(jax.jit, static_argnums=(2,))
def sample_many(replay, key, draws: int):
    keys = jax.random.split(key, draws)
    return jax.vmap(lambda k: replay_lib.sample(replay, k, 8, LENGTH))(keys)


def decode(batch) -> tuple[np.ndarray, np.ndarray]:
    """(insert index, env) of every sampled step, from the target vector."""
    ident = np.asarray(batch["obs"]["target"]["pos"][..., 0]).round().astype(int)
    return ident // 100, ident % 100


def test_inserted_sequences_come_back_intact():
    replay = filled_replay(11)
    batch = sample_many(replay, jax.random.PRNGKey(0), 50)
    index, env = decode(batch)
    # Every window is LENGTH consecutive inserts of one env.
    assert np.all(np.diff(index, axis=-1) == 1)
    assert np.all(env == env[..., :1])
    for i, e in zip(index.reshape(-1), env.reshape(-1)):
        assert 1 <= i <= 11 and 0 <= e < NUM_ENVS
    # Every other field matches the insert it came from.
    flat = jax.tree.map(lambda x: np.asarray(x).reshape((-1,) + x.shape[3:]), batch)
    for row, (i, e) in enumerate(zip(index.reshape(-1), env.reshape(-1))):
        expected = jax.tree.map(lambda x: np.asarray(x)[e], synthetic_step(int(i)))
        np.testing.assert_array_equal(flat["obs"]["target"]["pos"][row],
                                      expected["obs"]["target"]["pos"])
        np.testing.assert_array_equal(flat["obs"]["privileged"]["view"][row],
                                      expected["obs"]["privileged"]["view"])
        np.testing.assert_array_equal(flat["action"][row], expected["action"])
        np.testing.assert_allclose(flat["reward"][row], expected["reward"], rtol=1e-6)
        assert flat["is_last"][row] == expected["is_last"]
        assert flat["is_terminal"][row] == expected["is_terminal"]
    assert batch["obs"]["privileged"]["view"].dtype == jnp.uint8


def test_windows_never_read_unwritten_or_overwritten_slots():
    # Partly filled: 6 of 16 slots written; only starts 1..3 are valid for length 4.
    index, _ = decode(sample_many(filled_replay(6), jax.random.PRNGKey(1), 100))
    assert index.min() == 1 and index.max() == 6
    assert set(np.unique(index[..., 0])) == {1, 2, 3}
    # Wrapped around (40 inserts, capacity 16): only the newest 16 inserts (25..40) are held,
    # and no window crosses the cursor (where 40 meets 25).
    index, _ = decode(sample_many(filled_replay(40), jax.random.PRNGKey(2), 100))
    assert index.min() == 25 and index.max() == 40
    assert np.all(np.diff(index, axis=-1) == 1)
    assert set(np.unique(index[..., 0])) == set(range(25, 38))


def test_is_first_forced_at_window_start_and_kept_inside():
    batch = sample_many(filled_replay(40), jax.random.PRNGKey(3), 50)
    index, _ = decode(batch)
    first = np.asarray(batch["is_first"])
    assert first[..., 0].all()
    inner = index[..., 1:]
    np.testing.assert_array_equal(first[..., 1:], inner % EPISODE == 1)
    assert first[..., 1:].any()  # episode starts inside windows do occur


def test_sampling_covers_every_valid_window_uniformly():
    replay = filled_replay(40)
    draws = 3000
    batch = sample_many(replay, jax.random.PRNGKey(4), draws)
    index, env = decode(batch)
    starts = index[..., 0].reshape(-1) * NUM_ENVS + env[..., 0].reshape(-1)
    valid = [i * NUM_ENVS + e for i in range(25, 38) for e in range(NUM_ENVS)]
    counts = np.array([np.sum(starts == v) for v in valid])
    assert counts.sum() == draws * 8  # nothing outside the valid set
    expected = draws * 8 / len(valid)
    chi2 = np.sum((counts - expected) ** 2 / expected)
    # 38 degrees of freedom: the 99.9% quantile is about 70.7.
    assert chi2 < 70.7, (chi2, counts)


def test_num_windows_counts_over_all_envs():
    assert int(replay_lib.num_windows(filled_replay(3), LENGTH)) == 0
    assert int(replay_lib.num_windows(filled_replay(6), LENGTH)) == 3 * NUM_ENVS
    assert int(replay_lib.num_windows(filled_replay(40), LENGTH)) == 13 * NUM_ENVS


def test_capacity_and_bytes():
    # min(replay_size, budget) in total, split over envs (docs/algorithm.md §5.4 / §11).
    assert replay_lib.capacity_per_env(1_000_000, 250_000, 4) == 62_500
    assert replay_lib.capacity_per_env(500_000, 1_000_000, 4) == 125_000
    assert replay_lib.capacity_per_env(10, 100, 4) == 3  # rounded up
    with pytest.raises(ValueError, match="num_envs"):
        replay_lib.capacity_per_env(10, 100, 0)
    # pos 2 float32 + view 4 uint8 + action 3 float32 + reward float32 + 3 bools.
    assert replay_lib.bytes_per_step(OBS_SPEC, ACTION_SPEC) == 8 + 4 + 12 + 4 + 3
    replay = filled_replay(3)
    leaves = jax.tree.leaves(replay.steps)
    assert all(x.shape[:2] == (CAPACITY, NUM_ENVS) for x in leaves)


def test_log_keys_are_not_stored():
    spec = core.ObsSpec.from_keys(pos=core.vector(2, "target"),
                                  log_camera=core.image(8, 8, "privileged"))
    assert replay_lib.stored_keys(spec) == {"target": ("pos",), "privileged": ()}
    stored = replay_lib.step_spec(spec, ACTION_SPEC)["obs"]
    assert stored == {"target": {"pos": jax.ShapeDtypeStruct((2,), jnp.float32)},
                      "privileged": {}}
    assert replay_lib.bytes_per_step(spec, ACTION_SPEC) == 8 + 12 + 4 + 3
