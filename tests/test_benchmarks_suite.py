"""benchmarks/suite.py: the quick CPU run of every CPU-capable benchmark and the fields of each
record it writes; choosing by name, the budget and the subprocess runner with stand-ins."""

import dataclasses
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from benchmarks import report, suite
from scaffolder_jax.sizes import SIZES

# --------------------------------------------------------------------------------------------
# python -m benchmarks.suite --quick, once for the module
# --------------------------------------------------------------------------------------------
# Eleven benchmark subprocesses, each compiling its own programs: about 5 minutes on two cores,
# more than the default suite's budget holds, so these tests are marked slow (`pytest -m slow
# tests/test_benchmarks_suite.py` runs them). Run them before spending GPU time on the suite.


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """(exit code, console output, records by bench) of the quick suite, run as a user runs it.
    The subprocesses inherit conftest's CPU platform, XLA flags and compilation cache."""
    out = tmp_path_factory.mktemp("quick")
    env = {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    done = subprocess.run([sys.executable, "-m", "benchmarks.suite", "--quick", "--out",
                           str(out)], env=env, capture_output=True, text=True, timeout=1800)
    records = {}
    for record in report.read_records(out):
        records.setdefault(report.bench_of(record), []).append(record)
    return done.returncode, done.stdout + done.stderr, records, out


@pytest.mark.slow
def test_every_quick_benchmark_ran_and_wrote_complete_records(quick):
    code, output, records, _ = quick
    summary = output[output.rindex("| benchmark |"):]
    assert code == 0, summary
    quick_rows = suite.for_target(suite.BENCHMARKS, "quick")
    for bench in quick_rows:
        assert f"| {bench.name} | ok |" in summary
    # every script with a CPU-capable row wrote records, and all of them hold what the report
    # reads (the suite checks this too; a failure here names the record)
    modules = {bench.module.removeprefix("benchmarks.") for bench in quick_rows}
    assert set(records) == modules
    every = [record for group in records.values() for record in group]
    assert report.record_problems(every) == []
    for record in every:
        assert record["card"] == "cpu" and record["date"] == every[0]["date"]
        assert record["command"].startswith(f"python -m benchmarks.{report.bench_of(record)} ")
        assert "--out" in record["command"] and len(record["git_sha"]) >= 4


THROUGHPUT_FIELDS = {"date": str, "card": str, "env": str, "method": str, "size": str,
                     "train_ratio": float, "seeds": int, "num_envs": int,
                     "env_steps_per_s": float, "updates_per_s": float, "compile_s": float,
                     "tflops": float, "command": str, "git_sha": str, "xla_flags": str,
                     "compile_parts_s": dict, "compile_cache_requests": int,
                     "compile_cache_hits": int}


@pytest.mark.slow
def test_throughput_record(quick):
    _, output, records, _ = quick
    (record,) = records["throughput"]
    assert record["compile_cache_dir"] == os.environ["JAX_COMPILATION_CACHE_DIR"]
    # chunk, prefill, evaluation and initialiser at least
    assert 4 <= record["compile_cache_requests"]
    assert 0 <= record["compile_cache_hits"] <= record["compile_cache_requests"]
    for name, kind in THROUGHPUT_FIELDS.items():
        assert isinstance(record[name], kind), (name, record[name])
    assert "peak_mem_gb" in record   # None on CPU, a float on GPUs
    assert (record["env"], record["method"], record["size"]) == ("blind_nav", "dreamerv3",
                                                                 "debug")
    assert record["seeds"] == 1 and record["num_envs"] == 2
    # debug: ratio 32 and B*T = 4*8 = 32 -> exactly one update per env step, whatever the timing
    assert abs(record["env_steps_per_s"] / record["updates_per_s"] - 1.0) < 1e-9
    assert record["compile_s"] > 0 and record["tflops"] > 0 and record["update_gflop"] > 0
    # The programs are lowered one after another (the chunk first) and each compiles in its
    # own thread from the end of its lowering, so the wall time covers, for every program, the
    # lowerings up to its own plus its compile; it is part of the time to the first step.
    parts = record["compile_parts_s"]
    names = ("chunk", "init", "evaluate", "prefill")   # run_lowerings' order
    assert set(parts) == {"wall", *names, *(f"lower_{name}" for name in names)}
    assert [k.removeprefix("lower_") for k in parts if k.startswith("lower_")] == list(names)
    for index, name in enumerate(names):
        lowered_by = sum(parts[f"lower_{earlier}"] for earlier in names[:index + 1])
        assert parts["wall"] >= lowered_by + parts[name], name
    assert record["compile_s"] >= parts["wall"]
    assert "| blind_nav | dreamerv3 | debug |" in output
    # each phase is reported as it ends, so a run stopped mid-compile says where its time went
    assert "[throughput_quick] [throughput" in output   # the suite prefixes each line
    for name in names:
        assert f"lowered {name} in" in output and f"compiled {name} in" in output


HOST_FIELDS = {"date": str, "card": str, "env": str, "method": str, "size": str,
               "train_ratio": float, "seeds": int, "num_envs": int, "env_steps_per_s": float,
               "updates_per_s": float, "compile_s": float, "command": str, "git_sha": str,
               "arch": str}


@pytest.mark.slow
def test_host_loop_record_with_the_real_agent(quick):
    (record,) = quick[2]["host_loop"]
    for name, kind in HOST_FIELDS.items():
        assert isinstance(record[name], kind), (name, record[name])
    assert (record["arch"], record["env"], record["method"], record["size"]) == \
        ("host", "blind_nav", "dreamerv3", "debug")
    assert (record["seeds"], record["num_envs"], record["train_ratio"]) == (1, 2, 16.0)
    # debug block: B*T = 4 * 8 = 32; 2 envs * ratio 16 / 32 = 1 update per batched env step.
    assert (record["steps_per_iter"], record["updates_per_iter"]) == (1, 1)
    assert record["replayed_ratio"] == 16.0
    assert record["env_steps_per_s"] > 0 and record["updates_per_s"] > 0
    assert record["env_steps_per_s"] == pytest.approx(2 * record["updates_per_s"])
    assert record["compile_s"] > 0 and record["tflops"] is None
    assert record["peak_mem_gb"] is None or record["peak_mem_gb"] > 0
    assert 0 < record["collect_frac"] < 1 and 0 < record["learn_frac"] < 1
    assert record["command"].startswith("python -m benchmarks.host_loop --env=blind_nav")


@pytest.mark.slow
def test_rssm_step_records_and_their_floor(quick):
    from benchmarks import rssm_step

    records = quick[2]["rssm_step"]
    assert [r["method"] for r in records] == ["scaffolder", "dreamerv3"]
    size = SIZES["debug"]
    for record, rollouts in zip(records, (2, 1)):
        assert record["size"] == "debug" and record["precision"] == "bfloat16"
        assert (record["deter"], record["units"], record["stoch"], record["classes"]) == \
            (size.deter, size.rssm_units, size.stoch, size.classes)
        assert (record["obs_batch"], record["obs_steps"]) == (16, 64)
        assert (record["img_batch"], record["img_steps"]) == (1024, 15)
        for key in ("obs_step", "obs_step_fwdbwd", "obs_pair_step", "obs_pair_step_fwdbwd",
                    "img_step", "img_step_fwdbwd", "img_pair_step", "img_pair_step_fwdbwd"):
            assert record[f"{key}_us"] > 0
            flop_per_s = record[f"{key}_gflop"] * 1e9 / (record[f"{key}_us"] * 1e-6)
            assert record[f"{key}_tflops"] == pytest.approx(flop_per_s / 1e12)
        # the matmuls' backward: the input gradient (one forward's cost) and, where the
        # update trains the RSSM (the world-model loss's obs_step), the weight gradient (one
        # more); imagination under an actor loss has no weight gradients
        assert 2.4 < record["obs_step_fwdbwd_gflop"] / record["obs_step_gflop"] < 3.05
        assert 1.8 < record["img_step_fwdbwd_gflop"] / record["img_step_gflop"] < 2.05
        # img_step at B*T: the GRU and the prior MLP, 2·M·N·K each (no embed input)
        latent, units = size.stoch * size.classes, size.rssm_units
        img = 2 * 1024 * ((latent + rssm_step.DEFAULT_ACTION_SIZE) * units
                          + 3 * size.deter * (units + size.deter)
                          + size.deter * units + units * latent) / 1e9
        assert record["img_step_gflop"] == pytest.approx(img, rel=1e-6)
        # scaffolder's two rollouts share one scan (agent.fuses_actor_steps): H steps, each
        # on both rollouts' rows stacked
        assert record["imag_scans"] == 1
        assert record["sequential_steps_per_update"] == 64 + 15
        # two world models batched as one cell, or two rollouts' rows stacked: twice the
        # matmul work of one
        assert record["obs_pair_step_gflop"] == pytest.approx(2 * record["obs_step_gflop"])
        assert record["img_pair_step_gflop"] == pytest.approx(2 * record["img_step_gflop"])
        observe = "obs_pair_step_fwdbwd_us" if rollouts == 2 else "obs_step_fwdbwd_us"
        imagine = "img_pair_step_fwdbwd_us" if rollouts == 2 else "img_step_fwdbwd_us"
        assert record["observe_cells"] == (2 if rollouts == 2 else 1)
        floor_ms = (64 * record[observe] + 15 * record[imagine]) / 1e3
        assert record["floor_update_ms"] == pytest.approx(floor_ms)
        assert record["floor_updates_per_s"] == pytest.approx(1e3 / floor_ms)
    assert records[0]["obs_step_us"] == records[1]["obs_step_us"]  # one timing per size


@pytest.mark.slow
def test_compile_parts_records_each_part_and_the_whole_phase(quick):
    from benchmarks import compile_parts

    _, _, records, out = quick
    parts = {record["part"]: record for record in records["compile_parts"]}
    assert set(parts) == {"env_step", "act", "phase"}
    for part in ("env_step", "act"):
        record = parts[part]
        assert (record["env"], record["method"], record["size"]) == ("blind_nav", "dreamerv3",
                                                                     "debug")
        assert record["lower_s"] > 0 and record["compile_s"] > 0
        assert isinstance(record["hlo_instructions"], int) and record["hlo_instructions"] > 0
        assert record["num_envs"] == 2   # the debug block's env count
        # --dump_hlo: the optimised module whose instructions were counted
        dumped = (out / "hlo" / f"{part}.hlo").read_text()

        class Text:
            def as_text(self):
                return dumped

        assert compile_parts.hlo_instructions(Text()) == record["hlo_instructions"]
    phase = parts["phase"]
    programs = ("chunk", "init", "evaluate", "prefill")
    assert set(phase["seconds"]) == {*programs, *(f"lower_{p}" for p in programs), "wall"}
    assert phase["lower_s"] == pytest.approx(sum(phase["seconds"][f"lower_{p}"]
                                                 for p in programs))
    # the compiles overlap the lowerings after the chunk's, so the phase is shorter than the sum
    every_lowering_and_compile = sum(v for k, v in phase["seconds"].items() if k != "wall")
    assert phase["lower_s"] < phase["wall_s"] <= every_lowering_and_compile
    assert phase["compile_cache_requests"] >= 4
    # throughput_quick compiled these very programs just before, into the same persistent
    # cache: another process finds them there
    assert 1 <= phase["compile_cache_hits"] <= phase["compile_cache_requests"]


@pytest.mark.slow
def test_update_flops_pieces_add_up_and_pi_plus_imagines_like_dreamerv3(quick):
    records = {r["method"]: r for r in quick[2]["update_flops"]}
    for method, record in records.items():
        pieces = ("world_models_gflop", "actor_gflop", "explore_actor_gflop", "rest_gflop")
        assert sum(record[p] for p in pieces) == pytest.approx(record["update_gflop"])
        assert record["world_models_gflop"] > 0 and record["actor_gflop"] > 0, method
        assert record["rest_gflop"] > 0, method   # the critic steps
    scaffolder, dreamer = records["scaffolder"], records["dreamerv3"]
    assert dreamer["explore_actor_gflop"] == 0   # no pi+
    # Both world models share the RSSM sizes, so pi+'s plain imagination in the scaffolded model
    # costs what dreamerv3's imagination in its one model costs; nested latent imagination also
    # steps the target model's posterior, so scaffolder's target actor costs more.
    assert scaffolder["explore_actor_gflop"] == pytest.approx(dreamer["actor_gflop"], rel=1e-12)
    assert scaffolder["actor_gflop"] > dreamer["actor_gflop"]
    assert scaffolder["world_models_gflop"] > dreamer["world_models_gflop"]   # two models


@pytest.mark.slow
def test_the_update_profile_names_its_phases(quick):
    (record,) = quick[2]["update_profile"]
    phases = {(row["phase"], row["direction"]) for row in record["phases"]}
    # every piece of a Scaffolder update ran, and the world models' backward pass with them
    # (both actors train from one rollout scan by default: agent.fuses_actor_steps)
    for expected in ["world_models/observe", "world_models/encode", "world_models/optimizer",
                     "actors/imagine", "actors/actor_loss", "actors/optimizer", "critic",
                     "full_critic", "commit"]:
        assert any(path == expected or path.startswith(expected + "/")
                   for path, _ in phases), (expected, sorted(phases))
    assert ("world_models/observe", "backward") in phases
    assert sum(row["share"] for row in record["phases"]) == pytest.approx(1.0)
    assert record["kernels"] > 0 and len(record["top"]) == 5
    assert 0 < record["busy_ms"] <= record["wall_ms"] * 1.01
    assert record["hlo_instructions"] > 1000
    # raw events kept for an unknown trace format: a CPU trace's are host thunks
    assert record["sample_events"] and all(e["plane"].startswith("/host:")
                                           for e in record["sample_events"])


@pytest.mark.slow
def test_agent_update_record(quick):
    (record,) = quick[2]["agent_update"]
    assert (record["env"], record["method"], record["size"], record["seeds"]) == \
        ("blind_nav", "dreamerv3", "debug", 1)
    assert record["update_ms"] > 0 and record["act_ms"] > 0 and record["compile_s"] > 0
    assert record["updates_per_s"] == pytest.approx(1e3 / record["update_ms"])
    # --size picks the model only: the batch stays the default B = 16, T = 64
    assert record["batch"] == [16, 64]


@pytest.mark.slow
def test_env_and_renderer_records(quick):
    records = quick[2]
    (hand,) = records["hand_env"]
    assert (hand["env"], hand["num_envs"], hand["touch"], hand["reset"]) == \
        ("blind_cube", 2, "92", "rounds")
    (arm,) = records["task_env"]
    assert (arm["env"], arm["num_envs"], arm["cameras"]) == ("blind_pick", 2, False)
    for record in (hand, arm):
        # 2 envs x 2 scan steps in the fastest rollout's seconds
        assert record["steps_per_s"] == pytest.approx(2 * 2 / record["seconds"])
        assert record["finite"] and record["unstable_episodes"] == 0
        assert record["scan_steps"] == 2 and record["physics_steps_per_env_step"] == 20
    (render,) = records["render_bench"]
    assert (render["scene"], render["method"], render["cameras"], render["envs"]) == \
        ("test", "primitive", ["front"], 2)
    assert (render["height"], render["width"]) == (8, 8)
    assert render["frames_per_s"] == pytest.approx(2 / render["seconds_per_call"])


# --------------------------------------------------------------------------------------------
# Choosing, the budget, the runner: stand-ins, no benchmark runs
# --------------------------------------------------------------------------------------------


def _bench(name, expected_s, targets=("gpu",), **kwargs):
    return suite.Benchmark(name, "fake_bench", (f"--name={name}",), expected_s,
                           f"{name} stand-in", targets, **kwargs)


TABLE = (_bench("first", 50), _bench("second", 40), _bench("third", 30), _bench("fourth", 5),
         _bench("smoke", 1, targets=("quick",)))


def _pretend(ran, statuses=None):
    """A runner that runs nothing: each benchmark takes exactly its expected duration."""
    def run(bench, timeout_s):
        ran.append((bench.name, timeout_s))
        return suite.Outcome(bench.name, (statuses or {}).get(bench.name, "ok"),
                             bench.expected_s)
    return run


def test_an_unknown_name_exits_2_with_the_valid_names(capsys):
    assert suite.main(["--only", "cube_large,bogus"]) == 2
    err = capsys.readouterr().err
    assert "bogus" in err and "cube_large" in err and "hand_env_quick" in err
    assert suite.main(["--only", ","], table=TABLE, run=_pretend([])) == 2


def test_the_budget_stops_at_the_first_benchmark_that_does_not_fit(capsys):
    ran = []
    # 50 + 40 = 90 of 100 s spent: third expects 30 > 10 left, so it and fourth (5 s, which
    # would fit) are skipped: what runs is always the most valuable prefix
    assert suite.main(["--gpu", "--budget", "100"], table=TABLE, run=_pretend(ran)) == 0
    assert ran == [("first", 100.0), ("second", 50.0)]   # limits cut to what is left
    out = capsys.readouterr().out
    assert "budget: third expects 30 s, 10 s left; skipped: third, fourth" in out
    assert "| third | skipped |" in out and "| fourth | skipped |" in out
    ran.clear()
    assert suite.main(["--gpu"], table=TABLE, run=_pretend(ran)) == 0   # no budget: all
    assert [name for name, _ in ran] == ["first", "second", "third", "fourth"]
    assert [limit for _, limit in ran] == [150.0, 120.0, 90.0, 60.0]   # 3x, at least 60 s


def test_only_keeps_the_order_given_and_a_failure_does_not_stop_the_rest(capsys):
    ran = []
    code = suite.main(["--only", "fourth,smoke,first"], table=TABLE,
                      run=_pretend(ran, {"smoke": "failed"}))
    assert code == 1 and [name for name, _ in ran] == ["fourth", "smoke", "first"]
    assert "failed: smoke" in capsys.readouterr().err
    ran.clear()
    assert suite.main(["--quick", "--out", "/nonexistent"], table=TABLE, run=_pretend(ran)) == 0
    assert [name for name, _ in ran] == ["smoke"]


def test_the_list_names_every_benchmark_with_its_targets_and_duration(capsys):
    assert suite.main(["--list"], table=TABLE) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "targets", "expected", "measures"]
    assert lines[2].split() == ["first", "gpu", "50", "s", "first", "stand-in"]
    assert len(lines) == 2 + len(TABLE)


