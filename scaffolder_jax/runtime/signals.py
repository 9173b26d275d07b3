"""Stopping on SIGINT or SIGTERM at a chunk boundary, with a checkpoint there."""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import sys
import threading
from typing import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunStopped(Exception):
    """Training stopped on a signal after checkpointing; ``exit_code`` is 128 + the signal."""

    def __init__(self, signum: int, step: int, logdir: pathlib.Path, waiting: bool = False):
        name = signal.Signals(signum).name
        where = (f"while waiting for the device at env step {step:,}, nothing new to save"
                 if waiting else f"at env step {step:,} with a checkpoint there")
        super().__init__(f"stopped by {name} {where}; rerun the same command (logdir "
                         f"{logdir}) to resume")
        self.signum, self.step, self.exit_code = signum, step, 128 + signum


class StopRequest:
    """Remembers the first SIGINT or SIGTERM so that the host loop stops at a chunk boundary: a
    chunk is one device program and cannot be cut short, and the run state it returns is what
    the checkpoint needs. A second signal exits at once, saving nothing more."""

    def __init__(self, stream=None, exit_now: Callable[[int], None] = os._exit):
        self.signum: int | None = None
        self._stream, self._exit_now = stream, exit_now

    def __call__(self, signum: int, frame=None) -> None:
        del frame
        stream = self._stream or sys.stderr
        name = signal.Signals(signum).name
        if self.signum is not None:
            print(f"{name} again: exiting now, without a checkpoint", file=stream, flush=True)
            self._exit_now(128 + signum)
            return
        self.signum = signum
        print(f"{name} received: stopping after the chunk in flight, with a checkpoint "
              f"(send it again to exit at once)", file=stream, flush=True)

    @property
    def requested(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def handle_stop_signals(request: StopRequest):
    """Route SIGINT and SIGTERM to ``request`` while training. Python delivers signals to the
    main thread only; called from another thread this leaves the handlers as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {signum: signal.signal(signum, request) for signum in STOP_SIGNALS}
    try:
        yield request
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
