"""Runs that share one accelerator by taking turns on it.

Several runs that do not fit the accelerator's memory together can still compile together
(compiling is host work, and minutes of it per large program) and then train one after the
other, each with the whole device. A run whose environment names a lock file in
``SCAFFOLDER_DEVICE_TURN`` takes an exclusive ``flock`` on it once its programs have compiled
and before it allocates its state, and holds it until training ends; the next run waiting on
the file starts then. ``experiments.compare --take_turns`` sets the variable for its runs.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from typing import Callable, Iterator

TURN_VARIABLE = "SCAFFOLDER_DEVICE_TURN"
POLL_S = 1.0   # between tries while another run holds the device


class StoppedWhileWaiting(Exception):
    """A stop was asked for before the run's turn came; it had allocated nothing."""


def turn_file() -> str | None:
    """The lock file this process takes turns on (None: it has the device to itself)."""
    return os.environ.get(TURN_VARIABLE) or None


@contextlib.contextmanager
def device_turn(report: Callable[[str], None], should_stop: Callable[[], bool] = lambda: False,
                path: str | None = None, poll_s: float = POLL_S) -> Iterator[None]:
    """Hold the device for the block: at once where no other run holds ``path`` (default
    :func:`turn_file`; none: nothing to wait for), else once it is released. Polls, so that a
    stop asked for meanwhile raises :class:`StoppedWhileWaiting` instead of waiting on."""
    path = path or turn_file()
    if path is None:
        yield
        return
    with open(path, "a") as lock:
        waited_since = None
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if waited_since is None:
                    waited_since = time.monotonic()
                    report(f"waiting for the device: another run sharing {path} trains on it")
                if should_stop():
                    raise StoppedWhileWaiting(path) from None
                time.sleep(poll_s)
        if waited_since is not None:
            report(f"the device is free after {time.monotonic() - waited_since:.0f} s of "
                   f"waiting: training starts")
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
