"""What the experiments know about methods and tasks, apart from the learners."""

from __future__ import annotations

from scaffolder_jax.dreamer.config import METHODS
from scaffolder_jax.ppo.config import MODEL_FREE_METHODS

# Every method the run command trains: the DreamerV3 presets, then the model-free baselines.
ALL_METHODS = METHODS + MODEL_FREE_METHODS
