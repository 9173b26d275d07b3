"""The TD(λ) accuracy analysis along training: ``python -m experiments.td_lambda --env=blind_nav``.

Trains Scaffolder exactly as ``experiments.run`` does (the same flags, config blocks and dotted
overrides; the method is always scaffolder, with ``agent.td_probe`` on), in the one training loop
(``train``). At every evaluation point (every ``--every`` env steps, the first and the last
included) it collects about ``--transitions`` records of π⁻ in the real env per seed and
compares Scaffolder's λ-return (NLI, v(s⁻, s⁺)) and the target λ-return (target WM, a critic on
s⁻ alone) with the Monte-Carlo return (scaffolder_jax/dreamer/td_lambda.py). Under ``--out`` (default:
the logdir):

- ``td_lambda.jsonl``: one line per analysis point and seed (``step``, ``seed``,
  ``transitions``, ``mae_scaffolded``, ``mae_target``, ``advantage``, ``mc_return``);
- ``td_lambda.png``: the advantage (target MAE − scaffolded MAE) against env steps, median over
  seeds ± standard error, and both MAEs;
- ``td_lambda.md``: per step both MAEs and the advantage, mean ± standard error over seeds, and
  the command.

Rerunning the command with the same logdir resumes training from its newest checkpoint; the
analysis lines above that step are dropped first, since training recomputes them.

    python -m experiments.td_lambda --env=blind_nav [--every=N] [--transitions=1000]
        [--out=DIR] [experiments.run flags and dotted overrides]
"""

from __future__ import annotations

if __name__ == "__main__":  # first, before the imports below: a Ctrl-C in them exits quietly
    from . import quiet_interrupt
    quiet_interrupt.install()

import argparse
import dataclasses
import json
import math
import pathlib
import shlex
import sys

import numpy as np

from scaffolder_jax import overrides

from . import run as run_cli
from . import experiment as experiment_lib
from .summarize import read_jsonl

FILE = "td_lambda.jsonl"
FIELDS = ("transitions", "mae_scaffolded", "mae_target", "advantage", "mc_return")
METHOD = "scaffolder"


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def integer(text: str) -> int:
    """An integer as experiments.run reads one (1000, 1_000, 1e3)."""
    return overrides.parse_typed(text, int)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"python -m {__package__}.td_lambda",
        description="Train Scaffolder and measure, at every evaluation point, how close its "
                    "λ-return and the target λ-return come to π⁻'s Monte-Carlo return.",
        epilog=f"Every other flag is {__package__}.run's (python -m {__package__}.run --help): "
               "--env, --configs, --seeds, --steps, --logdir, dotted overrides, ...")
    parser.add_argument("--every", type=integer,
                        help="env steps between analysis points (default: the task's "
                             "evaluation cadence)")
    parser.add_argument("--transitions", type=integer, default=1000,
                        help="π⁻ records collected per seed and analysis point (default 1000)")
    parser.add_argument("--out", help="folder of td_lambda.{jsonl,png,md} (default: the logdir)")
    parser.add_argument("--method", help=f"always {METHOD} (the analysis needs NLI and π⁺)")
    return parser


def parse_args(argv: list[str]):
    """(experiment, analysis options, the argv given to experiments.run)."""
    parser = build_parser()
    options, rest = parser.parse_known_args(argv)
    if options.method not in (None, METHOD):
        parser.error(f"--method={options.method}: the TD(λ) analysis compares Scaffolder's "
                     f"NLI λ-return with the target one, so the method is always {METHOD}")
    if options.transitions < 1:
        parser.error(f"--transitions must be >= 1, got {options.transitions}")
    if options.every is not None and options.every < 1:
        parser.error(f"--every must be >= 1, got {options.every}")
    if any(item.split("=")[0] == "--eval_every" for item in rest):
        parser.error("give the analysis cadence as --every (it sets the evaluation cadence)")
    run_argv = [*rest, f"--method={METHOD}", "--agent.td_probe=true"]
    if options.every is not None:
        run_argv.append(f"--eval_every={options.every}")
    experiment = experiment_lib.parse_args(run_argv)
    if experiment.agent.method.full_policy_rollout_every == 0:
        parser.error("the analysis starts NLI from the real s⁺, which acting computes only "
                     "where π⁺ exists: keep agent.method.full_policy_rollout_every > 0")
    if not any(item.split("=")[0] == "--logdir" for item in rest):
        # apart from plain scaffolder runs, whose logdir would refuse the td_probe config
        experiment = dataclasses.replace(
            experiment, logdir=f"logs/{experiment.env}/td_lambda-{experiment.size}")
    return experiment, options, run_argv


