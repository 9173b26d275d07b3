"""Network building blocks (flax.linen, DreamerV3 v1.5 semantics, docs/algorithm.md §2.1-§2.4).

Parameters are always float32; matmuls and convolutions run in the module's ``dtype`` (bfloat16
by default); LayerNorm statistics and every head output are float32. Heads return raw outputs;
:mod:`scaffolder_jax.dists` interprets them.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from scaffolder_jax import dists

f32 = jnp.float32
DType = Any


# --------------------------------------------------------------------------------------------
# Initialisers (fan_avg; conv fans include the kernel area)
# --------------------------------------------------------------------------------------------


def _fans(shape: Sequence[int]) -> tuple[int, int]:
    if len(shape) == 0:
        return 1, 1
    if len(shape) == 1:
        return shape[0], shape[0]
    space = int(np.prod(shape[:-2]))
    return shape[-2] * space, shape[-1] * space


def fan_avg_init(dist: str = "normal", scale: float = 1.0):
    """``normal``: truncated normal on ±2σ with σ = sqrt(scale / fan_avg) / 0.8796;
    ``uniform``: U(±sqrt(3·scale / fan_avg)); scale 0: zeros."""
    if dist not in ("normal", "uniform"):
        raise ValueError(f"unknown initialiser {dist!r}; valid: normal, uniform")

    def init(key, shape, dtype=f32):
        if scale == 0.0:
            return jnp.zeros(shape, dtype)
        fan_in, fan_out = _fans(shape)
        avg = (fan_in + fan_out) / 2.0
        if dist == "uniform":
            limit = math.sqrt(3.0 * scale / avg)
            return jax.random.uniform(key, shape, dtype, -limit, limit)
        std = math.sqrt(scale / avg) / 0.87962566103423978
        return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)

    return init


def activation(name: str):
    if name == "none":
        return lambda x: x
    if name == "silu":
        return jax.nn.silu
    raise ValueError(f"unknown activation {name!r}; valid: none, silu")


def layer_norm(x, dtype: DType, name: str | None = None):
    """LayerNorm over the last axis in float32 (epsilon 1e-3), cast back to ``dtype``."""
    norm = nn.LayerNorm(epsilon=1e-3, dtype=f32, param_dtype=f32, name=name)
    return norm(x.astype(f32)).astype(dtype)


# --------------------------------------------------------------------------------------------
# Dense and MLP
# --------------------------------------------------------------------------------------------


# Collections through which rssm.observe takes a scan's weight gradients out of its loop: a
# Dense records its matmul input in MATMUL_INPUTS and adds a zero probe from MATMUL_PROBES to
# its matmul output (so the probe's gradient is that output's cotangent). Both are no-ops
# unless the caller passes those collections to ``apply``.
MATMUL_INPUTS = "matmul_inputs"
MATMUL_PROBES = "matmul_probes"


class Dense(nn.Module):
    """x·W (+ b), then optional LayerNorm, then activation. Bias only without the norm."""

    units: int
    norm: bool = False
    act: str = "none"
    winit: str = "normal"
    outscale: float = 1.0
    dtype: DType = f32

    @nn.compact
    def __call__(self, x, extra=None):
        """``extra``: float32 (..., units), the matmul's share from input rows this call does
        not see (computed elsewhere), added before the norm."""
        kernel = self.param("kernel", fan_avg_init(self.winit, self.outscale),
                            (x.shape[-1], self.units), f32)
        x = x.astype(self.dtype)
        if self.is_mutable_collection(MATMUL_INPUTS) and not self.is_initializing():
            self.put_variable(MATMUL_INPUTS, "x", x)
        if extra is None:
            y = jnp.dot(x, kernel.astype(self.dtype))
        else:
            y = (jnp.dot(x, kernel.astype(self.dtype), preferred_element_type=f32)
                 + extra).astype(self.dtype)
        if self.has_variable(MATMUL_PROBES, "y"):
            y = y + self.get_variable(MATMUL_PROBES, "y")
        x = y
        if self.norm:
            x = layer_norm(x, self.dtype, name="norm")
        else:
            x = x + self.param("bias", nn.initializers.zeros, (self.units,), f32).astype(self.dtype)
        return activation(self.act)(x)


class MLP(nn.Module):
    """``layers`` hidden Dense(``units``) layers with (optional) LayerNorm and silu."""

    layers: int
    units: int
    norm: bool = True
    dtype: DType = f32

    @nn.compact
    def __call__(self, x):
        x = x.astype(self.dtype)
        for i in range(self.layers):
            x = Dense(self.units, norm=self.norm, act="silu", dtype=self.dtype, name=f"h{i}")(x)
        return x


def out_layer(x, size: int, outscale: float, name: str):
    """Distribution output layer: uniform init with a bias (the v1.5 quirk), float32 out."""
    return Dense(size, winit="uniform", outscale=outscale, dtype=x.dtype, name=name)(x).astype(f32)


class Head(nn.Module):
    """An MLP with a distribution output. ``kind``:

    - ``symlog_disc``: 255 logits; ``binary``: one logit; ``mse``: a ``size`` prediction
    - ``normal``: (tanh mean, bounded std) from two output layers; ``onehot``: unimixed logits
    Returns a dict of float32 arrays.
    """

    kind: str
    size: int
    layers: int
    units: int
    norm: bool = True
    outscale: float = 1.0
    minstd: float = 0.1
    maxstd: float = 1.0
    unimix: float = 0.01
    dtype: DType = f32

    @nn.compact
    def __call__(self, x):
        x = MLP(self.layers, self.units, self.norm, self.dtype, name="mlp")(x)
        if self.kind in ("symlog_disc", "onehot"):
            logits = out_layer(x, self.size, self.outscale, "out")
            if self.kind == "onehot":
                logits = dists.unimix_logits(logits, self.unimix)
            return {"logits": logits}
        if self.kind == "binary":
            return {"logit": out_layer(x, 1, self.outscale, "out")[..., 0]}
        if self.kind == "mse":
            return {"pred": out_layer(x, self.size, self.outscale, "out")}
        if self.kind == "normal":
            mean = out_layer(x, self.size, self.outscale, "mean")
            std = out_layer(x, self.size, self.outscale, "std")
            mean, std = dists.bounded_normal(mean, std, self.minstd, self.maxstd)
            return {"mean": mean, "std": std}
        raise ValueError(f"unknown head kind {self.kind!r}; valid: symlog_disc, onehot, "
                         "binary, mse, normal")


# --------------------------------------------------------------------------------------------
# Image encoder / decoder
# --------------------------------------------------------------------------------------------


def conv_stages(resolution: int, minres: int) -> int:
    return int(round(math.log2(resolution) - math.log2(minres)))


def _flat_batch(x, event_dims: int):
    lead = x.shape[:x.ndim - event_dims]
    return x.reshape((-1,) + x.shape[x.ndim - event_dims:]), lead


class ConvEncoder(nn.Module):
    """Stride-2 kernel-4 convs (no bias) → channel LayerNorm → silu, depth doubling per stage,
    down to a ``minres`` map, flattened. Input: normalised images (..., H, W, C)."""

    depth: int
    minres: int = 4
    dtype: DType = f32

    @nn.compact
    def __call__(self, x):
        x, lead = _flat_batch(x.astype(self.dtype), 3)
        depth = self.depth
        for i in range(conv_stages(x.shape[-2], self.minres)):
            x = nn.Conv(depth, (4, 4), (2, 2), padding="SAME", use_bias=False, dtype=self.dtype,
                        param_dtype=f32, kernel_init=fan_avg_init("normal"), name=f"conv{i}")(x)
            x = jax.nn.silu(layer_norm(x, self.dtype, name=f"norm{i}"))
            depth *= 2
        return x.reshape(lead + (-1,))


class ConvDecoder(nn.Module):
    """Dense (uniform, bias) to a minres map, then transposed convs that halve the depth with
    channel LayerNorm + silu; the last outputs ``channels`` with a bias and no norm; + 0.5."""

    resolution: int
    channels: int
    depth: int
    minres: int = 4
    dtype: DType = f32

    @nn.compact
    def __call__(self, feat):
        feat, lead = _flat_batch(feat.astype(self.dtype), 1)
        stages = conv_stages(self.resolution, self.minres)
        depth = self.depth * 2 ** (stages - 1)
        x = Dense(self.minres * self.minres * depth, winit="uniform", dtype=self.dtype,
                  name="in")(feat)
        x = x.reshape((-1, self.minres, self.minres, depth))
        for i in range(stages):
            last = i == stages - 1
            depth = self.channels if last else depth // 2
            x = nn.ConvTranspose(depth, (4, 4), (2, 2), padding="SAME", use_bias=last,
                                 dtype=self.dtype, param_dtype=f32,
                                 kernel_init=fan_avg_init("uniform" if last else "normal"),
                                 name=f"deconv{i}")(x)
            if not last:
                x = jax.nn.silu(layer_norm(x, self.dtype, name=f"norm{i}"))
        x = x.astype(f32) + 0.5
        return x.reshape(lead + x.shape[1:])


def conv_module(module: type, remat: bool) -> type:
    """``module`` (a CNN), or with ``remat`` the same module recomputed in the backward pass
    from its input instead of keeping its activations: on a batch of 16 x 64 frames those are
    gigabytes per layer (config.AgentConfig.cnn_remat). The parameters are the same."""
    return nn.remat(module) if remat else module


# --------------------------------------------------------------------------------------------
# Multi-key encoder / decoder over the nested observation dict
# --------------------------------------------------------------------------------------------

KeyList = tuple  # ((stream, key, shape), ...)


def _get(obs, stream_key):
    stream, key = stream_key[:2]
    return obs[stream][key]


class Encoder(nn.Module):
    """Embedding = concat(CNN features of the stacked images, MLP features of the vectors).

    ``priv_keep`` (batch-shaped, optional) multiplies every privileged key in the normalised
    input space (guided observability: 0 drops the sequence's privileged inputs).
    """

    vector_keys: KeyList
    image_keys: KeyList
    mlp_layers: int
    mlp_units: int
    cnn_depth: int
    minres: int = 4
    symlog_inputs: bool = True
    dtype: DType = f32
    remat: bool = False   # recompute the CNN in the backward pass (conv_module)

    @nn.compact
    def __call__(self, obs, priv_keep=None):
        def keep(x, stream):
            if priv_keep is None or stream != "privileged":
                return x
            return x * priv_keep.reshape(priv_keep.shape + (1,) * (x.ndim - priv_keep.ndim))

        outputs = []
        if self.image_keys:
            images = [keep(_get(obs, k).astype(f32) / 255.0 - 0.5, k[0]) for k in self.image_keys]
            x = jnp.concatenate(images, -1)
            cnn = conv_module(ConvEncoder, self.remat)
            outputs.append(cnn(self.cnn_depth, self.minres, self.dtype, name="cnn")(x))
        if self.vector_keys:
            vectors = []
            for k in self.vector_keys:
                x = _get(obs, k).astype(f32)
                vectors.append(keep(dists.symlog(x) if self.symlog_inputs else x, k[0]))
            x = jnp.concatenate(vectors, -1)
            outputs.append(MLP(self.mlp_layers, self.mlp_units, True, self.dtype, name="mlp")(x))
        return jnp.concatenate([o.astype(self.dtype) for o in outputs], -1)


class Decoder(nn.Module):
    """Predictions for every decoded key: images (mean, + 0.5 offset), vectors in symlog space.

    Returns ``{stream: {key: prediction}}`` in float32.
    """

    vector_keys: KeyList
    image_keys: KeyList
    mlp_layers: int
    mlp_units: int
    cnn_depth: int
    minres: int = 4
    dtype: DType = f32
    remat: bool = False   # recompute the CNN in the backward pass (conv_module)

    @nn.compact
    def __call__(self, feat):
        out = {"target": {}, "privileged": {}}
        if self.image_keys:
            channels = [k[2][-1] for k in self.image_keys]
            cnn = conv_module(ConvDecoder, self.remat)
            x = cnn(self.image_keys[0][2][0], sum(channels), self.cnn_depth, self.minres,
                    self.dtype, name="cnn")(feat)
            splits = np.cumsum(channels)[:-1].tolist()
            for k, image in zip(self.image_keys, jnp.split(x, splits, -1)):
                out[k[0]][k[1]] = image
        if self.vector_keys:
            x = MLP(self.mlp_layers, self.mlp_units, True, self.dtype, name="mlp")(feat)
            for stream, key, shape in self.vector_keys:
                out[stream][key] = out_layer(x, shape[0], 1.0, f"out_{stream}_{key}")
        return out
