"""A run survives kills, signals and restarts, and bad input gets one message with exit code 2.

The fault-injection chain trains one debug run of a pure-JAX probe task in subprocesses, killing
it with SIGKILL at three pseudo-random moments (fixed seed), then stopping it with SIGINT and
with SIGTERM, rerunning the same command after each, and compares what the chain leaves with an
uninterrupted run of the same command: the final checkpoint, ``scores.jsonl`` and
``metrics.jsonl`` (less its timing fields) must be equal, and no jsonl may hold a step twice.
"""

import collections
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from experiments import run as cli
from scaffolder_jax.runtime import checkpoint as checkpoint_lib
from scaffolder_jax.runtime import host_loop
from scaffolder_jax.runtime.config import RunConfig
from scaffolder_jax.runtime.host_loop import checkpoint_due
from scaffolder_jax.runtime.logger import Logger, read_jsonl, truncate_jsonl
from scaffolder_jax.runtime.signals import StopRequest, handle_stop_signals
from tests.cli_calls import exit_code, must_not_train

ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
# debug: 2 envs, a chunk of 32 env steps, a prefill of 46: 430 env steps = prefill + 12 chunks.
# A checkpoint every 64 env steps (about every other chunk) as well as after the first chunk;
# the replay (400 steps) is below the budget, so a resume may raise the budget.
COMMAND = ["--env=probe_constant", "--configs=debug", "--method=dreamerv3", "--steps=430",
           "--eval_every=128", "--run.save_every_steps=64", "--run.replay_size=400"]
PROGRESS = "updates/s per seed"   # in every progress line, one per chunk


def start_run(logdir: pathlib.Path, log: pathlib.Path, extra=()) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *COMMAND, *extra,
                             f"--logdir={logdir}"], stdout=log.open("w"),
                            stderr=subprocess.STDOUT, env=ENV)


def wait_for_chunks(process: subprocess.Popen, log: pathlib.Path, chunks: int,
                    timeout: float = 300) -> None:
    """Until the run has printed ``chunks`` progress lines (or ended)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and process.poll() is None:
        if log.read_text().count(PROGRESS) >= chunks:
            return
        time.sleep(0.05)


def finish(process: subprocess.Popen, timeout: float = 300) -> int:
    return process.wait(timeout=timeout)


def checkpoint_tree(logdir: pathlib.Path):
    directory = logdir / "checkpoints"
    step = checkpoint_lib.finished_steps(directory)[-1]
    manager = ocp.CheckpointManager(directory.absolute())
    try:
        return step, jax.device_get(manager.restore(step, args=ocp.args.StandardRestore()))
    finally:
        manager.close()


def without_timing(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in records]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The uninterrupted run and the interrupted one, with every interruption's outcome."""
    root = tmp_path_factory.mktemp("faults")
    straight = start_run(root / "straight", root / "straight.log")
    assert finish(straight) == 0, (root / "straight.log").read_text()[-3000:]
    rng = random.Random(20261218)
    logdir, events = root / "interrupted", []
    for attempt, how in enumerate([signal.SIGKILL] * 3 + [signal.SIGINT, signal.SIGTERM]):
        log = root / f"attempt_{attempt}.log"
        process = start_run(logdir, log)
        # a kill lands after 0-3 chunks of this attempt, anywhere inside the next 0.3 s: in a
        # compile, a chunk, an evaluation, a jsonl write or a checkpoint save
        chunks = rng.randint(0, 3) if how == signal.SIGKILL else rng.randint(1, 3)
        wait_for_chunks(process, log, chunks)
        time.sleep(rng.uniform(0.0, 0.3))
        process.send_signal(how)
        events.append((how, finish(process), log.read_text(),
                       checkpoint_lib.finished_steps(logdir / "checkpoints")))
    last = start_run(logdir, root / "final.log")
    events.append((None, finish(last), (root / "final.log").read_text(), []))
    return root / "straight", logdir, events


def test_killed_and_stopped_runs_resume_to_what_an_uninterrupted_run_computes(chain):
    straight, interrupted, events = chain
    assert events[-1][1] == 0, events[-1][2][-3000:]
    step_a, state_a = checkpoint_tree(straight)
    step_b, state_b = checkpoint_tree(interrupted)
    assert step_a == step_b >= 430
    leaves_a, leaves_b = jax.tree.leaves(state_a), jax.tree.leaves(state_b)
    assert len(leaves_a) == len(leaves_b)
    for a, b in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert read_jsonl(straight / "scores.jsonl") == read_jsonl(interrupted / "scores.jsonl")
    assert (without_timing(read_jsonl(straight / "metrics.jsonl"))
            == without_timing(read_jsonl(interrupted / "metrics.jsonl")))


