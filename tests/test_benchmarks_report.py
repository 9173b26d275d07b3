"""benchmarks/report.py on a fixture of records: the exact tables, which record wins, what is
left out, and the checks the suite asks of new records."""

import json

from benchmarks import report

OLD_CUBE = {"date": "2026-01-01", "card": "h100", "env": "blind_cube", "method": "scaffolder",
            "size": "large", "train_ratio": 16.0, "seeds": 1, "num_envs": 256, "xla_flags": "",
            "overrides": [], "compile_cache_requests": 93, "compile_cache_hits": 0,
            "updates_per_s": 9.0, "env_steps_per_s": 600.0, "compile_s": 400.0,
            "tflops": 70.0, "peak_mem_gb": 16.0, "bench": "throughput", "git_sha": "aaa1111",
            "command": "python -m benchmarks.throughput --out /root/out --env=blind_cube "
                       "--method=scaffolder --chunks=3",
            "conditions": "FREE TEXT that the report must never print"}
STOPPED = {**{k: v for k, v in OLD_CUBE.items() if k not in ("updates_per_s", "env_steps_per_s",
                                                            "compile_s", "tflops")},
           "bench": "throughput (stopped by its limit)", "git_sha": "eee5555"}
NEW_CUBE = {**OLD_CUBE, "date": "2026-01-02", "git_sha": "bbb2222", "updates_per_s": 9.44,
            "env_steps_per_s": 604.3, "compile_s": 318.1, "tflops": 76.1, "peak_mem_gb": 16.3,
            "command": "python -m benchmarks.throughput --env=blind_cube --method=scaffolder "
                       "--chunks=3 --out=/elsewhere"}
WARM_CUBE = {**NEW_CUBE, "compile_cache_requests": 93, "compile_cache_hits": 4,
             "updates_per_s": 9.5, "env_steps_per_s": 608.0, "compile_s": 95.3}
HAND = {"date": "2026-01-02", "card": "h100", "env": "blind_cube", "num_envs": 1024,
        "touch": "92", "steps_per_s": 8316.2, "compile_and_first_run_s": 97.2,
        "git_sha": "ddd4444",   # an older hand record: no "bench" and no "reset" field
        "command": "python -m benchmarks.hand_env --out /root/out --envs 1024 --touch 92"}
HAND_SUMMARY = {**HAND, "touch_overhead": {"92": 0.003}}
del HAND_SUMMARY["steps_per_s"]
CPU_NAV = {"date": "2026-01-02", "card": "cpu", "bench": "throughput", "env": "blind_nav",
           "method": "dreamerv3", "size": "debug", "train_ratio": 32.0, "seeds": 1,
           "num_envs": 2, "xla_flags": "--xla_x=1", "overrides": ["--agent.a=1"],
           "updates_per_s": 0.5, "env_steps_per_s": 0.5, "compile_s": 12.3,
           "tflops": 0.0012, "peak_mem_gb": None, "git_sha": "ccc3333",
           "command": "python -m benchmarks.throughput --env=blind_nav --configs=debug "
                      "--agent.a=1 --out /tmp/x"}


def _write(path, records):
    path.write_text("".join(json.dumps(record) + "\n" for record in records))


def _readme(tmp_path):
    _write(tmp_path / "2026-01-01-h100.jsonl", [OLD_CUBE, STOPPED])
    _write(tmp_path / "2026-01-02-cpu.jsonl", [CPU_NAV])
    _write(tmp_path / "2026-01-02-h100.jsonl", [NEW_CUBE, WARM_CUBE, HAND, HAND_SUMMARY])
    (tmp_path / "LEARNED.md").write_text("## What we learned\n\nThe hand is fast.\n")
    assert report.main(["--results", str(tmp_path)]) == 0
    return (tmp_path / "README.md").read_text()


def _table(text, title):
    lines = text[text.index(title):].splitlines()[2:]
    return lines[:next((i for i, line in enumerate(lines) if not line.startswith("|")),
                       len(lines))]


