"""What the run command says before and after training: a banner naming what trains where, and
a summary of how it ended (the final evaluation's scores, the wall time, where the logs are).

The lines between the two (compiles, progress with elapsed time and ETA, losses, evaluations,
checkpoints) come from the training loop's logger (``scaffolder_jax/runtime/host_loop.py``).
"""

from __future__ import annotations

import pathlib

import numpy as np

import scaffolder_jax
from scaffolder_jax.runtime.evaluation import evaluation_line
from scaffolder_jax.runtime.logger import clock, read_jsonl


def seeds_text(seeds: tuple[int, ...]) -> str:
    """``0-3`` for a range, ``3, 7`` otherwise."""
    if len(seeds) > 2 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(str(s) for s in seeds)


def devices_text(devices) -> str:
    """``1 x cpu`` or ``8 x NVIDIA H100 80GB HBM3 (gpu)``: the devices this process sees."""
    kinds = sorted({f"{d.device_kind} ({d.platform})" if d.device_kind.lower() != d.platform
                    else d.platform for d in devices})
    return f"{len(devices)} x " + " + ".join(kinds)


def start_banner(env: str, method: str, size: str, logdir, run, num_envs: int,
                 devices) -> list[str]:
    """The lines that open a run: what trains, how much, where it logs, on what."""
    seeds = tuple(run.seeds)
    together = (f"{len(seeds)} seeds ({seeds_text(seeds)}) trained together" if len(seeds) > 1
                else f"seed {seeds[0]}")
    return [f"scaffolder_jax {scaffolder_jax.__version__}: {method} on {env}, size {size}, "
            f"{together}",
            f"budget {run.steps:,} env steps per seed, {num_envs} envs per seed, train ratio "
            f"{run.train_ratio:g}, evaluation every {run.eval_every:,} env steps",
            f"logdir {logdir}  (TensorBoard: tensorboard --logdir {logdir})",
            f"devices {devices_text(devices)}"]


def final_scores(scores: list[dict]) -> tuple[int, dict[str, np.ndarray]] | None:
    """The last evaluation in ``scores.jsonl`` records: (its env step, per policy the
    (seeds, episodes) episode scores); None before any evaluation."""
    if not scores:
        return None
    step = max(record["step"] for record in scores)
    last = [record for record in scores if record["step"] == step]
    by_policy: dict[str, list] = {}
    for record in sorted(last, key=lambda r: r["seed"]):
        by_policy.setdefault(record["policy"], []).append(record["episode_scores"])
    return step, {policy: np.asarray(rows, float) for policy, rows in by_policy.items()}


def end_summary(logdir: pathlib.Path, wall_seconds: float, outcome: str) -> list[str]:
    """The lines that close a run: how it ended, its last evaluation, where its logs are."""
    logdir = pathlib.Path(logdir)
    lines = [f"{outcome} after {clock(wall_seconds)} of wall time"]
    path = logdir / "scores.jsonl"
    last = final_scores(read_jsonl(path)) if path.is_file() else None
    if last is not None:
        lines.append("last " + evaluation_line(*last))
    lines.append(f"logs in {logdir}: metrics.jsonl, scores.jsonl, tb/, checkpoints/")
    return lines
