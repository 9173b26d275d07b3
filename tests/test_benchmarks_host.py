"""The benchmark helpers (benchmarks/common.py), the host-loop reference (benchmarks/host_loop.py)
and the RSSM latency floor (benchmarks/rssm_step.py), on CPU: schedules, the host replay's
contents, rollout and floor arithmetic. The scripts' records at the debug size are checked in
test_benchmarks_suite.py. No timing assertions (speed is measured on the GPU only)."""

import json
import re

import numpy as np
import pytest

from benchmarks import common, host_loop, rssm_step
from scaffolder_jax.dreamer import config as config_lib
from scaffolder_jax.dreamer import programs as dreamer_programs
from scaffolder_jax.dreamer.agent import fuses_actor_steps
from scaffolder_jax.runtime.config import RunConfig
from tests.fake_agent import FakeAgent, FakeAgentConfig, TinyEnv

ENV = TinyEnv()
# 3 envs, ratio 4, B*T = 8: 3 * 4 / 8 = 3/2 -> K = 2 batched steps and U = 3 updates.
RUN = RunConfig(steps=10**6, num_envs=3, train_ratio=4, replay_size=60, eval_every=10**9,
                     eval_episodes=3, chunk_steps=24, seeds=(0,), save_every=1e9)



# --------------------------------------------------------------------------------------------
# common
# --------------------------------------------------------------------------------------------


def test_card_names():
    assert common.card_slug("NVIDIA H100 80GB HBM3") == "h100"
    assert common.card_slug("NVIDIA H100 PCIe") == "h100"
    assert common.card_slug("NVIDIA H200") == "h200"
    assert common.card_slug("NVIDIA GH200 480GB") == "gh200"
    assert common.card_slug("Some New Card X1") == "some_new_card_x1"
    assert common.card_name() == "cpu"  # conftest forces the CPU


def test_results_path_records_table_and_command(tmp_path):
    path = common.results_path(tmp_path / "deep" / "results")
    assert path.parent == tmp_path / "deep" / "results"
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}-cpu\.jsonl", path.name)
    assert path.name.startswith(common.utc_date())
    common.append_record({"a": 1.5, "b": None}, path)
    common.append_record({"a": 2, "b": "x"}, path)
    lines = path.read_text().splitlines()
    assert [json.loads(line) for line in lines] == [{"a": 1.5, "b": None}, {"a": 2, "b": "x"}]
    table = common.markdown_table([{"a": 1.23456, "b": None}, {"a": 7, "c": True}], ["a", "b"])
    assert table.splitlines() == ["| a | b |", "|---|---|", "| 1.235 | - |", "| 7 | - |"]
    assert common.command_line(["--x=1", "a b"], "benchmarks.foo") == \
        "python -m benchmarks.foo --x=1 'a b'"
    sha = common.git_sha()
    assert sha == "unknown" or re.fullmatch(r"[0-9a-f]{4,40}", sha)
    peak = common.peak_memory_gb()
    assert peak is None or peak >= 0.0


# --------------------------------------------------------------------------------------------
# The host replay and the host-driven loop, with the cheap stand-in agent
# --------------------------------------------------------------------------------------------


def test_host_replay_windows_are_contiguous_per_env_and_fifo():
    replay = host_loop.host_replay(ENV.obs_spec, ENV.action_spec, num_envs=2, capacity=5)
    for step in range(7):  # 7 inserts into 5 slots: steps 0 and 1 are evicted
        transition = {"obs": {"target": {"pos": np.zeros((2, 1), np.float32)},
                              "privileged": {"goal": np.zeros((2, 1), np.float32),
                                             "view": np.zeros((2, 4, 4, 1), np.uint8)}},
                      "action": np.zeros((2, 1), np.float32),
                      "reward": np.array([10.0 * step, 10.0 * step + 1], np.float32),
                      "is_first": np.zeros(2, bool), "is_last": np.zeros(2, bool),
                      "is_terminal": np.zeros(2, bool)}
        host_loop.host_insert(replay, transition)
    assert (replay.filled, replay.cursor) == (5, 2)
    batch = host_loop.host_sample(replay, np.random.default_rng(0), 200, 3)
    assert batch["reward"].shape == (200, 3) and batch["obs"]["privileged"]["view"].shape == \
        (200, 3, 4, 4, 1)
    env = batch["reward"][:, 0] % 10
    start = batch["reward"][:, 0] // 10
    np.testing.assert_array_equal(batch["reward"] - batch["reward"][:, :1],
                                  np.broadcast_to([0.0, 10.0, 20.0], (200, 3)))
    assert set(start.tolist()) == {2.0, 3.0, 4.0} and set(env.tolist()) == {0.0, 1.0}
    assert batch["is_first"][:, 0].all() and not batch["is_first"][:, 1:].any()
    with pytest.raises(ValueError, match="fewer than one window"):
        host_loop.host_sample(replay, np.random.default_rng(0), 2, 6)


@pytest.fixture(scope="module")
def fake_setup():
    config = FakeAgentConfig()
    return dreamer_programs.make_setup(ENV, FakeAgent(config, ENV.obs_spec, ENV.action_spec), RUN,
                           config.batch_size, config.batch_length)


