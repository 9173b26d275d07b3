"""Command line: a debug smoke run of the real agent, resume/complete detection, bad input."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import yaml

from experiments import run as cli
from experiments import experiment as experiment_lib
from experiments.settings import UsageError
from scaffolder_jax.runtime.logger import read_jsonl

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
# debug: 2 envs, B*T = 4*8 = 32 -> prefill 7 + 16 = 23 batched steps (46 env steps); a chunk is
# 16 batched steps (32 env steps). 110 env steps = prefill + 2 chunks.
STEPS = 110


def run_cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], env=ENV,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("cli") / "run"
    args = ["--env=blind_nav", "--configs=debug", "--method=dreamerv3", f"--steps={STEPS}",
            f"--logdir={logdir}"]
    return logdir, args, run_cli(*args)


def test_debug_run_writes_config_metrics_scores_and_checkpoint(smoke):
    logdir, _, result = smoke
    assert result.returncode == 0, result.stderr[-3000:]
    config = yaml.safe_load((logdir / "config.yaml").read_text())
    assert (config["env"], config["method"], config["size"]) == ("blind_nav", "dreamerv3",
                                                                 "debug")
    assert config["run"]["steps"] == STEPS and config["agent"]["batch_size"] == 4
    metrics = read_jsonl(logdir / "metrics.jsonl")
    assert [m["step"] for m in metrics] == [78, 110]
    assert all(any(k.startswith("loss/") for k in m) for m in metrics)
    # dreamerv3 has no pi+: its one actor collects every step.
    assert metrics[-1]["counters/explore_steps"] == 0
    assert metrics[-1]["counters/target_steps"] == 64
    assert metrics[-1]["counters/updates"] == 2 * 32
    scores = read_jsonl(logdir / "scores.jsonl")
    assert [(s["step"], s["policy"]) for s in scores] == [(0, "target"), (STEPS, "target")]
    assert len(scores[0]["episode_scores"]) == 2
    assert (logdir / "checkpoints" / str(STEPS)).is_dir()
    assert "env steps/s" in result.stdout and "compile seconds" in result.stdout
    # the banner before training, a line per checkpoint, the summary after
    out = result.stdout
    assert "dreamerv3 on blind_nav, size debug, seed 0" in out and f"logdir {logdir}" in out
    assert f"checkpoint at env step {STEPS} written in" in out
    assert "finished after" in out and f"last eval at step {STEPS:,}" in out


def test_rerunning_the_same_command_finds_the_run_complete(smoke):
    _, args, first = smoke
    assert first.returncode == 0
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "already complete" in again.stdout and "nothing to train after" in again.stdout


def test_resuming_with_a_different_config_is_refused(smoke, capsys):
    _, args, first = smoke
    assert first.returncode == 0
    assert cli.main(args + ["--agent.actor_opt.lr=0.5"]) == 2
    assert "agent.actor_opt.lr: 3e-05 -> 0.5" in capsys.readouterr().err


def test_bad_env_exits_2_listing_the_envs():
    result = run_cli("--env=no_such_env")
    assert result.returncode == 2
    assert "blind_nav" in result.stderr and "car_flag" in result.stderr


@pytest.mark.parametrize("argv, expected", [
    (["--method=nope"], "scaffolder"),
    (["--size=huge"], "xsmall"),
    (["--configs=nope"], "debug"),
    (["--agent.actor_opt.lrr=1"], "lr, eps, clip"),
    (["--run.num_envs=four"], "not an integer"),
    (["--agent.rssm=3"], "a group of fields"),
    (["--seeds=a"], "comma list"),
    (["--bogus"], "dotted overrides"),
])
def test_bad_input_exits_2_naming_the_valid_choices(argv, expected, capsys):
    with pytest.raises(SystemExit) as exit_info:
        experiment_lib.parse_args(["--env=blind_nav", *argv])
    assert exit_info.value.code == 2
    assert expected in capsys.readouterr().err


def test_overrides_are_parsed_by_field_type():
    experiment = experiment_lib.parse_args([
        "--env=blind_nav", "--configs=debug", "--steps=2e4", "--seeds=3,5",
        "--agent.actor_opt.lr=3e-3", "--run.video=false", "--task.grid_size=5",
        "--agent.method.critic_inputs=deter,stoch", "--agent.method.guided_keep_until=none"])
    assert experiment.run.steps == 20_000 and experiment.agent.budget == 20_000
    assert experiment.run.seeds == (3, 5) and experiment.run.video is False
    assert experiment.agent.actor_opt.lr == 3e-3 and experiment.task.grid_size == 5
    assert experiment.agent.method.critic_inputs == ("deter", "stoch")
    assert experiment.agent.size == "debug" and experiment.run.num_envs == 2
    # Task defaults without blocks: blind_nav is xsmall, ratio 512, 250k steps
    # (docs/algorithm.md §11).
    default = experiment_lib.parse_args(["--env=blind_nav"])
    assert (default.size, default.run.train_ratio, default.run.steps) == ("xsmall", 512, 250_000)
    assert default.run.eval_every == 10_000 and default.run.num_envs == 4
    assert default.logdir == "logs/blind_nav/scaffolder-xsmall"


def test_resume_refuses_a_budget_change_that_would_resize_the_replay(tmp_path):
    # debug: replay_size 2000. A budget of 110 holds 110 steps; 5000 would hold 2000.
    base = ["--env=blind_nav", "--configs=debug", f"--logdir={tmp_path}"]
    original = experiment_lib.parse_args(base + ["--steps=110"])
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cli.to_plain(original)))
    # no finished checkpoint yet (a kill before the first save): a fresh run, any config goes
    cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--steps=5000"]))
    (tmp_path / "checkpoints" / "110").mkdir()
    with pytest.raises(UsageError, match="resize the replay"):
        cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--steps=5000"]))
    cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--steps=110"]))  # same: fine
    # Both budgets above the replay size: the replay keeps its shape, so extending is allowed.
    (tmp_path / "config.yaml").write_text(
        yaml.safe_dump(cli.to_plain(experiment_lib.parse_args(base + ["--steps=3000"]))))
    cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--steps=9000"]))


def test_compile_cache_directory_choice(tmp_path):
    from experiments.run import compile_cache_dir

    root = {"SCAFFOLDER_CACHE": str(tmp_path)}
    assert compile_cache_dir(None, root, None) == tmp_path / "xla"
    assert compile_cache_dir(str(tmp_path / "mine"), root, None) == tmp_path / "mine"
    assert compile_cache_dir("none", root, None) is None
    # A cache the harness or the user set up before the flags were read is left alone.
    assert compile_cache_dir(None, root, "/elsewhere") is None
    assert compile_cache_dir(None, {**root, "JAX_COMPILATION_CACHE_DIR": "/x"}, None) is None


def test_mjx_tasks_collect_wide_and_paper_envs_restores_the_papers_count():
    from experiments.experiment import parse_args

    default = parse_args(["--env=blind_cube"])
    paper = parse_args(["--env=blind_cube", "--configs=paper_envs"])
    assert (default.run.num_envs, paper.run.num_envs) == (256, 4)
    assert default.run.train_ratio == paper.run.train_ratio == 16
    assert parse_args(["--env=noisy_monkey", "--configs=paper_envs"]).run.num_envs == 1
    assert parse_args(["--env=blind_pick"]).run.num_envs == 64
    # a later flag still wins over the block
    assert parse_args(["--env=blind_cube", "--configs=paper_envs",
                       "--run.num_envs=16"]).run.num_envs == 16


# About 4 minutes on two cores (the hand, the scaffolder agent and the evaluation videos
# compile in the subprocess), so it is marked slow like the newer tasks' runs below; the
# checkpoint of zero-size arrays it relies on is unit-tested in tests/test_checkpoint.py.
@pytest.mark.slow
def test_the_headline_command_runs_blind_cube_at_debug_size(tmp_path):
    """``python -m experiments.run --env=blind_cube`` at debug size: the MJX Shadow Hand through
    prefill, one chunk of scaffolder updates, two evaluations with their videos, and a
    checkpoint (the hand's mjx.Data holds zero-size arrays, which orbax cannot write as such).
    A reset bank of 8 settled states and 25-step episodes keep settling and evaluation short on
    CPU."""
    logdir = tmp_path / "cube"
    steps = 78   # debug: prefill of 46 env steps, then one chunk of 32
    result = run_cli("--env=blind_cube", "--configs=debug", f"--steps={steps}",
                     "--task.reset_bank_size=8", "--task.episode_length=25",
                     f"--logdir={logdir}")
    assert result.returncode == 0, result.stderr[-3000:]
    config = yaml.safe_load((logdir / "config.yaml").read_text())
    assert (config["env"], config["method"], config["size"]) == ("blind_cube", "scaffolder",
                                                                 "debug")
    assert config["task"]["episode_length"] == 25
    metrics = read_jsonl(logdir / "metrics.jsonl")
    assert metrics[-1]["step"] == steps and metrics[-1]["counters/updates"] == 32
    assert {"loss/dec_touch", "loss/full_dec_touch", "loss/full_actor"} <= set(metrics[-1])
    scores = read_jsonl(logdir / "scores.jsonl")
    assert sorted((s["step"], s["policy"]) for s in scores) == [
        (0, "explore"), (0, "target"), (steps, "explore"), (steps, "target")]
    assert all(0.0 <= s["score"] <= 1.0 for s in scores)
    videos = sorted(p.name for p in (logdir / "videos").iterdir())
    assert videos == [f"eval_target_{0:09d}.gif", f"eval_target_{steps:09d}.gif"]
    assert (logdir / "checkpoints" / str(steps)).is_dir()
    # the trained policy scored again outside training, with a video of its first episode
    video = tmp_path / "again.gif"
    again = subprocess.run([sys.executable, "-m", "experiments.evaluate", str(logdir), "--json",
                            f"--video={video}"], env=ENV, capture_output=True, text=True,
                           timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    outcome = json.loads(again.stdout.strip().splitlines()[-1])
    for policy in ("target", "explore"):
        own = next(s for s in scores if s["step"] == steps and s["policy"] == policy)
        np.testing.assert_allclose(outcome["results"][policy]["score"][0],
                                   own["episode_scores"], atol=1e-6)
    assert video.stat().st_size > 0


# Each newer MJX task through the same command: prefill, one chunk of scaffolder updates, the
# evaluations with their videos (task.render: the hand camera, the track camera, the gibbon's
# side view) and a checkpoint. 25-step episodes (and a bank of 8 settled hand states) keep
# evaluation short. visual_pen runs through the same code path as visual_cube (the hand camera
# in the target stream), so one visual hand task covers it here. The piano keeps MJX's
# bounding-sphere cull of its 440 fingertip-key pairs at 20, which keeps the CPU compile
# short (about 3 minutes with it); contact fidelity is tests/test_piano.py's concern.
# Each run compiles a whole agent and task (3-6 minutes and up to 8 GB on two cores, 17
# worker-minutes for the four), more than the default suite's budget holds, so they are marked
# slow: README's test command skips them, `pytest -m slow` runs them.
NEW_TASKS = {"visual_cube": ("--task.reset_bank_size=8",),
             "blind_locomotion": (), "noisy_monkey": (),
             "blind_deaf_piano": ("--task.max_geom_pairs=20",)}


@pytest.mark.slow
@pytest.mark.parametrize("env", sorted(NEW_TASKS))
def test_the_run_command_completes_a_debug_run_of_each_newer_task(env, tmp_path):
    logdir = tmp_path / env
    steps = 78   # debug: prefill of 46 env steps, then one chunk of 32
    result = run_cli(f"--env={env}", "--configs=debug", f"--steps={steps}",
                     "--task.episode_length=25", *NEW_TASKS[env], f"--logdir={logdir}")
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = read_jsonl(logdir / "metrics.jsonl")
    assert metrics[-1]["step"] == steps and metrics[-1]["counters/updates"] == 32
    assert all(np.isfinite(v) for k, v in metrics[-1].items() if k.startswith("loss/"))
    scores = read_jsonl(logdir / "scores.jsonl")
    assert sorted((s["step"], s["policy"]) for s in scores) == [
        (0, "explore"), (0, "target"), (steps, "explore"), (steps, "target")]
    videos = sorted(p.name for p in (logdir / "videos").iterdir())
    assert videos == [f"eval_target_{0:09d}.gif", f"eval_target_{steps:09d}.gif"]
    assert (logdir / "checkpoints" / str(steps)).is_dir()


def _tree_bytes(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_logs_without_a_checkpoint_are_never_overwritten_by_another_run(tmp_path):
    base = ["--env=blind_nav", "--configs=debug", f"--logdir={tmp_path}"]
    original = experiment_lib.parse_args(base + ["--seeds=4"])
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cli.to_plain(original)))
    (tmp_path / "scores.jsonl").write_text('{"step": 0, "seed": 0, "score": 1.0}\n')
    before = _tree_bytes(tmp_path)
    # another config (1 seed instead of 4): refused, naming what differs and what to do
    with pytest.raises(UsageError, match=r"no checkpoint to resume.*run.seeds.*another "
                                             r"--logdir, or delete the folder"):
        cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--seeds=1"]))
    # the same run, stopped before its first checkpoint, starts over (it writes the same logs)
    cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--seeds=4"]))
    # logs with no config.yaml to say whose they are: refused as well
    (tmp_path / "config.yaml").unlink()
    with pytest.raises(UsageError, match="no config.yaml says which run wrote them"):
        cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--seeds=4"]))
    del before["config.yaml"]
    assert _tree_bytes(tmp_path) == before


def test_checkpoints_without_their_config_are_refused(tmp_path):
    base = ["--env=blind_nav", "--configs=debug", f"--logdir={tmp_path}"]
    (tmp_path / "checkpoints" / "110").mkdir(parents=True)
    with pytest.raises(UsageError, match="holds checkpoints but no config.yaml"):
        cli.check_resume_config(tmp_path, experiment_lib.parse_args(base + ["--steps=110"]))


def test_the_run_command_exits_2_and_leaves_such_a_logdir_as_it_was(tmp_path, capsys):
    logdir = tmp_path / "committed"
    logdir.mkdir()
    (logdir / "scores.jsonl").write_text('{"step": 0, "seed": 0, "score": 1.0}\n')
    before = _tree_bytes(logdir)
    code = cli.main(["--env=blind_nav", "--configs=debug", f"--logdir={logdir}",
                     "--compile_cache=none"])
    err = capsys.readouterr().err
    assert code == 2 and "no checkpoint to resume" in err and err.count("\n") == 1
    assert _tree_bytes(logdir) == before