def test_the_latest_record_of_each_configuration_and_card_with_its_numbers(tmp_path):
    text = _readme(tmp_path)
    assert _table(text, "### Fused training chunk") == [
        "| card | date | git | env | method | size | train_ratio | seeds | num_envs | xla_flags "
        "| overrides | cache | updates_per_s | env_steps_per_s | compile_s | tflops | peak_mem_gb "
        "| command |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        "| cpu | 2026-01-02 | ccc3333 | blind_nav | dreamerv3 | debug | 32 | 1 | 2 | --xla_x=1 "
        "| --agent.a=1 | - | 0.5 | 0.5 | 12.3 | 0.0012 | - "
        "| `python -m benchmarks.throughput --env=blind_nav --configs=debug --agent.a=1` |",
        # the later cold record replaced the older one (and the stopped one has no numbers)
        "| h100 | 2026-01-02 | bbb2222 | blind_cube | scaffolder | large | 16 | 1 | 256 | - | - "
        "| cold | 9.44 | 604.3 | 318.1 | 76.1 | 16.3 "
        "| `python -m benchmarks.throughput --env=blind_cube --method=scaffolder --chunks=3` |",
        # a warm cache makes another configuration: its time to first step means another thing
        "| h100 | 2026-01-02 | bbb2222 | blind_cube | scaffolder | large | 16 | 1 | 256 | - | - "
        "| warm | 9.50 | 608 | 95.3 | 76.1 | 16.3 "
        "| `python -m benchmarks.throughput --env=blind_cube --method=scaffolder --chunks=3` |",
    ]
    # a record without "bench" is placed by the module its command ran; the touch-overhead
    # summary line is left out
    assert _table(text, "### Shadow Hand env") == [
        "| card | date | git | num_envs | touch | reset | spread_episodes | steps_per_s "
        "| compile_and_first_run_s | command |",
        "|---|---|---|---|---|---|---|---|---|---|",
        "| h100 | 2026-01-02 | ddd4444 | 1,024 | 92 | - | - | 8,316 | 97.2 "
        "| `python -m benchmarks.hand_env --envs 1024 --touch 92` |",
    ]


def test_the_readme_is_header_then_findings_then_tables_and_no_free_text(tmp_path):
    text = _readme(tmp_path)
    assert text.startswith("# Benchmark results\n")
    assert text.index("## What we learned\n\nThe hand is fast.\n") < text.index(
        "## Latest records")
    assert "FREE TEXT" not in text and "eee5555" not in text and "aaa1111" not in text
    titles = [line for line in text.splitlines() if line.startswith("### ")]
    assert titles == ["### Fused training chunk (`benchmarks.throughput`)",
                      "### Shadow Hand env, random actions (`benchmarks.hand_env`)"]
    again = tmp_path / "again.md"   # the same records give the same file
    assert report.main(["--results", str(tmp_path), "--out", str(again)]) == 0
    assert again.read_text() == text


def test_cells():
    assert [report.cell(v) for v in (None, "", [], True, 16.0, 1024, 8316.2, 604.34, 9.444,
                                     0.029008, ["a", "b"], "x|y")] == \
        ["-", "-", "-", "yes", "16", "1,024", "8,316", "604.3", "9.44", "0.029", "a b", "x\\|y"]


def test_what_the_suite_is_told_about_new_records():
    assert report.record_problems([NEW_CUBE, CPU_NAV]) == []
    lacking = {k: v for k, v in NEW_CUBE.items() if k not in ("git_sha", "num_envs",
                                                              "updates_per_s")}
    assert report.record_problems([lacking]) == [
        "a throughput record lacks git_sha, num_envs, updates_per_s"]
    assert report.record_problems([{**HAND_SUMMARY, "bench": "hand_env"}]) == []
    assert report.record_problems([{"date": "d", "card": "c", "bench": "nope", "command": "x",
                                    "git_sha": "s"}]) == ["a record of no known benchmark ('nope')"]
