"""Typed, frozen configuration of the DreamerV3 family: the agent config and method presets.

Every number here is explained in docs/algorithm.md (its section numbers are in the comments).
The config is a tree of frozen dataclasses so that dotted overrides (``rssm.deter=64``,
``actor_opt.lr=1e-4``) can be applied generically with :func:`apply_overrides`.

A method preset is data (:class:`MethodConfig`): a handful of switches (docs/algorithm.md §6.1) that
the agent reads. Nothing subclasses anything per method.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from scaffolder_jax.overrides import replace_dotted
from scaffolder_jax.sizes import SIZES
from scaffolder_jax.checks import (
    AT_LEAST_1,
    FRACTION,
    NON_NEGATIVE,
    OPEN_FRACTION,
    POSITIVE,
    check_ranges,
)

# --------------------------------------------------------------------------------------------
# Leaves of the config tree
# --------------------------------------------------------------------------------------------


AUTO_UNROLL = 0   # an unroll factor chosen by the backend: see resolve_unroll
GPU_UNROLL = 16   # steps per loop iteration on a GPU (benchmarks/results/LEARNED.md)


def validate_unroll(name: str, value) -> None:
    """A ``lax.scan`` unroll factor: a plain integer >= 1 (1 = one step per loop iteration), or
    0 (:data:`AUTO_UNROLL`) for the backend's choice (:func:`resolve_unroll`).

    Unrolling changes no result (up to float rounding), only how the sequential scans compile: on
    a GPU every loop iteration costs loop and launch overhead on top of its small kernels, and
    unrolling k steps per iteration cuts the iteration count by k (a remainder is handled) at the
    price of k copies of the loop body to compile.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"invalid config: {name} must be an integer >= 1 (1 = no unrolling) or "
                         f"0 (the backend's choice), got {value!r}")


def resolve_unroll(value: int, backend: str | None = None) -> int:
    """The unroll factor a scan uses: ``value``, or for 0 :data:`GPU_UNROLL` on a GPU (where
    the sequential scans are bound by per-iteration overhead) and 1 elsewhere (a CPU gains
    little and would compile k copies of every loop body)."""
    if value != AUTO_UNROLL:
        return value
    import jax

    return GPU_UNROLL if (backend or jax.default_backend()) == "gpu" else 1


