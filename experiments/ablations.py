"""Tabulate and plot an ablation study from run folders that several ``experiments.compare``
commands wrote, with the statistics of ``experiments.compare`` (final score at the last
evaluation step every seed reached; median, mean ± SE, percentile-bootstrap 95% intervals,
normalised score against dreamerv3 and dreamerv3_privileged, permutation tests).

    python -m experiments.ablations --env=car_flag --seeds=0,1,2,3 \\
        --out=experiments/results/car_flag/ablations \\
        scaffolder=experiments/results/car_flag/gamma98_8seeds/runs/scaffolder \\
        dreamerv3=... dreamerv3_privileged=... no_scaff_wm=DIR ...

Each positional ``LABEL=LOGDIR`` is one ``experiments.run`` folder, shown as LABEL (so one
method run at several override values can appear once per value). ``--seeds`` keeps only
those seeds of every run, so that runs with more seeds are compared on the same ones. The
labels ``dreamerv3`` and ``dreamerv3_privileged`` are the normalisation's 0 and 1, and
``--reference`` (default ``scaffolder``) is the run every other row is tested against.

Writes to ``--out``: ``summary.json`` (compare's per-method results plus ``p_vs_reference``),
``summary.md`` (one table), ``ablations.png`` (each run's final score: the seeds as dots, the
median with its bootstrap 95% interval) and ``curves.png`` (compare's learning curves).
A LOGDIR without ``scores.jsonl`` yet is listed as missing and skipped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import shlex
import sys

from . import compare


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog=f"python -m {__package__}.ablations",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=LOGDIR")
    parser.add_argument("--env", required=True)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--seeds", default="",
                        help="comma-separated seeds to keep in every run (default: all)")
    parser.add_argument("--reference", default="scaffolder",
                        help="label every other run is tested against")
    args = parser.parse_args(argv)
    for item in args.runs:
        if "=" not in item:
            parser.error(f"{item!r}: expected LABEL=LOGDIR")
    return args


def read_labelled(items: list[str], seeds: tuple[int, ...]) -> tuple[list[compare.Run], list[str]]:
    """The runs, relabelled and cut to ``seeds``; and the labels with no scores yet."""
    runs, missing = [], []
    for item in items:
        label, logdir = item.split("=", 1)
        run = compare.read_run(pathlib.Path(logdir))
        if run is None:
            missing.append(label)
            continue
        if seeds:
            absent = sorted(set(seeds) - set(run.seeds))
            if absent:
                raise SystemExit(f"error: {label} ({logdir}) has no seeds {absent}")
            run = dataclasses.replace(run, seeds=seeds)
        runs.append(dataclasses.replace(run, name=label))
    return runs, missing


def add_reference_tests(results: dict[str, dict], reference: str) -> None:
    base = results.get(reference)
    for name, result in results.items():
        result["p_vs_reference"] = (
            compare.permutation_p_value(list(result["per_seed"].values()),
                                        list(base["per_seed"].values()))
            if base is not None and name != reference else None)


def _ci(interval) -> str:
    return "-" if interval is None else f"[{interval[0]:.3f}, {interval[1]:.3f}]"


def _num(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_markdown(results: dict[str, dict], reference: str) -> list[str]:
    lines = ["| method | seeds | final step | mean ± SE | mean 95% CI | median | median 95% CI "
             "| normalised (median) | normalised (mean) | per seed | p vs dreamerv3 "
             f"| p vs {reference} |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if r["mean"] is None:
            lines.append(f"| {name} | {r['seeds']} | - | - | - | - | - | - | - | - | - | - |")
            continue
        per_seed = ", ".join(f"{v:.2f}" for v in r["per_seed"].values())
        lines.append(
            f"| {name} | {','.join(map(str, r['per_seed']))} | {r['step']:,} | "
            f"{r['mean']:.3f} ± {r['se']:.3f} | {_ci(r['mean_ci'])} | {r['median']:.3f} | "
            f"{_ci(r['median_ci'])} | {_num(r['normalised_median'], 2)} | "
            f"{_num(r['normalised'], 2)} | {per_seed} | {_num(r['p_vs_dreamerv3'])} | "
            f"{_num(r['p_vs_reference'])} |")
    return lines


def summary_markdown(env: str, command: str, results: dict[str, dict], reference: str,
                     missing: list[str]) -> str:
    lines = [f"# {env}: ablations, final target-policy scores", "", "Produced by:", "",
             f"    {command}", "", *table_markdown(results, reference), "",
             f"Scores are the env's {compare.score_name(env)}. Each seed's score is its mean "
             "episode score at the final step, the last evaluation step that every seed of the "
             "run reached; mean, standard error (std with ddof=1 / sqrt(n)) and median are over "
             "seeds, with percentile-bootstrap 95% confidence intervals "
             f"({compare.BOOTSTRAP_RESAMPLES:,} resamples of the seeds). Normalised: (score - "
             f"{compare.LOW}) / ({compare.HIGH} - {compare.LOW}). p: two-sided permutation "
             "test of the difference of mean seed scores.", ""]
    if missing:
        lines += [f"Not run yet (no scores): {', '.join(missing)}.", ""]
    return "\n".join(lines)


def plot_final(runs: list[compare.Run], results: dict[str, dict], env: str,
               path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(max(6, 0.8 * len(runs) + 2), 4.5), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    names = [run.name for run in runs if results[run.name]["median"] is not None]
    for x, name in enumerate(names):
        r = results[name]
        colour = {compare.LOW: "tab:red", compare.HIGH: "tab:green"}.get(name, "tab:blue")
        values = list(r["per_seed"].values())
        axes.scatter([x] * len(values), values, color=colour, alpha=0.45, s=18, zorder=2)
        low, high = r["median_ci"] or (r["median"], r["median"])
        axes.errorbar([x], [r["median"]], yerr=[[r["median"] - low], [high - r["median"]]],
                      fmt="D", color=colour, markersize=7, capsize=5, zorder=3)
    for name, style in ((compare.LOW, "tab:red"), (compare.HIGH, "tab:green")):
        if name in results and results[name]["median"] is not None:
            axes.axhline(results[name]["median"], color=style, linestyle=":", linewidth=1)
    step = max((results[n]["step"] for n in names), default=0)
    labels = [name if results[name]["step"] == step else f"{name}\n(at {results[name]['step']:,})"
              for name in names]
    axes.set_xticks(range(len(names)), labels, rotation=30, ha="right")
    seeds = max((results[n]["seeds"] for n in names), default=0)
    axes.set_title(f"{env}: final target-policy score at {step:,} env steps\n"
                   f"median over {seeds} seeds with bootstrap 95% CI (dots: seeds)")
    axes.set_ylabel(compare.score_name(env))
    axes.grid(alpha=0.3, axis="y")
    figure.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    seeds = tuple(int(s) for s in args.seeds.split(",") if s.strip())
    runs, missing = read_labelled(args.runs, seeds)
    if not runs:
        print("error: none of the runs has scores", file=sys.stderr)
        return 1
    results = compare.summarise(runs)
    add_reference_tests(results, args.reference)
    command = shlex.join(["python", "-m", f"{__package__}.ablations", *argv])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").write_text(json.dumps(
        {"env": args.env, "command": command, "policy": compare.POLICY,
         "reference": args.reference, "missing": missing, "methods": results}, indent=2) + "\n")
    (args.out / "summary.md").write_text(
        summary_markdown(args.env, command, results, args.reference, missing))
    plot_final(runs, results, args.env, args.out / "ablations.png")
    compare.plot_curves(runs, args.env, args.out / "curves.png")
    print("\n".join(table_markdown(results, args.reference)))
    if missing:
        print(f"not run yet: {', '.join(missing)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
