"""The run survives its users: one writer per logdir, resume checks that cannot be bypassed,
settings changed on resume only where sound and on purpose, ranges the code can hold, a damaged
logdir reported in one message, and signals from the first instruction.

Every bad case ends with exit code 2 (or 130/143 for a signal) and one message, never a
traceback. Most cases run the command in this process with training replaced; the few that
need a real process (a lock holder, a signal during import) start one of a few seconds. The
fault-injection chain that kills real runs at random moments is tests/test_robustness.py.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import yaml

from experiments import run as cli
from scaffolder_jax import logdir_lock
from scaffolder_jax.runtime import host_loop
from tests.cli_calls import exit_code, must_not_train

ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}
NAV = ["--env=blind_nav", "--configs=debug"]
REPO = pathlib.Path(__file__).resolve().parent.parent


def _one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------------------------
# One writer per logdir
# --------------------------------------------------------------------------------------------

HOLD_LOCK = ("import sys, time\nfrom scaffolder_jax import logdir_lock\n"
             "logdir_lock.acquire(sys.argv[1])\nprint('held', flush=True)\ntime.sleep(120)\n")


@pytest.fixture
def lock_holder(tmp_path):
    """A process holding the lock of ``tmp_path / 'run'``; SIGKILLed at the end."""
    logdir = tmp_path / "run"
    logdir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(logdir)], cwd=REPO,
                              stdout=subprocess.PIPE, text=True, env=ENV)
    assert holder.stdout.readline().strip() == "held"
    yield logdir, holder
    holder.kill()
    holder.wait()


def test_a_second_process_on_a_logdir_exits_2_naming_the_holders_pid(lock_holder, capsys,
                                                                      monkeypatch):
    logdir, holder = lock_holder
    monkeypatch.setattr(host_loop, "train", must_not_train)
    assert cli.main([*NAV, f"--logdir={logdir}"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"in use by process {holder.pid}" in line and "--logdir" in line
    assert not (logdir / "config.yaml").exists()   # the refused run wrote nothing


def test_a_killed_holder_leaves_no_stale_lock(lock_holder):
    logdir, holder = lock_holder
    with pytest.raises(logdir_lock.LogdirLocked):
        logdir_lock.acquire(logdir)
    holder.kill()
    holder.wait()
    logdir_lock.acquire(logdir)          # the OS dropped the SIGKILLed holder's lock
    try:
        assert logdir_lock.holder_pid(logdir / logdir_lock.PID_NAME) == os.getpid()
    finally:
        logdir_lock.release(logdir)


def test_the_command_releases_its_lock_when_it_returns(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(host_loop, "train", lambda setup, logdir, **_: calls.append(logdir))
    logdir = tmp_path / "run"
    for _ in range(2):   # the same process twice in a row: its own lock does not refuse it
        assert cli.main([*NAV, f"--logdir={logdir}"]) == 0
    assert len(calls) == 2 and not logdir_lock.held()


# --------------------------------------------------------------------------------------------
# Resume checks that cannot be bypassed, and the settings a resume may change on request
# --------------------------------------------------------------------------------------------


def _fake_checkpointed_run(logdir: pathlib.Path, argv: list[str], step: int = 110) -> None:
    """A logdir as a run of ``argv`` leaves it after a checkpoint at ``step``: config.yaml, a
    log line, and the checkpoint's folder with its record (the arrays are not needed here)."""
    text = yaml.safe_dump(cli.to_plain(cli.parse_args([*argv, f"--logdir={logdir}"])),
                          sort_keys=False)
    (logdir / "checkpoints" / str(step)).mkdir(parents=True)
    (logdir / "checkpoints" / str(step) / "run_config.yaml").write_text(text)
    (logdir / "config.yaml").write_text(text)
    (logdir / "metrics.jsonl").write_text('{"step": 78, "seed": 0}\n')


def _main(argv: list[str], monkeypatch, train=must_not_train) -> int:
    monkeypatch.setattr(host_loop, "train", train)
    return exit_code(lambda: cli.main(argv))