# --------------------------------------------------------------------------------------------
# Records and summaries
# --------------------------------------------------------------------------------------------


def per_seed_records(step: int, seeds, summary: dict) -> list[dict]:
    """One JSON record per seed from the analysis' per-seed summary arrays."""
    records = []
    for index, seed in enumerate(seeds):
        record = {"step": int(step), "seed": int(seed)}
        for name in FIELDS:
            value = np.asarray(summary[name])[index]
            record[name] = int(value) if name == "transitions" else float(value)
        records.append(record)
    return records


def append_records(path: pathlib.Path, records: list[dict]) -> None:
    with open(path, "a") as f:
        for record in records:
            f.write(json.dumps(record) + "\n")


def by_step(records: list[dict]) -> dict[int, list[dict]]:
    """Records grouped by env step, in step order (the seeds of one analysis point)."""
    groups: dict[int, list[dict]] = {}
    for record in sorted(records, key=lambda r: (r["step"], r["seed"])):
        groups.setdefault(record["step"], []).append(record)
    return groups


def standard_error(values) -> float:
    """The standard error of the mean over seeds; NaN for a single seed (nothing to say)."""
    values = np.asarray(values, np.float64)
    if len(values) < 2:
        return math.nan
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def step_statistics(records: list[dict]) -> list[dict]:
    """Per step: mean, median and standard error over seeds of every field, and the seeds."""
    rows = []
    for step, group in by_step(records).items():
        row = {"step": step, "seeds": len(group)}
        for name in FIELDS:
            values = [r[name] for r in group]
            row[name] = {"mean": float(np.mean(values)), "median": float(np.median(values)),
                         "se": standard_error(values), "sum": float(np.sum(values))}
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


def _band(axis, steps, stats: list[dict], label: str, color: str) -> None:
    """Median line with a ± standard-error band (none for a single seed)."""
    median = np.array([s["median"] for s in stats])
    se = np.nan_to_num(np.array([s["se"] for s in stats]))
    axis.plot(steps, median, marker="o", color=color, label=label)
    axis.fill_between(steps, median - se, median + se, color=color, alpha=0.25, linewidth=0)


