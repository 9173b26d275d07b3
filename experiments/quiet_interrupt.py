"""Ctrl-C (or SIGTERM) before training has its own handlers: exit at once, without a traceback.

The training loop stops on a signal at a chunk boundary with a checkpoint
(``training.handle_stop_signals``), but it installs that handler only once it starts. Before
then (importing jax, building the task, checking the logdir) there is nothing to save, and
Python's default handler would print a KeyboardInterrupt traceback from wherever the import
happened to be. A command installs this as its first instruction; training's handler replaces
it while training runs and puts it back after.
"""

from __future__ import annotations

import os
import signal
import sys

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_quietly(signum: int, frame=None) -> None:
    """Say why in one line and exit with 128 + the signal's number (130 for Ctrl-C)."""
    del frame
    try:
        sys.stderr.write(f"{signal.Signals(signum).name} received before training started: "
                         f"exiting (nothing to save yet)\n")
        sys.stderr.flush()
    finally:
        # os._exit: no interpreter teardown that could raise (or print) on the way out;
        # the logdir's lock goes with the process
        os._exit(128 + signum)


def install() -> None:
    for signum in SIGNALS:
        signal.signal(signum, exit_quietly)
