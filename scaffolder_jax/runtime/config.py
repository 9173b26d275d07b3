"""What a run is made of: its settings (``RunConfig``), what a method family contributes
(``Programs``), the static ``Setup`` they make together, and the protocols the runtime reads.

The runtime asks nothing else of a family: its run state is a :class:`RunState`, its agent an
:class:`Agent`. Everything else about a run state (replay, acting carry, stage) is the
family's own.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol

import jax

from envs_mjx import core
from scaffolder_jax.checks import (A_BUDGET, A_COUNT, INT32_MAX, NON_NEGATIVE,
                                   NON_NEGATIVE_COUNT, POSITIVE, check_ranges)

COUNTERS = ("env_steps", "updates", "prefill_steps", "explore_steps", "target_steps",
            "explore_episodes", "target_episodes", "nonfinite", "nonfinite_streak",
            "nonfinite_max_streak")
POLICIES = ("explore", "target")


class RunState(Protocol):
    """A family's run state: a flax struct with at least these fields (checkpointed whole).
    ``replay`` is the family's replay buffer, None where it keeps none (counted by the memory
    plan)."""

    agent: Any                 # the agent's train state, what evaluation reads
    env: core.EnvState         # the batched env state of the training envs
    rng: jax.Array
    counters: dict             # int32 scalars named in COUNTERS

    @property
    def replay(self) -> Any: ...

    def replace(self, **changes) -> RunState: ...


class Agent(Protocol):
    """What the runtime asks of an agent: evaluation acts through ``act`` alone.

    ``guided``: guided observability evaluates π⁻ with the privileged keys dropped, so its two
    policies cannot share one evaluation rollout."""

    has_explore_policy: bool
    guided: bool

    def initial_carry(self, batch_size: int) -> Any: ...

    def act(self, train_state, carry, obs: dict, is_first: jax.Array, key: jax.Array, policy,
            env_step: jax.Array) -> tuple[Any, jax.Array]: ...


def _setting(default, meaning: str):
    """A run setting with what it means (and its unit): ``--help`` lists them."""
    return dataclasses.field(default=default, metadata={"help": meaning})


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Run-level settings (the experiments fill them from a task's settings)."""

    steps: int = _setting(250_000, "budget in env steps per seed (the seeds step together), "
                                   "prefill included")
    num_envs: int = _setting(4, "parallel envs per seed")
    train_ratio: float = _setting(512.0, "replayed steps per env step")
    replay_size: int = _setting(1_000_000, "replay capacity in steps over all envs, capped by "
                                           "the budget")
    expl_until: int = _setting(0, "env steps before which the privileged policy collects "
                                  "everywhere")
    eval_every: int = _setting(15_000, "env steps between evaluations")
    eval_episodes: int = _setting(15, "episodes per evaluation and seed")
    eval_initial: bool = _setting(True, "evaluate once before training")
    save_every: float = _setting(900.0, "seconds between checkpoints (0: no time cadence); "
                                        "one is also written after the first chunk, at a stop "
                                        "and at the end")
    save_every_steps: int = _setting(0, "env steps between checkpoints (0: no step cadence)")
    chunk_steps: int = _setting(4096, "env steps per jitted chunk (whole iterations)")
    max_nonfinite_streak: int = _setting(10, "stop after this many consecutive non-finite "
                                             "updates (0: never stop)")
    seeds: tuple[int, ...] = _setting((0,), "seeds, trained together (vmapped)")
    video: bool = _setting(True, "evaluation videos where the env renders")
    video_fps: int = _setting(20, "frames per second of the videos")
    memory_fraction: float = _setting(0.9, "share of device memory the run may plan to use")
    devices: int = _setting(0, "devices to spread the seeds over (0: all visible)")
    env_devices: int = _setting(1, "devices each seed's envs and replay are split over")
    wandb: str = _setting("", "Weights & Biases project to log to as well ('': off; needs "
                              "pip install -e .[wandb])")

    def __post_init__(self):  # every construction, dataclasses.replace and override included
        check_ranges(self, {
            "steps": A_BUDGET, "num_envs": A_COUNT, "train_ratio": POSITIVE,
            "replay_size": A_COUNT, "expl_until": NON_NEGATIVE_COUNT, "eval_every": A_COUNT,
            "eval_episodes": A_COUNT, "save_every": NON_NEGATIVE,
            "save_every_steps": NON_NEGATIVE_COUNT, "chunk_steps": A_COUNT,
            "max_nonfinite_streak": NON_NEGATIVE_COUNT, "video_fps": A_COUNT,
            "memory_fraction": (lambda v: 0 < v <= 1, "in (0, 1]"),
            "devices": NON_NEGATIVE_COUNT, "env_devices": A_COUNT})
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"invalid config: seeds must be distinct and non-empty, got "
                             f"{self.seeds}")
        if not all(0 <= seed <= INT32_MAX for seed in self.seeds):  # PRNG keys take int32
            raise ValueError(f"invalid config: seeds must be integers in [0, {INT32_MAX:_}], "
                             f"got {self.seeds}")




# --------------------------------------------------------------------------------------------
# What a method family contributes, and the static setup
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Programs:
    """A method family's per-seed device programs (unbatched: the seed axis is added here).

    ``init_one(setup, key) -> state``; ``chunk_one(setup, state, num_iters) -> (state,
    outputs)`` with ``outputs`` holding update-metric means and the ``collect/<policy>/...`` sums
    of ``episode_stats``; ``prefill_one(setup, state) -> state`` or None (no prefill);
    ``shard_envs(setup, shapes, shardings) -> shardings`` lays each seed's envs over the
    ``envs`` mesh axis (None: the family supports one device per seed only)."""

    name: str
    init_one: Callable
    chunk_one: Callable
    prefill_one: Callable | None = None
    shard_envs: Callable | None = None


class ChunkCounts:
    """What one chunk holds, for a schedule with ``num_envs``, ``steps_per_iter`` (batched env
    steps per iteration), ``updates_per_iter`` and ``iters_per_chunk``."""

    @property
    def chunk_env_steps(self) -> int:
        return self.iters_per_chunk * self.steps_per_iter * self.num_envs

    @property
    def chunk_updates(self) -> int:
        return self.iters_per_chunk * self.updates_per_iter


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """Everything static about a run: the wrapped envs, the agent, the configs, the schedule
    (``num_envs``, ``steps_per_iter`` batched env steps and ``updates_per_iter`` updates per
    iteration, ``iters_per_chunk``) and the family's programs."""

    task: core.Env
    agent: Agent
    run: RunConfig
    schedule: Any
    train_env: core.Env
    eval_env: core.Env
    mesh: jax.sharding.Mesh | None = None   # None: everything on the first device
    programs: Programs | None = None
