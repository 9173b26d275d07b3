"""The model-free baselines: PPO's known answers, what AAC's and RMA+'s networks read, RMA+'s
stages through a resume, and the run command for both."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import envs_mjx
from experiments import run as cli
from experiments import experiment as experiment_lib
from scaffolder_jax.ppo import agent as ppo_agent
from scaffolder_jax.ppo import config as ppo_config
from scaffolder_jax.ppo import programs as ppo_programs
from scaffolder_jax.runtime.checkpoint import Checkpointer
from scaffolder_jax.runtime.chunk import full_chunk, host_counters, make_train_chunk
from scaffolder_jax.runtime.config import RunConfig
from scaffolder_jax.runtime.evaluation import eval_keys, make_evaluate
from scaffolder_jax.runtime.logger import read_jsonl
from scaffolder_jax.runtime.seeds import abstract_run_state, init_run_state

# --------------------------------------------------------------------------------------------
# GAE and the clipped objective
# --------------------------------------------------------------------------------------------

REWARD = jnp.array([1.0, 2.0, 3.0, 4.0])
VALUE = jnp.array([0.5, 1.0, 1.5, 2.0])
NEXT_VALUE = jnp.array([1.0, 1.5, 2.0, 2.5])
GAMMA, LAMBDA = 0.9, 0.8


def test_gae_stops_at_a_terminal_in_the_middle():
    """o_2 is terminal: δ_1 = r_1 − v_1 (nothing bootstrapped) and A_1 does not reach past it.
    By hand: δ = 1.4, 1.0, 3.3, 4.25; A_3 = 4.25, A_2 = 3.3 + 0.72·4.25 = 6.36, A_1 = 1.0,
    A_0 = 1.4 + 0.72·1.0 = 2.12."""
    flags = jnp.array([False, True, False, False])
    advantage = ppo_agent.gae(REWARD, VALUE, NEXT_VALUE, flags, flags, GAMMA, LAMBDA)
    np.testing.assert_allclose(advantage, [2.12, 1.0, 6.36, 4.25], rtol=1e-6)


def test_gae_bootstraps_a_truncated_episode_end():
    """o_2 ends the episode by the time limit only: δ_1 = 2 + 0.9·1.5 − 1 = 2.35 bootstraps,
    but A_1 still does not reach into the next episode: A_0 = 1.4 + 0.72·2.35 = 3.092."""
    last = jnp.array([False, True, False, False])
    advantage = ppo_agent.gae(REWARD, VALUE, NEXT_VALUE, jnp.zeros(4, bool), last, GAMMA, LAMBDA)
    np.testing.assert_allclose(advantage, [3.092, 2.35, 6.36, 4.25], rtol=1e-6)


@pytest.mark.parametrize("ratio, advantage, zero", [
    (1.5, 1.0, True),     # above 1 + ε with A > 0: clipped
    (0.5, -1.0, True),    # below 1 − ε with A < 0: clipped
    (1.1, 1.0, False),    # inside the range
    (0.5, 1.0, False),    # below the range but A > 0: the unclipped term is the minimum
    (1.5, -1.0, False),   # above the range but A < 0: likewise
])
def test_the_clipped_objective_has_no_gradient_outside_the_clip_range(ratio, advantage, zero):
    grad = jax.grad(lambda log_ratio: ppo_agent.clipped_surrogate(
        log_ratio, jnp.array([advantage]), 0.2, jnp.array([True])))(jnp.log(jnp.array([ratio])))
    if zero:
        assert float(grad[0]) == 0.0
    else:  # d/dlogρ of −ρA is −ρA
        np.testing.assert_allclose(grad[0], -ratio * advantage, rtol=1e-6)


def test_running_normalisation_matches_the_data_statistics():
    data = jax.random.normal(jax.random.PRNGKey(0), (3, 50, 2)) * jnp.array([2.0, 0.5]) + 3.0
    stats = ppo_agent.norm_init(2)
    for part in data:
        stats = ppo_agent.norm_update(stats, part)
    flat = data.reshape(-1, 2)
    np.testing.assert_allclose(stats["mean"], flat.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats["var"], flat.var(0), rtol=1e-3)


# --------------------------------------------------------------------------------------------
# PPO learns the probe: one of K actions rewarded, the cue in the target stream
# --------------------------------------------------------------------------------------------

PROBE_STEPS = 12_288


@pytest.fixture(scope="module")
def probe_run():
    task = envs_mjx.make("probe_cue")
    config = dataclasses.replace(ppo_config.make_ppo_config("aac", "debug"), rollout_length=16,
                                 epochs=4, minibatches=4, budget=PROBE_STEPS)
    run = RunConfig(steps=PROBE_STEPS, num_envs=16, seeds=(0, 1), chunk_steps=2048,
                             eval_episodes=64)
    setup = ppo_programs.make_ppo_setup(task, config, run)
    state = init_run_state(setup)
    chunk = make_train_chunk(setup)
    while int(host_counters(state)["env_steps"][0]) < PROBE_STEPS:
        state, _ = chunk(state, full_chunk(setup))
    keys = np.asarray(eval_keys(run.seeds, PROBE_STEPS))
    results, _ = make_evaluate(setup)(state.agent, keys, np.int32(PROBE_STEPS))
    return setup, state, results


def test_ppo_follows_the_cue_on_every_seed(probe_run):
    """A uniform policy succeeds 1 time in 4; after 12,288 env steps PPO picks the cued action
    in at least 95% of 64 evaluation episodes, on both (vmapped) seeds."""
    _, state, results = probe_run
    success = np.asarray(results["target"]["score"]).mean(axis=1)
    assert success.shape == (2,) and np.all(success >= 0.95), success
    counters = host_counters(state)
    np.testing.assert_array_equal(counters["env_steps"], [PROBE_STEPS] * 2)
    np.testing.assert_array_equal(counters["updates"], [PROBE_STEPS // 256 * 16] * 2)


# --------------------------------------------------------------------------------------------
# What the networks read
# --------------------------------------------------------------------------------------------


def _agent(method: str, env: str = "car_flag"):
    task = envs_mjx.make(env)
    agent = ppo_agent.PPOAgent(ppo_config.make_ppo_config(method, "debug"), task.obs_spec,
                         task.action_spec, ppo_programs.sim_state_size(task))
    state = task.reset(jax.random.PRNGKey(1))
    obs = jax.tree.map(lambda x: x[None], state.obs)
    return agent, jax.jit(agent.init)(jax.random.PRNGKey(2)), obs


def _privileged_gradient(fn, obs):
    grads = jax.jit(jax.grad(lambda o: jnp.sum(fn(o))))(obs)
    return (float(sum(jnp.sum(jnp.abs(g)) for g in jax.tree.leaves(grads["privileged"]))),
            float(sum(jnp.sum(jnp.abs(g)) for g in jax.tree.leaves(grads["target"]))))


def test_aac_critic_reads_the_privileged_keys_and_its_actor_does_not():
    agent, train_state, obs = _agent("aac")
    params, norm, first = train_state.params, train_state.norm, jnp.array([True])

    def actor(o):
        carry = agent.observe(agent.initial_carry(1), o, first)
        return agent.policy(params, norm, carry["frames"])["mean"]

    def critic(o):
        carry = agent.observe(agent.initial_carry(1), o, first)
        return agent.value(params, norm, carry["frames"], o)

    actor_priv, actor_target = _privileged_gradient(actor, obs)
    critic_priv, critic_target = _privileged_gradient(critic, obs)
    assert actor_priv == 0.0 and actor_target > 0.0
    assert critic_priv > 0.0 and critic_target > 0.0


def test_the_rma_regressor_targets_the_teachers_latent_with_stopped_gradients():
    agent, train_state, obs = _agent("rma_plus")
    params, norm = train_state.params, train_state.norm
    carry = agent.observe(agent.initial_carry(1), obs, jnp.array([True]))
    batch = {"history": carry["history"], "sim_state": jnp.array([[0.3, -0.2, 1.0, 0.0]]),
             "valid": jnp.array([True])}
    grads = jax.jit(jax.grad(
        lambda p: ppo_programs.adaptation_loss(agent, p["adapt"], p, norm, batch)))(params)
    assert all(float(jnp.max(jnp.abs(g))) == 0.0 for g in jax.tree.leaves(grads["extrinsics"]))
    assert any(float(jnp.max(jnp.abs(g))) > 0.0 for g in jax.tree.leaves(grads["adapt"]))
    expected = jnp.mean(jnp.square(agent.student_latent(params, norm, batch["history"])
                                   - agent.teacher_latent(params, norm, batch["sim_state"])))
    np.testing.assert_allclose(ppo_programs.adaptation_loss(agent, params["adapt"], params, norm,
                                                        batch), expected, rtol=1e-6)


def test_the_deployed_rma_policy_reads_no_privileged_key_and_no_sim_state():
    """``act`` takes the observations only (the simulator state is in the env's info, which it
    never gets); the privileged stream changes nothing, the target stream does."""
    agent, train_state, obs = _agent("rma_plus")
    train_state = train_state.replace(stage=jnp.ones((), jnp.int32))
    carry, first, key = agent.initial_carry(1), jnp.array([True]), jax.random.PRNGKey(3)

    def action(o):
        return agent.act(train_state, carry, o, first, key, "eval")[1]

    def with_stream(stream, scale):
        return {**obs, stream: jax.tree.map(lambda x: x * scale + 3.0, obs[stream])}

    np.testing.assert_array_equal(action(with_stream("privileged", -5.0)), action(obs))
    assert not np.array_equal(action(with_stream("target", -5.0)), action(obs))

    def deployed_mean(o):  # what act computes, before its action leaves the graph
        observed = agent.observe(carry, o, first)
        latent = agent.student_latent(train_state.params, train_state.norm,
                                      observed["history"])
        return agent.policy(train_state.params, train_state.norm, observed["frames"],
                            latent)["mean"]

    priv, target = _privileged_gradient(deployed_mean, obs)
    assert priv == 0.0 and target > 0.0


# --------------------------------------------------------------------------------------------
# The run command, RMA+'s stages and a resume in stage 2
# --------------------------------------------------------------------------------------------

# debug block: 8 envs x 16 steps = 128 env steps an iteration, 2 iterations a chunk. RMA+'s
# teacher has 80% of the budget: 1,638 of 2,048 env steps, so it hands over at 1,664.
CLI_STEPS, TEACHER_UNTIL = 2048, 1664


def _cli(method, logdir, steps):
    return cli.main(["--env=car_flag", f"--method={method}", "--configs=debug",
                     f"--steps={steps}", f"--logdir={logdir}", "--eval_every=1024"])


def test_aac_runs_from_the_command_line(tmp_path):
    assert _cli("aac", tmp_path, 1024) == 0
    config = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert (config["method"], config["agent"]["method"]) == ("aac", "aac")
    assert [r["step"] for r in read_jsonl(tmp_path / "scores.jsonl")] == [0, 1024]
    metrics = read_jsonl(tmp_path / "metrics.jsonl")
    assert metrics[-1]["counters/env_steps"] == 1024 and metrics[-1]["ppo/value_loss"] > 0


@pytest.fixture(scope="module")
def rma_run(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("rma")
    first = _cli("rma_plus", logdir, CLI_STEPS)
    records = read_jsonl(logdir / "metrics.jsonl")
    # Resumed with a larger budget, the teacher's share (80% of 4,096) would not be spent yet:
    # only the stored stage keeps the run in stage 2.
    second = _cli("rma_plus", logdir, 2 * CLI_STEPS)
    return logdir, first, records, second


def test_rma_trains_the_teacher_then_the_student(rma_run):
    _, first, records, _ = rma_run
    assert first == 0
    teacher = [r for r in records if r["step"] <= TEACHER_UNTIL - 128]
    student = [r for r in records if r["step"] > TEACHER_UNTIL + 128]
    assert teacher and student
    assert all(r["ppo/value_loss"] > 0 and r["adapt/loss"] == 0 for r in teacher)
    assert all(r["ppo/value_loss"] == 0 and r["adapt/loss"] > 0 for r in student)
    assert records[-1]["counters/explore_steps"] == TEACHER_UNTIL  # the teacher's env steps
    assert records[-1]["counters/target_steps"] == CLI_STEPS - TEACHER_UNTIL


def test_a_resume_in_stage_2_restores_the_stage(rma_run):
    logdir, _, _, second = rma_run
    assert second == 0
    checkpointer = Checkpointer(logdir / "checkpoints")
    experiment = experiment_lib.parse_args(["--env=car_flag", "--method=rma_plus", "--configs=debug",
                                 f"--steps={2 * CLI_STEPS}", f"--logdir={logdir}"])
    setup = experiment_lib.build(experiment)
    step, state = checkpointer.restore_latest(abstract_run_state(setup), print)
    checkpointer.close()
    assert step == 2 * CLI_STEPS and int(state.agent.stage[0]) == 1
    resumed = [r for r in read_jsonl(logdir / "metrics.jsonl") if r["step"] > CLI_STEPS]
    assert resumed and all(r["adapt/loss"] > 0 and r["ppo/value_loss"] == 0 for r in resumed)
    counters = host_counters(state)
    assert int(counters["explore_steps"][0]) == TEACHER_UNTIL


def test_the_comparison_accepts_the_model_free_methods_after_the_presets():
    from experiments import compare

    assert compare.parse_methods("rma_plus,aac,dreamerv3") == ["rma_plus", "aac", "dreamerv3"]
    order = sorted(["rma_plus", "scaffolder", "aac", "dreamerv3"], key=compare.method_order)
    assert order == ["scaffolder", "dreamerv3", "aac", "rma_plus"]


def test_image_keys_go_through_the_cnn_with_the_frames_on_channels():
    """A target image stack of 4 frames enters the actor as one 4·C-channel image; a
    privileged image reaches AAC's critic alone."""
    from envs_mjx.core import ActionSpec, ObsSpec, image, vector

    spec = ObsSpec.from_keys(camera=image(16, 16, "target"), joints=vector(3, "target"),
                             side=image(16, 16, "privileged"))
    agent = ppo_agent.PPOAgent(ppo_config.make_ppo_config("aac", "debug"), spec, ActionSpec(size=2),
                         sim_size=1)
    train_state = agent.init(jax.random.PRNGKey(0))
    actor_cnn = train_state.params["actor"]["params"]["torso"]["cnn0"]
    critic_torso = train_state.params["critic"]["params"]["torso"]
    assert actor_cnn["conv0"]["kernel"].shape[2] == 4 * 3
    assert "cnn1" not in train_state.params["actor"]["params"]["torso"]
    assert {"cnn0", "cnn1"} <= set(critic_torso)   # the target and the privileged camera
    obs = spec.zeros((2,))
    carry, action = agent.act(train_state, agent.initial_carry(2), obs, jnp.array([True, True]),
                              jax.random.PRNGKey(1), "eval")
    assert action.shape == (2, 2) and carry["frames"]["camera"].shape == (2, 4, 16, 16, 3)


def _exit_code(argv):
    try:
        return cli.main(argv)
    except SystemExit as stop:   # argparse's error: flags that do not resolve
        return stop.code


@pytest.mark.parametrize("flag", ["--agent.minibatches=7", "--agent.method=rma_plus",
                                  "--agent.rssm.deter=8", "--agent.clip=0"])
def test_bad_ppo_settings_exit_2_before_training(tmp_path, flag, capsys):
    assert _exit_code(["--env=car_flag", "--method=aac", flag, f"--logdir={tmp_path}"]) == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "checkpoints").exists()
