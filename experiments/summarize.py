"""Compare finished (or stopped) runs: evaluation scores per step and training speed.

    python -m experiments.summarize LOGDIR [LOGDIR ...] [--policy=target]

Each LOGDIR is one ``experiments.run`` output folder, or a folder whose subfolders are (a
folder with neither is an error, exit code 2). A run's label is the method named in its
``config.yaml`` (the folder's name where that is missing). Printed as markdown:

- runs: each run's env, model size, seeds and evaluation episodes per seed;
- scores: one row per evaluation step, one column per run: the mean over seeds of each seed's
  mean episode score, the standard error over seeds (sample standard deviation / sqrt(n)) and
  the number of seeds, for ``--policy`` (``target``, what the method deploys; ``explore``, its
  privileged policy where it has one). Only steps every seed of a run has reached are shown
  for that run.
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

from . import safe_yaml
from scaffolder_jax.runtime.logger import standard_error


def read_jsonl(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def read_config(logdir: pathlib.Path) -> dict:
    return safe_yaml.load_mapping_or_warn(logdir / "config.yaml",
                                          lambda line: print(line, file=sys.stderr))


def run_label(logdir: pathlib.Path) -> str:
    return str(read_config(logdir).get("method") or logdir.name)


def is_run(folder: pathlib.Path) -> bool:
    return any((folder / name).is_file() for name in ("config.yaml", "scores.jsonl"))


def runs_below(folder: pathlib.Path) -> list[pathlib.Path]:
    """The run folders at any depth under ``folder`` (a run's own subfolders are not looked
    into), in path order."""
    found = []
    for child in sorted(p for p in folder.iterdir() if p.is_dir()):
        found += [child] if is_run(child) else runs_below(child)
    return found


def find_runs(folders: list[pathlib.Path]) -> list[pathlib.Path]:
    """Each folder that is a run, or else the runs at any depth below it; FileNotFoundError
    naming a folder that is neither."""
    runs = []
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"no run folder at {folder}")
        found = [folder] if is_run(folder) else runs_below(folder)
        if not found:
            raise FileNotFoundError(f"{folder} holds no run (no config.yaml or scores.jsonl in "
                                    f"it or any folder below it)")
        runs += found
    return runs


def episodes_by_step(records: list[dict], policy: str,
                     default: int | None) -> dict[int, dict[int, int]]:
    """step -> seed -> number of evaluation episodes, the last record of a step winning as in
    ``scores_by_step``; ``default`` (the config's ``run.eval_episodes``) where a record lacks
    ``episode_scores``."""
    table: dict[int, dict[int, int]] = {}
    for record in records:
        if record["policy"] == policy:
            count = len(record["episode_scores"]) if "episode_scores" in record else default
            table.setdefault(int(record["step"]), {})[int(record["seed"])] = count
    return table


def scores_by_step(records: list[dict], policy: str) -> dict[int, dict[int, float]]:
    """step -> seed -> that seed's mean episode score, for one policy (a repeated evaluation of
    a step, after a resume, keeps the last one)."""
    table: dict[int, dict[int, float]] = collections.defaultdict(dict)
    for record in records:
        if record["policy"] == policy:
            table[int(record["step"])][int(record["seed"])] = float(record["score"])
    return dict(table)


def score_summary(per_seed: dict[int, float]) -> tuple[float, float, int]:
    """(mean, standard error over seeds, number of seeds); the error of one seed is 0."""
    values = list(per_seed.values())
    return statistics.fmean(values), standard_error(values), len(values)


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


def describe_run(logdir: pathlib.Path, records: list[dict], policy: str) -> dict:
    """The run's env, size, seeds and evaluation episodes per seed (from its config, and from
    its records where the config does not say)."""
    config = read_config(logdir)
    run = config.get("run") or {}
    counts = {n for per_seed in episodes_by_step(records, policy, run.get("eval_episodes"))
              .values() for n in per_seed.values() if n is not None}
    seeds = run.get("seeds") or sorted({int(r["seed"]) for r in records})
    return {"env": config.get("env", "-"), "size": config.get("size", "-"),
            "seeds": len(seeds), "episodes": "/".join(map(str, sorted(counts))) or "-"}


def runs_table(described: dict[str, dict]) -> str:
    lines = ["| run | env | size | seeds | episodes per evaluation and seed |",
             "|---|---|---|---|---|"]
    for label, run in described.items():
        lines.append(f"| {label} | {run['env']} | {run['size']} | {run['seeds']} | "
                     f"{run['episodes']} |")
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
    scores, speeds, described = {}, {}, {}
    for logdir in find_runs(logdirs):
        label = run_label(logdir)
        if label in scores:  # several runs of one method: the later ones say where they are
            named = f"{label} ({logdir.name})"
            label = named if named not in scores else f"{label} ({logdir})"
        records = read_jsonl(logdir / "scores.jsonl")
        scores[label] = scores_by_step(records, policy)
        speeds[label] = speed_summary(read_jsonl(logdir / "metrics.jsonl"))
        described[label] = describe_run(logdir, records, policy)
    return (f"runs\n\n{runs_table(described)}\n\n"
            f"scores ({policy} policy: mean ± standard error over seeds)\n\n"
            f"{scores_table(scores)}\n\nspeed\n\n{speed_table(speeds)}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.summarize",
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
