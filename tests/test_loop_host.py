"""The host side of the loop with a cheap stand-in agent (tests/fake_agent.py): train() resumes
bit-identically, evaluation, videos, non-finite handling, expl_until, checkpoints that survive
SIGKILL, and the device-memory check."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import jax
import numpy as np
import pytest

from scaffolder_jax.dreamer import programs as dreamer_programs
from scaffolder_jax.runtime import chunk, compilation, host_loop, seeds
from scaffolder_jax.runtime.checkpoint import Checkpointer
from scaffolder_jax.runtime.config import RunConfig
from scaffolder_jax.runtime.logger import Logger, read_jsonl
from tests.fake_agent import FakeAgent, FakeAgentConfig, TinyEnv

ENV = TinyEnv()
# 3 envs, ratio 4, B*T = 8: 3 * 4 / 8 = 3/2 -> K = 2 batched steps and U = 3 updates.
RUN = RunConfig(steps=10**6, num_envs=3, train_ratio=4, replay_size=60, eval_every=10**9,
                     eval_episodes=3, chunk_steps=24, seeds=(0, 1), save_every=1e9)


def make_setup(agent_config=FakeAgentConfig(), **run_changes):
    run = dataclasses.replace(RUN, **run_changes)
    return dreamer_programs.make_setup(ENV, FakeAgent(agent_config, ENV.obs_spec, ENV.action_spec), run,
                           agent_config.batch_size, agent_config.batch_length)


def budget(chunks: int) -> int:
    schedule = make_setup(steps=10**6).schedule
    return schedule.prefill_steps * schedule.num_envs + chunks * schedule.chunk_env_steps


def strip_perf(records):
    return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]


@pytest.fixture(scope="module")
def host_runs(tmp_path_factory):
    """A 4-chunk run, and a 2-chunk run resumed by the same call with a 4-chunk budget."""
    root = tmp_path_factory.mktemp("host")
    eval_every = budget(2)  # evaluations at 0, after chunk 2 and at the end (chunk 4)
    straight = host_loop.train(make_setup(steps=budget(4), eval_every=eval_every), root / "straight")
    host_loop.train(make_setup(steps=budget(2), eval_every=eval_every), root / "resumed")
    resumed = host_loop.train(make_setup(steps=budget(4), eval_every=eval_every), root / "resumed")
    return root, jax.device_get(straight), jax.device_get(resumed)


def test_train_resumes_bit_identically(host_runs):
    root, straight, resumed = host_runs
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    metrics = [strip_perf(read_jsonl(root / name / "metrics.jsonl"))
               for name in ("straight", "resumed")]
    assert len(metrics[0]) == 4 * 2  # 4 chunks x 2 seeds
    assert metrics[0] == metrics[1]
    scores = [read_jsonl(root / name / "scores.jsonl") for name in ("straight", "resumed")]
    assert scores[0] == scores[1]
    assert sorted({r["step"] for r in scores[0]}) == [0, budget(2), budget(4)]
    assert Checkpointer(root / "resumed" / "checkpoints").all_steps() == [budget(2), budget(4)]


def test_rerunning_a_complete_run_does_nothing(host_runs, capsys):
    root, _, _ = host_runs
    before = (root / "straight" / "metrics.jsonl").read_text()
    assert host_loop.train(make_setup(steps=budget(4)), root / "straight") is None
    assert "already complete" in capsys.readouterr().out
    assert (root / "straight" / "metrics.jsonl").read_text() == before


def test_resume_drops_log_lines_written_after_the_checkpoint(host_runs, tmp_path):
    root, _, _ = host_runs
    import shutil

    run_dir = tmp_path / "killed"
    shutil.copytree(root / "resumed", run_dir)
    # Pretend the run was killed after logging chunk 4 but before its checkpoint.
    shutil.rmtree(run_dir / "checkpoints" / str(budget(4)))
    host_loop.train(make_setup(steps=budget(4), eval_every=budget(2)), run_dir)
    assert (strip_perf(read_jsonl(run_dir / "metrics.jsonl"))
            == strip_perf(read_jsonl(root / "resumed" / "metrics.jsonl")))
    assert read_jsonl(run_dir / "scores.jsonl") == read_jsonl(root / "resumed" / "scores.jsonl")


def test_scores_and_videos_are_written(host_runs):
    root, _, _ = host_runs
    scores = read_jsonl(root / "straight" / "scores.jsonl")
    assert {r["policy"] for r in scores} == {"target", "explore"}
    assert {r["seed"] for r in scores} == {0, 1}
    for record in scores:
        assert len(record["episode_scores"]) == RUN.eval_episodes
        # TinyEnv's score is the episode return; the mean is over the eval episodes.
        assert record["score"] == pytest.approx(record["return"], abs=1e-5)
        assert record["score"] == pytest.approx(np.mean(record["episode_scores"]), abs=1e-5)
        assert 1 <= record["length"] <= ENV.episode_length
    videos = sorted((root / "straight" / "videos").glob("*.gif"))
    assert len(videos) == 3
    import imageio.v2 as imageio

    frames = imageio.mimread(videos[0])
    assert 1 <= len(frames) <= ENV.episode_length and frames[0].shape[:2] == (8, 8)
    assert (root / "straight" / "tb" / "mean").is_dir()
    assert (root / "straight" / "tb" / "seed_1").is_dir()


def test_chunks_shorten_to_hit_evaluation_points_and_the_budget(tmp_path):
    setup = make_setup(steps=budget(2) + 5, eval_every=20)  # > replay_size: same shapes
    host_loop.train(setup, tmp_path)
    per_iter = setup.schedule.steps_per_iter * setup.schedule.num_envs  # 6 env steps
    steps = [r["step"] for r in read_jsonl(tmp_path / "metrics.jsonl")][::2]
    prefill = setup.schedule.prefill_steps * setup.schedule.num_envs
    assert all((s - prefill) % per_iter == 0 for s in steps)
    assert setup.run.steps <= steps[-1] < setup.run.steps + per_iter
    evals = sorted({r["step"] for r in read_jsonl(tmp_path / "scores.jsonl")})
    # One evaluation at 0, then the first iteration boundary at or after each multiple of 20.
    assert evals[0] == 0 and evals[-1] == steps[-1]
    for multiple in range(20, steps[-1], 20):
        assert any(multiple <= e < multiple + per_iter for e in evals), (multiple, evals)
    counters = read_jsonl(tmp_path / "metrics.jsonl")[-1]
    realised = (counters["counters/updates"] * 8
                / (counters["counters/env_steps"] - counters["counters/prefill_steps"]))
    assert realised == setup.run.train_ratio


def test_a_new_run_compiles_its_initialiser_beside_the_other_programs():
    setup = make_setup()
    abstract = seeds.abstract_run_state(setup)
    fresh = compilation.compile_run(setup, abstract, fresh=True)
    assert {"init", "lower_init"} <= set(fresh.seconds)
    by_compiled = jax.device_get(seeds.init_run_state(setup, init=fresh.init))
    by_jit = jax.device_get(seeds.init_run_state(setup))
    for a, b in zip(jax.tree.leaves(by_compiled), jax.tree.leaves(by_jit), strict=True):
        np.testing.assert_array_equal(a, b)
    resumed = compilation.compile_run(setup, abstract)   # a resumed run restores instead
    assert resumed.init is None and "init" not in resumed.seconds


def test_a_new_run_evaluates_and_prefills_while_the_chunk_compiles(tmp_path, monkeypatch):
    """The chunk's compile is held until the initial evaluation has been logged: a train() that
    waited for every compile before running anything would wait here for the full 60 s."""
    evaluated, seen = threading.Event(), {}
    plain_lowerings = compilation.run_lowerings

    class HeldChunk:
        def __init__(self, lowered):
            self.lowered = lowered

        def compile(self):
            seen["evaluated_first"] = evaluated.wait(60)
            return self.lowered.compile()

    def held_lowerings(*args, **kwargs):
        lowerings = plain_lowerings(*args, **kwargs)
        lower_chunk = lowerings["chunk"]
        return {**lowerings, "chunk": lambda: HeldChunk(lower_chunk())}

    class Watching(Logger):
        def print(self, message):
            if message.startswith("eval at step 0"):
                evaluated.set()
            super().print(message)

    monkeypatch.setattr(compilation, "run_lowerings", held_lowerings)
    setup = make_setup(steps=budget(1))
    logger = Watching(tmp_path, setup.run.seeds, tensorboard=False)
    state = host_loop.train(setup, tmp_path, logger)
    logger.close()
    assert seen == {"evaluated_first": True}
    counters = jax.device_get(state.counters)
    np.testing.assert_array_equal(counters["env_steps"], budget(1))
    np.testing.assert_array_equal(counters["prefill_steps"],
                                  setup.schedule.prefill_steps * setup.schedule.num_envs)


@pytest.fixture(scope="module")
def forced_explore_nan():
    """pi+ forced by expl_until everywhere, and every update from the 4th on non-finite."""
    setup = make_setup(FakeAgentConfig(nonfinite_from=3), steps=10**6, expl_until=10**6,
                       max_nonfinite_streak=5)
    state = chunk.make_prefill(setup)(seeds.init_run_state(setup))
    state, _ = chunk.make_train_chunk(setup)(state, chunk.full_chunk(setup))
    return setup, chunk.host_counters(state), jax.device_get(state)


def test_expl_until_forces_the_exploration_policy(forced_explore_nan):
    setup, counters, _ = forced_explore_nan
    np.testing.assert_array_equal(counters["explore_steps"], [setup.schedule.chunk_env_steps] * 2)
    np.testing.assert_array_equal(counters["target_steps"], [0, 0])
    np.testing.assert_array_equal(counters["target_episodes"], [0, 0])


def test_nonfinite_updates_are_counted_and_stop_the_run(forced_explore_nan):
    setup, counters, state = forced_explore_nan
    updates = setup.schedule.chunk_updates
    np.testing.assert_array_equal(counters["nonfinite"], [updates - 3] * 2)
    np.testing.assert_array_equal(counters["nonfinite_streak"], [updates - 3] * 2)
    # The fake agent, like the real one, keeps its parameters on a non-finite update.
    np.testing.assert_array_equal(state.agent.updates, [updates] * 2)

    class Quiet:
        def print(self, message):
            self.last = message

    with pytest.raises(FloatingPointError, match="9 consecutive non-finite"):
        host_loop.check_nonfinite(counters, setup.run, Quiet())
    never = dataclasses.replace(setup.run, max_nonfinite_streak=0)
    quiet = Quiet()
    host_loop.check_nonfinite(counters, never, quiet, previous_total=counters["nonfinite"])
    assert not hasattr(quiet, "last")  # nothing new: nothing reported
    host_loop.check_nonfinite(counters, never, quiet, previous_total=[0, 0])
    assert "non-finite updates so far per seed: [9, 9]" in quiet.last


def test_memory_check_names_the_bytes_needed():
    setup = make_setup(steps=10**6)
    abstract = seeds.abstract_run_state(setup)
    plan = compilation.memory_plan(abstract)
    schedule = setup.schedule
    from scaffolder_jax.dreamer import replay

    per_step = replay.bytes_per_step(ENV.obs_spec, ENV.action_spec)
    assert plan["replay"] == 2 * schedule.capacity * schedule.num_envs * per_step + 2 * 2 * 4
    compilation.check_memory(plan, None)
    compilation.check_memory(plan, 10 * plan["total"])
    with pytest.raises(MemoryError, match=f"{plan['total']:,} bytes"):
        compilation.check_memory(plan, plan["total"])


SAVER = textwrap.dedent("""
    import sys, numpy as np, jax.numpy as jnp
    from scaffolder_jax.runtime.checkpoint import Checkpointer
    checkpointer = Checkpointer(sys.argv[1])
    step = 0
    while True:
        step += 1
        tree = {"step": jnp.full((), step), "big": jnp.full((256, 1024), step, jnp.float32)}
        checkpointer.save(step, tree)
        print(step, flush=True)
