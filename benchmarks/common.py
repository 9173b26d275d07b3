"""Helpers shared by the benchmark scripts: which card ran, where results go, one record a line.

Every benchmark appends its records, one JSON object a line, to
``benchmarks/results/<YYYY-MM-DD>-<card>.jsonl`` (UTC date), so numbers from one day on one card
sit together and numbers from different cards are never mixed up. A record names the exact
command and commit that produced it (``command_line``, ``git_sha``).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import pathlib
import re
import shlex
import subprocess
import sys
import time

import jax

# Card families worth a short name; the first match in device_kind wins.
_KNOWN_CARDS = ("gh200", "h200", "h100", "a100", "a10g", "l40s", "l4", "v100", "t4", "rtx4090")


def card_name() -> str:
    """Short lowercase slug of the first device: "h100", "h200", "cpu", "tpu_v4", ...

    "NVIDIA H100 80GB HBM3" -> "h100". An unknown kind becomes its lowercase words joined by "_".
    """
    device = jax.devices()[0]
    if device.platform == "cpu":
        return "cpu"
    return card_slug(device.device_kind) or device.platform


def card_slug(device_kind: str) -> str:
    """"NVIDIA H100 80GB HBM3" -> "h100"; an unknown kind -> its words joined by "_"."""
    kind = device_kind.lower()
    for card in _KNOWN_CARDS:
        if re.search(rf"\b{card}\b", kind):
            return card
    return "_".join(re.findall(r"[a-z0-9]+", kind.replace("nvidia", "")))


def utc_date() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")


def first_seed_shapes(tree):
    """Shapes of one seed of a tree whose leaves lead with the seed axis (arrays or shapes)."""
    import jax

    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), tree)


def results_path(root="benchmarks/results") -> pathlib.Path:
    """``<root>/<YYYY-MM-DD>-<card>.jsonl`` with today's UTC date and this process's card."""
    return pathlib.Path(root) / f"{utc_date()}-{card_name()}.jsonl"


def git_sha() -> str:
    """Short sha of HEAD of the checkout this file lives in, "unknown" outside a git checkout.

    ``SCAFFOLDER_GIT_SHA`` wins when set: a copy of the tree without ``.git`` (on a remote GPU
    host, say) still names the commit it was made from."""
    if os.environ.get("SCAFFOLDER_GIT_SHA"):
        return os.environ["SCAFFOLDER_GIT_SHA"]
    try:
        result = subprocess.run(["git", "rev-parse", "--short", "HEAD"],
                                cwd=pathlib.Path(__file__).resolve().parent,
                                capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return result.stdout.strip() or "unknown"


def command_line(argv: list[str] | None = None, module: str | None = None) -> str:
    """The command that reproduces this run: "python -m benchmarks.<name> <args>".

    Defaults: the running ``python -m benchmarks.x`` module and ``sys.argv[1:]``; a script's
    ``main(argv)`` called in-process (tests) passes its own ``argv`` and ``module``."""
    if module is None:
        main_spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        if main_spec is not None and main_spec.name.startswith("benchmarks."):
            module = main_spec.name  # run as ``python -m benchmarks.x``
        else:
            stem = pathlib.Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else "unknown"
            module = f"benchmarks.{stem}"
    args = sys.argv[1:] if argv is None else list(argv)
    return shlex.join(["python", "-m", module, *args])


def peak_memory_gb() -> float | None:
    """Peak bytes the first device has held (GB, 1e9 bytes); None where the backend keeps none."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # some backends raise instead of returning None
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 1e9


_CACHE_EVENTS = {"/jax/compilation_cache/compile_requests_use_cache": "compile_cache_requests",
                 "/jax/compilation_cache/cache_hits": "compile_cache_hits"}


@contextlib.contextmanager
def compile_cache_counts():
    """Count, while the block runs, the compiles that consulted JAX's persistent compilation
    cache and those it answered; yields ``{"compile_cache_dir", "compile_cache_requests",
    "compile_cache_hits"}``, filled in as compiles end (any thread). A time to first step
    means something different cold and warm: the record must say which it was."""
    counts = {"compile_cache_dir": jax.config.jax_compilation_cache_dir or None,
              **{name: 0 for name in _CACHE_EVENTS.values()}}

    def listener(event, **_):
        if event in _CACHE_EVENTS:
            counts[_CACHE_EVENTS[event]] += 1   # += on a dict entry is atomic under the GIL

    jax.monitoring.register_event_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_listener(listener)


