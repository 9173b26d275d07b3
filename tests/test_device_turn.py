"""Runs taking turns on one accelerator (``scaffolder_jax.runtime.device_turn``, ``experiments
.compare --take_turns``): a run waits, once compiled, until no other run holds the lock file,
and a stop asked for while it waits ends it without training."""

import fcntl
import os
import subprocess
import sys
import threading
import time

import pytest

from scaffolder_jax.runtime import device_turn as turn_lib


def test_without_a_turn_file_the_device_is_there_at_once(monkeypatch):
    monkeypatch.delenv(turn_lib.TURN_VARIABLE, raising=False)
    said = []
    with turn_lib.device_turn(said.append):
        entered = True
    assert entered and said == []


def test_a_second_holder_waits_until_the_first_is_done(tmp_path):
    path = str(tmp_path / "turn.lock")
    order, said = [], []
    first_in, release_first = threading.Event(), threading.Event()

    def first():
        with turn_lib.device_turn(lambda _: None, path=path):
            order.append("first in")
            first_in.set()
            release_first.wait(10)
            order.append("first out")

    def second():
        first_in.wait(10)
        with turn_lib.device_turn(said.append, path=path, poll_s=0.01):
            order.append("second in")

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + 10
    while not said and time.monotonic() < deadline:   # the second is waiting now
        time.sleep(0.01)
    assert order == ["first in"]
    release_first.set()
    for thread in threads:
        thread.join(10)
    assert order == ["first in", "first out", "second in"]
    assert "waiting for the device" in said[0] and "training starts" in said[1]


def test_a_stop_while_waiting_raises_and_leaves_the_holder_alone(tmp_path):
    path = tmp_path / "turn.lock"
    with open(path, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        stops = iter([False, False, True])
        with pytest.raises(turn_lib.StoppedWhileWaiting):
            with turn_lib.device_turn(lambda _: None, lambda: next(stops), path=str(path),
                                      poll_s=0.001):
                pytest.fail("entered while the device was held")
        # the holder still has it: a third try cannot take it
        with open(path, "a") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)


@pytest.mark.slow   # a debug run compiles and trains in a subprocess: about a minute on 2 cores
def test_a_run_compiles_then_waits_for_its_turn_and_trains_once_it_comes(tmp_path):
    from tests.test_robustness import COMMAND, ENV, PROGRESS

    path = tmp_path / "turn.lock"
    log = tmp_path / "run.log"
    with open(path, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        process = subprocess.Popen(
            [sys.executable, "-m", "experiments.run", *COMMAND, f"--logdir={tmp_path / 'run'}"],
            stdout=log.open("w"), stderr=subprocess.STDOUT,
            env={**ENV, turn_lib.TURN_VARIABLE: str(path)})
        deadline = time.monotonic() + 300
        while "waiting for the device" not in log.read_text():
            assert process.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.1)
        time.sleep(1.0)
        waiting = log.read_text()
        assert "compiled chunk" in waiting      # every program compiled before it waits
        assert PROGRESS not in waiting and "eval at step" not in waiting
        assert not (tmp_path / "run" / "checkpoints").exists() or not os.listdir(
            tmp_path / "run" / "checkpoints")
        fcntl.flock(held, fcntl.LOCK_UN)
        assert process.wait(timeout=300) == 0, log.read_text()[-3000:]
    output = log.read_text()
    assert "the device is free" in output
    assert output.index("the device is free") < output.index(PROGRESS)
