"""Imagination steps and image CNNs recomputed in the backward pass (config.AgentConfig
.imag_remat, rssm.remat_step; .cnn_remat, nets.conv_module): the same values and gradients as
keeping every intermediate, in the plain rollout and in the updates of Scaffolder (NLI and π⁺'s
rollout in one scan) and DreamerV3, with the recomputation actually in the traced update.

Recomputing runs the same operations again, so results are compared at float32 to rtol 1e-5,
atol 1e-6 (XLA may fuse the recomputed steps differently). Debug size, CPU."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.core import ActionSpec, ObsSpec, image, vector
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.agent import Agent
from scaffolder_jax.dreamer.config import apply_overrides, make_agent_config
from scaffolder_jax.sizes import SIZES
from tests.test_agent import SMALL, random_batch
from tests.test_unroll import (ACTION, ATOL, RTOL, VECTOR_SPEC, assert_trees_close,
                               imagine_value_and_grads)


def test_imagine_recomputed_equals_kept_with_gradients():
    s = SIZES["debug"]
    rssm = rssm_lib.RSSM(s.deter, s.rssm_units, s.stoch, s.classes)
    params = rssm_lib.init_params(rssm, jax.random.PRNGKey(0), ACTION, 6)
    results = {remat: imagine_value_and_grads(rssm, params, remat=remat)
               for remat in (False, True)}
    assert_trees_close(results[True], results[False])
    # the gradient is not trivially zero: the comparison has something to compare
    assert float(jnp.abs(results[False][1][1]).sum()) > 0


# a target camera and a privileged vector: both world models encode and decode an image
IMAGE_SPEC = ObsSpec.from_keys(cam=image(16, 16, "target"), obs=vector(3, "target"),
                               flag=vector(2, "privileged"))
CASES = {"imag_remat": VECTOR_SPEC, "cnn_remat": IMAGE_SPEC}


def agent(method: str, option: str, on: bool) -> Agent:
    config = apply_overrides(make_agent_config(method, "debug"), {**SMALL, option: on})
    return Agent(config, CASES[option], ActionSpec(ACTION))


def has_remat(jaxpr) -> bool:
    """Whether a checkpoint (remat) call appears anywhere in ``jaxpr``, sub-jaxprs included."""
    for eqn in jaxpr.eqns:
        if "remat" in eqn.primitive.name or "checkpoint" in eqn.primitive.name:
            return True
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns") and has_remat(inner):
                    return True
    return False


@pytest.mark.parametrize("method,option", [("scaffolder", "imag_remat"),
                                           ("dreamerv3", "imag_remat"),
                                           ("scaffolder", "cnn_remat")])
def test_an_update_with_recomputed_steps_equals_the_kept_one(method, option):
    plain, recomputed = agent(method, option, False), agent(method, option, True)
    state = jax.jit(plain.init)(jax.random.PRNGKey(0))
    batch, key = random_batch(plain), jax.random.PRNGKey(1)
    results = {}
    for name, learner in (("plain", plain), ("recomputed", recomputed)):
        traced = jax.jit(learner.update).trace(state, batch, key, 0)
        results[name] = (has_remat(traced.jaxpr.jaxpr),
                         jax.device_get(traced.lower().compile()(state, batch, key, 0)))
    assert not results["plain"][0] and results["recomputed"][0]
    (new_plain, metrics_plain), (new_recomputed, metrics_recomputed) = (
        results["plain"][1], results["recomputed"][1])
    assert set(metrics_plain) == set(metrics_recomputed)
    assert "loss/actor" in metrics_plain
    for name in sorted(metrics_plain):
        np.testing.assert_allclose(metrics_recomputed[name], metrics_plain[name], rtol=RTOL,
                                   atol=ATOL, err_msg=name)
    assert_trees_close(new_recomputed.params, new_plain.params)
    # the actors did move, so equal params mean equal actor gradients
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), new_plain.params["actor"],
                         state.params["actor"])
    assert max(jax.tree.leaves(moved)) > 0


@pytest.mark.parametrize("field", ["imag_remat", "cnn_remat"])
@pytest.mark.parametrize("value", [1, "yes", None])
def test_a_bad_remat_choice_is_rejected_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        apply_overrides(make_agent_config("scaffolder", "debug"), {field: value})
