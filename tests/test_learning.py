"""Does it learn? Training runs with known answers, through the same loop and agent as a user's run.

The probes (``envs_mjx/tasks/probes.py``) each isolate one ingredient: a critic fitting a
discounted constant return, a critic splitting values by a visible bit, an actor following a
visible cue, and the privileged-sensing case where only the privileged stream says which action
pays. The last test is a regression guard on a real task: the privileged DreamerV3 upper bound
solving a small blind_nav.

Every run is one seed at the ``debug`` size in float32 (``--configs=debug``), trained by
``scaffolder_jax.runtime.host_loop.train`` exactly as ``python -m experiments.run`` would; the analytic
answers and the budgets are stated beside each test. Each run is a module-scoped fixture, built
once and read by every test that needs it; the explicit xdist groups split the runs over the
two CI workers.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import experiment as experiment_lib
from scaffolder_jax.dreamer.behavior import TARGET_STATE, named_state, state_input
from scaffolder_jax.runtime import host_loop

EVAL_EPISODES = 64          # behind every success rate below
PROBE_STEPS = 3_000         # env steps (= updates at the debug train ratio) per probe run
CUE_STEPS = 3_000
LOOK_STEPS = 4_000
LOOK_MIN_SUCCESS = 0.95     # looking first always: 1.0; looking half the time: 0.75
LOOK_SEEDS = "0,1"          # trained together; each must reach LOOK_MIN_SUCCESS
NAV_STEPS = 20_000
NAV_MIN_SUCCESS = 0.85
VALUE_TOLERANCE = 0.10      # relative
# The probes' settings. Learning rates of 1e-3: at the debug size (32 units) the defaults (1e-4
# for the world model, 3e-5 for actor and critic) move a critic by 0.001 in 3,000 updates. No
# free nats: a probe's whole observation holds a nat or two (a bit is 0.69), and under
# DreamerV3's 1-nat free bits the prior is not trained on it and the posterior may keep what
# the prior cannot predict, so imagination goes blind to it (the sign probe's values came out
# ±0.7 instead of ±1, the constant probe's 33% low); real tasks carry far more than a nat.
PROBE_FLAGS = ("--agent.model_opt.lr=1e-3", "--agent.actor_opt.lr=1e-3",
               "--agent.critic_opt.lr=1e-3", "--agent.dyn_free=0", "--agent.rep_free=0")


def train(logdir, env: str, method: str, steps: int, *overrides: str):
    """Train one seed as the run command would; returns (setup, final run state, the last
    evaluation's scores by policy)."""
    experiment = experiment_lib.parse_args([
        f"--env={env}", f"--method={method}", "--configs=debug", f"--steps={steps}",
        f"--eval_every={steps}", f"--run.eval_episodes={EVAL_EPISODES}", "--run.video=false",
        "--run.chunk_steps=1024", f"--logdir={logdir}", *overrides])
    setup = experiment_lib.build(experiment)
    state = host_loop.train(setup, logdir)
    records = [json.loads(line) for line in (logdir / "scores.jsonl").read_text().splitlines()]
    last = max(record["step"] for record in records)
    scores = {r["policy"]: r for r in records if r["step"] == last}
    assert all(len(r["episode_scores"]) == EVAL_EPISODES for r in scores.values())
    return setup, state, scores


@functools.lru_cache(maxsize=None)
def _first_step_fn(setup):
    """jit(cues -> (critic values, π⁻'s action probabilities)) at the first state of an episode
    with each given cue, for seed 0's agent."""
    agent = setup.agent

    def fn(agent_state, cues):
        first = jax.vmap(setup.task.reset_to)(cues)
        carry = agent.initial_carry(cues.shape[0])
        is_first = jnp.ones(cues.shape, bool)
        carry, _ = agent.act(agent_state, carry, first.obs, is_first, jax.random.PRNGKey(0),
                             "target")
        logits = agent.actor.dist(agent_state.params["actor"],
                                  state_input(named_state(carry["state"]), TARGET_STATE))
        return agent.values(agent_state, carry), jax.nn.softmax(logits["logits"], -1)

    return jax.jit(fn)


def first_step(setup, state, cues):
    agent_state = jax.tree.map(lambda x: x[0], state.agent)
    values, probs = _first_step_fn(setup)(agent_state, jnp.asarray(cues, jnp.int32))
    return {k: np.asarray(v) for k, v in values.items()}, np.asarray(probs)


def far_from(measured, expected, what: str) -> str | None:
    """None within 10% of the analytic value, or of the reward's unit where the value is
    smaller (a value near 0 has no meaningful relative error); else what is off."""
    tolerance = VALUE_TOLERANCE * max(abs(expected), 1.0)
    if abs(measured - expected) <= tolerance:
        return None
    return f"{what}: {measured:.3f}, analytic {expected:.3f} (tolerance {tolerance:.3f})"


def assert_close(measured, expected, what: str):
    problem = far_from(measured, expected, what)
    assert problem is None, problem


# The known answers, as checks that name what is off (empty: learnt). tests/test_broken_learners.py
# asserts that each check fails on a learner broken the way it should catch.


def constant_value_problems(setup, state) -> list[str]:
    # γ = 1 − 1/horizon = 0.9 (the probes' settings); T = 5 rewards of 1: 4.0951
    expected = setup.task.value(setup.agent.config.discount)
    values, _ = first_step(setup, state, [0, 1])
    found = [far_from(float(value), expected, f"v(first state), distractor bit {distractor}")
             for distractor, value in enumerate(values["critic"])]
    return [problem for problem in found if problem]


def cue_problems(scores) -> list[str]:
    # 4 actions: a uniform policy succeeds 25% of the time
    score = scores["target"]["score"]
    return [] if score >= 0.95 else [f"π⁻ follows the cue in {score:.3f} of the episodes"]


def final_target_scores(logdir) -> dict[int, float]:
    """Each seed's π⁻ score at the run's last evaluation."""
    records = [json.loads(line) for line in (logdir / "scores.jsonl").read_text().splitlines()]
    last = max(record["step"] for record in records)
    return {r["seed"]: r["score"] for r in records
            if r["step"] == last and r["policy"] == "target"}


def look_problems(seed_scores: dict[int, float]) -> list[str]:
    # a π⁻ that looks with probability q succeeds with probability (1 + q) / 2: 0.75 at q = 1/2
    return [f"seed {seed}: π⁻ succeeds in {score:.3f} of the episodes (it looks first in about "
            f"{max(2 * score - 1, 0):.2f})"
            for seed, score in seed_scores.items() if score < LOOK_MIN_SUCCESS]


def train_look(tmp_path) -> dict[int, float]:
    """probe_look for Scaffolder, LOOK_SEEDS vmapped; each seed's final π⁻ score."""
    train(tmp_path, "probe_look", "scaffolder", LOOK_STEPS, *PROBE_FLAGS, f"--seeds={LOOK_SEEDS}")
    return final_target_scores(tmp_path)


# blind_nav keeps DreamerV3's free nats (its observations hold several nats) and the default
# actor and critic learning rates (3e-5); only the world model learns faster, at 1e-3. At the
# debug size the default world-model rate (1e-4) needs about 10k updates before the reward head
# beats its base rate and 30k to solve the grid; with 1e-3 for the world model, seeds 0-3 reach
# 0.95-0.98 from 16-20k updates on; with actor and critic at 1e-4 as well, seed 0 wavers between
# 0.77 and 0.88 from 16k to 32k updates.
NAV_FLAGS = ("--agent.model_opt.lr=1e-3",)


# --------------------------------------------------------------------------------------------
# Probes on the target stream (DreamerV3, o⁻ only)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def constant_run(tmp_path_factory):
    return train(tmp_path_factory.mktemp("constant"), "probe_constant", "dreamerv3",
                 PROBE_STEPS, *PROBE_FLAGS)


@pytest.fixture(scope="module")
def sign_run(tmp_path_factory):
    return train(tmp_path_factory.mktemp("sign"), "probe_sign", "dreamerv3", PROBE_STEPS,
                 *PROBE_FLAGS)


@pytest.fixture(scope="module")
def cue_run(tmp_path_factory):
    return train(tmp_path_factory.mktemp("cue"), "probe_cue", "dreamerv3", CUE_STEPS,
                 *PROBE_FLAGS)


@pytest.mark.xdist_group("learning-target")
def test_critic_learns_a_discounted_constant_return(constant_run):
    setup, state, _ = constant_run
    assert not constant_value_problems(setup, state)


@pytest.mark.xdist_group("learning-target")
def test_critic_splits_values_by_a_visible_bit(sign_run):
    setup, state, _ = sign_run
    values, _ = first_step(setup, state, [0, 1])
    for bit, value in enumerate(values["critic"]):
        assert_close(float(value), setup.task.value(bit), f"v(first state | bit {bit})")


@pytest.mark.xdist_group("learning-target")
def test_actor_follows_a_visible_cue(cue_run):
    _, _, scores = cue_run
    assert not cue_problems(scores), scores["target"]


# --------------------------------------------------------------------------------------------
# The privileged cue: only o^p says which action pays
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def privileged_runs(tmp_path_factory):
    return {method: train(tmp_path_factory.mktemp(method), "probe_privileged_cue", method,
                          PROBE_STEPS, *PROBE_FLAGS)
            for method in ("dreamerv3_privileged", "scaffolder", "dreamerv3")}


@pytest.mark.xdist_group("learning-privileged")
def test_privileged_policies_use_the_privileged_cue(privileged_runs):
    assert privileged_runs["dreamerv3_privileged"][2]["target"]["score"] >= 0.95
    assert privileged_runs["scaffolder"][2]["explore"]["score"] >= 0.95   # π⁺


@pytest.mark.xdist_group("learning-privileged")
def test_target_policies_stay_at_chance(privileged_runs):
    # 2 actions, 64 episodes: chance is 0.5 with a standard deviation of 0.0625
    for method in ("dreamerv3", "scaffolder"):
        score = privileged_runs[method][2]["target"]["score"]
        assert 0.3 <= score <= 0.7, (method, score)


@pytest.mark.xdist_group("learning-privileged")
def test_scaffolded_critic_knows_the_privileged_bit(privileged_runs):
    setup, state, _ = privileged_runs["scaffolder"]
    task = setup.task
    values, probs = first_step(setup, state, [0, 1])
    for bit in (0, 1):
        # v(s⁻, s⁺) of the blind π⁻: 1 + q for bit 1, 1 − q for bit 0 (q = π⁻(action 1), bonus 1)
        expected = task.blind_value(bit, float(probs[bit, 1]))
        assert_close(float(values["critic"][bit]), expected, f"v(s⁻, s⁺ | bit {bit})")
        # v⁺(s⁺) of π⁺, which follows the bit: return 2 for bit 1, 1 for bit 0
        assert_close(float(values["full_critic"][bit]), task.sighted_value(bit),
                     f"v⁺(s⁺ | bit {bit})")


@pytest.mark.xdist_group("learning-privileged")
def test_target_only_critic_predicts_the_average(privileged_runs):
    setup, state, _ = privileged_runs["dreamerv3"]
    values, _ = first_step(setup, state, [0, 1])
    # blind to the bit, any policy's value is the average over bits: (1 + bonus) / 2 = 1
    average = (1.0 + setup.task.config.bonus) / 2
    for bit in (0, 1):
        assert_close(float(values["critic"][bit]), average, f"v(s⁻), bit {bit} hidden")


# --------------------------------------------------------------------------------------------
# Looking first: π⁻ learns through nested latent imagination
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("learning-look")
def test_scaffolders_target_policy_learns_to_look_through_nli(tmp_path):
    # Looking pays only through the view it brings at the next step, which π⁻ can value only
    # by imagining it: the target posterior stepping on embeddings predicted from s⁺.
    # Every seed must: a learner with its embedding predictor untrained still learnt to look
    # in one seed of two (the untrained head's output still varies with s⁺).
    seed_scores = train_look(tmp_path)
    assert len(seed_scores) == 2 and not look_problems(seed_scores), seed_scores


# --------------------------------------------------------------------------------------------
# Regression: a real task
# --------------------------------------------------------------------------------------------


@pytest.mark.xdist_group("learning-nav")
def test_privileged_dreamer_solves_a_small_blind_nav(tmp_path):
    _, _, scores = train(tmp_path, "blind_nav", "dreamerv3_privileged", NAV_STEPS,
                         "--task.grid_size=5", "--task.episode_length=10", *NAV_FLAGS)
    # random walk: 0.16-0.27 (5 x 5 grid, 10 steps)
    assert scores["target"]["score"] >= NAV_MIN_SUCCESS, scores["target"]