def test_the_real_table_is_consistent():
    names = [bench.name for bench in suite.BENCHMARKS]
    assert len(names) == len(set(names))
    assert {t for bench in suite.BENCHMARKS for t in bench.targets} == set(suite.TARGETS)
    gpu = [bench.name for bench in suite.for_target(suite.BENCHMARKS, "gpu")]
    assert gpu[0] == "cube_large" and gpu.index("cube_large") < gpu.index("compile_warm")
    # the warm run reuses the cache the headline emptied and filled
    caches = {bench.name: bench.cache for bench in suite.BENCHMARKS if bench.cache}
    assert caches == {"cube_large": "fresh", "compile_warm": "warm"}
    for bench in suite.BENCHMARKS:
        assert all(key == "XLA_FLAGS" for key, _ in bench.env), bench.name
        assert bench.module.startswith(("benchmarks.", "experiments.")), bench.name


FAKE_BENCH = textwrap.dedent("""\
    import json, pathlib, sys, time
    args = dict(a.split("=", 1) for a in sys.argv[1:] if "=" in a)
    out = pathlib.Path(sys.argv[sys.argv.index("--out") + 1])
    mode = args["--mode"]
    print("fake says", mode, flush=True)
    if mode == "sleep":
        time.sleep(60)
    record = {"date": "2026-01-02", "card": "cpu", "bench": "hand_env", "git_sha": "abc1234",
              "command": "python -m benchmarks.hand_env --envs 2",
              "num_envs": 2, "touch": "92", "reset": "rounds", "spread_episodes": False,
              "steps_per_s": 10.0}
    if mode == "short":
        del record["steps_per_s"]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "2026-01-02-cpu.jsonl", "a") as f:
        f.write(json.dumps(record) + "\\n")
    sys.exit(3 if mode == "fail" else 0)
""")