def write_plot(path: pathlib.Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [row["step"] for row in rows]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    _band(left, steps, [row["advantage"] for row in rows], "advantage", "tab:green")
    left.axhline(0.0, color="black", linewidth=0.8)
    left.set(xlabel="env steps", ylabel="target MAE − scaffolded MAE",
             title="advantage (> 0: the scaffolded λ-return is closer)")
    _band(right, steps, [row["mae_scaffolded"] for row in rows], "scaffolded (NLI, v(s⁻, s⁺))",
          "tab:blue")
    _band(right, steps, [row["mae_target"] for row in rows], "target (target WM, v(s⁻))",
          "tab:orange")
    right.set(xlabel="env steps", ylabel="MAE against the Monte-Carlo return",
              title="λ-return errors")
    right.legend()
    seeds = max(row["seeds"] for row in rows)
    figure.suptitle(f"{title}: median over {seeds} seed(s) ± standard error")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _mean_se(stats: dict) -> str:
    if math.isnan(stats["se"]):
        return f"{stats['mean']:.4f}"
    return f"{stats['mean']:.4f} ± {stats['se']:.4f}"


def report_markdown(rows: list[dict], title: str, command: str) -> str:
    seeds = max(row["seeds"] for row in rows)
    lines = [f"# TD(λ) accuracy: {title}", "",
             "Mean absolute error of each λ-return estimate of π⁻'s return against the "
             "Monte-Carlo return on real π⁻ states (scaffolder_jax/dreamer/td_lambda.py): scaffolded = "
             "NLI in the scaffolded world model with v(s⁻, s⁺); target = imagination in the "
             "target world model with a critic on s⁻ alone. Advantage = target MAE − "
             "scaffolded MAE (positive: the scaffolded λ-return is closer). Mean ± standard "
             f"error over {seeds} seed(s); transitions: the steps behind the errors, summed "
             "over seeds.", "",
             "| env steps | seeds | scaffolded MAE | target MAE | advantage | mean MC return "
             "| transitions |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        lines.append(f"| {row['step']:,} | {row['seeds']} | {_mean_se(row['mae_scaffolded'])} "
                     f"| {_mean_se(row['mae_target'])} | {_mean_se(row['advantage'])} "
                     f"| {_mean_se(row['mc_return'])} | {int(row['transitions']['sum']):,} |")
    lines += ["", "Made by:", "", "```", command, "```", ""]
    return "\n".join(lines)


def write_outputs(out: pathlib.Path, title: str, command: str) -> None:
    """td_lambda.png and td_lambda.md from every record of td_lambda.jsonl."""
    rows = step_statistics(read_jsonl(out / FILE))
    if not rows:
        return
    write_plot(out / "td_lambda.png", rows, title)
    (out / "td_lambda.md").write_text(report_markdown(rows, title, command))


def drop_recomputed(path: pathlib.Path, resume_step: int | None) -> int:
    """Drop the records training will recompute: those above the checkpoint it resumes from,
    all of them where it starts afresh. Returns how many were dropped."""
    from scaffolder_jax.runtime.logger import truncate_jsonl

    return truncate_jsonl(path, -1 if resume_step is None else resume_step)


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def make_hook(setup, transitions: int, out: pathlib.Path, logger):
    """``train``'s ``after_evaluation``: analyse every seed, append its records."""
    from scaffolder_jax.dreamer import td_lambda
    from scaffolder_jax.runtime import distributed

    analysis = td_lambda.make_analysis(setup.agent, setup.task, transitions)
    seeds = setup.run.seeds
    programs = []

    def after_evaluation(state, step: int) -> None:
        keys = td_lambda.analysis_keys(seeds, step)
        if not programs:
            # Compiled once, for the first state's layout: a jitted call would compile again
            # for the trained states, which the chunk leaves uncommitted to a device where a
            # fresh or restored state is committed.
            programs.append(analysis.lower(state.agent, keys).compile())
        summary = distributed.to_host(programs[0](state.agent, keys)["summary"])
        records = per_seed_records(step, seeds, summary)
        if distributed.is_main_process():
            append_records(out / FILE, records)
        logger.print(f"td(λ) at step {step:,}: " + ", ".join(
            f"seed {r['seed']}: MAE scaffolded {r['mae_scaffolded']:.4f}, target "
            f"{r['mae_target']:.4f}, advantage {r['advantage']:+.4f} ({r['transitions']} "
            f"transitions)" for r in records))

    return after_evaluation


def main(argv: list[str] | None = None) -> int:
    from scaffolder_jax.runtime import distributed

    distributed.initialize()  # several hosts: join them before anything touches a device
    argv = sys.argv[1:] if argv is None else argv
    experiment, options, run_argv = parse_args(argv)
    setup = run_cli.prepare(experiment, run_argv,
                            shlex.join(["python", "-m", f"{__package__}.td_lambda", *argv]))
    if setup is None:
        return 2
    from scaffolder_jax.runtime import tracking
    from scaffolder_jax.runtime.checkpoint import Checkpointer
    from scaffolder_jax.runtime.host_loop import process_logdir, train
    from scaffolder_jax.runtime.logger import Logger

    logdir = pathlib.Path(experiment.logdir)
    out = pathlib.Path(options.out) if options.out else logdir
    checkpointer = Checkpointer(logdir / "checkpoints")
    resume_step = checkpointer.latest_step()
    checkpointer.close()
    logger = Logger(process_logdir(logdir), setup.run.seeds,
                    tracker=tracking.make_tracker(setup.run.wandb, logdir))
    if distributed.is_main_process():
        out.mkdir(parents=True, exist_ok=True)
        dropped = drop_recomputed(out / FILE, resume_step)
        if dropped:
            logger.print(f"td(λ): dropped {dropped} record(s) above step {resume_step or 0:,}, "
                         f"which training recomputes")
    hook = make_hook(setup, options.transitions, out, logger)
    try:
        train(setup, logdir, logger, after_evaluation=hook)
        if distributed.is_main_process():
            command = shlex.join(["python", "-m", f"{__package__}.td_lambda", *argv])
            write_outputs(out, f"{experiment.env}, {experiment.size}", command)
            logger.print(f"td(λ): wrote {out / FILE}, {out / 'td_lambda.png'} and "
                         f"{out / 'td_lambda.md'}")
    finally:
        logger.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
