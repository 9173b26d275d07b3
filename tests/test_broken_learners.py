"""The learning tests catch broken learners: each variant below breaks one piece of the update,
trains exactly as its learning test does (tests/test_learning.py), and the test's own check
must then fail.

| variant | what is broken | the check that must fail |
|---|---|---|
| advantages zeroed | λ-returns replaced by the critic's values, so every advantage is 0 | π⁻ follows a visible cue |
| reward head detached | the reward loss is dropped: the head keeps its initial output | the critic's value of a constant return |
| critic target shifted | the critic regresses R_{t+1} instead of R_t | the critic's value of a constant return |
| embeddings untrained | the embed head's loss is dropped: ê⁻ in NLI carries no information | π⁻ learns to look |
| prior in NLI | NLI's target chain steps the prior, never seeing ê⁻ | π⁻ learns to look |
| π⁻ frozen | π⁻'s gradient is zeroed before its optimiser step | π⁻ learns to look |

Each variant is a whole probe training run (about two minutes of a core), so the module is
marked slow.
"""

import jax
import jax.numpy as jnp
import pytest

from scaffolder_jax.dreamer import agent as agent_lib
from scaffolder_jax.dreamer import behavior, imagine, rssm as rssm_lib, world_model
from tests import test_learning as learning

pytestmark = pytest.mark.slow


def _advantages_zeroed(monkeypatch):
    def returns_equal_to_values(rewards, values, conts, discount, lam, unroll=1):
        return values[:-1]

    monkeypatch.setattr(behavior, "lambda_returns", returns_equal_to_values)


def _reward_head_detached(monkeypatch):
    losses = world_model.WorldModel.losses

    def without_reward_loss(self, *args, **kwargs):
        out = losses(self, *args, **kwargs)
        return {**out, "reward": jnp.zeros_like(out["reward"])}

    monkeypatch.setattr(world_model.WorldModel, "losses", without_reward_loss)


def _critic_target_shifted(monkeypatch):
    critic_loss = behavior.critic_loss

    def one_step_later(critic, config, params, slow_params, traj, returns):
        shifted = jnp.concatenate([returns[1:], returns[-1:]], 0)
        return critic_loss(critic, config, params, slow_params, traj, shifted)

    monkeypatch.setattr(agent_lib, "critic_loss", one_step_later)


def _embeddings_untrained(monkeypatch):
    embed_loss = world_model.WorldModel.embed_loss

    def no_embed_training(self, *args, **kwargs):
        return 0.0 * embed_loss(self, *args, **kwargs)

    monkeypatch.setattr(world_model.WorldModel, "embed_loss", no_embed_training)


def _prior_in_nli(monkeypatch):
    def prior_step(rssm, params, state, action, embed, noise):
        return rssm_lib.img_step(rssm, params, state, action, noise)

    # only NLI's target chain: imagine.py reaches post_step through rssm_lib, so a module of
    # its own with the prior in its place
    class Chain:
        def __getattr__(self, name):
            return prior_step if name == "post_step" else getattr(rssm_lib, name)

    monkeypatch.setattr(imagine, "rssm_lib", Chain())


def _target_policy_frozen(monkeypatch):
    apply = agent_lib.Agent._apply

    def zero_for_target_actor(self, name, params, grads, opt_state):
        if name == "actor":
            grads = jax.tree.map(jnp.zeros_like, grads)
        return apply(self, name, params, grads, opt_state)

    monkeypatch.setattr(agent_lib.Agent, "_apply", zero_for_target_actor)


def _cue_check(tmp_path):
    _, _, scores = learning.train(tmp_path, "probe_cue", "dreamerv3", learning.CUE_STEPS,
                                  *learning.PROBE_FLAGS)
    return learning.cue_problems(scores)


def _constant_check(tmp_path):
    setup, state, _ = learning.train(tmp_path, "probe_constant", "dreamerv3",
                                     learning.PROBE_STEPS, *learning.PROBE_FLAGS)
    return learning.constant_value_problems(setup, state)


def _look_check(tmp_path):
    return learning.look_problems(learning.train_look(tmp_path))


@pytest.mark.parametrize("breaks, check", [
    (_advantages_zeroed, _cue_check),
    (_reward_head_detached, _constant_check),
    (_critic_target_shifted, _constant_check),
    (_embeddings_untrained, _look_check),
    # Caught since looking costs 0.1 (probe_look's look_cost): without the cost π⁻ drifted to
    # looking here (0.984) although its imagined chain never showed it the view.
    (_prior_in_nli, _look_check),
    (_target_policy_frozen, _look_check),
], ids=["advantages_zeroed", "reward_head_detached", "critic_target_shifted",
        "embeddings_untrained", "prior_in_nli", "target_policy_frozen"])
def test_the_learning_check_fails_on_a_broken_learner(breaks, check, tmp_path, monkeypatch):
    breaks(monkeypatch)
    problems = check(tmp_path)
    assert problems, f"the check passed although the learner was broken by {breaks.__name__}"
