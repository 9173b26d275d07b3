"""The TD(λ) analysis: Monte-Carlo returns, known λ-returns of an untrained agent, the probe
critic's isolation from training, and the command end to end (debug size, a 5 x 5 blind_nav).

One experiment (the command's own flags) serves every test; the analysis the untrained-agent
test compiles is the program the command runs at step 0, so the command finds it in the
compilation cache.
"""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import experiment as experiment_lib
from experiments import td_lambda as command
from scaffolder_jax.dreamer import td_lambda
from scaffolder_jax.dreamer.agent import Agent, make_agent
from scaffolder_jax.dreamer.config import apply_overrides, make_agent_config
from scaffolder_jax.runtime.seeds import init_run_state

TRANSITIONS = 100
ARGS = ["--env=blind_nav", "--configs=debug", "--task.grid_size=5", "--task.episode_length=10",
        "--steps=600", "--every=300", f"--transitions={TRANSITIONS}"]


@pytest.fixture(scope="module")
def experiment():
    return command.parse_args(ARGS)[0]


@pytest.fixture(scope="module")
def setup(experiment):
    return experiment_lib.build(experiment)


# --------------------------------------------------------------------------------------------
# Monte-Carlo returns
# --------------------------------------------------------------------------------------------


def test_monte_carlo_returns_of_a_terminated_a_truncated_and_an_unfinished_episode():
    # Records as replay stores them (r_t: the reward of arriving at o_t). Env 0: a terminated
    # episode (t 0-3), one cut by the time limit (t 4-6), one still running (t 7-8); env 1: one
    # episode that never ends. γ = 0.5.
    reward = np.array([[0, 1, 0, 2, 0, 1, 1, 0, 4], [0, 1, 1, 1, 1, 1, 1, 1, 1]], np.float32).T
    is_last = np.zeros((9, 2), bool)
    is_last[[3, 6], 0] = True
    returns, counted = td_lambda.monte_carlo_returns(reward, is_last, 0.5)
    # t0: 1 + 0.5·0 + 0.25·2; t1: 0 + 0.5·2; t2: 2; t4: 1 + 0.5·1; t5: 1. The truncated
    # episode's sum ends at its time limit like the terminated one's.
    expected_counted = np.array([1, 1, 1, 0, 1, 1, 0, 0, 0], bool)
    np.testing.assert_array_equal(np.asarray(counted[:, 0]), expected_counted)
    np.testing.assert_allclose(np.asarray(returns[:, 0])[expected_counted],
                               [1.5, 1.0, 2.0, 1.5, 1.0])
    assert np.asarray(returns[[3, 6], 0]).tolist() == [0.0, 0.0]  # last steps: nothing follows
    assert not np.asarray(counted[:, 1]).any()  # an episode that did not end is dropped


def test_collection_records_a_full_episode_in_every_env():
    assert td_lambda.collection_shape(10, 100) == (9, 12)
    assert td_lambda.collection_shape(100, 1000) == (9, 112)
    assert td_lambda.collection_shape(100, 10) == (1, 101)


# --------------------------------------------------------------------------------------------
# An untrained agent: every reward head and critic outputs 0 (outscale 0)
# --------------------------------------------------------------------------------------------


def test_untrained_lambda_returns_are_zero_and_the_errors_the_mean_absolute_return(setup):
    analysis = td_lambda.make_analysis(setup.agent, setup.task, TRANSITIONS)
    agent_states = init_run_state(setup).agent  # the command's state at step 0
    out = jax.device_get(analysis(agent_states, td_lambda.analysis_keys((0,), 0)))
    counted, returns = out["counted"][0], out["returns"][0]
    envs, steps = td_lambda.collection_shape(10, TRANSITIONS)
    assert counted.shape == (steps, envs) and counted.sum() >= envs
    for name in td_lambda.ESTIMATES:
        # zero logits decode to symexp of the bins' mean: 0 up to float32 rounding
        np.testing.assert_allclose(out[name][0], 0.0, atol=1e-5)
    summary = {k: v[0] for k, v in out["summary"].items()}
    mean_abs_return = np.abs(returns[counted]).mean()
    assert mean_abs_return > 0  # some random walks find the goal: a non-trivial answer
    for name in td_lambda.ESTIMATES:
        np.testing.assert_allclose(summary[f"mae_{name}"], mean_abs_return, atol=1e-5)
    assert summary["transitions"] == counted.sum()
    np.testing.assert_allclose(summary["advantage"], 0.0, atol=1e-5)


# --------------------------------------------------------------------------------------------
# The probe critic trains apart from everything else
# --------------------------------------------------------------------------------------------


