"""Regenerate ``benchmarks/results/README.md`` from the records and the hand-written findings.

    python -m benchmarks.report [--results benchmarks/results] [--learned FILE] [--out FILE]

The README is three parts: a short header (``HEADER`` below), the hand-written findings of
``LEARNED.md`` in the results folder, included as they are, and generated tables: for every
benchmark script, the latest record of each configuration on each card, with its date, git sha,
command and headline numbers. A configuration is what ``SECTIONS`` names for that script (task,
method, size, env count, XLA flags, ...), so two runs of one command on one card share a row and
the later one wins; records are read in file-name order (``<date>-<card>.jsonl``), then line
order. Records without their headline number (a run stopped before its timed part, a summary
line such as the hand's touch overhead) are left out. Free text of records (notes, conditions)
is never printed.

``record_problems`` is the same knowledge used as a check: ``benchmarks.suite`` asks it whether
the records a benchmark just wrote carry what this report needs.

No JAX here: only the records are read.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import shlex
import sys
from typing import Iterable, Sequence

COMMON_FIELDS = ("date", "card", "bench", "command", "git_sha")
ALIASES = {"render": "render_bench"}   # the renderer's records say "render"


@dataclasses.dataclass(frozen=True)
class Section:
    """One script's table: the fields that tell its configurations apart and its numbers, the
    first of which every measurement record carries."""

    bench: str
    title: str
    config: tuple[str, ...]
    numbers: tuple[str, ...]
    summary_keys: tuple[str, ...] = ()   # a record with one of these summarises others


SECTIONS: tuple[Section, ...] = (
    Section("throughput", "Fused training chunk (`benchmarks.throughput`)",
            ("env", "method", "size", "train_ratio", "seeds", "num_envs", "xla_flags",
             "overrides", "cache"),
            ("updates_per_s", "env_steps_per_s", "compile_s", "tflops", "peak_mem_gb")),
    Section("host_loop", "Host-driven loop vs fused chunk (`benchmarks.host_loop`)",
            ("arch", "env", "method", "size", "train_ratio", "num_envs"),
            ("env_steps_per_s", "updates_per_s", "compile_s", "fused_over_host")),
    Section("update_profile", "Where an update's time goes (`benchmarks.update_profile`)",
            ("env", "method", "size", "seeds", "overrides"),
            ("wall_ms", "untraced_ms", "busy_ms", "device_ms", "matmul_ms", "kernels")),
    Section("rssm_step", "RSSM latency floor (`benchmarks.rssm_step`)",
            ("size", "method", "unroll", "hoist_weight_grads", "precision", "xla_flags"),
            ("floor_update_ms", "floor_updates_per_s", "obs_step_fwdbwd_us",
             "obs_pair_step_fwdbwd_us", "img_step_fwdbwd_us", "img_pair_step_fwdbwd_us")),
    Section("compile_parts", "Lowering and compile by part (`benchmarks.compile_parts`)",
            ("env", "method", "size", "part", "num_envs", "train_ratio", "xla_flags",
             "overrides", "lower_only"),
            ("lower_s", "compile_s", "hlo_instructions", "wall_s", "compile_cache_hits")),
    Section("agent_update", "One update and one act step alone (`benchmarks.agent_update`)",
            ("env", "method", "size", "seeds", "precision", "overrides", "xla_flags"),
            ("update_ms", "updates_per_s", "act_ms", "compile_s", "peak_mem_gb")),
    Section("update_flops", "Analytic matmul FLOPs of one update (`benchmarks.update_flops`)",
            ("env", "method", "size"),
            ("update_gflop", "world_models_gflop", "actor_gflop", "explore_actor_gflop",
             "rest_gflop")),
    Section("scaling", "1 vs N devices (`benchmarks.scaling`)",
            ("env", "method", "size", "devices", "env_devices", "seeds_per_device"),
            ("env_steps_per_s", "updates_per_s", "env_steps_efficiency", "updates_efficiency",
             "compile_s")),
    Section("hand_env", "Shadow Hand env, random actions (`benchmarks.hand_env`)",
            ("num_envs", "touch", "reset", "spread_episodes"),
            ("steps_per_s", "compile_and_first_run_s"), summary_keys=("touch_overhead",)),
    Section("task_env", "Envs with cameras, random actions (`benchmarks.task_env`)",
            ("env", "num_envs", "cameras", "reset", "spread_episodes"),
            ("steps_per_s", "compile_and_first_run_s")),
    # the same measurement under the script's earlier name (arm tasks only)
    Section("arm_env", "Arm envs, random actions (`benchmarks.arm_env`, now `task_env`)",
            ("env", "num_envs", "cameras", "reset", "spread_episodes"),
            ("steps_per_s", "compile_and_first_run_s")),
    Section("render_bench", "Camera renderer (`benchmarks.render_bench`)",
            ("scene", "method", "cameras", "envs", "height"),
            ("frames_per_s", "env_steps_per_s", "compile_s"), summary_keys=("skipped",)),
)
SECTION_OF = {section.bench: section for section in SECTIONS}
DERIVED = ("cache", "lower_only")   # computed from a record (``field``), not stored in it

HEADER = """\
# Benchmark results