def append_record(record: dict, path) -> None:
    """Append ``record`` as one JSON line to ``path``, creating its folders."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as file:
        file.write(json.dumps(record, sort_keys=False) + "\n")


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def markdown_table(records: list[dict], columns: list[str]) -> str:
    """A GitHub markdown table of ``columns`` (missing values and None print as "-")."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for record in records:
        lines.append("| " + " | ".join(_cell(record.get(name)) for name in columns) + " |")
    return "\n".join(lines)


def random_rollout_fn(env, steps: int):
    """jit of ``steps`` env steps with uniform random actions drawn inside one ``lax.scan``;
    ``rollout(state, key) -> (state, summed reward, episodes started)``. ``env`` is batched
    (``wrap_for_training``)."""
    import jax.numpy as jnp

    def body(carry, key):
        state, reward_sum, starts = carry
        state = env.step(state, env.action_spec.sample(key, env.batch_shape))
        return (state, reward_sum + state.reward.sum(), starts + state.is_first.sum()), None

    def rollout(state, key):
        (state, reward_sum, starts), _ = jax.lax.scan(
            body, (state, jnp.zeros(()), jnp.zeros((), jnp.int32)), jax.random.split(key, steps))
        return state, reward_sum, starts

    return jax.jit(rollout)


def spread_episodes(env, state):
    """``state`` with each env's episode step counter drawn uniformly from [0, episode_length):
    episodes then end out of step, about num_envs / episode_length per step, as they do after
    a while of training. Straight after a reset every episode ends on the same step, so a short
    timed rollout would see no auto-reset at all."""
    import jax.numpy as jnp

    counters = jax.random.randint(jax.random.key(7), env.batch_shape, 0, env.episode_length)
    return state.replace(info={**state.info, "step": counters.astype(jnp.int32)})


def add_reset_arguments(parser) -> None:
    """The env benchmarks' ``--spread`` and ``--reset`` flags (see ``apply_reset_choice``)."""
    parser.add_argument("--spread", action="store_true",
                        help="start from out-of-step episodes (benchmarks.common.spread_episodes) "
                             "so the timed steps include auto-resets, as in training")
    parser.add_argument("--reset", choices=("rounds", "whole"), default="rounds",
                        help="rounds: the auto-reset resets finished envs only (the default); "
                             "whole: every env whenever one finished, the behaviour before "
                             "2026-12-13, for comparison")


def apply_reset_choice(args) -> None:
    """``--reset whole``: one reset round holding every env, i.e. the whole-batch reset."""
    if args.reset == "whole":
        from envs_mjx import core

        core.reset_round_size = lambda num_envs: num_envs


def time_random_rollout(env, steps: int, repeats: int, spread: bool = False) -> dict:
    """Env steps/s of a batched env under random actions: compile (ahead of time), warm up once, then the fastest of ``repeats`` timed rollouts (each ending in
    ``block_until_ready``). ``spread``: start from out-of-step episodes (``spread_episodes``)."""
    import jax.numpy as jnp

    num_envs = env.batch_shape[0]
    # A jitted reset gives the state the exact dtypes the rollout returns (an eager one can
    # leave weak types), so the timed calls reuse the warm-up's executable.
    state = jax.block_until_ready(jax.jit(env.reset)(jax.random.key(0)))
    if spread:
        state = spread_episodes(env, state)
    start = time.perf_counter()
    rollout = random_rollout_fn(env, steps).lower(state, jax.random.key(1)).compile()
    compile_s = time.perf_counter() - start
    times = []
    start = time.perf_counter()
    state, _, _ = jax.block_until_ready(rollout(state, jax.random.key(1)))  # warm-up
    compile_s += time.perf_counter() - start
    for repeat in range(repeats):
        start = time.perf_counter()
        state, reward_sum, starts = jax.block_until_ready(
            rollout(state, jax.random.key(2 + repeat)))
        times.append(time.perf_counter() - start)
    return {"steps_per_s": num_envs * steps / min(times), "seconds": min(times),
            "compile_and_first_run_s": compile_s,
            "unstable_episodes": int(state.info["unstable_count"].sum()),
            "finite": bool(jnp.isfinite(reward_sum)), "spread_episodes": spread,
            "episodes_started_last_rollout": int(starts)}


def parse_with_dotted(parser, argv):
    """``parser``'s own flags plus pass-through ``--dotted.key=value`` overrides for
    experiments.run; anything else is a usage error (exit 2) naming it."""
    args, extra = parser.parse_known_args(argv)
    bad = [e for e in extra if not e.startswith("--") or "=" not in e]
    if bad:
        parser.error(f"unrecognised arguments {bad}; extra options must be --dotted.key=value")
    return args, extra
