"""Checkpoints of the whole run state (replay included) with orbax.

Orbax's CheckpointManager writes each checkpoint into a temporary directory and renames it into
place only once every array is on disk (atomic rename on local filesystems), and lists only
finished checkpoints. A run killed with SIGKILL mid-save therefore leaves at worst an unfinished
temporary directory that is never offered for restore; the previous checkpoints stay intact.
We keep the newest ``keep`` (default 2) and save synchronously, so a save returned means the
checkpoint is complete (the run state is donated to the next chunk right after a save). A kill
while orbax deletes an old checkpoint can leave a half-deleted old step; opening the directory
again prunes it, and ``restore_latest`` falls back to an older checkpoint if the newest does not
load. Opening the directory also removes the temporary directories of saves a kill cut short.

Sharded states (several devices) are saved shard by shard and restored into the shardings of the
restore target (``runtime.seeds.abstract_run_state`` carries the run's), so a run can resume on
another number of devices.

Zero-size arrays (``mjx.Data.act`` of a model without actuator activations, such as the Shadow
Hand) hold nothing, and orbax refuses to save them: they are stored as empty nodes and rebuilt
from the restore target's shape, dtype and sharding.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import pathlib
import shutil
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

TEMPORARY_MARKER = ".orbax-checkpoint-tmp"   # in the names of orbax's unfinished saves
# The run's config as it was when a checkpoint was written, inside that checkpoint's folder: a
# resume checks itself against this, not against <logdir>/config.yaml, which anyone may edit.
RECORD_NAME = "run_config.yaml"


class CheckpointError(Exception):
    """No checkpoint of a run could be read: the message says which and why."""


def finished_steps(directory: str | pathlib.Path) -> list[int]:
    """The steps of the finished checkpoints under ``directory`` (orbax renames a save's
    temporary directory to the bare step once it is complete), without opening orbax."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def write_record(step_directory: pathlib.Path, text: str) -> None:
    """Write ``text`` as the checkpoint's ``RECORD_NAME`` (whole or not at all)."""
    tmp = step_directory / (RECORD_NAME + ".tmp")
    tmp.write_text(text)
    tmp.replace(step_directory / RECORD_NAME)


def newest_record(directory: str | pathlib.Path) -> tuple[int, str] | None:
    """``(step, text)`` of the newest finished checkpoint under ``directory`` that holds a
    record, or None where none does (checkpoints written before records were kept)."""
    directory = pathlib.Path(directory)
    for step in reversed(finished_steps(directory)):
        path = directory / str(step) / RECORD_NAME
        if path.is_file():
            return step, path.read_bytes().decode("utf-8", errors="replace")
    return None


def remove_unfinished(directory: str | pathlib.Path) -> list[str]:
    """Delete the temporary directories of saves that never finished; return their names."""
    directory = pathlib.Path(directory)
    removed = [p for p in directory.glob(f"*{TEMPORARY_MARKER}*") if p.is_dir()]
    for path in removed:
        shutil.rmtree(path, ignore_errors=True)
    return [p.name for p in removed]


def first_line(error: BaseException, limit: int = 160) -> str:
    """``Type: the error's first line``, cut to ``limit`` characters (tensorstore errors run to
    dozens of lines)."""
    text = (str(error).strip().splitlines() or [""])[0]
    text = text if len(text) <= limit else text[:limit - 3] + "..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@contextlib.contextmanager
def stderr_held_back():
    """Send everything written to file descriptor 2 (Python's and native code's) to a
    temporary file while the block runs; yields a list that then holds the text. A failed
    orbax read prints hundreds of lines from tensorstore's threads (an event loop closed under
    pending reads) that say nothing the one-line report does not."""
    written: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield written
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            held.seek(0)
            written.append(held.read().decode(errors="replace"))


def abstract_like(tree, sharding: jax.sharding.Sharding | None = None):
    """``jax.ShapeDtypeStruct`` leaves describing ``tree`` -- the restore target, so a restore
    never needs a second concrete copy. Each leaf keeps its own sharding unless ``sharding`` is
    given; leaves without one go to the first device."""
    default = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def describe(x):
        placed = sharding or getattr(x, "sharding", None) or default
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=placed)

    return jax.tree.map(describe, tree)


def _is_empty(leaf) -> bool:
    return math.prod(leaf.shape) == 0


def without_empty_arrays(tree):
    """``tree`` with every zero-size leaf replaced by None (an empty node to orbax)."""
    return jax.tree.map(lambda x: None if _is_empty(x) else x, tree)