""")


def test_sigkill_never_leaves_a_checkpoint_that_fails_to_load(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(tmp_path / "ckpt")],
                            stdout=subprocess.PIPE, env=env, text=True)
    saved = 0
    deadline = time.monotonic() + 120
    while saved < 4 and time.monotonic() < deadline:
        saved = int(proc.stdout.readline() or saved)
    time.sleep(0.137)   # land somewhere inside a later save
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert saved >= 4
    checkpointer = Checkpointer(tmp_path / "ckpt")
    steps = checkpointer.all_steps()
    assert 1 <= len(steps) <= 2 and steps[-1] >= saved   # keeps only the newest two
    abstract = {"step": jax.ShapeDtypeStruct((), np.int32),
                "big": jax.ShapeDtypeStruct((256, 1024), np.float32)}
    for step in steps:
        tree = checkpointer.restore(abstract, step)
        assert int(tree["step"]) == step and np.all(np.asarray(tree["big"]) == step)
    json.dumps(steps)


def test_checkpointer_prunes_old_steps_and_falls_back_when_the_newest_is_broken(tmp_path):
    tree = {"x": np.arange(4, dtype=np.float32)}
    abstract = {"x": jax.ShapeDtypeStruct((4,), np.float32)}
    writer = Checkpointer(tmp_path, keep=3)
    for step in (1, 2, 3):
        writer.save(step, {"x": tree["x"] + step})
    writer.close()
    checkpointer = Checkpointer(tmp_path, keep=2)   # as after a kill during deletion of step 1
    assert checkpointer.all_steps() == [2, 3]
    for path in (tmp_path / "3").rglob("*"):
        if path.is_file() and "manifest" in path.name:
            path.write_bytes(b"garbage")
    messages = []
    step, restored = checkpointer.restore_latest(abstract, messages.append)
    assert step == 2 and np.array_equal(restored["x"], tree["x"] + 2)
    assert len(messages) == 1 and "3 could not be read" in messages[0]
    assert "resuming from the one at step 2" in messages[0] and "\n" not in messages[0]
