"""benchmarks/update_profile.py: scope paths and kernel attribution with a known answer (the
script's record at the debug size is checked in test_benchmarks_suite.py)."""

import jax
import jax.numpy as jnp
import pytest

from benchmarks import update_profile
from scaffolder_jax.dreamer.update import UPDATE_PHASES, phase


def test_scope_paths_strip_transforms_and_keep_only_update_scopes():
    path = update_profile.scope_path
    assert path("jit(update)/vmap(jvp(world_models))/jvp(observe)/while/body/dot_general") == (
        "world_models/observe", "forward")
    assert path("jit(update)/vmap(transpose(jvp(actor)))/imagine/vmap(Head)/mlp/h0/dot") == (
        "actor/imagine", "backward")
    assert path("jit(update)/vmap(jvp(Head))/mlp/h0") == ("other", "forward")
    assert path("") == ("other", "forward")


def test_a_phase_outside_the_list_is_refused():
    with pytest.raises(ValueError, match="unknown update phase 'nope'.*world_models"):
        phase("nope")
    assert phase("observe") is not None and "observe" in UPDATE_PHASES


def test_nested_events_count_once():
    events = [{"name": "while", "start_ns": 0, "duration_ns": 100},
              {"name": "a", "start_ns": 10, "duration_ns": 20},
              {"name": "b", "start_ns": 40, "duration_ns": 20},
              {"name": "c", "start_ns": 200, "duration_ns": 5}]
    assert [e["name"] for e in update_profile.kernel_leaves(events)] == ["a", "b", "c"]
    assert update_profile.busy_ns(events) == 105
    assert update_profile.busy_ns(events[1:]) == 45


def test_kernels_of_one_graph_that_overlap_their_successor_all_count():
    """A CUDA graph's kernels are stamped so that each starts a little before the previous
    one ends: overlap is not nesting, and every kernel stays (a filter that dropped them kept
    about one kernel in six of a large update's on an H200)."""
    events = [{"name": f"k{i}", "start_ns": 1000 * i, "duration_ns": 1200} for i in range(5)]
    assert [e["name"] for e in update_profile.kernel_leaves(events)] == [e["name"] for e in events]
    assert update_profile.busy_ns(events) == 4000 + 1200
    # an event that holds the next one whole is still a parent, and goes
    nested = [{"name": "loop", "start_ns": 0, "duration_ns": 5000}, *events[:2]]
    assert [e["name"] for e in update_profile.kernel_leaves(nested)] == ["k0", "k1"]


def test_kernel_families_by_name():
    kind = update_profile.kernel_kind
    assert kind("nvjet_sm90_tst_128x128_64x6_1x2_h_bz_NTT") == "library_gemm"
    assert kind("gemm_fusion_dot_1900") == "triton_gemm"
    assert kind("input_concatenate_reduce_fusion_1") == "reduction_fusion"
    assert kind("loop_add_fusion_75") == "elementwise_fusion"
    assert kind("memcpy32_post") == "copy_or_memset"
    assert kind("sort_4") == "other"
    kernels = [{"name": "loop_add_fusion_1", "duration_ns": 3000},
               {"name": "loop_mul_fusion_2", "duration_ns": 1000},
               {"name": "input_reduce_fusion", "duration_ns": 8000}]
    table = update_profile.kinds_table(kernels, iters=2)
    assert table == [
        {"kind": "reduction_fusion", "ms": 0.004, "kernels": 0.5, "mean_us": 8.0},
        {"kind": "elementwise_fusion", "ms": 0.002, "kernels": 1.0, "mean_us": 2.0}]


