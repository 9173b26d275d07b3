"""Every registered env, through the training wrappers: a batch of 8 for 200 random steps.

One jitted rollout (reset + lax.scan) per env, run three times (two keys, one of them twice).
New tasks are covered as soon as they are added to the registry.

MuJoCo tasks cost minutes to compile on a 2-core CPU, so they run a smaller profile
(``PHYSICS_PROFILE``): a batch of 2 stepped by the jitted wrapped ``env.step`` from Python, the
same compiled function (same config and batch) that their own test modules use, so the
persistent compilation cache serves both. Their physics is checked in depth there (parity with
C MuJoCo, contacts, touch, information structure).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import list_envs, make
from envs_mjx.core import wrap_for_training

NUM_ENVS, NUM_STEPS = 8, 200
# name -> (num_envs, num_steps, task overrides) for MuJoCo tasks; see the module docstring.
_HAND = (2, 40, {"reset_bank_size": 16})
PHYSICS_PROFILE = {
    "blind_cube": _HAND, "blind_pen": _HAND, "visual_cube": _HAND, "visual_pen": _HAND,
    "blind_pick": (2, 40, {}), "wrist_pick_place": (2, 40, {}), "occluded_pick_place": (2, 40, {}),
    "blind_locomotion": (2, 40, {}), "noisy_monkey": (2, 40, {}),
    "blind_deaf_piano": (2, 40, {}),
}

# Tasks whose reset is deterministic by definition (docs/tasks.md §5.3): every key and every env
# of a batch start from the same state.
DETERMINISTIC_RESET = {"blind_deaf_piano"}


def _digest(obs) -> dict:
    """Per env, the sum of every observation key (enough to compare trajectories cheaply)."""
    return jax.tree.map(lambda x: x.reshape(x.shape[0], -1).astype(jnp.float32).sum(-1), obs)


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _record(state) -> dict:
    return {"obs": _digest(state.obs), "reward": state.reward,
            "is_first": state.is_first, "is_last": state.is_last,
            "terminated": state.terminated, "step": state.info["step"],
            "unstable": state.info["unstable"],
            "finite": _all_finite((state.obs, state.reward, state.metrics,
                                   state.info.get("sim_state", ())))}


def _rollout_fn(env):
    def body(state, key):
        action = env.action_spec.sample(key, env.batch_shape)
        state = env.step(state, action)
        return state, _record(state)

    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        first = env.reset(reset_key)
        last, records = jax.lax.scan(body, first, jax.random.split(action_key, NUM_STEPS))
        return first, last, records

    return jax.jit(rollout)


def _stepwise_rollout_fn(env, num_steps):
    """The same rollout from Python over the jitted wrapped step (shares its compilation)."""
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    sample = jax.jit(lambda key: env.action_spec.sample(key, env.batch_shape))

    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        state = first = reset(reset_key)
        records = []
        for action_key in jax.random.split(action_key, num_steps):
            state = step(state, sample(action_key))
            records.append(_record(state))
        return first, state, jax.tree.map(lambda *xs: jnp.stack(xs), *records)

    return rollout


# one xdist worker per env (README runs pytest with --dist loadgroup): the fixture builds and
# compiles its env once; the group is named after the env so that test_hand joins blind_cube's
@pytest.fixture(scope="module", params=[pytest.param(name, marks=pytest.mark.xdist_group(name))
                                        for name in list_envs()])
def run(request):
    if request.param in PHYSICS_PROFILE:
        num_envs, num_steps, overrides = PHYSICS_PROFILE[request.param]
        env = wrap_for_training(make(request.param, **overrides), num_envs=num_envs)
        rollout = _stepwise_rollout_fn(env, num_steps)
    else:
        env = wrap_for_training(make(request.param), num_envs=NUM_ENVS)
        rollout = _rollout_fn(env)
    results = [rollout(jax.random.key(seed)) for seed in (0, 0, 1)]
    return env, results


def test_states_match_the_specs(run):
    env, results = run
    for state in results[0][:2]:   # after reset and after 200 steps
        batch = env.batch_shape
        env.obs_spec.check(state.obs, batch)
        assert state.reward.shape == batch and state.reward.dtype == jnp.float32
        for flag in (state.terminated, state.truncated, state.is_first):
            assert flag.shape == batch and flag.dtype == jnp.bool_
        for name, value in state.metrics.items():
            assert value.shape == batch and value.dtype == jnp.float32, name
        sim_state = state.info["sim_state"]   # docs/tasks.md §1: every env provides one
        assert sim_state.ndim == 2 and sim_state.shape[0] == batch[0]
        assert sim_state.dtype == jnp.float32
    assert env.obs_spec.target, "the target stream must have at least one key"
    assert env.episode_length >= 1


def test_random_rollout_stays_finite_and_stable(run):
    _, results = run
    first, _, records = results[0]
    assert bool(_all_finite((first.obs, first.info["sim_state"])))
    np.testing.assert_array_equal(records["finite"], True)
    assert not np.any(records["unstable"]), "some env blew up under random actions"


def test_auto_reset_contract(run):
    env, results = run
    first, _, records = results[0]
    assert np.all(first.is_first)
    is_first, is_last = np.asarray(records["is_first"]), np.asarray(records["is_last"])
    # a finished episode is followed by exactly one fresh first step, with zero reward
    np.testing.assert_array_equal(is_first[1:], is_last[:-1])
    np.testing.assert_array_equal(np.asarray(records["reward"])[is_first], 0.0)
    assert not np.any(is_first & is_last)
    assert np.all(np.asarray(records["step"]) <= env.episode_length)
    assert not np.any(np.asarray(records["terminated"]) & ~is_last)


def test_same_key_same_trajectory(run):
    _, results = run
    for a, b in zip(jax.tree.leaves(results[0][2]), jax.tree.leaves(results[1][2])):
        np.testing.assert_array_equal(a, b)


def test_different_keys_different_resets(run, request):
    _, results = run
    first_a, first_b = results[0][0], results[2][0]
    if request.node.callspec.params["run"] in DETERMINISTIC_RESET:
        for a, b in zip(jax.tree.leaves(first_a.obs), jax.tree.leaves(first_b.obs)):
            np.testing.assert_array_equal(a, b)
        return
    differs = [bool(jnp.any(a != b)) for a, b in zip(jax.tree.leaves(first_a.obs),
                                                       jax.tree.leaves(first_b.obs))]
    assert any(differs), "two reset keys gave the same initial observations"
    # and the envs of one batch start differently from each other
    within = [bool(jnp.any(x != x[:1])) for x in jax.tree.leaves(first_a.obs)]
    assert any(within), "all envs of the batch start from the same observation"
