"""CPU smoke test of benchmarks/throughput.py at the debug size: the record's fields and types."""

import json

import jax

from benchmarks import throughput

FIELDS = {"date": str, "card": str, "env": str, "method": str, "size": str,
          "train_ratio": float, "seeds": int, "num_envs": int, "env_steps_per_s": float,
          "updates_per_s": float, "compile_s": float, "tflops": float, "command": str,
          "git_sha": str, "xla_flags": str, "compile_parts_s": dict,
          "compile_cache_requests": int, "compile_cache_hits": int}


def test_throughput_writes_complete_records_and_counts_cache_hits(tmp_path, capsys):
    # the same configuration twice, so the second finds in the persistent compilation cache
    # (the tests', conftest.py) what the first compiled
    argv = ["--env=blind_nav", "--method=dreamerv3", "--configs=debug", "--chunks=1",
            "--seeds=1,1", f"--out={tmp_path}"]
    assert throughput.main(argv) == 0
    (path,) = tmp_path.glob("*.jsonl")
    record, again = [json.loads(line) for line in path.read_text().splitlines()]
    assert record["compile_cache_dir"] == again["compile_cache_dir"] == \
        jax.config.jax_compilation_cache_dir
    for measured in (record, again):   # chunk, prefill, evaluation and initialiser at least
        assert measured["compile_cache_requests"] >= 4
    assert again["compile_cache_hits"] >= max(1, record["compile_cache_hits"])
    for name, kind in FIELDS.items():
        assert isinstance(record[name], kind), (name, record[name])
    assert "peak_mem_gb" in record   # None on CPU, a float on GPUs
    assert (record["env"], record["method"], record["size"]) == ("blind_nav", "dreamerv3",
                                                                 "debug")
    assert record["card"] == "cpu" and record["seeds"] == 1 and record["num_envs"] == 2
    # debug: ratio 32 and B*T = 4*8 = 32 -> exactly one update per env step, whatever the timing
    assert abs(record["env_steps_per_s"] / record["updates_per_s"] - 1.0) < 1e-9
    assert record["compile_s"] > 0 and record["tflops"] > 0 and record["update_gflop"] > 0
    # The programs are lowered one after another (the chunk first) and each compiles in its
    # own thread from the end of its lowering, so the wall time covers, for every program, the
    # lowerings up to its own plus its compile; it is part of the time to the first step.
    parts = record["compile_parts_s"]
    names = ("chunk", "init", "evaluate", "prefill")   # loop.run_lowerings' order
    assert set(parts) == {"wall", *names, *(f"lower_{name}" for name in names)}
    # the record keeps the lowerings in the order they ended
    assert [k.removeprefix("lower_") for k in parts if k.startswith("lower_")] == list(names)
    for index, name in enumerate(names):
        lowered_by = sum(parts[f"lower_{earlier}"] for earlier in names[:index + 1])
        assert parts["wall"] >= lowered_by + parts[name], name
    assert record["compile_s"] >= parts["wall"]
    captured = capsys.readouterr()
    assert "| blind_nav | dreamerv3 | debug |" in captured.out
    # each phase is reported as it ends, so a run stopped mid-compile says where its time went
    for name in names:
        assert f"lowered {name} in" in captured.err and f"compiled {name} in" in captured.err