@pytest.fixture
def fake_module(tmp_path, monkeypatch):
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "fake_bench.py").write_text(FAKE_BENCH)
    monkeypatch.setenv("PYTHONPATH", f"{folder}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    return tmp_path / "out"


@pytest.mark.parametrize("mode, status, records, detail", [
    ("ok", "ok", 1, ""),
    ("short", "failed", 1, "a hand_env record lacks steps_per_s"),
    ("fail", "failed", 1, "exit code 3"),
    ("sleep", "timed out", 0, "stopped after 2 s"),
])
def test_the_runner_checks_exit_code_records_and_time(fake_module, mode, status, records,
                                                      detail, tmp_path):
    bench = suite.Benchmark("fake", "fake_bench", (f"--mode={mode}",), 1, "stand-in", ("gpu",))
    lines = []

    class Sink:
        def write(self, text):
            lines.append(text)

        def flush(self):
            pass

    outcome = suite.run_one(bench, fake_module, 2.0, tmp_path / "cache", sink=Sink())
    assert (outcome.status, outcome.records, outcome.detail) == (status, records, detail)
    assert "[fake] fake says " + mode + "\n" in lines
    assert outcome.seconds < 30


def test_the_environment_of_a_benchmark(tmp_path):
    bench = _bench("x", 1, env=(("XLA_FLAGS", "--b=1"), ("OTHER", "y")), cache="warm")
    env = suite.child_env(bench, tmp_path, base={"XLA_FLAGS": "--a=0", "KEEP": "z"})
    assert env["XLA_FLAGS"] == "--a=0 --b=1" and env["OTHER"] == "y" and env["KEEP"] == "z"
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path)
    assert "JAX_COMPILATION_CACHE_DIR" not in suite.child_env(_bench("y", 1), tmp_path, base={})
    out = pathlib.Path("/r")
    assert _bench("z", 1, out_subdir="sub").command(out, "py") == \
        ["py", "-m", "fake_bench", "--name=z", "--out", "/r/sub"]
    placeholder = suite.Benchmark("p", "m", ("--dump={out}/hlo",), 1, "", ())
    assert placeholder.command(out, "py")[3:] == ["--dump=/r/hlo", "--out", "/r"]


def test_a_fresh_cache_is_emptied_and_a_warm_one_kept(fake_module, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "old-entry").write_text("x")
    warm = suite.Benchmark("w", "fake_bench", ("--mode=ok",), 1, "", (), cache="warm")
    suite.run_one(warm, fake_module, 20.0, cache)
    assert (cache / "old-entry").exists()
    fresh = dataclasses.replace(warm, cache="fresh")
    suite.run_one(fresh, fake_module, 20.0, cache)
    assert cache.is_dir() and not (cache / "old-entry").exists()
