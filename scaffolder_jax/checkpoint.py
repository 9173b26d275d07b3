"""Checkpoints of the whole run state (replay included) with orbax.

Orbax's CheckpointManager writes each checkpoint into a temporary directory and renames it into
place only once every array is on disk (atomic rename on local filesystems), and lists only
finished checkpoints. A run killed with SIGKILL mid-save therefore leaves at worst an unfinished
temporary directory that is never offered for restore; the previous checkpoints stay intact.
We keep the newest ``keep`` (default 2) and save synchronously, so a save returned means the
checkpoint is complete (the run state is donated to the next chunk right after a save).
"""

from __future__ import annotations

import pathlib

import jax
import orbax.checkpoint as ocp


def abstract_like(tree, sharding: jax.sharding.Sharding | None = None):
    """``jax.ShapeDtypeStruct`` leaves describing ``tree`` -- the restore target, so a restore
    never needs a second concrete copy. Each leaf keeps its own sharding unless ``sharding`` is
    given; leaves without one go to the first device."""
    default = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def describe(x):
        placed = sharding or getattr(x, "sharding", None) or default
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=placed)

    return jax.tree.map(describe, tree)


class Checkpointer:
    """Save and restore pytrees under ``directory/<step>``; step = env steps of the run."""

    def __init__(self, directory: str | pathlib.Path, keep: int = 2):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 checkpoint, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        self._manager.reload()
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def save(self, step: int, state) -> None:
        self._manager.save(int(step), args=ocp.args.StandardSave(state), force=True)
        self._manager.wait_until_finished()

    def restore(self, abstract_state, step: int | None = None):
        """The checkpoint at ``step`` (default: the newest), shaped like ``abstract_state``
        (a tree of arrays or ``jax.ShapeDtypeStruct``)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no finished checkpoint in {self.directory}")
        abstract_state = abstract_like(abstract_state)
        return self._manager.restore(step, args=ocp.args.StandardRestore(abstract_state))

    def close(self) -> None:
        self._manager.close()
