"""The Sensory Scaffolding Suite (S3) and small tasks, as pure-JAX / MuJoCo-MJX environments."""

from envs_mjx.registry import list_envs, make

__all__ = ["list_envs", "make"]