def test_a_large_matmul_scope_takes_the_time_of_a_traced_program():
    """Known answer: one scope multiplies 384x384 matrices eight times, the other negates
    eight numbers; the trace must put most of the time, and every matmul, in the first."""
    def program(x, y):
        with jax.named_scope("big"):
            for _ in range(8):
                x = jnp.tanh(x @ x)
        with jax.named_scope("small"):
            y = -y
        return x, y

    compiled = jax.jit(program).lower(jnp.ones((384, 384)) / 384, jnp.ones(8)).compile()
    state = (jnp.ones((384, 384)) / 384, jnp.ones(8))
    step = lambda s: compiled(*s)  # noqa: E731
    jax.block_until_ready(step(state))
    _, profile, wall_s = update_profile.trace(step, state, iters=3)
    instructions = update_profile.hlo_instructions(compiled.as_text())
    assert any(info["matmul"] for info in instructions.values())
    summary = update_profile.attribute(update_profile.kernel_events(profile), instructions, 3,
                                       phases=("big", "small"))
    by_phase = {row["phase"]: row for row in summary["phases"]}
    assert by_phase["big"]["share"] > 0.5
    assert by_phase["big"]["matmul_ms"] > 0
    assert by_phase.get("small", {"matmul_ms": 0.0})["matmul_ms"] == 0
    assert "unmatched" not in by_phase
    assert 0 < summary["busy_ms"] <= 1e3 * wall_s * 1.01
    assert summary["matmul_ms"] <= summary["device_ms"] + 1e-9
    assert sum(row["kernels"] for row in summary["kinds"]) == pytest.approx(summary["kernels"])


def test_a_kept_trace_reads_back_to_the_same_summary(tmp_path):
    """--keep_trace's files give the summary of the live trace again, phases included."""
    def program(x):
        with jax.named_scope("big"):
            return jnp.tanh(x @ x)

    compiled = jax.jit(program).lower(jnp.ones((256, 256))).compile()
    step = lambda x: compiled(x)  # noqa: E731
    x = jax.block_until_ready(step(jnp.ones((256, 256)) / 256))
    kept, hlo = str(tmp_path / "t.xplane.pb.gz"), str(tmp_path / "t.hlo.txt")
    _, profile, _ = update_profile.trace(step, x, iters=2, keep_as=kept)
    (tmp_path / "t.hlo.txt").write_text(compiled.as_text())
    instructions = update_profile.hlo_instructions(compiled.as_text())
    live = update_profile.attribute(update_profile.kernel_events(profile), instructions, 2,
                                    phases=UPDATE_PHASES)
    again = update_profile.from_trace(kept, 2, hlo)
    assert again["kernels"] == live["kernels"] > 0
    assert again["device_ms"] == pytest.approx(live["device_ms"])
    assert again["phases"] == live["phases"]


def test_an_override_outside_the_agent_config_is_refused():
    from experiments.settings import UsageError

    with pytest.raises(UsageError, match="unknown field 'nope'.*valid fields: .*rssm"):
        update_profile.main(["--env=blind_nav", "--size=debug", "--out=/tmp/unused",
                             "--agent.nope=1"])
    with pytest.raises(UsageError, match="only agent"):
        update_profile.main(["--env=blind_nav", "--size=debug", "--out=/tmp/unused",
                             "--run.num_envs=4"])


def test_without_a_trace_the_record_keeps_the_update_time(monkeypatch):
    """A host whose profiler cannot trace still gets the update's own time, and says why."""
    import types

    def step(state, batch, key, env_step):
        return state @ state / 64.0, batch

    args = (jnp.eye(64), jnp.zeros(2), jnp.zeros(2), jnp.zeros(()))
    compiled = jax.jit(step).lower(*args).compile()
    config = types.SimpleNamespace(size="tiny", batch_size=2, batch_length=3, imag_horizon=4)
    monkeypatch.setattr(update_profile, "compiled_update",
                        lambda *a, **k: (None, config, None, compiled, args, 0.5))

    def no_trace(*a, **k):
        raise RuntimeError("no CUPTI here")

    monkeypatch.setattr(update_profile, "trace", no_trace)
    record = update_profile.measure("blind_nav", "scaffolder", "tiny", 1, "float32", 3, 5)
    assert record["profile_error"] == "no CUPTI here" and "phases" not in record
    assert record["wall_ms"] == record["untraced_ms"] > 0
    assert "no trace: no CUPTI here" in update_profile.report(record)
