"""PPO's settings for the model-free baselines AAC and RMA+ (docs/algorithm.md §6.3)."""

from __future__ import annotations

import dataclasses

from scaffolder_jax.checks import AT_LEAST_1, FRACTION, NON_NEGATIVE, POSITIVE, check_ranges

from scaffolder_jax.sizes import SIZES

MODEL_FREE_METHODS = ("aac", "rma_plus")
MODEL_FREE_SIZE = "xsmall"      # the image encoder's size; the MLPs are 3 x 256 at every size
MODEL_FREE_BUDGET = 100_000_000  # env steps, as in the paper
MODEL_FREE_ENVS = 128


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO for AAC and RMA+: CleanRL's continuous-action defaults (a categorical head where the
    actions are discrete). ``budget`` is the run's env steps (the learning-rate schedule and the
    RMA+ stage split read it)."""

    method: str = "aac"           # "aac": critic on o⁺; "rma_plus": teacher, then a student
    size: str = MODEL_FREE_SIZE
    lr: float = 3e-4
    anneal_lr: bool = True        # linearly to zero over the stage's budget
    adam_eps: float = 1e-5
    discount: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2             # of the probability ratio, and of the value change
    clip_value: bool = True
    epochs: int = 10
    minibatches: int = 32
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    norm_adv: bool = True
    rollout_length: int = 64      # env steps per env and iteration
    layers: int = 3
    units: int = 256
    cnn_depth: int = 24           # the xsmall CNN
    frame_stack: int = 4          # target observations stacked as the actor's input
    obs_clip: float = 10.0        # normalised vectors are clipped to ± this
    # RMA+ only
    latent: int = 8               # extrinsics latent z = μ(sim_state)
    history: int = 30             # steps of target observations and actions the student reads
    adapt_lr: float = 3e-4
    teacher_fraction: float = 0.8  # share of the budget for stage 1 (the teacher)
    budget: int = MODEL_FREE_BUDGET

    def __post_init__(self):  # every construction, dataclasses.replace and override included
        if self.method not in MODEL_FREE_METHODS:
            raise ValueError(f"invalid config: method must be one of {MODEL_FREE_METHODS}, got "
                             f"{self.method!r}")
        check_ranges(self, {
            "lr": POSITIVE, "adam_eps": POSITIVE, "discount": FRACTION, "gae_lambda": FRACTION,
            "clip": POSITIVE, "epochs": AT_LEAST_1, "minibatches": AT_LEAST_1,
            "value_coef": NON_NEGATIVE, "entropy_coef": NON_NEGATIVE,
            "max_grad_norm": POSITIVE, "rollout_length": AT_LEAST_1, "layers": NON_NEGATIVE,
            "units": AT_LEAST_1, "cnn_depth": AT_LEAST_1, "frame_stack": AT_LEAST_1,
            "obs_clip": POSITIVE, "latent": AT_LEAST_1, "history": AT_LEAST_1,
            "adapt_lr": POSITIVE, "teacher_fraction": (lambda v: 0 < v < 1, "in (0, 1)"),
            "budget": AT_LEAST_1})
        for name in ("anneal_lr", "clip_value", "norm_adv"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"invalid config: {name} must be true or false, got "
                                 f"{getattr(self, name)!r}")

    @property
    def teacher_steps(self) -> int:
        """Env steps of RMA+'s stage 1; the rest of the budget trains the student."""
        return int(self.teacher_fraction * self.budget)


def make_ppo_config(method: str, size: str | None = None) -> PPOConfig:
    """The PPOConfig of ``method`` (aac or rma_plus); ``size`` picks the image encoder's depth
    (``debug`` also shrinks the MLPs, for CPU tests)."""
    size = size or MODEL_FREE_SIZE
    if size not in SIZES:
        raise ValueError(f"unknown model size {size!r}; valid sizes: {', '.join(SIZES)}")
    config = PPOConfig(method=method, size=size, cnn_depth=SIZES[size].cnn_depth)
    if size == "debug":
        config = dataclasses.replace(config, layers=2, units=32)
    return config
