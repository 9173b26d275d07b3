"""Model sizes (docs/algorithm.md §10): DreamerV3's size table, whose CNN depths the model-free
baselines share."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SizeConfig:
    deter: int
    rssm_units: int
    head_layers: int
    head_units: int
    cnn_depth: int
    enc_mlp_layers: int = 5
    enc_mlp_units: int = 1024
    stoch: int = 32
    classes: int = 32


SIZES: dict[str, SizeConfig] = {
    # CPU tests only: tiny everything, including 4 x 4 latents.
    "debug": SizeConfig(32, 32, 1, 32, 4, enc_mlp_layers=2, enc_mlp_units=32, stoch=4, classes=4),
    "xsmall": SizeConfig(256, 256, 1, 256, 24),
    "small": SizeConfig(512, 512, 2, 512, 32),
    "medium": SizeConfig(1024, 640, 3, 640, 48),
    "large": SizeConfig(2048, 768, 4, 768, 64),
    "xlarge": SizeConfig(4096, 1024, 5, 1024, 96),
}