@dataclasses.dataclass(frozen=True)
class RSSMConfig:
    deter: int = 4096
    units: int = 1024
    stoch: int = 32
    classes: int = 32
    unimix: float = 0.01
    action_clip: float = 1.0
    # Unroll factor of the observe scan over the batch length T (the world-model loss); the
    # imagination scans over H use AgentConfig.imag_unroll. See validate_unroll (0: the
    # backend's choice, resolve_unroll).
    unroll: int = AUTO_UNROLL
    # Take the observe scan's weight gradients out of its backward loop: one matmul per kernel
    # over all T·B rows after the loop instead of T accumulations of every weight inside it
    # (rssm._hoisted_posterior_scan). Same gradients up to float rounding. On CPU it cut the
    # small observe's forward+backward by 0-15% in float32 and 15-35% in bfloat16
    # (benchmarks/results/README.md); False is plain autodiff.
    hoist_weight_grads: bool = True

    def __post_init__(self):  # every construction, dataclasses.replace and override included
        validate_unroll("rssm.unroll", self.unroll)
        check_ranges(self, {"deter": AT_LEAST_1, "units": AT_LEAST_1, "stoch": AT_LEAST_1,
                            "classes": AT_LEAST_1, "unimix": OPEN_FRACTION,
                            "action_clip": POSITIVE})
        if not isinstance(self.hoist_weight_grads, bool):
            raise ValueError(f"invalid config: rssm.hoist_weight_grads must be true or false, "
                             f"got {self.hoist_weight_grads!r}")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    mlp_layers: int = 5
    mlp_units: int = 1024
    cnn_depth: int = 96
    minres: int = 4
    symlog_inputs: bool = True

    def __post_init__(self):
        check_ranges(self, {"mlp_layers": NON_NEGATIVE, "mlp_units": AT_LEAST_1,
                            "cnn_depth": AT_LEAST_1, "minres": AT_LEAST_1})


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    mlp_layers: int = 5
    mlp_units: int = 1024
    cnn_depth: int = 96
    minres: int = 4

    def __post_init__(self):
        check_ranges(self, {"mlp_layers": NON_NEGATIVE, "mlp_units": AT_LEAST_1,
                            "cnn_depth": AT_LEAST_1, "minres": AT_LEAST_1})


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """An MLP head: ``layers`` x Dense(``units``) then a distribution output layer."""

    layers: int = 5
    units: int = 1024
    norm: bool = True
    outscale: float = 1.0
    bins: int = 255

    def __post_init__(self):
        check_ranges(self, {"layers": NON_NEGATIVE, "units": AT_LEAST_1,
                            "outscale": NON_NEGATIVE, "bins": (lambda v: v >= 2, ">= 2")})


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    layers: int = 5
    units: int = 1024
    outscale: float = 1.0
    minstd: float = 0.1
    maxstd: float = 1.0
    unimix: float = 0.01
    entropy: float = 3e-4  # actent (docs/algorithm.md §3.1)
    # "auto": backprop for continuous actions, reinforce for discrete ones (docs/algorithm.md §3.4).
    grad: str = "auto"

    def __post_init__(self):
        check_ranges(self, {"layers": NON_NEGATIVE, "units": AT_LEAST_1, "outscale": NON_NEGATIVE,
                            "minstd": POSITIVE, "maxstd": POSITIVE, "unimix": OPEN_FRACTION,
                            "entropy": NON_NEGATIVE})
        if self.maxstd < self.minstd:
            raise ValueError(f"invalid config: maxstd ({self.maxstd}) must be >= minstd "
                             f"({self.minstd})")


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    layers: int = 5
    units: int = 1024
    outscale: float = 0.0
    bins: int = 255
    slowreg: float = 1.0
    slow_fraction: float = 0.02
    slow_update_every: int = 1

    def __post_init__(self):
        check_ranges(self, {"layers": NON_NEGATIVE, "units": AT_LEAST_1, "outscale": NON_NEGATIVE,
                            "bins": (lambda v: v >= 2, ">= 2"), "slowreg": NON_NEGATIVE,
                            "slow_fraction": (lambda v: 0 < v <= 1, "in (0, 1]"),
                            "slow_update_every": AT_LEAST_1})


@dataclasses.dataclass(frozen=True)
class OptConfig:
    lr: float = 1e-4
    eps: float = 1e-8
    clip: float = 1000.0

    def __post_init__(self):
        check_ranges(self, {"lr": POSITIVE, "eps": POSITIVE, "clip": POSITIVE})


@dataclasses.dataclass(frozen=True)
class LossScales:
    dyn: float = 0.5
    rep: float = 0.1
    image: float = 1.0
    vector: float = 1.0
    reward: float = 1.0
    cont: float = 1.0
    embed: float = 1.0
    actor: float = 1.0
    critic: float = 1.0

    def __post_init__(self):
        check_ranges(self, {f.name: NON_NEGATIVE for f in dataclasses.fields(self)})


@dataclasses.dataclass(frozen=True)
class RetNormConfig:
    decay: float = 0.99
    max: float = 1.0
    perclo: float = 5.0
    perchi: float = 95.0

    def __post_init__(self):
        check_ranges(self, {"decay": OPEN_FRACTION, "max": POSITIVE,
                            "perclo": (lambda v: 0 <= v <= 100, "in [0, 100]"),
                            "perchi": (lambda v: 0 <= v <= 100, "in [0, 100]")})
        if self.perclo >= self.perchi:
            raise ValueError(f"invalid config: perclo ({self.perclo}) must be below perchi "
                             f"({self.perchi})")


# --------------------------------------------------------------------------------------------
# Method switches (docs/algorithm.md §6.1)
# --------------------------------------------------------------------------------------------

# The scaffolded side (o⁺, s⁺; "full" in the paper's code) is named by this prefix everywhere:
# state parts, networks (full_wm, full_actor, full_critic), metrics and checkpoints, so stored
# runs and their config.yaml stay readable.
SCAFFOLDED = "full_"
STATE_INPUTS = ("deter", "stoch", "full_deter", "full_stoch")


