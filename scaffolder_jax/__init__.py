"""Scaffolder (privileged-sensing model-based RL) in JAX."""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("scaffolder-jax")
except _metadata.PackageNotFoundError:  # imported from a checkout that was never installed
    __version__ = "unknown"