def test_an_edited_config_yaml_is_refused_not_trusted(tmp_path, capsys, monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    edited = yaml.safe_load((logdir / "config.yaml").read_text())
    edited["agent"]["rssm"]["deter"] = 64
    (logdir / "config.yaml").write_text(yaml.safe_dump(edited))
    code = _main([*NAV, "--agent.rssm.deter=64", f"--logdir={logdir}"], monkeypatch)
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "no longer matches the config recorded in the checkpoints" in line
    assert "agent.rssm.deter" in line


def test_a_deleted_config_yaml_is_refused(tmp_path, capsys, monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    (logdir / "config.yaml").unlink()
    code = _main([*NAV, "--agent.actor_opt.lr=1e-3", f"--logdir={logdir}"], monkeypatch)
    assert code == 2 and "no config.yaml" in _one_error_line(capsys.readouterr().err)


def test_the_checkpoints_record_wins_over_config_yaml(tmp_path, capsys, monkeypatch):
    # config.yaml rewritten to say the new command's config: the record still refuses it
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    forged = cli.parse_args([*NAV, "--agent.rssm.deter=64", f"--logdir={logdir}"])
    (logdir / "config.yaml").write_text(yaml.safe_dump(cli.to_plain(forged)))
    code = _main([*NAV, "--agent.rssm.deter=64", f"--logdir={logdir}"], monkeypatch)
    assert code == 2 and "agent.rssm.deter" in _one_error_line(capsys.readouterr().err)


def test_a_learning_rate_changes_on_resume_only_on_request_and_is_recorded(tmp_path, capsys,
                                                                          monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    changed = [*NAV, "--agent.actor_opt.lr=1e-5", "--agent.precision=bfloat16",
               f"--logdir={logdir}"]
    assert _main(changed, monkeypatch) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "--resume_with_changes" in line and "agent.actor_opt.lr" in line
    trained = []
    assert _main([*changed, "--resume_with_changes"], monkeypatch,
                 lambda setup, logdir, **_: trained.append(setup)) == 0
    assert trained[0].agent.config.actor_opt.lr == 1e-5
    entry, = [json.loads(line) for line in
              (logdir / "resume_changes.jsonl").read_text().splitlines()]
    assert entry["step"] == 110 and entry["changes"]["agent.actor_opt.lr"] == {
        "from": 3e-05, "to": 1e-05}
    assert entry["changes"]["agent.precision"] == {"from": "float32", "to": "bfloat16"}
    assert "resume_changes.jsonl" in capsys.readouterr().out
    assert yaml.safe_load((logdir / "config.yaml").read_text())["agent"]["actor_opt"]["lr"] == 1e-5


def test_resume_with_changes_still_refuses_what_the_state_depends_on(tmp_path, capsys,
                                                                    monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    code = _main([*NAV, "--agent.rssm.deter=64", "--resume_with_changes", f"--logdir={logdir}"],
                 monkeypatch)
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "agent.rssm.deter" in line and "may change with" not in line


@pytest.mark.parametrize("checkpointed", [True, False], ids=["checkpoint", "no_checkpoint"])
def test_the_nonfinite_guards_advice_is_a_command_that_runs(checkpointed, tmp_path, capsys,
                                                            monkeypatch):
    logdir = tmp_path / "run"
    argv = [*NAV, "--agent.precision=bfloat16", f"--logdir={logdir}"]
    if checkpointed:
        _fake_checkpointed_run(logdir, argv[:-1])

    def diverge(setup, logdir, **_):
        (logdir / "metrics.jsonl").write_text('{"step": 78, "seed": 0, "loss/x": "nan"}\n')
        raise FloatingPointError("seed(s) [0]: 10 consecutive non-finite updates; stopping.")

    assert _main(argv, monkeypatch, diverge) == 1
    line = _one_error_line(capsys.readouterr().err)
    assert ("Resume from the checkpoint at env step 110" in line) == checkpointed
    assert ("No checkpoint yet" in line) == (not checkpointed)
    command = line.split("settings: ")[1].split(" (or ")[0].split()
    assert command[:3] == ["python", "-m", "experiments.run"]
    assert "--resume_with_changes" in command and "--agent.precision=float32" in command
    assert "--agent.precision=bfloat16" not in command
    trained = []
    assert _main(command[3:], monkeypatch, lambda setup, logdir, **_: trained.append(setup)) == 0
    assert trained[0].agent.config.precision == "float32"


def test_nonfinite_scalars_are_counted_not_printed_each(tmp_path, capsys):
    from scaffolder_jax.runtime.logger import Logger, read_jsonl

    logger = Logger(tmp_path, seeds=(0, 1))
    for step in range(5):
        logger.write_metrics(step, [{"loss": float("nan"), "ok": 1.0}] * 2)
    logger.close()
    out = capsys.readouterr()
    assert (out.out + out.err).count("non-finite") == 1 and logger.nonfinite_scalars == 15
    assert read_jsonl(tmp_path / "metrics.jsonl")[0]["loss"] == "nan"


# --------------------------------------------------------------------------------------------
# A damaged logdir: one message, never a traceback
# --------------------------------------------------------------------------------------------

ALIAS_BOMB = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},"
    f"*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},"
    f"*{chr(97 + i)}]\n" for i in range(8))
DAMAGED_CONFIGS = {
    "garbage": (b"{{{: : ::\n\t- [", "not valid YAML"),
    "a_list": (b"- 1\n- 2\n", "not a mapping"),
    "a_string": (b"just words", "not a mapping"),
    "alias_bomb": (ALIAS_BOMB.encode(), "YAML alias"),
    "not_utf8": (b"env: blind_nav\n\xff\xfe\x00", "not UTF-8"),
}


@pytest.mark.parametrize("checkpointed", [True, False], ids=["checkpoint", "logs_only"])
@pytest.mark.parametrize("damage", DAMAGED_CONFIGS)
def test_a_damaged_config_yaml_is_one_message(damage, checkpointed, tmp_path, capsys,
                                              monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    if not checkpointed:
        import shutil
        shutil.rmtree(logdir / "checkpoints")
    content, expected = DAMAGED_CONFIGS[damage]
    (logdir / "config.yaml").write_bytes(content)
    assert _main([*NAV, f"--logdir={logdir}"], monkeypatch) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert expected in line and "config.yaml" in line


def test_summaries_read_a_damaged_config_as_missing_with_one_warning(tmp_path, capsys):
    from experiments import summarize

    (tmp_path / "config.yaml").write_text(ALIAS_BOMB)
    assert summarize.read_config(tmp_path) == {}
    assert summarize.run_label(tmp_path) == tmp_path.name
    err = capsys.readouterr().err
    assert "YAML alias" in err and "Traceback" not in err


def test_a_damaged_record_in_a_checkpoint_is_one_message(tmp_path, capsys, monkeypatch):
    logdir = tmp_path / "run"
    _fake_checkpointed_run(logdir, NAV)
    (logdir / "checkpoints" / "110" / "run_config.yaml").write_text(ALIAS_BOMB)
    assert _main([*NAV, f"--logdir={logdir}"], monkeypatch) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "run_config.yaml" in line and "damaged" in line


# --------------------------------------------------------------------------------------------
# Ranges the code can hold: refused before anything compiles
# --------------------------------------------------------------------------------------------

OUT_OF_RANGE = [
    (["--run.train_ratio=inf"], "train_ratio"),
    (["--run.train_ratio=1e309"], "train_ratio"),
    (["--run.train_ratio=1e300"], "int32 update counter"),
    (["--run.train_ratio=1e-9"], "gives no update"),
    (["--run.train_ratio=0.01", "--steps=2000"], "gives no update"),  # 1 per 3,200 steps
    (["--agent.rssm.deter=1e9"], "bytes of memory"),
    (["--steps=1e11", "--run.replay_size=1e11"], "steps"),
    (["--steps=1e9", "--run.replay_size=1e9"], "bytes of memory"),   # checked on CPU too
    (["--run.eval_episodes=1e9"], "evaluation envs"),
    (["--steps=1e30"], "int32"),
    (["--seeds=1e12"], "at most 4096 seeds"),
    (["--seeds=-1,2"], "seeds must be integers in [0"),
    (["--agent.actor_opt.lr=inf"], "agent.actor_opt.lr"),
    (["--agent.loss_scales.dyn=inf"], "agent.loss_scales.dyn"),
    (["--method=dreamerv3", "--agent.method.enc_keys=[foo]"], "enc_keys"),
    (["--agent.method.name=dreamerv3"], "contradicts --method=scaffolder"),
    (["--logdir="], "--logdir is empty"),
    (["--task.episode_length=1e12"], "int32"),     # any integer setting, the task's included
]


@pytest.mark.parametrize("argv, expected", OUT_OF_RANGE, ids=[" ".join(a) for a, _ in
                                                               OUT_OF_RANGE])
def test_values_the_code_cannot_hold_exit_2_before_compiling(argv, expected, tmp_path, capsys,
                                                             monkeypatch):
    def must_not_compile(*args, **kwargs):
        raise AssertionError("a value out of range reached the compiler")

    monkeypatch.setattr(host_loop, "compile_run", must_not_compile)
    logdir = [] if any(a.startswith("--logdir") for a in argv) else [f"--logdir={tmp_path}/r"]
    code = exit_code(lambda: cli.main([*NAV, *argv, *logdir, "--compile_cache=none"]))
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and expected in err, err
    assert len([line for line in err.splitlines() if line.startswith(("error", "python"))]) == 1


def test_the_memory_plan_holds_on_cpu_against_the_hosts_memory():
    from scaffolder_jax.runtime import compilation

    limit = compilation.device_memory_limit()
    assert limit is not None and 0 < limit <= compilation.available_host_memory()


# --------------------------------------------------------------------------------------------
# Signals from the first instruction
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("after", [0.2, 0.6, 1.2])
def test_ctrl_c_during_import_and_setup_exits_130_without_a_traceback(after, tmp_path):
    """Moments inside the imports (jax, the envs) and the setup, before training installs its
    handler; a signal after that is the fault chain's (tests/test_robustness.py)."""
    process = subprocess.Popen(
        [sys.executable, "-m", "experiments.run", *NAV, "--steps=110", "--compile_cache=none",
         f"--logdir={tmp_path / 'run'}"], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    time.sleep(after)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 130, output[-3000:]
    assert "Traceback" not in output and "KeyboardInterrupt" not in output


# --------------------------------------------------------------------------------------------
# Damaged logs and a full disk
# --------------------------------------------------------------------------------------------


def test_log_lines_that_are_not_utf8_or_json_are_dropped_like_torn_ones(tmp_path, capsys):
    from scaffolder_jax.runtime.logger import Logger, read_jsonl

    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"step": 10, "seed": 0}\n\xff\xfe garbage\n[1, 2]\n'
                     b'{"step": 20, "seed": 0}\n{"step": 30, "se')
    logger = Logger(tmp_path, seeds=(0,))
    logger.truncate_after(20)
    assert [r["step"] for r in read_jsonl(path)] == [10, 20]
    assert "dropped 3 line(s) of metrics.jsonl" in capsys.readouterr().out


def test_a_full_disk_during_a_checkpoint_is_one_line_naming_the_one_kept(tmp_path, capfd):
    import errno

    import jax.numpy as jnp

    from scaffolder_jax.runtime import checkpoint as checkpoint_lib

    checkpointer = checkpoint_lib.Checkpointer(tmp_path / "checkpoints", record="env: x\n")
    state = {"w": jnp.arange(4.0)}
    checkpointer.save(46, state)

    def disk_full(*args, **kwargs):
        os.write(2, b"Traceback (most recent call last): orbax's native threads\n")
        raise OSError(errno.ENOSPC, "No space left on device")

    checkpointer._manager.save = disk_full
    with pytest.raises(checkpoint_lib.CheckpointError) as failure:
        checkpointer.save(78, state)
    message = str(failure.value)
    assert "No space left on device" in message and "env step 46 is kept" in message
    assert "Traceback" not in capfd.readouterr().err
    assert checkpoint_lib.finished_steps(tmp_path / "checkpoints") == [46]
    step, restored = checkpointer.restore_latest(state)
    assert step == 46 and restored["w"].tolist() == [0.0, 1.0, 2.0, 3.0]
    record = checkpoint_lib.newest_record(tmp_path / "checkpoints")
    assert record == (46, "env: x\n")
    checkpointer.close()


def test_the_command_reports_a_failed_checkpoint_write_in_one_line(tmp_path, capsys,
                                                                  monkeypatch):
    from scaffolder_jax.runtime import checkpoint as checkpoint_lib

    def disk_full(setup, logdir, **_):
        raise checkpoint_lib.CheckpointError("could not write the checkpoint at env step 78 "
                                             "(OSError: No space left on device); ...")

    assert _main([*NAV, f"--logdir={tmp_path / 'run'}"], monkeypatch, disk_full) == 2
    assert "No space left" in _one_error_line(capsys.readouterr().err)


# --------------------------------------------------------------------------------------------
# Two real runs on one logdir (slow: two debug trainings of a probe task, 2-4 minutes)
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_two_concurrent_runs_end_with_one_exit_2_and_the_logdir_of_a_single_run(tmp_path):
    from tests import test_robustness as chain

    straight = chain.start_run(tmp_path / "straight", tmp_path / "straight.log")
    assert chain.finish(straight) == 0
    first = chain.start_run(tmp_path / "shared", tmp_path / "first.log")
    while not (tmp_path / "shared" / logdir_lock.PID_NAME).exists():
        assert first.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
        time.sleep(0.05)
    second = chain.start_run(tmp_path / "shared", tmp_path / "second.log")
    assert chain.finish(second) == 2
    refusal = (tmp_path / "second.log").read_text()
    assert f"in use by process {first.pid}" in refusal and "Traceback" not in refusal
    assert chain.finish(first) == 0, (tmp_path / "first.log").read_text()[-3000:]
    assert (chain.without_timing(chain.read_jsonl(tmp_path / "straight" / "metrics.jsonl"))
            == chain.without_timing(chain.read_jsonl(tmp_path / "shared" / "metrics.jsonl")))
    assert (chain.read_jsonl(tmp_path / "straight" / "scores.jsonl")
            == chain.read_jsonl(tmp_path / "shared" / "scores.jsonl"))
    step_a, state_a = chain.checkpoint_tree(tmp_path / "straight")
    step_b, state_b = chain.checkpoint_tree(tmp_path / "shared")
    assert step_a == step_b
    for a, b in zip(chain.jax.tree.leaves(state_a), chain.jax.tree.leaves(state_b)):
        chain.np.testing.assert_array_equal(a, b)
    assert len(list((tmp_path / "shared" / "tb").rglob("events.out.tfevents.*"))) == len(
        list((tmp_path / "straight" / "tb").rglob("events.out.tfevents.*")))


# A real resume with changed settings: the restored state serves the new precision and rates
# (slow: two debug trainings of blind_nav in subprocesses, 2-4 minutes on two cores).
@pytest.mark.slow
def test_a_real_checkpoint_resumes_with_changes_and_records_them(tmp_path):
    logdir = tmp_path / "run"
    base = [sys.executable, "-m", "experiments.run", *NAV, "--method=dreamerv3",
            "--run.replay_size=70", f"--logdir={logdir}",
            f"--compile_cache={tmp_path / 'cache'}"]
    first = subprocess.run([*base, "--steps=78"], cwd=REPO, env=ENV, capture_output=True,
                           text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    changes = ["--steps=110", "--agent.precision=bfloat16", "--agent.actor_opt.lr=1e-4"]
    refused = subprocess.run([*base, *changes], cwd=REPO, env=ENV, capture_output=True,
                             text=True, timeout=900)
    assert refused.returncode == 2 and "--resume_with_changes" in refused.stderr
    resumed = subprocess.run([*base, *changes, "--resume_with_changes"], cwd=REPO, env=ENV,
                             capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resumed from the checkpoint at env step 78" in resumed.stdout
    entry = json.loads((logdir / "resume_changes.jsonl").read_text())
    assert entry["step"] == 78 and set(entry["changes"]) == {"agent.precision",
                                                            "agent.actor_opt.lr"}
    record = yaml.safe_load((logdir / "checkpoints" / "110" / "run_config.yaml").read_text())
    assert record["agent"]["precision"] == "bfloat16"