@dataclasses.dataclass(frozen=True)
class MethodConfig:
    """The switches of docs/algorithm.md §6.1. Key selections are ``"target"`` (o⁻), ``"full"``
    (o⁺), or an explicit tuple of observation key names."""

    name: str = "scaffolder"
    arch: str = "dual"                      # dual: two WMs, four behaviour nets; single: one each
    enc_keys: Any = "target"                # what the target (or only) WM encodes
    full_enc_keys: Any = "full"             # what the scaffolded WM encodes (dual only)
    dec_keys: Any = "full"                  # what D⁻ reconstructs
    full_dec_keys: Any = "full"             # what D⁺ reconstructs (dual only)
    pred_embed: bool = True                 # the embed head ("transdecoder") exists
    train_policy_in_full_wm: bool = True    # π⁻ by NLI (else imagined in the target WM)
    critic_inputs: tuple = STATE_INPUTS     # inputs of the π⁻ critic v
    full_policy_rollout_every: int = 1      # 0: π⁺ neither collects nor trains
    model_opt_shared: bool = True           # one optimiser and one clip for both WMs
    bc_weight: float = 0.0                  # DreamerV3+BC term weight β
    guided_keep_until: float | None = None  # fraction of the budget; None = off
    eval_obs: str = "target"                # "target" or "full": what the evaluated policy sees


def _preset(**changes) -> MethodConfig:
    return dataclasses.replace(MethodConfig(), **changes)


_SINGLE = dict(arch="single", pred_embed=False, train_policy_in_full_wm=False,
               critic_inputs=("deter", "stoch"), full_policy_rollout_every=0)

METHOD_PRESETS: dict[str, MethodConfig] = {
    "scaffolder": _preset(name="scaffolder"),
    "dreamerv3": _preset(name="dreamerv3", enc_keys="target", dec_keys="target", **_SINGLE),
    "dreamerv3_privileged": _preset(name="dreamerv3_privileged", enc_keys="full",
                                    dec_keys="full", eval_obs="full", **_SINGLE),
    "informed_dreamer": _preset(name="informed_dreamer", enc_keys="target", dec_keys="full",
                                **_SINGLE),
    "dreamerv3_bc": _preset(name="dreamerv3_bc", pred_embed=False, train_policy_in_full_wm=False,
                            critic_inputs=("deter", "stoch"), dec_keys="target",
                            model_opt_shared=False, bc_weight=0.01),
    "guided_obs": _preset(name="guided_obs", enc_keys="full", dec_keys="full",
                          guided_keep_until=0.5, **_SINGLE),
    "no_scaff_wm": _preset(name="no_scaff_wm", train_policy_in_full_wm=False,
                           critic_inputs=("deter", "stoch")),
    "no_scaff_critic": _preset(name="no_scaff_critic", critic_inputs=("deter", "stoch")),
    "no_scaff_explore": _preset(name="no_scaff_explore", full_policy_rollout_every=0),
    "no_scaff_repr": _preset(name="no_scaff_repr", dec_keys="target"),
}
METHODS = tuple(METHOD_PRESETS)


def validate_method(method: MethodConfig) -> None:
    """Reject inconsistent switch combinations (docs/algorithm.md §4.4, §6.1)."""
    def fail(msg):
        raise ValueError(f"invalid method config {method.name!r}: {msg}")

    if method.arch not in ("dual", "single"):
        fail(f"arch must be 'dual' or 'single', got {method.arch!r}")
    if method.eval_obs not in ("target", "full"):
        fail(f"eval_obs must be 'target' or 'full', got {method.eval_obs!r}")
    unknown = [name for name in method.critic_inputs if name not in STATE_INPUTS]
    if unknown or not method.critic_inputs:
        fail(f"critic_inputs {method.critic_inputs} must be a non-empty subset of {STATE_INPUTS}")
    uses_full_state = any(name.startswith(SCAFFOLDED) for name in method.critic_inputs)
    if method.arch == "single":
        if method.pred_embed or method.train_policy_in_full_wm or uses_full_state:
            fail("a single-WM method has no scaffolded WM: pred_embed, train_policy_in_full_wm "
                 "and full_* critic inputs need arch='dual'")
        if method.full_policy_rollout_every or method.bc_weight:
            fail("a single-WM method has no exploration policy (full_policy_rollout_every, "
                 "bc_weight need arch='dual')")
    else:
        if method.enc_keys != "target":
            fail("with arch='dual' the target WM must encode o⁻ (enc_keys='target')")
        if method.train_policy_in_full_wm and not method.pred_embed:
            fail("train_policy_in_full_wm=True (NLI) needs the embed head (pred_embed=True)")
        if not method.train_policy_in_full_wm and uses_full_state:
            fail("train_policy_in_full_wm=False imagines only s⁻, so critic_inputs must be "
                 "('deter', 'stoch')")
        if method.guided_keep_until is not None:
            fail("guided observability is a single-WM method (arch='single')")
        if method.bc_weight and not method.full_policy_rollout_every:
            fail("bc_weight > 0 needs the teacher π⁺ (full_policy_rollout_every=1)")
    if method.bc_weight < 0:
        fail(f"bc_weight must be >= 0, got {method.bc_weight}")
    if method.guided_keep_until is not None:
        if not method.guided_keep_until > 0:
            fail(f"guided_keep_until must be > 0 or None, got {method.guided_keep_until}")
        if method.enc_keys != "full":
            fail("guided observability drops privileged inputs, so enc_keys must be 'full'")
    if method.eval_obs == "full" and method.enc_keys != "full":
        fail("eval_obs='full' needs an encoder that reads o⁺ (enc_keys='full')")


