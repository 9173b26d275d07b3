"""The benchmark helpers (benchmarks/common.py), the host-loop reference (benchmarks/host_loop.py)
and the RSSM latency floor (benchmarks/rssm_step.py), on CPU: records, fields, schedules and the
host replay's contents. No timing assertions (speed is measured on the GPU only)."""

import json
import re
import time

import numpy as np
import pytest

from benchmarks import common, host_loop, rssm_step
from scaffolder_jax import config as config_lib
from scaffolder_jax import loop
from scaffolder_jax.agent import fuses_actor_steps
from tests.fake_agent import FakeAgent, FakeAgentConfig, TinyEnv

ENV = TinyEnv()
# 3 envs, ratio 4, B*T = 8: 3 * 4 / 8 = 3/2 -> K = 2 batched steps and U = 3 updates.
RUN = loop.RunConfig(steps=10**6, num_envs=3, train_ratio=4, replay_size=60, eval_every=10**9,
                     eval_episodes=3, chunk_steps=24, seeds=(0,), save_every=1e9)
HOST_FIELDS = {"date": str, "card": str, "env": str, "method": str, "size": str,
               "train_ratio": float, "seeds": int, "num_envs": int, "env_steps_per_s": float,
               "updates_per_s": float, "compile_s": float, "command": str, "git_sha": str,
               "arch": str}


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
    return loop.make_setup(ENV, FakeAgent(config, ENV.obs_spec, ENV.action_spec), RUN,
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


def test_host_loop_cli_writes_a_record_with_the_real_agent(tmp_path):
    records = host_loop.main(["--env=blind_nav", "--configs=debug", "--method=dreamerv3",
                              "--train_ratio=16", "--num_envs=2", "--seconds=1",
                              "--warmup_iters=1", "--out", str(tmp_path)])
    lines = common.results_path(tmp_path).read_text().splitlines()
    assert len(records) == len(lines) == 1
    record = json.loads(lines[0])
    for name, kind in HOST_FIELDS.items():
        assert isinstance(record[name], kind), (name, record[name])
    assert (record["arch"], record["env"], record["method"], record["size"]) == \
        ("host", "blind_nav", "dreamerv3", "debug")
    assert (record["seeds"], record["num_envs"], record["train_ratio"]) == (1, 2, 16.0)
    # debug block: B*T = 4 * 8 = 32; 2 envs * ratio 16 / 32 = 1 update per batched env step.
    assert (record["steps_per_iter"], record["updates_per_iter"]) == (1, 1)
    assert record["replayed_ratio"] == 16.0 and record["card"] == "cpu"
    assert record["env_steps_per_s"] > 0 and record["updates_per_s"] > 0
    assert record["env_steps_per_s"] == pytest.approx(2 * record["updates_per_s"])
    assert record["compile_s"] > 0 and record["tflops"] is None
    assert record["peak_mem_gb"] is None or record["peak_mem_gb"] > 0
    assert record["command"].startswith("python -m benchmarks.host_loop --env=blind_nav")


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


def test_rssm_step_debug_records(tmp_path):
    records = rssm_step.main(["--sizes=debug", "--repeats=1", "--out", str(tmp_path)])
    lines = [json.loads(x) for x in common.results_path(tmp_path).read_text().splitlines()]
    assert lines == json.loads(json.dumps(records))
    assert [r["method"] for r in records] == ["scaffolder", "dreamerv3"]
    size = config_lib.SIZES["debug"]
    for record, rollouts in zip(records, (2, 1)):
        assert record["bench"] == "rssm_step" and record["size"] == "debug"
        assert (record["deter"], record["units"], record["stoch"], record["classes"]) == \
            (size.deter, size.rssm_units, size.stoch, size.classes)
        assert record["precision"] == "bfloat16"  # as configured, no debug block here
        assert (record["obs_batch"], record["obs_steps"]) == (16, 64)
        assert (record["img_batch"], record["img_steps"]) == (1024, 15)
        for key in ("obs_step", "obs_step_fwdbwd", "obs_pair_step", "obs_pair_step_fwdbwd",
                    "img_step", "img_step_fwdbwd", "img_pair_step", "img_pair_step_fwdbwd"):
            assert record[f"{key}_us"] > 0
            flop_per_s = record[f"{key}_gflop"] * 1e9 / (record[f"{key}_us"] * 1e-6)
            assert record[f"{key}_tflops"] == pytest.approx(flop_per_s / 1e12)
        # the matmuls' backward: the input gradient (one forward's cost) and, where the
        # update trains the RSSM (the world-model loss's obs_step), the weight gradient (one
        # more); imagination under an actor loss has no weight gradients
        assert 2.4 < record["obs_step_fwdbwd_gflop"] / record["obs_step_gflop"] < 3.05
        assert 1.8 < record["img_step_fwdbwd_gflop"] / record["img_step_gflop"] < 2.05
        # img_step at B*T: the GRU and the prior MLP, 2·M·N·K each (no embed input)
        latent, units = size.stoch * size.classes, size.rssm_units
        img = 2 * 1024 * ((latent + rssm_step.DEFAULT_ACTION_SIZE) * units
                          + 3 * size.deter * (units + size.deter)
                          + size.deter * units + units * latent) / 1e9
        assert record["img_step_gflop"] == pytest.approx(img, rel=1e-6)
        # scaffolder's two rollouts share one scan (agent.fuses_actor_steps): H steps, each
        # on both rollouts' rows stacked
        assert record["imag_scans"] == 1
        assert record["sequential_steps_per_update"] == 64 + 15
        # two world models batched as one cell, or two rollouts' rows stacked: twice the
        # matmul work of one
        assert record["obs_pair_step_gflop"] == pytest.approx(2 * record["obs_step_gflop"])
        assert record["img_pair_step_gflop"] == pytest.approx(2 * record["img_step_gflop"])
        observe = "obs_pair_step_fwdbwd_us" if rollouts == 2 else "obs_step_fwdbwd_us"
        imagine = "img_pair_step_fwdbwd_us" if rollouts == 2 else "img_step_fwdbwd_us"
        assert record["observe_cells"] == (2 if rollouts == 2 else 1)
        floor_ms = (64 * record[observe] + 15 * record[imagine]) / 1e3
        assert record["floor_update_ms"] == pytest.approx(floor_ms)
        assert record["floor_updates_per_s"] == pytest.approx(1e3 / floor_ms)
    assert records[0]["obs_step_us"] == records[1]["obs_step_us"]  # one timing per size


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


def _lock_is_free(path) -> bool:
    import fcntl

    with open(path, "a") as other:   # a second open file description: flock conflicts with it
        try:
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(other, fcntl.LOCK_UN)
        return True


def test_device_turn_holds_the_lock_only_while_timing(tmp_path, monkeypatch):
    lock = tmp_path / "bench.lock"
    monkeypatch.delenv("SCAFFOLDER_BENCH_LOCK", raising=False)
    with common.device_turn() as waited:   # no lock configured: a no-op
        assert waited == 0.0
    monkeypatch.setenv("SCAFFOLDER_BENCH_LOCK", str(lock))
    monkeypatch.setenv("SCAFFOLDER_BENCH_BARRIER", f"{tmp_path / 'barrier'}:1")
    monkeypatch.setattr(common, "_arrived_at_barrier", False)
    monkeypatch.setattr(common, "_held_lock", None)
    with common.device_turn():
        assert not _lock_is_free(lock)
    assert _lock_is_free(lock)
    assert len(list((tmp_path / "barrier").iterdir())) == 1   # this process arrived once
    # sticky: the first turn is kept, so later timed parts (and the compiles between them)
    # never overlap another process's timing
    monkeypatch.setenv("SCAFFOLDER_BENCH_STICKY", "1")
    with common.device_turn():
        pass
    assert not _lock_is_free(lock)
    with common.device_turn() as waited:
        assert waited == 0.0 and not _lock_is_free(lock)
    common._held_lock.close()   # what process exit does
    assert _lock_is_free(lock)


def test_a_malformed_barrier_is_refused(monkeypatch, tmp_path):
    monkeypatch.setattr(common, "_arrived_at_barrier", False)
    monkeypatch.setenv("SCAFFOLDER_BENCH_BARRIER", str(tmp_path))   # no ":N"
    with pytest.raises(ValueError, match="SCAFFOLDER_BENCH_BARRIER must be DIR:N"):
        common._wait_for_everyone_compiled()


def test_the_barrier_gives_up_after_its_seconds_and_counts_exited_processes(
        monkeypatch, tmp_path, capsys):
    folder = tmp_path / "barrier"
    monkeypatch.setattr(common, "_arrived_at_barrier", False)
    monkeypatch.setenv("SCAFFOLDER_BENCH_BARRIER", f"{folder}:3:0.5")
    start = time.monotonic()
    common._wait_for_everyone_compiled()   # alone of 3: waits 0.5 s, then goes on
    assert 0.5 <= time.monotonic() - start < 5.0
    assert "1/3" in capsys.readouterr().err
    # a process that exited (the launcher touches exited-NAME) counts as arrived
    (folder / "exited-cube_large").touch()
    (folder / "12345").touch()
    monkeypatch.setattr(common, "_arrived_at_barrier", False)
    start = time.monotonic()
    common._wait_for_everyone_compiled()
    err = capsys.readouterr().err
    assert "3/3" in err and "(full)" in err and time.monotonic() - start < 0.5
