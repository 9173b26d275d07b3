"""The Sensory Scaffolding Suite (S3) and small tasks, as pure-JAX / MuJoCo-MJX environments."""

import contextlib
import io
import sys


def _import_mjx_quietly() -> None:
    """Import ``mujoco.mjx`` without its two "Failed to import warp" lines: MJX probes for its
    optional Warp backend at import and prints when it is absent; this suite never uses it.
    Anything else the import prints still reaches stdout."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import mujoco.mjx  # noqa: F401
    for line in printed.getvalue().splitlines():
        if "import warp" not in line and "import mujoco_warp" not in line:
            print(line, file=sys.stdout)


_import_mjx_quietly()

from envs_mjx.registry import list_envs, make, register  # noqa: E402

__all__ = ["list_envs", "make", "register"]