# --------------------------------------------------------------------------------------------
# The agent config
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    method: MethodConfig = MethodConfig()
    size: str = "xlarge"
    rssm: RSSMConfig = RSSMConfig()
    encoder: EncoderConfig = EncoderConfig()
    decoder: DecoderConfig = DecoderConfig()
    reward_head: HeadConfig = HeadConfig(outscale=0.0)
    cont_head: HeadConfig = HeadConfig(outscale=1.0)
    embed_head: HeadConfig = HeadConfig(layers=3, norm=False)
    actor: ActorConfig = ActorConfig()
    critic: CriticConfig = CriticConfig()
    model_opt: OptConfig = OptConfig(lr=1e-4, eps=1e-8, clip=1000.0)
    actor_opt: OptConfig = OptConfig(lr=3e-5, eps=1e-5, clip=100.0)
    critic_opt: OptConfig = OptConfig(lr=3e-5, eps=1e-5, clip=100.0)
    loss_scales: LossScales = LossScales()
    dyn_free: float = 1.0
    rep_free: float = 1.0
    retnorm: RetNormConfig = RetNormConfig()
    horizon: int = 333
    return_lambda: float = 0.95
    imag_horizon: int = 15
    # Unroll factor of the rollout scans over the imagination horizon H: the plain rollout
    # (rssm.imagine) and NLI (imagine.imagine_nested). See validate_unroll. (The lambda returns
    # are always unrolled whole: behavior.actor_loss says why.)
    imag_unroll: int = AUTO_UNROLL
    # π⁻'s NLI and π⁺'s rollout in one scan where both roll the scaffolded WM (scaffolder and
    # the dual presets without BC): each step's scaffolded prior then runs once on both
    # batches stacked (imagine.imagine_nested_and_full). Same values up to float rounding;
    # False runs the two actor steps one after the other.
    imag_fused: bool = True
    # Recompute each imagination step in the backward pass from its inputs, keeping only its
    # matmul outputs (rssm.remat_step): the scans' residuals otherwise hold every
    # intermediate of every step and rollout row, most of a large visual update's memory.
    # Same values; more work in the backward pass.
    imag_remat: bool = False
    # The same for the world models' image encoders and decoders (nets.conv_module): their
    # activations on the batch's 1,024 frames are most of the rest of that memory.
    cnn_remat: bool = False
    batch_size: int = 16
    batch_length: int = 64
    budget: int = 1_000_000        # env steps; only the guided_obs schedule reads it
    precision: str = "bfloat16"    # "bfloat16" compute with float32 params, or "float32"
    # Observation keys no encoder or decoder ever reads (RMA+'s simulator state, docs/tasks.md §1);
    # keys starting with "log_" are always ignored as well.
    ignore_keys: tuple = ("sim_state",)
    # Analysis only (the TD(λ) study, dreamer/td_lambda.py): also train a critic on s⁻
    # alone in the target WM (``probe_critic``), the way DreamerV3 would, so that its λ-return
    # can be compared with NLI's; agent.make_agent then builds td_lambda.ProbedAgent. Nothing
    # else reads it: every other parameter trains exactly as without it. Needs a dual preset
    # whose π⁻ trains by NLI (validate_td_probe).
    td_probe: bool = False

    def __post_init__(self):  # every construction, dataclasses.replace and override included
        validate_unroll("imag_unroll", self.imag_unroll)
        for name in ("imag_remat", "cnn_remat"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"invalid agent config: {name} must be true or false, got "
                                 f"{getattr(self, name)!r}")
        check_ranges(self, {"dyn_free": NON_NEGATIVE, "rep_free": NON_NEGATIVE,
                            "horizon": AT_LEAST_1, "return_lambda": FRACTION,
                            "imag_horizon": AT_LEAST_1, "batch_size": AT_LEAST_1,
                            "batch_length": (lambda v: v >= 2, "an integer >= 2"),
                            "budget": AT_LEAST_1})
        if self.precision not in ("bfloat16", "float32"):
            raise ValueError(f"invalid config: precision must be 'bfloat16' or 'float32', got "
                             f"{self.precision!r}")

    @property
    def discount(self) -> float:
        return 1.0 - 1.0 / self.horizon


