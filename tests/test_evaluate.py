"""experiments.evaluate and experiments.policy: a trained run scored and acted with outside
training, against what the run itself logged."""

import json
import os
import pathlib
import subprocess
import sys

import chex
import jax
import numpy as np
import pytest

from experiments import evaluate as evaluate_cli
from experiments import policy as policy_lib
from experiments.settings import UsageError
from scaffolder_jax.runtime.logger import read_jsonl
from tests.cli_calls import exit_code

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
# debug blind_nav: prefill + 2 chunks end at env step 110, where the run evaluates and saves.
STEPS, EPISODES = 110, 6


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> pathlib.Path:
    logdir = tmp_path_factory.mktemp("evaluate") / "run"
    result = subprocess.run(
        [sys.executable, "-m", "experiments.run", "--env=blind_nav", "--configs=debug",
         "--method=scaffolder", f"--steps={STEPS}", f"--run.eval_episodes={EPISODES}",
         f"--logdir={logdir}"], env=ENV, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    return logdir


def logged(logdir: pathlib.Path, policy: str) -> dict:
    return next(s for s in read_jsonl(logdir / "scores.jsonl")
                if s["step"] == STEPS and s["policy"] == policy)


def tree_bytes(logdir: pathlib.Path) -> dict:
    return {str(p.relative_to(logdir)): p.read_bytes() for p in sorted(logdir.rglob("*"))
            if p.is_file()}


def test_evaluate_reproduces_the_runs_own_last_evaluation(trained, capsys):
    before = tree_bytes(trained)
    outcome = evaluate_cli.main([str(trained)])
    assert outcome["step"] == STEPS and outcome["episodes"] == EPISODES
    assert set(outcome["results"]) == {"target", "explore"}
    for policy in ("target", "explore"):
        own = logged(trained, policy)
        scores = outcome["results"][policy]["score"][0]
        returns = outcome["results"][policy]["return"][0]
        np.testing.assert_allclose(scores, own["episode_scores"], atol=1e-6)
        # the mean return is continuous: another policy's would not match it
        np.testing.assert_allclose(returns.mean(), own["return"], rtol=1e-5, atol=1e-6)
    text = capsys.readouterr().out
    assert f"checkpoint at env step {STEPS}" in text and "the run logged" in text
    assert tree_bytes(trained) == before   # nothing in the logdir is written


def test_only_the_agent_is_read_from_the_checkpoint(trained):
    """The partial restore gives the agent state the full restore gives."""
    from scaffolder_jax.runtime import checkpoint as checkpoint_lib
    from scaffolder_jax.runtime import seeds as seeds_lib

    run = policy_lib.load_run(trained)
    full = checkpoint_lib.Checkpointer(trained / "checkpoints").restore(
        seeds_lib.abstract_run_state(run.setup), STEPS)
    assert run.step == STEPS
    chex.assert_trees_all_equal(run.agent_states, full.agent)


def test_load_policy_acts_as_the_evaluation_does(trained):
    """Rolling the eval env with load_policy's target policy, keys drawn as the evaluation
    draws them, gives the episodes' returns the run logged. (Scaffolder's evaluation runs π⁻ on
    its first ``EPISODES`` envs and π⁺ on as many more, in one rollout.)"""
    from scaffolder_jax.runtime import evaluation

    run = policy_lib.load_run(trained)
    policy = policy_lib.load_policy(trained, "target")
    env = run.setup.eval_env
    key = evaluation.eval_keys(run.experiment.run.seeds, STEPS)[0]
    reset_key, key = jax.random.split(key)
    env_state = env.reset(reset_key)
    state = policy.initial_state(env.batch_shape[0])
    finished = np.zeros(env.batch_shape[0], bool)
    returns = np.zeros(env.batch_shape[0])
    for _ in range(env.episode_length):
        key, act_key = jax.random.split(key)
        action, state = policy(env_state.obs, state, act_key, is_first=env_state.is_first)
        env_state = env.step(env_state, action)
        ended = np.asarray(env_state.info["episode_done"]) & ~finished
        returns = np.where(ended, np.asarray(env_state.info["last_episode"]["return"]), returns)
        finished |= ended
    assert finished.all() and env.batch_shape[0] == 2 * EPISODES
    np.testing.assert_allclose(returns[:EPISODES].mean(), logged(trained, "target")["return"],
                               rtol=1e-5, atol=1e-6)


def test_more_episodes_and_json(trained, capsys):
    """Another episode count scores as many episodes, and says nothing of the run's own
    evaluation, which it cannot match. (--video on a rendering task: tests/test_cli.py's
    slow blind_cube run.)"""
    evaluate_cli.main([str(trained), "--episodes", "3", "--policy", "target", "--json"])
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["results"]) == {"target"}
    assert np.asarray(printed["results"]["target"]["score"]).shape == (1, 3)
    evaluate_cli.main([str(trained), "--episodes", "3"])
    assert "the run logged" not in capsys.readouterr().out


def test_a_video_of_a_task_that_does_not_render_is_refused(trained, tmp_path, capsys):
    assert exit_code(lambda: evaluate_cli.main([str(trained), "--video",
                                                str(tmp_path / "v.gif")])) == 2
    assert "does not render" in capsys.readouterr().err
    assert not (tmp_path / "v.gif").exists()


def test_bad_input_exits_2_with_one_message(trained, tmp_path, capsys):
    assert exit_code(lambda: evaluate_cli.main([str(tmp_path / "nope")])) == 2
    assert "no folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert exit_code(lambda: evaluate_cli.main([str(empty)])) == 2
    assert "holds no config.yaml" in capsys.readouterr().err
    assert exit_code(lambda: evaluate_cli.main([str(trained), "--episodes", "0"])) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err
    with pytest.raises(UsageError, match="unknown policy 'best'.*target, explore"):
        policy_lib.load_policy(trained, "best")
    with pytest.raises(UsageError, match="seed_index 3 is outside the run's 1 seed"):
        policy_lib.load_policy(trained, seed_index=3)


def test_a_run_without_a_checkpoint_is_named(trained, tmp_path, capsys):
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.yaml").write_bytes((trained / "config.yaml").read_bytes())
    assert exit_code(lambda: evaluate_cli.main([str(bare)])) == 2
    assert "holds no finished checkpoint" in capsys.readouterr().err


def test_from_plain_rebuilds_typed_values():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Inner:
        lr: float = 1e-3
        sizes: tuple = (1, 2)

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        name: str = "a"

    rebuilt = policy_lib.from_plain(Outer(), {"inner": {"lr": 1, "sizes": [3, 4, 5]}})
    assert rebuilt == Outer(Inner(1.0, (3, 4, 5)), "a")
    assert isinstance(rebuilt.inner.lr, float) and isinstance(rebuilt.inner.sizes, tuple)
    with pytest.raises(UsageError, match="unknown field.*nope.*valid: inner, name"):
        policy_lib.from_plain(Outer(), {"nope": 1})
