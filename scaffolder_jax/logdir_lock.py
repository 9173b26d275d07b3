"""One writer per logdir: an exclusive ``flock`` on the logdir folder itself.

Two runs writing one logdir interleave their jsonl lines and race on the same checkpoint's
temporary directory, so the second one to start is refused. The lock is an ``flock`` on the
open folder: the operating system drops it when the process ends however it ends (SIGKILL
included), so a killed run never leaves a stale lock behind, and a refused process writes
nothing into the folder. The holder writes its pid into ``<logdir>/.writer_pid`` only so that
the refusal can name it; that file's presence means nothing (a killed holder leaves it).

Within one process the lock is re-entrant (a command that trains several times in a row on one
logdir, or a test that calls the command twice): ``flock`` locks belong to an open file, and a
second ``open`` in the same process would otherwise refuse its own holder.

A command that refuses its input after taking the lock (a resume check) releases it and
removes the pid file, so the folder is left as it was.
"""

from __future__ import annotations

import errno
import fcntl
import os
import pathlib

PID_NAME = ".writer_pid"

# logdir (resolved) -> the open file holding its lock, for as long as this process holds it
_held: dict[pathlib.Path, int] = {}


class LogdirLocked(Exception):
    """Another process holds the logdir's lock; the message names its pid."""


def holder_pid(pid_path: pathlib.Path) -> int | None:
    """The pid the holder wrote, or None where the file is missing or unreadable."""
    try:
        text = pid_path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None


def acquire(logdir: str | pathlib.Path) -> None:
    """Take ``logdir``'s lock for this process, or raise :class:`LogdirLocked`. The logdir
    must exist. Holding it already is fine."""
    logdir = pathlib.Path(logdir).resolve()
    if logdir in _held:
        return
    descriptor = os.open(logdir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as error:
        os.close(descriptor)
        if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        pid = holder_pid(logdir / PID_NAME)
        holder = f"process {pid}" if pid is not None else "another process"
        raise LogdirLocked(
            f"{logdir} is in use by {holder}, which is training there; wait for it to end "
            f"or stop it (a rerun of the same command then resumes), or choose another "
            f"--logdir") from None
    _held[logdir] = descriptor
    tmp = logdir / f"{PID_NAME}.{os.getpid()}"
    tmp.write_text(f"{os.getpid()}\n")
    tmp.replace(logdir / PID_NAME)


def held() -> list[pathlib.Path]:
    """The logdirs whose lock this process holds."""
    return sorted(_held)


def release(logdir: str | pathlib.Path) -> None:
    """Drop this process's lock on ``logdir`` (nothing where it holds none)."""
    logdir = pathlib.Path(logdir).resolve()
    descriptor = _held.pop(logdir, None)
    if descriptor is not None:
        (logdir / PID_NAME).unlink(missing_ok=True)   # under the lock: no other writer's
        os.close(descriptor)   # closing the folder drops the flock
