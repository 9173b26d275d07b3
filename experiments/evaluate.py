"""Score a trained run without training: ``python -m experiments.evaluate LOGDIR``.

    python -m experiments.evaluate logs/blind_nav/scaffolder-xsmall [--episodes 64] \
        [--policy target|explore|all] [--video eval.gif] [--json]

The run's experiment is rebuilt from its logdir (``experiments.policy``), the agent's part of
the newest checkpoint is restored alone (replay and env state are never read) and every seed's
policy runs one episode in each of ``--episodes`` envs, as the run's evaluations do: the same
rollout program, and keys derived from the seeds and the checkpoint's env step. With the run's
own episode count the scores are those the run logged at that step, which is printed beside
them. Nothing in the logdir is written; ``--video`` writes seed 0's first target-policy episode
as a GIF where the task renders. Bad input exits with code 2 and one message.
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before the imports below: a Ctrl-C in them exits quietly
    from . import quiet_interrupt
    quiet_interrupt.install()

import argparse
import json
import pathlib
import sys

import imageio.v2 as imageio
import jax
import numpy as np

from .policy import POLICIES, load_run
from .settings import UsageError
from scaffolder_jax.runtime import evaluation


def logged_scores(logdir: pathlib.Path, step: int) -> dict[str, list[float]]:
    """{policy: per-seed mean scores} the run logged at ``step`` (empty where it did not)."""
    path = logdir / "scores.jsonl"
    logged: dict[str, list[float]] = {}
    if not path.is_file():
        return logged
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("step") == step and "score" in record:
            logged.setdefault(record.get("policy", "target"), []).append(record["score"])
    return logged


def evaluate(logdir: str, episodes: int | None = None, video: str | None = None) -> dict:
    """Every policy's per-episode scores per seed at the newest checkpoint:
    {"step", "seeds", "episodes", "results": {policy: {"score"|"return"|"length": (seeds, E)}},
    "video": path or None}."""
    changes = {"video": bool(video)}
    if episodes is not None:
        changes["eval_episodes"] = episodes
    run = load_run(logdir, **changes)
    setup = run.setup
    if video and not setup.task.can_render:
        raise UsageError(f"--video: the {run.experiment.env} task does not render; leave "
                         f"--video out")
    keys = np.asarray(evaluation.eval_keys(setup.run.seeds, run.step))
    results, frames = evaluation.make_evaluate(setup)(run.agent_states, keys,
                                                      np.int32(run.step))
    results = {policy: {k: np.asarray(v) for k, v in values.items()}
               for policy, values in results.items()}
    written = None
    if video and frames is not None:
        states, visible = jax.tree.map(lambda x: np.asarray(x)[0], frames)   # seed 0
        rgb = evaluation.render_frames(evaluation.make_render(setup), states, visible)
        pathlib.Path(video).parent.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(video, list(rgb), duration=1000.0 / setup.run.video_fps, loop=0)
        written = video
    return {"step": run.step, "seeds": list(setup.run.seeds),
            "episodes": setup.run.eval_episodes, "results": results, "video": written,
            "own_episodes": run.trained.run.eval_episodes}


def report(logdir: str, outcome: dict, policies: tuple[str, ...]) -> str:
    """The scores per policy and seed, beside what the run logged at the same step."""
    logged = logged_scores(pathlib.Path(logdir), outcome["step"])
    lines = [f"{logdir}: checkpoint at env step {outcome['step']:,}, {outcome['episodes']} "
             f"episodes per seed"]
    for policy in policies:
        per_seed = outcome["results"][policy]["score"].mean(axis=1)
        seeds = ", ".join(f"seed {s}: {v:.3f}" for s, v in zip(outcome["seeds"], per_seed))
        line = f"{policy} score {per_seed.mean():.3f} ({seeds})"
        if policy in logged and outcome["episodes"] == outcome["own_episodes"]:
            line += f"; the run logged {np.mean(logged[policy]):.3f} at this step"
        lines.append(line)
    if outcome["video"]:
        lines.append(f"video: {outcome['video']}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.evaluate",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("logdir", help="a run's folder (holds config.yaml and checkpoints/)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per seed and policy (default: the run's eval_episodes)")
    parser.add_argument("--policy", default="all", choices=(*POLICIES, "all"),
                        help="which policy to score (default all the method has)")
    parser.add_argument("--video", default=None, metavar="PATH.gif",
                        help="write seed 0's first target-policy episode here")
    parser.add_argument("--json", action="store_true",
                        help="print the result as one JSON object instead of text")
    return parser


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    if not pathlib.Path(args.logdir).is_dir():
        parser.error(f"no folder {args.logdir!r}: give a run's logdir (e.g. "
                     f"logs/<env>/<method>-<size>)")
    try:
        outcome = evaluate(args.logdir, args.episodes, args.video)
    except UsageError as error:
        parser.error(str(error))
    available = tuple(outcome["results"])
    if args.policy != "all" and args.policy not in available:
        parser.error(f"--policy {args.policy}: this run has no {args.policy} policy; valid: "
                     f"{', '.join(available)}, all")
    policies = available if args.policy == "all" else (args.policy,)
    if args.json:
        print(json.dumps({**outcome, "results": {
            p: {k: v.tolist() for k, v in outcome["results"][p].items()} for p in policies}}))
    else:
        print(report(args.logdir, outcome, policies), flush=True)
    return outcome


if __name__ == "__main__":
    main(sys.argv[1:])
