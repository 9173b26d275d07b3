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
