"""The brax / Playground adapter (envs_mjx.adapters): a brax env stepped through the project's
env contract and training wrappers, its observation split into the declared streams."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs_mjx import core
from envs_mjx.adapters import BraxAdapter

envs = pytest.importorskip("brax.envs")  # brax is in the dev extra and the brax extra

SPLIT = {"positions": ("target", slice(0, 2)), "velocities": ("privileged", [2, 3])}


@pytest.fixture(scope="module")
def pendulum():
    # inverted_pendulum's observation: cart position, pole angle, then their velocities
    return envs.get_environment("inverted_pendulum", backend="mjx")


def test_the_split_puts_each_part_of_the_observation_in_its_stream(pendulum):
    adapter = BraxAdapter(pendulum, SPLIT, episode_length=50)
    assert adapter.obs_spec.target["positions"].shape == (2,)
    assert adapter.obs_spec.privileged["velocities"].shape == (2,)
    assert adapter.action_spec == core.ActionSpec(1)
    key = jax.random.PRNGKey(3)
    state = jax.jit(adapter.reset)(key)
    raw = pendulum.reset(key).obs
    np.testing.assert_allclose(state.obs["target"]["positions"], raw[:2])
    np.testing.assert_allclose(state.obs["privileged"]["velocities"], raw[2:])
    adapter.obs_spec.check(state.obs)
    assert state.info["sim_state"].shape == (4,)  # q and qd of the cart and the pole


def test_batched_training_steps_are_the_brax_envs_and_the_limit_truncates(pendulum):
    env = core.wrap_for_training(BraxAdapter(pendulum, SPLIT, episode_length=3), num_envs=2)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    action = jnp.array([[0.5], [-0.5]])
    after = step(state, action)
    # the first step is the brax env's own step from the state the adapter holds
    expected = jax.vmap(pendulum.step)(state.physics, action)
    np.testing.assert_allclose(after.reward, expected.reward, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(after.obs["target"]["positions"], expected.obs[:, :2],
                               rtol=1e-5, atol=1e-6)
    lasts, firsts = [bool(after.is_last[0])], [bool(after.is_first[0])]
    for _ in range(3):
        after = step(after, action)
        lasts.append(bool(after.is_last[0]))
        firsts.append(bool(after.is_first[0]))
    # steps 1-3 of the episode, the third truncated by the limit, then a fresh episode
    assert lasts == [False, False, True, False] and firsts == [False, False, False, True]
    assert not bool(after.terminated.any())


def test_a_split_that_misses_or_repeats_elements_is_refused(pendulum):
    with pytest.raises(ValueError, match=r"missing \[3\]"):
        BraxAdapter(pendulum, {"a": ("target", slice(0, 3))})
    with pytest.raises(ValueError, match=r"taken twice \[1\]"):
        BraxAdapter(pendulum, {"a": ("target", [0, 1]), "b": ("privileged", [1, 2, 3])})
    with pytest.raises(ValueError, match="stream"):
        BraxAdapter(pendulum, {"a": ("secret", slice(0, 4))})


@struct.dataclass
class _Data:
    qpos: jax.Array
    qvel: jax.Array


@struct.dataclass
class _State:
    data: _Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class _DictObsEnv:
    """Playground's shape of env: a dict observation and ``data`` with qpos and qvel."""

    action_size = 2

    def reset(self, rng):
        return self._state(jnp.zeros(3))

    def step(self, state, action):
        return self._state(state.data.qpos + action.sum())

    @staticmethod
    def _state(qpos):
        return _State(data=_Data(qpos, qpos * 0), obs={"state": qpos[:2], "privileged_state": qpos},
                      reward=qpos.sum(), done=jnp.zeros(()), metrics={"height": qpos[0]},
                      info={})


def test_a_dict_observation_maps_its_keys_to_streams():
    adapter = BraxAdapter(_DictObsEnv(), {"state": "target", "privileged_state": "privileged"})
    state = adapter.reset(jax.random.PRNGKey(0))
    assert set(state.obs["target"]) == {"state"}
    assert state.obs["privileged"]["privileged_state"].shape == (3,)
    state = adapter.step(state, jnp.array([0.25, 0.25]))
    np.testing.assert_allclose(state.obs["target"]["state"], [0.5, 0.5])
    assert float(state.reward) == pytest.approx(1.5)
    assert float(state.metrics["height"]) == pytest.approx(0.5)
    assert state.info["sim_state"].shape == (6,)
    with pytest.raises(ValueError, match="every observation key"):
        BraxAdapter(_DictObsEnv(), {"state": "target"})