def validate_td_probe(config: AgentConfig) -> None:
    """``td_probe`` compares NLI's λ-return with a target-WM one, so it needs NLI: a dual preset
    with ``train_policy_in_full_wm``. Elsewhere π⁻'s own critic already is a target-WM critic."""
    method = config.method
    if config.td_probe and not (method.arch == "dual" and method.train_policy_in_full_wm):
        raise ValueError(
            f"invalid agent config: td_probe needs a method whose π⁻ trains by Nested Latent "
            f"Imagination (arch='dual', train_policy_in_full_wm=True, e.g. scaffolder); "
            f"{method.name!r} has arch={method.arch!r}, train_policy_in_full_wm="
            f"{method.train_policy_in_full_wm}, so its critic already is a target-WM critic")


def apply_size(config: AgentConfig, size: str) -> AgentConfig:
    """Override deter, every cnn_depth, and the units/layers of every head
    (docs/algorithm.md §10)."""
    if size not in SIZES:
        raise ValueError(f"unknown model size {size!r}; valid sizes: {', '.join(SIZES)}")
    s = SIZES[size]
    heads = dict(layers=s.head_layers, units=s.head_units)
    rep = dataclasses.replace
    enc_units = min(config.encoder.mlp_units, s.enc_mlp_units)  # keeps noisy_monkey's 256
    return rep(
        config, size=size,
        rssm=rep(config.rssm, deter=s.deter, units=s.rssm_units, stoch=s.stoch,
                 classes=s.classes),
        encoder=rep(config.encoder, cnn_depth=s.cnn_depth, mlp_layers=s.enc_mlp_layers,
                    mlp_units=enc_units),
        decoder=rep(config.decoder, cnn_depth=s.cnn_depth, mlp_layers=s.enc_mlp_layers,
                    mlp_units=s.enc_mlp_units),
        reward_head=rep(config.reward_head, **heads), cont_head=rep(config.cont_head, **heads),
        embed_head=rep(config.embed_head, **heads), actor=rep(config.actor, **heads),
        critic=rep(config.critic, **heads))


def make_agent_config(method: str, size: str | None = None, **fields) -> AgentConfig:
    """The AgentConfig of ``method`` at model ``size``.

    ``fields`` replace AgentConfig fields first (a task's horizon, batch shape or budget;
    ``encoder_mlp_units``: the encoder MLP's width), the size second (docs/algorithm.md §10:
    the size wins).
    """
    if method not in METHOD_PRESETS:
        raise ValueError(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    if size is None:
        raise ValueError("make_agent_config needs a size when no task is given; valid sizes: "
                         f"{', '.join(SIZES)}")
    config = AgentConfig(method=METHOD_PRESETS[method])
    encoder_units = fields.pop("encoder_mlp_units", None)
    config = dataclasses.replace(config, **fields)
    if encoder_units is not None:
        config = dataclasses.replace(
            config, encoder=dataclasses.replace(config.encoder, mlp_units=encoder_units))
    config = apply_size(config, size)
    validate_method(config.method)
    return config


def apply_overrides(config, overrides: dict[str, Any]):
    """Replace dotted fields with typed values: ``{"rssm.deter": 64, "method.bc_weight":
    0.1}`` (``scaffolder_jax.overrides``, the parser the command line uses too), then check the
    method's switches together."""
    for dotted, value in overrides.items():
        config = replace_dotted(config, dotted, value)
    if isinstance(config, AgentConfig):
        validate_method(config.method)
        validate_td_probe(config)
    return config
