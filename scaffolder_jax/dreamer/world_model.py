"""One world model for one observation stream (docs/algorithm.md §2.2-§2.5, §3.1).

:class:`WorldModel` is built from an ObsSpec and two key sets: what it encodes and what it decodes.
Scaffolder builds it twice: the target WM (encodes o⁻) and the scaffolded WM (encodes o⁺, and
carries the embed head that predicts the target embedding e⁻ for NLI). Parameters live in a
plain dict ``{"encoder", "rssm", "decoder", "reward", "cont"[, "embed"]}``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs_mjx.core import STREAMS, ObsSpec
from scaffolder_jax import dists, nets
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.config import AgentConfig

f32 = jnp.float32
sg = jax.lax.stop_gradient


def compute_dtype(precision: str):
    if precision == "bfloat16":
        return jnp.bfloat16
    if precision == "float32":
        return f32
    raise ValueError(f"unknown precision {precision!r}; valid: bfloat16, float32")


# --------------------------------------------------------------------------------------------
# Key selection
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class KeySet:
    """Selected observation keys: ``((stream, key, shape), ...)`` for vectors and images."""

    vectors: tuple = ()
    images: tuple = ()

    @property
    def all(self) -> tuple:
        return self.images + self.vectors

    def names(self) -> set:
        return {k[1] for k in self.all}

    def streams(self) -> set:
        return {k[0] for k in self.all}


def usable_keys(obs_spec: ObsSpec, ignore: tuple) -> list:
    """(stream, key, spec) of every key a network may read: not ignored, not ``log_*``."""
    return [(s, k, spec) for s, k, spec in obs_spec.items()
            if k not in ignore and not k.startswith("log_")]


def select_keys(obs_spec: ObsSpec, selection, ignore: tuple, minres: int, what: str) -> KeySet:
    """``selection``: "target" (o⁻), "full" (o⁺) or a tuple of key names."""
    usable = usable_keys(obs_spec, ignore)
    if selection == "target":
        chosen = [item for item in usable if item[0] == "target"]
    elif selection == "full":
        chosen = usable
    elif isinstance(selection, (tuple, list)):
        valid = {k for _, k, _ in usable}
        missing = [k for k in selection if k not in valid]
        if missing:
            raise ValueError(
                f"{what}: observation key(s) {missing} are in neither stream of the ObsSpec "
                f"(or ignored); target keys: {sorted(obs_spec.target)}, privileged keys: "
                f"{sorted(obs_spec.privileged)}")
        chosen = [item for item in usable if item[1] in selection]
    else:
        raise ValueError(f"{what}: key selection must be 'target', 'full' or a tuple of key "
                         f"names, got {selection!r}")
    vectors, images = [], []
    for stream, key, spec in chosen:
        if spec.kind == "image":
            _check_image(key, spec.shape, minres, what)
            images.append((stream, key, spec.shape))
        elif spec.kind == "vector" and len(spec.shape) == 1:
            vectors.append((stream, key, spec.shape))
        else:
            raise ValueError(f"{what}: key {key!r} has kind {spec.kind!r} and shape {spec.shape}; "
                             "only rank-1 vectors and (H, W, C) images can be read")
    resolutions = {shape[:2] for _, _, shape in images}
    if len(resolutions) > 1:
        raise ValueError(f"{what}: all images of one encoder must share one resolution, got "
                         f"{ {k: shape for _, k, shape in images} }")
    if not vectors and not images:
        raise ValueError(f"{what}: selection {selection!r} leaves no observation key")
    return KeySet(tuple(vectors), tuple(images))


def _check_image(key: str, shape: tuple, minres: int, what: str) -> None:
    ok = len(shape) == 3 and shape[0] == shape[1] and shape[0] >= 2 * minres
    ok = ok and math.log2(shape[0]).is_integer() if ok else False
    if not ok:
        raise ValueError(f"{what}: image key {key!r} has shape {shape}; images must be "
                         f"(H, H, C) with H a power of two >= {2 * minres} (e.g. 32 or 64)")


def embed_size(keys: KeySet, mlp_units: int, cnn_depth: int, minres: int) -> int:
    size = mlp_units if keys.vectors else 0
    if keys.images:
        stages = nets.conv_stages(keys.images[0][2][0], minres)
        size += minres * minres * cnn_depth * 2 ** (stages - 1)
    return size


# --------------------------------------------------------------------------------------------
# The world model
# --------------------------------------------------------------------------------------------


class WorldModel:
    """Encoder + RSSM + decoder + reward and continue heads (+ the embed head when
    ``embed_target_size`` is given). Static: holds only modules and sizes, never params."""

    def __init__(self, config: AgentConfig, action_size: int, enc_keys: KeySet,
                 dec_keys: KeySet, embed_target_size: int | None = None):
        dtype = compute_dtype(config.precision)
        enc, dec, r = config.encoder, config.decoder, config.rssm
        self.config = config
        self.enc_keys, self.dec_keys = enc_keys, dec_keys
        self.action_size = action_size
        self.embed_size = embed_size(enc_keys, enc.mlp_units, enc.cnn_depth, enc.minres)
        self.feat_size = r.deter + r.stoch * r.classes
        self.encoder = nets.Encoder(enc_keys.vectors, enc_keys.images, enc.mlp_layers,
                                    enc.mlp_units, enc.cnn_depth, enc.minres, enc.symlog_inputs,
                                    dtype, remat=config.cnn_remat)
        self.rssm = rssm_lib.RSSM(r.deter, r.units, r.stoch, r.classes, r.unimix, r.action_clip,
                                  dtype)
        self.decoder = nets.Decoder(dec_keys.vectors, dec_keys.images, dec.mlp_layers,
                                    dec.mlp_units, dec.cnn_depth, dec.minres, dtype,
                                    remat=config.cnn_remat)
        rh, ch = config.reward_head, config.cont_head
        self.bins = dists.symlog_bins(rh.bins)
        self.reward_head = nets.Head("symlog_disc", rh.bins, rh.layers, rh.units, rh.norm,
                                     rh.outscale, dtype=dtype)
        self.cont_head = nets.Head("binary", 1, ch.layers, ch.units, ch.norm, ch.outscale,
                                   dtype=dtype)
        self.embed_head = None
        if embed_target_size is not None:
            eh = config.embed_head
            self.embed_head = nets.Head("mse", embed_target_size, eh.layers, eh.units, eh.norm,
                                        eh.outscale, dtype=dtype)

    def init(self, key) -> dict:
        keys = jax.random.split(key, 6)
        obs = {s: {} for s in STREAMS}
        for stream, name, shape in self.enc_keys.all:
            dtype = jnp.uint8 if len(shape) == 3 else f32
            obs[stream][name] = jnp.zeros((1,) + shape, dtype)
        feat = jnp.zeros((1, self.feat_size), f32)
        params = {
            "encoder": self.encoder.init(keys[0], obs)["params"],
            "rssm": rssm_lib.init_params(self.rssm, keys[1], self.action_size, self.embed_size),
            "decoder": self.decoder.init(keys[2], feat)["params"],
            "reward": self.reward_head.init(keys[3], feat)["params"],
            "cont": self.cont_head.init(keys[4], feat)["params"],
        }
        if self.embed_head is not None:
            params["embed"] = self.embed_head.init(keys[5], feat)["params"]
        return params

    # ---- pieces ------------------------------------------------------------------------------

    def encode(self, params, obs, priv_keep=None):
        return self.encoder.apply({"params": params["encoder"]}, obs, priv_keep)

    def cell(self, params):
        return self.rssm, params["rssm"]

    def initial_state(self, params, batch_shape: tuple) -> dict:
        return rssm_lib.initial_state(self.rssm, params["rssm"], batch_shape)

    def reward_logits(self, params, feat):
        return self.reward_head.apply({"params": params["reward"]}, feat)["logits"]

    def reward(self, params, feat):
        return dists.disc_mean(self.reward_logits(params, feat), self.bins)

    def cont_logit(self, params, feat):
        return self.cont_head.apply({"params": params["cont"]}, feat)["logit"]

    def predict_embed(self, params, feat):
        """Mean of the embed head: ê⁻ (docs/algorithm.md §2.5)."""
        return self.embed_head.apply({"params": params["embed"]}, feat)["pred"]

    # ---- losses ------------------------------------------------------------------------------

    def loss_scales(self) -> dict:
        s = self.config.loss_scales
        scales = {"dyn": s.dyn, "rep": s.rep, "reward": s.reward, "cont": s.cont}
        for _, key, shape in self.dec_keys.all:
            scales[f"dec_{key}"] = s.image if len(shape) == 3 else s.vector
        return scales

    def losses(self, params, data: dict, post: dict, prior_logit, dec_keep=None) -> dict:
        """Per-step (B, T) losses: KLs, reconstruction per decoded key, reward, continue.

        ``dec_keep`` (B,) masks the reconstruction of privileged keys per sequence (guided obs).
        Every head here trains the encoder and RSSM (grad_heads: decoder, reward, cont).
        """
        cfg = self.config
        feat = rssm_lib.feat(post)
        losses = {"dyn": dists.dyn_loss(post["logit"], prior_logit, cfg.dyn_free),
                  "rep": dists.rep_loss(post["logit"], prior_logit, cfg.rep_free)}
        preds = self.decoder.apply({"params": params["decoder"]}, feat)
        for stream, key, shape in self.dec_keys.all:
            target = data["obs"][stream][key]
            if len(shape) == 3:
                loss = dists.mse_loss(preds[stream][key], target.astype(f32) / 255.0, 3)
            else:
                loss = dists.symlog_mse_loss(preds[stream][key], target)
            if dec_keep is not None and stream == "privileged":
                loss = loss * dec_keep[:, None]
            losses[f"dec_{key}"] = loss
        losses["reward"] = -dists.disc_log_prob(self.reward_logits(params, feat), self.bins,
                                                data["reward"])
        losses["cont"] = -dists.binary_log_prob(self.cont_logit(params, feat), data["cont"])
        return losses

    def embed_loss(self, params, full_post: dict, target_embed) -> jax.Array:
        """Embed head MSE to sg(e⁻) from sg(scaffolded posterior): trains only the head."""
        pred = self.predict_embed(params, sg(rssm_lib.feat(full_post)))
        return dists.mse_loss(pred, sg(target_embed), 1)
