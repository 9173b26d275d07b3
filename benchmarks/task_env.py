"""Env steps per second of the MJX tasks, under random actions.

    python -m benchmarks.task_env --out DIR [--tasks blind_pick,visual_cube,...]
        [--envs 256,1024] [--variants cameras,physics] [--steps 50] [--repeats 2]

Tasks: the arm tasks (blind_pick, wrist_pick_place, occluded_pick_place), the visual hand tasks
(visual_cube, visual_pen: 20 physics steps, the 64x64 hand camera in the target stream),
blind_locomotion (5 physics steps, the 64x64 tracking camera), and the two tasks without
cameras, noisy_monkey (8 physics steps, the PD controller on each) and blind_deaf_piano (10
physics steps, fingertip-key contacts). ``blind_cube`` has its own script,
``benchmarks.hand_env``, which also measures its touch variants.

For every (task, env count, variant) it builds the task through the training wrappers (episode
statistics, delayed auto-reset, vmap), jits one ``lax.scan`` of STEPS env steps with uniform
random actions drawn inside the scan, runs it once to compile and warm up, then times REPEATS
further runs (``block_until_ready``) and reports the fastest. One env step is 20 physics steps for
the arm and hand tasks (25 Hz control), 5 for blind_locomotion (20 Hz), plus, in the ``cameras``
variant, every camera of the task (three 32x32 images for blind_pick, three 64x64 for the
pick-and-place tasks, one 64x64 for the others; auto-resets render their first frame too).
The ``physics`` variant is the same env with ``render_cameras=False`` (zero images), which
splits the step time into physics and rendering; the tasks without cameras have only the
``physics`` variant. Each result is one JSON line (``"bench":
"task_env"``), printed and appended to ``DIR/<date>-<card>.jsonl`` (benchmarks.common) as soon
as it is measured.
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

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints warp import notes to stdout
    from mujoco import mjx  # noqa: F401  (imported here so its notes go to stderr)

    from envs_mjx import make
    from envs_mjx.core import wrap_for_training
    from envs_mjx.tasks import (blind_deaf_piano, blind_locomotion, gripper, noisy_monkey,
                                shadow_hand)

# task -> physics steps per env step
PHYSICS_STEPS = {"blind_pick": gripper.SUBSTEPS, "wrist_pick_place": gripper.SUBSTEPS,
                 "occluded_pick_place": gripper.SUBSTEPS, "visual_cube": shadow_hand.SUBSTEPS,
                 "visual_pen": shadow_hand.SUBSTEPS, "blind_locomotion": blind_locomotion.SUBSTEPS,
                 "noisy_monkey": noisy_monkey.SUBSTEPS,
                 "blind_deaf_piano": blind_deaf_piano.SUBSTEPS}
TASKS = tuple(PHYSICS_STEPS)
WITHOUT_CAMERAS = ("noisy_monkey", "blind_deaf_piano")   # no render_cameras switch to flip
VARIANTS = ("cameras", "physics")


def measure(task: str, variant: str, num_envs: int, steps: int, repeats: int,
            spread: bool = False) -> dict:
    start = time.perf_counter()
    overrides = {} if task in WITHOUT_CAMERAS else {"render_cameras": variant == "cameras"}
    env = wrap_for_training(make(task, **overrides), num_envs=num_envs)
    build_s = time.perf_counter() - start
    return {**common.time_random_rollout(env, steps, repeats, spread), "env_build_s": build_s}


def _emit(path: pathlib.Path, record: dict) -> None:
    print(json.dumps(record), flush=True)
    common.append_record(record, path)


def _parse_list(text: str, valid: tuple[str, ...], flag: str, parser) -> list[str]:
    items = [item for item in text.split(",") if item]
    bad = [item for item in items if item not in valid]
    if bad or not items:
        parser.error(f"{flag} takes a comma-separated subset of {valid}, got {text!r}")
    return items


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=pathlib.Path)
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--envs", default="1024")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=2)
    common.add_reset_arguments(parser)
    args = parser.parse_args(argv)
    common.apply_reset_choice(args)
    tasks = _parse_list(args.tasks, TASKS, "--tasks", parser)
    variants = _parse_list(args.variants, VARIANTS, "--variants", parser)
    try:
        env_counts = [int(n) for n in args.envs.split(",")]
    except ValueError:
        parser.error(f"--envs takes comma-separated positive ints, got {args.envs!r}")
    if args.steps < 1 or args.repeats < 1 or min(env_counts) < 1:
        parser.error("--steps, --repeats and every --envs value must be positive")
    path = common.results_path(args.out)
    base = {"date": common.utc_date(), "card": common.card_name(), "bench": "task_env",
            "device_kind": jax.devices()[0].device_kind,
            "command": common.command_line(argv, "benchmarks.task_env"),
            "git_sha": common.git_sha()}
    for task in tasks:
        for num_envs in env_counts:
            # A task without cameras has one variant: its physics.
            for variant in (["physics"] if task in WITHOUT_CAMERAS else variants):
                result = measure(task, variant, num_envs, args.steps, args.repeats, args.spread)
                _emit(path, {**base, "env": task, "num_envs": num_envs,
                             "cameras": variant == "cameras", "reset": args.reset, **result,
                             "scan_steps": args.steps,
                             "physics_steps_per_env_step": PHYSICS_STEPS[task]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
