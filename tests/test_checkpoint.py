"""Checkpoints of states that hold zero-size arrays (mjx.Data.act of the Shadow Hand, whose
actuators have no activation state): orbax refuses to save those, so they travel as empty nodes
and come back with their shapes, dtypes and shardings."""

import flax
import jax
import jax.numpy as jnp
import numpy as np

from scaffolder_jax.runtime.checkpoint import Checkpointer, with_empty_arrays, without_empty_arrays


@flax.struct.dataclass
class PhysicsLike:
    qpos: jax.Array
    act: jax.Array       # (envs, 0): no activation state
    sensors: dict


def _state():
    return PhysicsLike(qpos=jnp.arange(6.0).reshape(2, 3), act=jnp.zeros((2, 0)),
                       sensors={"touch": jnp.ones((2, 0), jnp.int32), "steps": jnp.full((2,), 7)})


def test_empty_arrays_become_empty_nodes_and_come_back():
    state = _state()
    stripped = without_empty_arrays(state)
    assert stripped.act is None and stripped.sensors["touch"] is None
    np.testing.assert_array_equal(stripped.qpos, state.qpos)
    refilled = with_empty_arrays(stripped, jax.eval_shape(lambda: state))
    assert refilled.act.shape == (2, 0) and refilled.act.dtype == jnp.float32
    assert refilled.sensors["touch"].shape == (2, 0)
    assert refilled.sensors["touch"].dtype == jnp.int32


def test_a_state_with_empty_arrays_saves_and_restores(tmp_path):
    state = _state()
    checkpointer = Checkpointer(tmp_path / "ckpt")
    checkpointer.save(5, state)
    step, restored = checkpointer.restore_latest(state)
    assert step == 5
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        assert got.shape == want.shape and got.dtype == want.dtype
        assert got.sharding == want.sharding
        np.testing.assert_array_equal(got, want)
    checkpointer.close()
