"""Env steps per second of the MJX Shadow Hand (``blind_cube``) under random actions.

    python -m benchmarks.hand_env --out DIR [--envs 256,1024,4096] [--touch 92,20,none]
        [--steps 50] [--repeats 2]

For every (touch variant, env count) it builds ``blind_cube`` through the training wrappers
(episode statistics, delayed auto-reset, vmap), jits one ``lax.scan`` of STEPS env steps with
uniform random actions drawn inside the scan, runs it once to compile and warm up, then times
REPEATS further runs (``block_until_ready``) and reports the fastest. One env step is 20 physics
steps (25 Hz control). Each result is one JSON line (``"bench": "hand_env"``), printed and
appended to ``DIR/<date>-<card>.jsonl`` (benchmarks.common) as soon as it is measured.

Touch variants: ``92`` (the default, native TOUCH sensors), ``20`` (coarse regions) and
``none``: the 92-sensor env with its touch evaluation skipped (readings forced to zero), the
baseline for tasks.md §5.4's rule "switch to 20 regions if the 92 sensors add more than 25% to
the step time". After all measurements a ``touch_overhead`` line per env count gives
steps_per_s(none) / steps_per_s(variant) - 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pathlib
import sys
import time

import jax

from benchmarks import common
import jax.numpy as jnp

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints warp import notes to stdout
    from envs_mjx.core import wrap_for_training
    from envs_mjx.tasks.blind_cube import BlindCube

TOUCH_VARIANTS = ("92", "20", "none")


def _make_env(touch: str) -> BlindCube:
    env = BlindCube(BlindCube.Config(touch_regions=20 if touch == "20" else 92))
    if touch == "none":  # same model and physics, touch evaluation skipped
        width = env.obs_spec.privileged["touch"].shape[0]
        env.touch = lambda data: jnp.zeros((width,), jnp.float32)
    return env


def measure(touch: str, num_envs: int, steps: int, repeats: int,
            spread: bool = False) -> dict:
    start = time.perf_counter()
    env = wrap_for_training(_make_env(touch), num_envs=num_envs)
    build_s = time.perf_counter() - start
    return {**common.time_random_rollout(env, steps, repeats, spread), "env_build_s": build_s}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=pathlib.Path)
    parser.add_argument("--envs", default="256,1024,4096")
    parser.add_argument("--touch", default=",".join(TOUCH_VARIANTS))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=2)
    common.add_reset_arguments(parser)
    args = parser.parse_args(argv)
    common.apply_reset_choice(args)
    env_counts = [int(n) for n in args.envs.split(",")]
    touches = args.touch.split(",")
    bad = [t for t in touches if t not in TOUCH_VARIANTS]
    if bad or args.steps < 1 or args.repeats < 1 or min(env_counts) < 1:
        parser.error(f"--touch takes a subset of {TOUCH_VARIANTS} (got {bad}); --steps, "
                     f"--repeats and --envs must be positive")
    path = common.results_path(args.out)
    base = {"date": common.utc_date(), "card": common.card_name(), "bench": "hand_env",
            "device_kind": jax.devices()[0].device_kind, "env": "blind_cube",
            "command": common.command_line(argv, "benchmarks.hand_env"),
            "git_sha": common.git_sha()}
    speeds = {}
    for num_envs in env_counts:
        for touch in touches:
            result = measure(touch, num_envs, args.steps, args.repeats, args.spread)
            speeds[touch, num_envs] = result["steps_per_s"]
            _emit(path, {**base, "num_envs": num_envs, "touch": touch, "reset": args.reset,
                         **result, "scan_steps": args.steps, "physics_steps_per_env_step": 20})
        if "none" in touches:
            overhead = {t: speeds["none", num_envs] / speeds[t, num_envs] - 1
                        for t in touches if t != "none"}
            _emit(path, {**base, "num_envs": num_envs, "touch_overhead": overhead,
                         "rule": "use touch_regions=20 if the 92 sensors' overhead exceeds 0.25"})
    return 0


def _emit(path: pathlib.Path, record: dict) -> None:
    print(json.dumps(record), flush=True)
    common.append_record(record, path)


if __name__ == "__main__":
    sys.exit(main())
