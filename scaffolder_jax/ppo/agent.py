"""PPO for the model-free baselines AAC and RMA+ (docs/algorithm.md §6.3): the pure pieces.

GAE, the clipped surrogate and value losses, running mean/std normalisation, the networks and
the agent that acts. The collection and the update as a chunk of the shared training loop are
in ``scaffolder_jax.ppo.programs``.

What each policy reads (observations are structure: ``obs["target"]`` is o⁻,
``obs["privileged"]`` oᵖ; ``sim_state`` lives in the env's info, outside ``obs``):

- AAC: the actor reads the last ``frame_stack`` target observations; the critic reads o⁺, both
  streams of the current step.
- RMA+ teacher (stage 1): actor and critic read the stacked target observations and
  z = μ(sim_state). Student (stage 2, and what is deployed): the same actor, with z regressed
  by φ from the last ``history`` target vectors and actions; μ and the actor are frozen.

The acting carry holds the frame stack, RMA+'s history and the previous action, each reset at
an episode's first step. Vectors are normalised with running statistics (clipped to
± ``obs_clip``); images are scaled to [-0.5, 0.5] and encoded by the ``nets.ConvEncoder``.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_mjx.core import ActionSpec, ObsSpec
from scaffolder_jax.nets import ConvEncoder
from scaffolder_jax.ppo.config import PPOConfig

f32 = jnp.float32
sg = jax.lax.stop_gradient
SIM_STATE = "sim_state"   # the normaliser's name for the simulator state


# --------------------------------------------------------------------------------------------
# Advantages and losses
# --------------------------------------------------------------------------------------------


def gae(reward, value, next_value, terminal, last, discount: float, lam: float):
    """Generalised advantage estimates over a time-major rollout, (T, ...) each.

    ``reward[t]``: the reward for the action at t; ``value[t]``: v(o_t); ``next_value[t]``:
    v(o_{t+1}); ``terminal[t]``: o_{t+1} is terminal (its value is 0, nothing is bootstrapped);
    ``last[t]``: o_{t+1} ends the episode (terminal or truncated: the estimate of t does not reach
    past it; a truncated o_{t+1} still bootstraps through ``next_value``). Returns (T, ...)."""
    not_terminal = 1.0 - jnp.asarray(terminal, f32)
    not_last = 1.0 - jnp.asarray(last, f32)
    delta = reward + discount * not_terminal * next_value - value

    def back(following, inputs):
        delta_t, not_last_t = inputs
        advantage = delta_t + discount * lam * not_last_t * following
        return advantage, advantage

    _, advantages = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, not_last),
                                 reverse=True)
    return advantages


def masked_mean(x, mask):
    mask = mask.astype(f32)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def clipped_surrogate(log_ratio, advantage, clip: float, mask):
    """PPO's policy loss: −E[min(ρA, clip(ρ, 1 − ε, 1 + ε)A)], ρ = exp(log_ratio). Where the
    clipped term is the smaller one its gradient is zero: the update stops moving ρ out of
    the trust region."""
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * advantage
    clipped = jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantage
    return -masked_mean(jnp.minimum(unclipped, clipped), mask)


def value_loss(value, old_value, target, clip: float | None, mask):
    """½ E[(v − G)²]; with ``clip`` the larger of that and the loss of v moved at most ``clip``
    from its old estimate (CleanRL's clipped value loss)."""
    loss = jnp.square(value - target)
    if clip is not None:
        moved = old_value + jnp.clip(value - old_value, -clip, clip)
        loss = jnp.maximum(loss, jnp.square(moved - target))
    return 0.5 * masked_mean(loss, mask)


# --------------------------------------------------------------------------------------------
# Running mean and variance of vector observations
# --------------------------------------------------------------------------------------------


def norm_init(size: int) -> dict:
    return {"mean": jnp.zeros((size,), f32), "var": jnp.ones((size,), f32),
            "count": jnp.full((), 1e-4, f32)}


def norm_update(stats: dict, x, mask=None) -> dict:
    """The statistics after also seeing the rows of ``x`` (..., size) where ``mask`` (...) is
    set (parallel form of Welford's update, as gym's RunningMeanStd)."""
    x = x.reshape(-1, x.shape[-1]).astype(f32)
    weight = jnp.ones((x.shape[0],), f32) if mask is None else mask.reshape(-1).astype(f32)
    n = jnp.sum(weight)
    batch_mean = jnp.sum(x * weight[:, None], 0) / jnp.maximum(n, 1.0)
    batch_var = jnp.sum(jnp.square(x - batch_mean) * weight[:, None], 0) / jnp.maximum(n, 1.0)
    total = stats["count"] + n
    delta = batch_mean - stats["mean"]
    mean = stats["mean"] + delta * n / total
    m2 = (stats["var"] * stats["count"] + batch_var * n
          + jnp.square(delta) * stats["count"] * n / total)
    return {"mean": mean, "var": m2 / total, "count": total}


def normalize(stats: dict, x, clip: float):
    return jnp.clip((x - stats["mean"]) / jnp.sqrt(stats["var"] + 1e-8), -clip, clip)


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------


def _orthogonal(scale: float):
    return nn.initializers.orthogonal(scale)


class Torso(nn.Module):
    """Images through one ConvEncoder each, concatenated with the vectors, then ``layers`` x
    tanh Dense(``units``) (orthogonal √2 init, as CleanRL)."""

    layers: int
    units: int
    cnn_depth: int

    @nn.compact
    def __call__(self, vectors: tuple, images: tuple):
        parts = [ConvEncoder(self.cnn_depth, name=f"cnn{i}")(x) for i, x in enumerate(images)]
        x = jnp.concatenate(parts + list(vectors), axis=-1)
        for i in range(self.layers):
            x = jnp.tanh(nn.Dense(self.units, kernel_init=_orthogonal(math.sqrt(2)),
                                  name=f"h{i}")(x))
        return x


class PolicyNet(nn.Module):
    """Action logits (discrete) or the Gaussian's mean with a state-independent log std."""

    size: int
    discrete: bool
    layers: int
    units: int
    cnn_depth: int

    @nn.compact
    def __call__(self, vectors: tuple, images: tuple) -> dict:
        x = Torso(self.layers, self.units, self.cnn_depth, name="torso")(vectors, images)
        out = nn.Dense(self.size, kernel_init=_orthogonal(0.01), name="out")(x)
        if self.discrete:
            return {"logits": out}
        return {"mean": out, "log_std": self.param("log_std", nn.initializers.zeros,
                                                   (self.size,), f32)}


class ValueNet(nn.Module):
    layers: int
    units: int
    cnn_depth: int

    @nn.compact
    def __call__(self, vectors: tuple, images: tuple):
        x = Torso(self.layers, self.units, self.cnn_depth, name="torso")(vectors, images)
        return nn.Dense(1, kernel_init=_orthogonal(1.0), name="out")(x)[..., 0]


class Extrinsics(nn.Module):
    """μ: the simulator state to a bounded latent (tanh)."""

    latent: int
    units: int

    @nn.compact
    def __call__(self, sim_state):
        x = sim_state
        for i, units in enumerate((self.units, max(self.units // 2, 1))):
            x = jax.nn.elu(nn.Dense(units, name=f"h{i}")(x))
        return jnp.tanh(nn.Dense(self.latent, name="out")(x))


def time_windows(x, kernel: int, stride: int):
    """(B, T, C) -> (B, ceil(T / stride), kernel·C): the zero-padded ("SAME") windows a 1-D
    convolution reads, so that a Dense over them is that convolution. Strided slices and a
    matmul stay fast when the seeds are vmapped, where a convolution with per-seed kernels
    becomes a grouped convolution, and a gather's gradient a scatter, both slow on CPU (RMA+'s
    student ran 100x slower with two seeds than with one)."""
    steps = x.shape[1]
    out = -(-steps // stride)
    pad_total = max((out - 1) * stride + kernel - steps, 0)
    padded = jnp.pad(x, ((0, 0), (pad_total // 2, pad_total - pad_total // 2), (0, 0)))
    span = (out - 1) * stride + 1
    windows = jnp.stack([padded[:, j:j + span:stride] for j in range(kernel)], axis=2)
    return windows.reshape(windows.shape[:2] + (-1,))                 # (B, out, kernel·C)


class Adaptation(nn.Module):
    """φ: a history (..., H, d) to the latent: a per-step MLP, three 1-D temporal convolutions
    over the steps (kernels 9, 5, 5; the first with stride 2), flattened, then tanh."""

    latent: int
    channels: int = 32

    @nn.compact
    def __call__(self, history):
        lead = history.shape[:-2]
        x = history.reshape((-1,) + history.shape[-2:])
        for i in range(2):
            x = jax.nn.elu(nn.Dense(self.channels, name=f"step{i}")(x))
        for i, (kernel, stride) in enumerate(((9, 2), (5, 1), (5, 1))):
            x = jax.nn.elu(nn.Dense(self.channels, name=f"conv{i}")(time_windows(x, kernel,
                                                                                 stride)))
        x = x.reshape(x.shape[0], -1)
        return jnp.tanh(nn.Dense(self.latent, name="out")(x)).reshape(lead + (self.latent,))


# --------------------------------------------------------------------------------------------
# Action distributions (CleanRL: raw Gaussian samples, the env clips; one-hot categoricals)
# --------------------------------------------------------------------------------------------


def log_prob(out: dict, action):
    if "logits" in out:
        return jnp.sum(action * jax.nn.log_softmax(out["logits"]), -1)
    std = jnp.exp(out["log_std"])
    z = (action - out["mean"]) / std
    return jnp.sum(-0.5 * jnp.square(z) - out["log_std"] - 0.5 * math.log(2 * math.pi), -1)


def entropy(out: dict):
    if "logits" in out:
        logp = jax.nn.log_softmax(out["logits"])
        return -jnp.sum(jnp.exp(logp) * logp, -1)
    per_dim = out["log_std"] + 0.5 * (1.0 + math.log(2 * math.pi))
    return jnp.broadcast_to(jnp.sum(per_dim, -1), out["mean"].shape[:-1])


def sample(out: dict, key):
    if "logits" in out:
        index = jax.random.categorical(key, out["logits"])
        return jax.nn.one_hot(index, out["logits"].shape[-1], dtype=f32)
    noise = jax.random.normal(key, out["mean"].shape, f32)
    return out["mean"] + jnp.exp(out["log_std"]) * noise


def mode(out: dict):
    if "logits" in out:
        return jax.nn.one_hot(jnp.argmax(out["logits"], -1), out["logits"].shape[-1], dtype=f32)
    return out["mean"]


# --------------------------------------------------------------------------------------------
# The acting carry
# --------------------------------------------------------------------------------------------


def push_frame(stack, frame, is_first):
    """The stack (B, S, ...) with ``frame`` (B, ...) appended and the oldest dropped; at an
    episode's first step every slot holds the first frame."""
    shifted = jnp.concatenate([stack[:, 1:], frame[:, None].astype(stack.dtype)], axis=1)
    fresh = jnp.broadcast_to(frame[:, None].astype(stack.dtype), stack.shape)
    first = is_first.reshape((-1,) + (1,) * (stack.ndim - 1))
    return jnp.where(first, fresh, shifted)


def push_history(history, entry, is_first):
    """The history (B, H, d) with ``entry`` (B, d) appended; it starts as zeros each episode."""
    history = jnp.where(is_first[:, None, None], 0.0, history)
    return jnp.concatenate([history[:, 1:], entry[:, None]], axis=1)


@struct.dataclass
class TrainState:
    params: dict          # actor, critic, [extrinsics, adapt]
    opt: dict             # optax states: ppo, [adapt]
    norm: dict            # running statistics per vector key (and sim_state)
    stage: jax.Array      # int32: 0 PPO (AAC, the RMA+ teacher), 1 the RMA+ student
    updates: jax.Array    # int32: applied updates
    skipped: jax.Array    # int32: updates discarded because something was non-finite


def make_ppo_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Global-norm clipping and Adam's scaling; the (annealed) step size is applied outside."""
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm),
                       optax.scale_by_adam(eps=config.adam_eps))


def make_adapt_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    return optax.adam(config.adapt_lr)


class PPOAgent:
    """The acting and loss side of AAC or RMA+ for one task's observation and action specs."""

    has_explore_policy = False   # one deployed policy is evaluated
    guided = False

    def __init__(self, config: PPOConfig, obs_spec: ObsSpec, action_spec: ActionSpec,
                 sim_size: int):
        self.config, self.obs_spec, self.action_spec = config, obs_spec, action_spec
        self.sim_size = sim_size
        self.rma = config.method == "rma_plus"
        self.keys = {stream: {kind: sorted(k for k, s in obs_spec.stream(stream).items()
                                           if s.kind == kind) for kind in ("vector", "image")}
                     for stream in ("target", "privileged")}
        self.history_size = sum(obs_spec.target[k].shape[0]
                                for k in self.keys["target"]["vector"]) + action_spec.size
        c = config
        self.actor = PolicyNet(action_spec.size, action_spec.discrete, c.layers, c.units,
                               c.cnn_depth)
        self.critic = ValueNet(c.layers, c.units, c.cnn_depth)
        self.extrinsics = Extrinsics(c.latent, c.units)
        self.adapt = Adaptation(c.latent)

    # ---- inputs -------------------------------------------------------------------------

    def _vector(self, norm, stream: str, key: str, x):
        return normalize(norm[f"{stream}/{key}"], x, self.config.obs_clip)

    def actor_inputs(self, norm, frames: dict, latent=None):
        """The stacked target observations (and RMA+'s latent) as (vectors, images)."""
        vectors = [self._vector(norm, "target", k, frames[k]).reshape(frames[k].shape[0], -1)
                   for k in self.keys["target"]["vector"]]
        images = [_stack_channels(frames[k]) for k in self.keys["target"]["image"]]
        if latent is not None:
            vectors.append(latent)
        return tuple(vectors), tuple(images)

    def full_inputs(self, norm, obs: dict):
        """o⁺ of the current step, both streams, as (vectors, images)."""
        vectors, images = [], []
        for stream in ("target", "privileged"):
            vectors += [self._vector(norm, stream, k, obs[stream][k])
                        for k in self.keys[stream]["vector"]]
            images += [obs[stream][k].astype(f32) / 255.0 - 0.5
                       for k in self.keys[stream]["image"]]
        return tuple(vectors), tuple(images)

    def teacher_latent(self, params, norm, sim_state):
        return self.extrinsics.apply(params["extrinsics"],
                                     normalize(norm[SIM_STATE], sim_state, self.config.obs_clip))

    def student_latent(self, params, norm, history):
        return self.adapt.apply(params["adapt"], self.normalize_history(norm, history))

    def normalize_history(self, norm, history):
        """Each step's target vectors normalised like the actor's; the actions stay as taken."""
        parts, start = [], 0
        for k in self.keys["target"]["vector"]:
            size = self.obs_spec.target[k].shape[0]
            parts.append(self._vector(norm, "target", k, history[..., start:start + size]))
            start += size
        return jnp.concatenate(parts + [history[..., start:]], axis=-1)

    def policy(self, params, norm, frames, latent=None) -> dict:
        return self.actor.apply(params["actor"], *self.actor_inputs(norm, frames, latent))

    def value(self, params, norm, frames, obs, latent=None):
        """AAC's critic reads o⁺; RMA+'s teacher critic the actor's inputs."""
        inputs = (self.actor_inputs(norm, frames, latent) if self.rma
                  else self.full_inputs(norm, obs))
        return self.critic.apply(params["critic"], *inputs)

    # ---- state --------------------------------------------------------------------------

    def norm_keys(self) -> dict:
        sizes = {f"{stream}/{k}": self.obs_spec.stream(stream)[k].shape[0]
                 for stream in ("target", "privileged") for k in self.keys[stream]["vector"]}
        if self.rma:
            sizes[SIM_STATE] = self.sim_size
        return sizes

    def init(self, key) -> TrainState:
        keys = jax.random.split(key, 4)
        norm = {name: norm_init(size) for name, size in self.norm_keys().items()}
        carry = self.initial_carry(1)
        latent = jnp.zeros((1, self.config.latent), f32) if self.rma else None
        obs = self.obs_spec.zeros((1,))
        params = {"actor": self.actor.init(keys[0], *self.actor_inputs(norm, carry["frames"],
                                                                       latent))}
        critic_inputs = (self.actor_inputs(norm, carry["frames"], latent) if self.rma
                         else self.full_inputs(norm, obs))
        params["critic"] = self.critic.init(keys[1], *critic_inputs)
        opt = {}
        if self.rma:
            params["extrinsics"] = self.extrinsics.init(keys[2], jnp.zeros((1, self.sim_size)))
            params["adapt"] = self.adapt.init(keys[3], carry["history"])
            opt["adapt"] = make_adapt_optimizer(self.config).init(params["adapt"])
        opt["ppo"] = make_ppo_optimizer(self.config).init(self.ppo_params(params))
        zero = jnp.zeros((), jnp.int32)
        return TrainState(params=params, opt=opt, norm=norm, stage=zero, updates=zero,
                          skipped=zero)

    def ppo_params(self, params) -> dict:
        """What PPO trains: actor, critic and (RMA+) μ; the student's φ trains apart."""
        return {k: v for k, v in params.items() if k != "adapt"}

    def initial_carry(self, batch_size: int) -> dict:
        stack = self.config.frame_stack
        carry = {"frames": {k: jnp.zeros((batch_size, stack) + s.shape, s.dtype)
                            for k, s in self.obs_spec.target.items()},
                 "action": jnp.zeros((batch_size, self.action_spec.size), f32)}
        if self.rma:
            carry["history"] = jnp.zeros((batch_size, self.config.history, self.history_size),
                                         f32)
        return carry

    def observe(self, carry: dict, obs: dict, is_first) -> dict:
        """The carry after seeing ``obs`` (the previous action is already in it)."""
        is_first = jnp.asarray(is_first, bool)
        carry = dict(carry)
        carry["frames"] = {k: push_frame(carry["frames"][k], obs["target"][k], is_first)
                           for k in carry["frames"]}
        if self.rma:
            previous = jnp.where(is_first[:, None], 0.0, carry["action"])
            entry = jnp.concatenate([obs["target"][k] for k in self.keys["target"]["vector"]]
                                    + [previous], axis=-1)
            carry["history"] = push_history(carry["history"], entry, is_first)
        return carry

    def act(self, train_state: TrainState, carry: dict, obs: dict, is_first, key, policy,
            env_step=0):
        """The deployed policy (AAC's actor; RMA+'s actor on the regressed latent), which reads
        the target stream only: ``policy="eval"`` takes the mode, anything else samples."""
        del env_step
        params, norm = train_state.params, train_state.norm
        carry = self.observe(carry, obs, is_first)
        latent = self.student_latent(params, norm, carry["history"]) if self.rma else None
        out = self.policy(params, norm, carry["frames"], latent)
        if isinstance(policy, str) and policy == "eval":
            action = mode(out)
        else:
            action = sample(out, key)
        carry["action"] = sg(action).astype(f32)
        return carry, carry["action"]


def _stack_channels(frames):
    """(B, S, H, W, C) uint8 frames as one (B, H, W, S·C) image in [-0.5, 0.5]."""
    x = jnp.moveaxis(frames, 1, -2)
    x = x.reshape(x.shape[:-2] + (-1,))
    return x.astype(f32) / 255.0 - 0.5