def random_batch(agent, batch: int, length: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    size = agent.action_spec.size
    is_first = np.zeros((batch, length), bool)
    is_first[:, 0] = is_first[0, 5] = True
    is_terminal = np.zeros((batch, length), bool)
    is_terminal[0, 4] = is_terminal[1, 6] = True
    obs = {stream: {key: jnp.asarray(rng.uniform(size=(batch, length) + spec.shape),
                                     jnp.float32)
                    for key, spec in agent.obs_spec.stream(stream).items()}
           for stream in ("target", "privileged")}
    return {"obs": obs, "reward": jnp.asarray(rng.normal(size=(batch, length)), jnp.float32),
            "action": jnp.asarray(np.eye(size, dtype=np.float32)[
                rng.integers(0, size, (batch, length))]),
            "is_first": jnp.asarray(is_first), "is_last": jnp.asarray(is_terminal),
            "is_terminal": jnp.asarray(is_terminal)}


def without_probe(tree: dict) -> dict:
    return {k: v for k, v in tree.items() if k != "probe_critic"}


def test_the_probe_critic_changes_no_other_parameter(setup, experiment):
    task, config = setup.task, experiment.agent
    agents = {probe: make_agent(dataclasses.replace(config, td_probe=probe), task.obs_spec,
                                task.action_spec) for probe in (False, True)}
    # the probe is an addition to the Agent, which knows nothing of it
    assert type(agents[False]) is Agent and isinstance(agents[True], td_lambda.ProbedAgent)
    assert not hasattr(agents[False], "probe_critic")
    assert set(agents[True].critics) == set(agents[False].critics) | {"probe_critic"}
    batch = random_batch(agents[True], config.batch_size, config.batch_length)
    key, init_key = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    out = {}
    for probe, agent in agents.items():
        state = agent.init(init_key)
        out[probe] = (state, *jax.jit(agent.update)(state, batch, key))
    (before, plain, plain_metrics), (probe_before, probed, probed_metrics) = out[False], out[True]
    assert probed_metrics["nonfinite"] == 0 and probed.updates == 1
    for field in ("params", "slow", "opt"):
        other = without_probe(getattr(probed, field))
        assert set(other) == set(getattr(plain, field))
        chex.assert_trees_all_equal(other, getattr(plain, field))
        chex.assert_trees_all_equal(without_probe(getattr(probe_before, field)),
                                    getattr(before, field))
    chex.assert_trees_all_equal(probed.retnorm, plain.retnorm)
    for name, value in plain_metrics.items():
        np.testing.assert_array_equal(probed_metrics[name], value, err_msg=name)
    # the probe itself trained, with a slow copy, an optimiser and losses of its own
    moved = jax.tree.map(lambda a, b: bool(np.any(a != b)), probed.params["probe_critic"],
                         probe_before.params["probe_critic"])
    assert any(jax.tree.leaves(moved))
    assert {"loss/probe_critic", "grad_norm/probe_critic"} <= set(probed_metrics)
    assert "probe_critic" in probed.slow and "probe_critic" in probed.opt


def test_the_probe_needs_nested_latent_imagination(setup):
    for method in ("dreamerv3", "no_scaff_wm"):
        config = make_agent_config(method, "debug")
        with pytest.raises(ValueError, match="td_probe needs a method whose π⁻ trains by"):
            make_agent(dataclasses.replace(config, td_probe=True), setup.task.obs_spec,
                       setup.task.action_spec)
        with pytest.raises(ValueError, match="td_probe needs"):
            apply_overrides(config, {"td_probe": True})
    with pytest.raises(SystemExit) as exit_info:
        experiment_lib.parse_args(["--env=blind_nav", "--method=dreamerv3", "--agent.td_probe=true"])
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit):
        command.parse_args(["--env=blind_nav", "--method=dreamerv3"])
    # the analysis refuses an agent without the probe
    plain = make_agent(dataclasses.replace(setup.agent.config, td_probe=False),
                       setup.task.obs_spec, setup.task.action_spec)
    with pytest.raises(ValueError, match="needs the probe critic"):
        td_lambda.check_agent(plain)
    # Agent.values reports the probe's value of an acting carry's s⁻
    values = setup.agent.values(setup.agent.init(jax.random.PRNGKey(0)),
                                setup.agent.initial_carry(1))
    assert {"critic", "full_critic", "probe_critic"} == set(values)


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def read_steps(path) -> list[int]:
    return [json.loads(line)["step"] for line in path.read_text().splitlines()]


def test_the_command_writes_the_analysis_and_a_rerun_repeats_no_step(tmp_path):
    logdir = tmp_path / "run"
    argv = [*ARGS, f"--logdir={logdir}"]
    assert command.main(argv) == 0
    path = logdir / command.FILE
    assert read_steps(path) == [0, 300, 600]
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert all(set(r) == {"step", "seed", *command.FIELDS} and r["seed"] == 0 for r in records)
    assert all(r["transitions"] > 0 and np.isfinite(r["advantage"]) for r in records)
    assert (logdir / "td_lambda.png").read_bytes()[:4] == b"\x89PNG"
    report = (logdir / "td_lambda.md").read_text()
    assert "| 300 |" in report and "| 600 |" in report and "experiments.td_lambda" in report
    # a run killed after an analysis its checkpoint does not cover left a record behind
    with open(path, "a") as f:
        f.write(json.dumps({**records[-1], "step": 700}) + "\n")
    assert command.main(argv) == 0  # complete: nothing retrains, the stale record goes
    assert read_steps(path) == [0, 300, 600]