def test_host_loop_follows_the_schedule_and_stores_real_transitions(fake_setup):
    schedule = fake_setup.schedule
    assert (schedule.steps_per_iter, schedule.updates_per_iter) == (2, 3)
    h = host_loop.init_host_loop(fake_setup)
    for _ in range(schedule.prefill_steps):
        host_loop.collect_step(h, random=True)
    for _ in range(6):
        host_loop.iteration(h)
    steps = schedule.prefill_steps + 6 * schedule.steps_per_iter
    assert h.env_steps == steps * RUN.num_envs and h.updates == 6 * 3
    assert int(h.agent_state.updates) == 18 and h.replay.filled == steps
    # Time order per env; TinyEnv moves pos by 0.3 * action, so the stored action must be the
    # one taken at the stored observation: pos[t + 1] = clip(pos[t] + 0.3 a[t]) within episodes.
    pos = h.replay.steps["obs"]["target"]["pos"][:, :steps, 0]
    action = h.replay.steps["action"][:, :steps, 0]
    first, last = h.replay.steps["is_first"][:, :steps], h.replay.steps["is_last"][:, :steps]
    inside = ~last[:, :-1]
    expected = np.clip(pos[:, :-1] + 0.3 * action[:, :-1], -1.0, 1.0)
    np.testing.assert_allclose(pos[:, 1:][inside], expected[inside], atol=1e-6)
    assert last.any() and (first[:, 1:] == last[:, :-1]).all() and first[:, 0].all()
    assert (action[last] == 0.0).all() and (h.replay.steps["reward"][:, :steps][first] == 0).all()


def test_host_and_fused_measurements_count_whole_iterations(fake_setup):
    host = host_loop.measure_host(fake_setup, seconds=0.2, warmup_iters=1)
    fused = host_loop.measure_fused(fake_setup, seconds=0.2)
    for result in (host, fused):
        assert result["env_steps_per_s"] > 0 and result["compile_s"] > 0
        # K * N env steps per U updates: (2 * 3) / 3 over the same wall time.
        assert result["env_steps_per_s"] / result["updates_per_s"] == pytest.approx(2.0)
    assert 0 < host["collect_frac"] < 1 and 0 < host["learn_frac"] < 1
    assert fused["chunks"] >= 1


def test_host_loop_rejects_bad_input(capsys):
    with pytest.raises(SystemExit) as exit_info:
        host_loop.main(["--env=blind_nav", "--seconds=0"])
    assert exit_info.value.code == 2 and "--seconds must be > 0" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# The RSSM latency floor
# --------------------------------------------------------------------------------------------


def test_imagination_rollouts_per_preset():
    rollouts = {name: rssm_step.imag_rollouts(preset)
                for name, preset in config_lib.METHOD_PRESETS.items()}
    assert rollouts["scaffolder"] == 2 and rollouts["dreamerv3_bc"] == 2
    assert rollouts["dreamerv3"] == 1 and rollouts["no_scaff_explore"] == 1
    assert rollouts["dreamerv3_privileged"] == 1 and rollouts["guided_obs"] == 1
    cells = {name: rssm_step.observe_cells(preset)
             for name, preset in config_lib.METHOD_PRESETS.items()}
    assert cells["scaffolder"] == cells["no_scaff_explore"] == cells["dreamerv3_bc"] == 2
    assert cells["dreamerv3"] == cells["dreamerv3_privileged"] == cells["guided_obs"] == 1
    # one rollout scan for both actors where both imagine in the scaffolded WM without BC
    fused = {name for name in config_lib.METHODS
             if fuses_actor_steps(config_lib.make_agent_config(name, "debug"))}
    assert fused == {"scaffolder", "no_scaff_critic", "no_scaff_repr"}
    off = config_lib.apply_overrides(config_lib.make_agent_config("scaffolder", "debug"),
                                     {"imag_fused": False})
    assert not fuses_actor_steps(off)


def test_rssm_step_rejects_unknown_sizes(capsys):
    with pytest.raises(SystemExit) as exit_info:
        rssm_step.main(["--sizes=debug,huge"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "huge" in err and "xlarge" in err


def test_spread_episodes_end_out_of_step():
    """benchmarks.common.spread_episodes: step counters spread over [0, episode_length), so on
    the next step exactly the envs at the last counter value are truncated."""
    import jax
    import numpy as np

    from envs_mjx import make
    from envs_mjx.core import wrap_for_training

    env = wrap_for_training(make("blind_nav"), num_envs=256)
    state = common.spread_episodes(env, jax.jit(env.reset)(jax.random.key(0)))
    counters = np.asarray(state.info["step"])
    assert counters.min() >= 0 and counters.max() < env.episode_length
    assert len(np.unique(counters)) > env.episode_length // 2   # spread, not all alike
    action = env.action_spec.sample(jax.random.key(1), env.batch_shape)
    stepped = jax.jit(env.step)(state, action)
    np.testing.assert_array_equal(np.asarray(stepped.truncated),
                                  (counters == env.episode_length - 1)
                                  & ~np.asarray(stepped.terminated))