def test_no_jsonl_holds_a_step_twice_and_nothing_unfinished_is_left(chain):
    _, interrupted, _ = chain
    for name, key in (("metrics.jsonl", ("step", "seed")),
                      ("scores.jsonl", ("step", "seed", "policy"))):
        records = read_jsonl(interrupted / name)
        counts = collections.Counter(tuple(r[k] for k in key) for r in records)
        assert records and max(counts.values()) == 1, name
    checkpoints = interrupted / "checkpoints"
    assert not list(checkpoints.glob(f"*{checkpoint_lib.TEMPORARY_MARKER}*"))
    # every checkpoint carries the config it was written with, which a resume checks against
    for step in checkpoint_lib.finished_steps(checkpoints):
        assert ((checkpoints / str(step) / checkpoint_lib.RECORD_NAME).read_text()
                == (interrupted / "config.yaml").read_text())
    events_files = list((interrupted / "tb").rglob("events.out.tfevents.*"))
    assert events_files and all(path.stat().st_size > 0 for path in events_files)


@pytest.mark.parametrize("how, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_with_its_exit_code_and_a_checkpoint_where_it_stopped(chain, how, code):
    _, interrupted, events = chain
    (_, exit_code, output, checkpoints), = [event for event in events if event[0] == how]
    assert exit_code == code, output[-3000:]
    assert "Traceback" not in output
    stopped_line, = [line for line in output.splitlines() if "stopped by" in line]
    assert signal.Signals(how).name in stopped_line and "rerun the same command" in stopped_line
    step = int(stopped_line.split("env step ")[1].split(" ")[0].replace(",", ""))
    last_logged = [line for line in output.splitlines() if PROGRESS in line][-1]
    assert last_logged.split("step ")[1].startswith(f"{step:,}/")
    assert checkpoints[-1] == step   # the newest checkpoint is the stop's


def test_a_run_whose_checkpoints_are_all_unreadable_exits_2_with_one_message(chain, tmp_path,
                                                                           capsys):
    import shutil

    _, interrupted, _ = chain
    logdir = tmp_path / "broken"
    shutil.copytree(interrupted, logdir)
    for path in (logdir / "checkpoints").rglob("*"):
        if path.is_file() and "manifest" in path.name:
            path.write_bytes(b"garbage")
    assert cli.main([*COMMAND[:3], "--steps=500", *COMMAND[4:], f"--logdir={logdir}"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint in" in err and "could be read" in err and len(err.splitlines()) == 1


# --------------------------------------------------------------------------------------------
# Bad input: exit code 2, one message naming the flag, no traceback
# --------------------------------------------------------------------------------------------

NAV = ["--env=blind_nav", "--configs=debug"]
MALFORMED = [
    (["--steps=0"], "steps"),
    (["--steps=-5"], "steps"),
    (["--steps=10"], "--steps"),                      # below the prefill
    (["--steps=abc"], "--steps"),
    (["--eval_every=0"], "eval_every"),
    (["--run.num_envs=0"], "run.num_envs"),
    (["--run.eval_episodes=0"], "run.eval_episodes"),
    (["--run.train_ratio=0"], "run.train_ratio"),
    (["--run.save_every=-1"], "run.save_every"),
    (["--run.save_every_steps=-3"], "run.save_every_steps"),
    (["--run.chunk_steps=0"], "run.chunk_steps"),
    (["--run.memory_fraction=2"], "run.memory_fraction"),
    (["--run.video_fps=0"], "run.video_fps"),
    (["--task.episode_length=0"], "episode_length"),
    (["--task.grid_size=0"], "grid_size"),
    (["--agent.actor_opt.lr=-1e-4"], "agent.actor_opt.lr"),
    (["--agent.model_opt.lr=nan"], "agent.model_opt.lr"),
    (["--agent.batch_size=0"], "agent.batch_size"),
    (["--agent.return_lambda=1.5"], "agent.return_lambda"),
    (["--agent.rssm.deter=0"], "agent.rssm.deter"),
    (["--agent.loss_scales.reward=-1"], "agent.loss_scales.reward"),
    (["--agent.precision=float16"], "agent.precision"),
    (["--seeds=0"], "--seeds"),
    (["--method=nope"], "--method"),
]


@pytest.mark.parametrize("argv, flag", MALFORMED, ids=[" ".join(a) for a, _ in MALFORMED])
def test_malformed_input_exits_2_naming_the_flag(argv, flag, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(host_loop, "train", must_not_train)
    code = exit_code(lambda: cli.main([*NAV, *argv, f"--logdir={tmp_path / 'run'}"]))
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and flag in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_logdir_that_is_a_file_or_unwritable_exits_2(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert exit_code(lambda: cli.main([*NAV, f"--logdir={a_file}"])) == 2
    assert "--logdir" in capsys.readouterr().err
    assert exit_code(lambda: cli.main([*NAV, f"--logdir={a_file / 'below'}"])) == 2
    assert "cannot be written" in capsys.readouterr().err


@pytest.mark.parametrize("damage", ["empty", "missing_file"])
def test_an_incomplete_asset_folder_exits_2_naming_it(damage, tmp_path, capsys, monkeypatch):
    from envs_mjx import assets

    monkeypatch.setattr(host_loop, "train", must_not_train)
    folder = tmp_path / "assets"
    folder.mkdir()
    if damage == "missing_file":
        assets.export(folder)
        (folder / "fetch" / "pick_and_place.xml").unlink()
    monkeypatch.setenv(assets.ENV_VAR, str(folder))
    code = exit_code(lambda: cli.main(["--env=wrist_pick_place", "--configs=debug",
                                        f"--logdir={tmp_path / 'run'}"]))
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and assets.ENV_VAR in err
    assert ("pick_and_place.xml" in err) == (damage == "missing_file")


def test_help_lists_the_run_settings_with_defaults_and_units(capsys):
    assert exit_code(lambda: cli.main(["--help"])) == 0
    out = capsys.readouterr().out
    for field in ("save_every (default 900.0): seconds", "save_every_steps (default 0): env steps",
                  "eval_every (default 15000): env steps"):
        assert field in out


# --------------------------------------------------------------------------------------------
# Units: the log truncation, the signal handler, the checkpoint cadence
# --------------------------------------------------------------------------------------------


def test_truncation_keeps_steps_up_to_the_checkpoint_and_drops_a_half_written_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"step": s, "seed": 0}) + "\n" for s in (10, 20, 30))
                    + '{"step": 40, "se')
    assert truncate_jsonl(path, 20) == 2
    assert [r["step"] for r in read_jsonl(path)] == [10, 20]


def test_a_fresh_start_removes_an_earlier_attempts_logs_and_a_resume_later_videos(tmp_path):
    logger = Logger(tmp_path, seeds=(0,))
    logger.write_metrics(5, [{"x": 1.0}])
    logger.write_video("eval_target", 5, np.zeros((2, 4, 4, 3), np.uint8))
    logger.write_video("eval_target", 50, np.zeros((2, 4, 4, 3), np.uint8))
    logger.truncate_after(10)
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == [
        "eval_target_000000005.gif"]
    logger.start_over()
    assert not (tmp_path / "metrics.jsonl").exists() and not (tmp_path / "tb").exists()
    assert not (tmp_path / "videos").exists()
    logger.close()
    quiet = Logger(tmp_path / "quiet", seeds=(0,))   # writers open on their first scalar
    quiet.close()
    assert not (tmp_path / "quiet" / "tb").exists()


def test_the_first_signal_asks_for_a_stop_and_the_second_exits_at_once():
    exits, stream = [], open(os.devnull, "w")
    request = StopRequest(stream, exit_now=exits.append)
    with handle_stop_signals(request):
        assert signal.getsignal(signal.SIGTERM) is request
        os.kill(os.getpid(), signal.SIGTERM)   # delivered to this (main) thread
        time.sleep(0.01)
        assert request.requested and request.signum == signal.SIGTERM and not exits
        request(signal.SIGINT)
        assert exits == [130]
    assert signal.getsignal(signal.SIGTERM) is not request   # the old handler is back
    stream.close()


def test_checkpoints_come_after_the_first_chunk_then_by_steps_or_seconds():
    run = RunConfig(save_every=100.0, save_every_steps=64)
    assert checkpoint_due(run, 46, None, 0.0, 0.0)          # the first chunk
    assert not checkpoint_due(run, 100, 70, 0.0, 1.0)       # same 64-step block, 1 s on
    assert checkpoint_due(run, 142, 110, 0.0, 1.0)          # crossed 128
    assert checkpoint_due(run, 100, 70, 0.0, 100.0)         # 100 s on
    never = RunConfig(save_every=0.0, save_every_steps=0)
    assert not checkpoint_due(never, 10**6, 46, 0.0, 10**6)
    assert not checkpoint_due(run, 46, 46, 0.0, 10**6)     # nothing new to save
