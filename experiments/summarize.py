"""Compare finished (or stopped) runs: evaluation scores per step and training speed.

    python -m experiments.summarize LOGDIR [LOGDIR ...] [--policy=target]

Each LOGDIR is one ``experiments.run`` output folder. Its label is the method named in its
``config.yaml`` (the folder's name where that is missing). Printed as markdown:

- scores: one row per evaluation step, one column per run: the mean over seeds of each seed's
  mean episode score, the standard deviation over seeds and the number of seeds, for
  ``--policy`` (``target``, what the method deploys; ``explore``, its privileged policy where
  it has one). Only steps every seed of a run has reached are shown for that run.
- speed: the env steps and updates reached, and the median over training chunks of env
  steps/s and updates/s per seed (``perf/*`` in ``metrics.jsonl``; the chunks run all seeds at
  once, so the aggregate is that times the seed count).
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import statistics
import sys

import yaml


def read_jsonl(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_label(logdir: pathlib.Path) -> str:
    config_path = logdir / "config.yaml"
    if config_path.exists():
        method = (yaml.safe_load(config_path.read_text()) or {}).get("method")
        if method:
            return str(method)
    return logdir.name


def scores_by_step(records: list[dict], policy: str) -> dict[int, dict[int, float]]:
    """step -> seed -> that seed's mean episode score, for one policy (a repeated evaluation of
    a step, after a resume, keeps the last one)."""
    table: dict[int, dict[int, float]] = collections.defaultdict(dict)
    for record in records:
        if record["policy"] == policy:
            table[int(record["step"])][int(record["seed"])] = float(record["score"])
    return dict(table)


def score_summary(per_seed: dict[int, float]) -> tuple[float, float, int]:
    """(mean, standard deviation over seeds, number of seeds); the deviation of one seed is 0."""
    values = list(per_seed.values())
    spread = statistics.pstdev(values) if len(values) > 1 else 0.0
    return statistics.fmean(values), spread, len(values)


def speed_summary(metrics: list[dict]) -> dict:
    """Reached counters (of the first seed) and median per-seed rates over training chunks."""
    first_seed = [r for r in metrics if r["seed"] == metrics[0]["seed"]] if metrics else []
    if not first_seed:
        return {"env_steps": 0, "updates": 0, "env_steps_per_s": None, "updates_per_s": None}
    last = first_seed[-1]
    return {"env_steps": int(last.get("counters/env_steps", last["step"])),
            "updates": int(last.get("counters/updates", 0)),
            "env_steps_per_s": statistics.median(r["perf/env_steps_per_s"] for r in first_seed),
            "updates_per_s": statistics.median(r["perf/updates_per_s"] for r in first_seed)}


def seeds_of(scores: dict[int, dict[int, float]]) -> set[int]:
    return {seed for per_seed in scores.values() for seed in per_seed}


def scores_table(runs: dict[str, dict[int, dict[int, float]]]) -> str:
    labels = list(runs)
    complete = {label: {step: per_seed for step, per_seed in scores.items()
                        if set(per_seed) == seeds_of(scores)}
                for label, scores in runs.items()}
    steps = sorted({step for scores in complete.values() for step in scores})
    lines = ["| env step | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(labels)]
    for step in steps:
        cells = []
        for label in labels:
            if step in complete[label]:
                mean, spread, count = score_summary(complete[label][step])
                cells.append(f"{mean:.3f} ± {spread:.3f} (n={count})")
            else:
                cells.append("-")
        lines.append(f"| {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def speed_table(speeds: dict[str, dict]) -> str:
    lines = ["| run | env steps | updates | env steps/s per seed | updates/s per seed |",
             "|---|---|---|---|---|"]
    for label, speed in speeds.items():
        rates = [f"{speed[k]:.1f}" if speed[k] is not None else "-"
                 for k in ("env_steps_per_s", "updates_per_s")]
        lines.append(f"| {label} | {speed['env_steps']:,} | {speed['updates']:,} | "
                     f"{rates[0]} | {rates[1]} |")
    return "\n".join(lines)


def summarize(logdirs: list[pathlib.Path], policy: str = "target") -> str:
    scores, speeds = {}, {}
    for logdir in logdirs:
        if not logdir.is_dir():
            raise FileNotFoundError(f"no run folder at {logdir}")
        label = run_label(logdir)
        if label in scores:
            label = f"{label} ({logdir.name})"
        scores[label] = scores_by_step(read_jsonl(logdir / "scores.jsonl"), policy)
        speeds[label] = speed_summary(read_jsonl(logdir / "metrics.jsonl"))
    return (f"scores ({policy} policy: mean ± std over seeds)\n\n{scores_table(scores)}\n\n"
            f"speed\n\n{speed_table(speeds)}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.summarize",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("logdirs", nargs="+", type=pathlib.Path)
    parser.add_argument("--policy", default="target", choices=("target", "explore"))
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        print(summarize(args.logdirs, args.policy))
    except FileNotFoundError as error:
        parser.exit(2, f"error: {error}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