<!-- Generated by `python -m benchmarks.report` from the records in this folder and from
LEARNED.md. Edit LEARNED.md (or the header in benchmarks/report.py), not this file. -->

Every benchmark script appends one JSON record per measurement to `<YYYY-MM-DD>-<card>.jsonl`
in this folder (UTC date; card from the first JAX device, e.g. `h100`, `cpu`). A record names
the `command` and `git_sha` that produced it. `python -m benchmarks.suite` runs the scripts
(`--list` shows them all); `python -m benchmarks.report` rewrites this file. Compare numbers
within one card, and prefer ratios measured in one run (fused/host, scaffolder/dreamerv3) to
absolutes from different days. `logs/` keeps raw console output of some runs.
"""


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------


def read_records(folder: pathlib.Path) -> list[dict]:
    """Every record of ``folder/*.jsonl``, files in name order (date, then card), lines in
    order."""
    records = []
    for path in sorted(pathlib.Path(folder).glob("*.jsonl")):
        records.extend(json.loads(line) for line in path.read_text().splitlines()
                       if line.strip())
    return records


def command_of(record: dict) -> str:
    return record.get("command") or record.get("command_line") or ""


def bench_of(record: dict) -> str | None:
    """The script that wrote ``record``: the module its command ran, else its ``bench``."""
    words = command_of(record).split()
    if len(words) >= 3 and words[1] == "-m" and words[2].startswith("benchmarks."):
        return words[2].removeprefix("benchmarks.")
    bench = record.get("bench")
    return ALIASES.get(bench, bench)


def field(record: dict, name: str):
    """A record's value of ``name``, the derived fields included: ``cache`` is warm when the
    persistent compilation cache answered a compile, cold when it was asked and never did;
    ``lower_only`` is whether a compile_parts part was lowered and not compiled."""
    if name == "cache":
        if record.get("compile_cache_hits"):
            return "warm"
        return "cold" if "compile_cache_requests" in record else None
    if name == "lower_only":
        return record.get("compile_s") is None and record.get("part") != "phase"
    return record.get(name)


def is_summary(record: dict, section: Section) -> bool:
    return any(key in record for key in section.summary_keys)


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_measurement(record: dict, section: Section) -> bool:
    return not is_summary(record, section) and is_number(record.get(section.numbers[0]))


def record_problems(records: Iterable[dict]) -> list[str]:
    """What keeps each record out of (or short in) this report: missing common fields, an
    unknown script, a configuration field or the headline number missing."""
    problems = []
    for record in records:
        missing = [name for name in COMMON_FIELDS if not record.get(name)]
        bench = bench_of(record)
        section = SECTION_OF.get(bench)
        if section is None:
            problems.append(f"a record of no known benchmark ({bench!r})")
            continue
        if not is_summary(record, section):
            missing += [name for name in section.config
                        if name not in DERIVED and name not in record]
            if not is_number(record.get(section.numbers[0])):
                missing.append(section.numbers[0])
        if missing:
            problems.append(f"a {bench} record lacks {', '.join(missing)}")
    return problems


def latest(records: Iterable[dict]) -> dict[str, list[dict]]:
    """Per script, the last measurement record of each (card, configuration)."""
    kept: dict[str, dict[tuple, dict]] = {}
    for record in records:
        section = SECTION_OF.get(bench_of(record))
        if section is None or not is_measurement(record, section):
            continue
        key = (record.get("card"), *(json.dumps(field(record, name), sort_keys=True)
                                     for name in section.config))
        table = kept.setdefault(section.bench, {})
        table.pop(key, None)     # re-inserted: the later record wins
        table[key] = record
    return {bench: list(rows.values()) for bench, rows in kept.items()}


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------


def cell(value) -> str:
    """A table cell: numbers to about four significant digits with thousands separators,
    lists joined by spaces, None and empty text as "-"."""
    if value is None or value == "" or value == []:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e9:
        value = int(value)
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        size = abs(value)
        text = (f"{value:,.0f}" if size >= 1000 else f"{value:.1f}" if size >= 10
                else f"{value:.2f}" if size >= 1 else f"{value:.3g}")
        return text
    if isinstance(value, (list, tuple)):
        return " ".join(str(item) for item in value) or "-"
    return str(value).replace("|", "\\|")


def shown_command(record: dict) -> str:
    """The record's command without its ``--out`` folder (where it ran is no part of what)."""
    command = command_of(record)
    if not command:
        return "-"
    words, kept, skip = shlex.split(command), [], False
    for word in words:
        if skip:
            skip = False
        elif word == "--out":
            skip = True
        elif not word.startswith("--out="):
            kept.append(word)
    return f"`{shlex.join(kept)}`".replace("|", "\\|")


def section_table(section: Section, records: Sequence[dict]) -> list[str]:
    columns = ("card", "date", "git", *section.config, *section.numbers, "command")
    rows = sorted(records, key=lambda r: (str(r.get("card")),
                                          *(cell(field(r, name)) for name in section.config)))
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for record in rows:
        cells = [cell(record.get("card")), cell(record.get("date")), cell(record.get("git_sha")),
                 *(cell(field(record, name)) for name in (*section.config, *section.numbers)),
                 shown_command(record)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def generated_part(records: Sequence[dict]) -> str:
    newest = latest(records)
    lines = ["## Latest records", "",
             "Generated: for each script, the latest record of each configuration on each card "
             "(units: per second, seconds, milliseconds `_ms`, microseconds `_us`, GB, TFLOP/s, "
             "GFLOP). `cache` says whether the persistent compilation cache served the "
             "compiles (warm) or not (cold)."]
    for section in SECTIONS:
        if section.bench in newest:
            lines += ["", f"### {section.title}", "", *section_table(section,
                                                                     newest[section.bench])]
    return "\n".join(lines) + "\n"


def readme(records: Sequence[dict], learned: str) -> str:
    return "\n".join([HEADER, learned.strip() + "\n", generated_part(records)])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.report",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=pathlib.Path, default=pathlib.Path("benchmarks/results"),
                        help="folder of <date>-<card>.jsonl records")
    parser.add_argument("--learned", type=pathlib.Path,
                        help="hand-written findings to include (default: RESULTS/LEARNED.md)")
    parser.add_argument("--out", type=pathlib.Path, help="default: RESULTS/README.md")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    learned = args.learned or args.results / "LEARNED.md"
    out = args.out or args.results / "README.md"
    text = readme(read_records(args.results), learned.read_text() if learned.exists() else "")
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