def with_empty_arrays(restored, target):
    """Refill the None nodes that :func:`without_empty_arrays` left, from ``target`` (arrays or
    ``jax.ShapeDtypeStruct``): zeros of the target's shape and dtype on its sharding."""
    def refill(got, want):
        if got is not None:
            return got
        empty = jnp.zeros(want.shape, want.dtype)
        sharding = getattr(want, "sharding", None)
        return empty if sharding is None else jax.device_put(empty, sharding)

    return jax.tree.map(refill, restored, target, is_leaf=lambda x: x is None)


class Checkpointer:
    """Save and restore pytrees under ``directory/<step>``; step = env steps of the run."""

    def __init__(self, directory: str | pathlib.Path, keep: int = 2, record: str | None = None):
        """``record``: text written beside each checkpoint (``RECORD_NAME``), None for none."""
        if keep < 1:
            raise ValueError(f"keep must be >= 1 checkpoint, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        remove_unfinished(self.directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        self.keep = keep
        self.record = record
        self._prune()

    def _prune(self) -> None:
        """Delete all but the newest ``keep`` checkpoints. Orbax removes old checkpoints after a
        new one is finished; a kill during that removal leaves a half-deleted old step that
        still looks finished, so it is cleaned up here (it is never one of the newest)."""
        for step in self.all_steps()[:-self.keep]:
            try:
                self._manager.delete(step)
            except Exception:  # noqa: BLE001 - a half-deleted step may confuse orbax itself
                shutil.rmtree(self.directory / str(step), ignore_errors=True)
        self._manager.reload()

    def latest_step(self) -> int | None:
        self._manager.reload()
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def save(self, step: int, state) -> None:
        """Write the checkpoint at ``step``; :class:`CheckpointError` in one line where it
        cannot be written (a full disk), naming the checkpoint that is kept instead. Orbax's
        threads print hundreds of lines when a write fails: stderr is held back meanwhile."""
        kept = self.all_steps()
        with stderr_held_back() as written:
            try:
                self._manager.save(int(step),
                                   args=ocp.args.StandardSave(without_empty_arrays(state)),
                                   force=True)
                self._manager.wait_until_finished()
                if self.record is not None:
                    write_record(self.directory / str(int(step)), self.record)
                failure = None
            except Exception as error:  # noqa: BLE001 - any write failure: one line, below
                failure = first_line(error)
        if failure is None:
            sys.stderr.write("".join(written))   # a clean save's messages are not lost
            return
        remove_unfinished(self.directory)   # the half-written save holds nothing to keep
        if int(step) not in kept:   # finished, but without its record: not to be trusted
            shutil.rmtree(self.directory / str(int(step)), ignore_errors=True)
        kept = [k for k in kept if k != int(step)]
        fallback = (f"the checkpoint at env step {kept[-1]:,} is kept: free space (or fix the "
                    f"cause), then rerun the same command to resume from it" if kept else
                    "there is no earlier checkpoint: free space (or fix the cause), then rerun "
                    "the same command to start over")
        raise CheckpointError(f"could not write the checkpoint at env step {int(step):,} in "
                              f"{self.directory} ({failure}); {fallback}")

    def restore_latest(self, abstract_state, log=print):
        """The newest checkpoint that loads, falling back to older ones; each that fails is
        reported via ``log`` in one line. Raises :class:`CheckpointError` if none loads.

        While a read fails, and while reads go on after one failed, orbax's native threads
        print hundreds of lines of tracebacks (callbacks into an event loop closed under
        pending reads): stderr is held back meanwhile and dropped if a read failed."""
        failures, found = [], None
        with stderr_held_back() as written:
            for step in reversed(self.all_steps()):
                try:
                    found = step, self.restore(abstract_state, step)
                    break
                except Exception as error:  # noqa: BLE001 - any read failure: try an older one
                    failures.append((step, first_line(error)))
            if failures:
                gc.collect()      # the failed reads' tasks report themselves when collected
                time.sleep(0.2)   # and their threads' last callbacks land
        if not failures:
            sys.stderr.write("".join(written))   # a clean read's messages are not lost
        if found is None:
            raise CheckpointError(
                f"no checkpoint in {self.directory} could be read ("
                + "; ".join(f"step {bad}: {why}" for bad, why in failures) + "); move the "
                "folder away to start the run over, or restore it from a backup")
        for bad, why in failures:
            log(f"warning: the checkpoint {self.directory / str(bad)} could not be read "
                f"({why}); resuming from the one at step {found[0]} instead")
        return found

    def restore(self, abstract_state, step: int | None = None):
        """The checkpoint at ``step`` (default: the newest), shaped like ``abstract_state``
        (a tree of arrays or ``jax.ShapeDtypeStruct``)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no finished checkpoint in {self.directory}")
        abstract_state = abstract_like(abstract_state)
        restored = self._manager.restore(
            step, args=ocp.args.StandardRestore(without_empty_arrays(abstract_state)))
        return with_empty_arrays(restored, abstract_state)

    def close(self) -> None:
        self._manager.close()
