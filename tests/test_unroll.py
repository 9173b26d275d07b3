"""``lax.scan`` unrolling (config.RSSMConfig.unroll, config.AgentConfig.imag_unroll): the same
results as the rolled scans, wired into the sequential scans of an update and a
validated config.

Unrolling only changes how a scan compiles (k steps per loop iteration), so everything is compared
at float32 to rtol 1e-5, atol 1e-6: the only differences allowed are XLA fusing the unrolled
steps differently (in practice the results here are bit-identical or within a few ulp).
Debug size, CPU, small batches; each update is traced and compiled once, shared by the tests.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import common, rssm_step
from envs_mjx.core import ActionSpec, ObsSpec, vector
from experiments import experiment as experiment_lib
from scaffolder_jax.dreamer import behavior
from scaffolder_jax.dreamer import config as config_lib
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.agent import Agent
from scaffolder_jax.dreamer.config import apply_overrides, make_agent_config
from scaffolder_jax.sizes import SIZES
from tests.test_agent import SMALL, H, T, random_batch

RTOL, ATOL = 1e-5, 1e-6
ACTION, EMBED = 2, 6
VECTOR_SPEC = ObsSpec.from_keys(obs=vector(3, "target"), flag=vector(2, "privileged"))


def assert_trees_close(got, want):
    """Same tree structure, every leaf within float tolerance (chex names the leaf that is not)."""
    chex.assert_trees_all_close(got, want, rtol=RTOL, atol=ATOL)


# --------------------------------------------------------------------------------------------
# (a) The RSSM scans and the lambda returns: unroll 4 equals unroll 1
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cells():
    """Two debug-size float32 RSSM cells (observe scans both world models jointly)."""
    s = SIZES["debug"]
    rssm = rssm_lib.RSSM(s.deter, s.rssm_units, s.stoch, s.classes)
    params = rssm_lib.init_params(rssm, jax.random.PRNGKey(0), ACTION, EMBED)
    return [(rssm, params), (rssm, jax.tree.map(lambda x: x * 0.7 + 0.1, params))]


def uniform(key, shape):
    return jax.random.uniform(key, shape, jnp.float32, 0.01, 0.99)


def test_observe_unrolled_equals_rolled_with_gradients(cells):
    rssm = cells[0][0]
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    batch, steps = 2, 7  # unroll 4: one unrolled iteration plus a remainder of 3
    embeds = [jax.random.normal(k, (batch, steps, EMBED)) for k in keys[:2]]
    actions = jax.random.uniform(keys[2], (batch, steps, ACTION), jnp.float32, -1, 1)
    is_first = jnp.zeros((batch, steps), bool).at[:, 0].set(True).at[0, 5].set(True)
    noises = [uniform(k, (batch, steps, rssm.stoch, rssm.classes)) for k in keys[3:]]

    def run(unroll, hoist, params, embeds, actions):
        outs = rssm_lib.observe([(rssm, params[0]), (rssm, params[1])], embeds, actions,
                                is_first, noises, unroll=unroll, hoist_weight_grads=hoist)
        total = sum(jnp.sum(post["deter"] ** 2) + jnp.sum(post["logit"] * prior)
                    for post, prior in outs)
        return total, outs

    params = [p for _, p in cells]
    results = {}
    # unroll 4, also with the weight gradients hoisted out of the unrolled loop
    for unroll, hoist in ((1, False), (4, False), (4, True)):
        fn = jax.jit(jax.value_and_grad(functools.partial(run, unroll, hoist),
                                        argnums=(0, 1, 2), has_aux=True))
        results[unroll, hoist] = fn(params, embeds, actions)
    (_, outs_ref), grads_ref = results[1, False]
    for key in ((4, False), (4, True)):
        (_, outs), grads = results[key]
        assert_trees_close(outs, outs_ref)
        for post, post_ref in ((o[0], r[0]) for o, r in zip(outs, outs_ref)):
            np.testing.assert_array_equal(post["stoch"], post_ref["stoch"])  # same samples
        assert_trees_close(grads, grads_ref)


def imagine_value_and_grads(rssm, params, horizon: int = 5, **options):
    """A rollout of ``horizon`` steps from 3 initial states under a fixed tanh policy, its scalar
    objective and the gradients w.r.t. the RSSM params and the policy weight:
    ((total, (states, actions, aux)), (params grads, weight grad)). ``options`` go to
    ``rssm.imagine`` (unroll, remat)."""
    starts = 3
    start = rssm_lib.initial_state(rssm, params, (starts,))
    shapes = rssm_lib.imagine_noise_shapes(rssm, starts, ACTION, horizon)
    keys = jax.random.split(jax.random.PRNGKey(1), len(shapes))
    noise = {name: uniform(k, shape) for k, (name, shape) in zip(keys, shapes.items())}
    weight = jax.random.normal(jax.random.PRNGKey(2), (rssm.deter, ACTION)) * 0.3

    def run(params, weight):
        def policy(state, u):
            return jnp.tanh(state["deter"] @ weight) + 0.1 * u, u.sum(-1)

        states, actions, aux = rssm_lib.imagine(rssm, params, start, policy, horizon, noise,
                                                **options)
        total = jnp.sum(states["deter"] ** 2) + jnp.sum(actions * aux[..., None])
        return total, (states, actions, aux)

    return jax.jit(jax.value_and_grad(run, argnums=(0, 1), has_aux=True))(params, weight)


def test_imagine_unrolled_equals_rolled_with_gradients(cells):
    rssm, params = cells[0]
    # horizon 5, unroll 4: one unrolled iteration plus a remainder of 1
    results = {unroll: imagine_value_and_grads(rssm, params, unroll=unroll) for unroll in (1, 4)}
    assert_trees_close(results[4], results[1])
    np.testing.assert_array_equal(results[4][0][1][0]["stoch"], results[1][0][1][0]["stoch"])


def test_lambda_returns_unrolled_equal_rolled():
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    horizon, n = 5, 4
    rewards = jax.random.normal(keys[0], (horizon, n))
    values = jax.random.normal(keys[1], (horizon + 1, n))
    conts = (jax.random.uniform(keys[2], (horizon + 1, n)) > 0.2).astype(jnp.float32)
    want = behavior.lambda_returns(rewards, values, conts, 0.997, 0.95)
    for unroll in (2, 4, 8):
        got = behavior.lambda_returns(rewards, values, conts, 0.997, 0.95, unroll=unroll)
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


# --------------------------------------------------------------------------------------------
# (b) One full Agent.update (scaffolder: joint observe, NLI for pi-, plain imagination for pi+)
# --------------------------------------------------------------------------------------------


def scans_in(jaxpr) -> list[tuple[int, int, bool]]:
    """(length, unroll, reverse) of every scan in ``jaxpr``, nested ones included."""
    found = []
    for eqn in getattr(jaxpr, "jaxpr", jaxpr).eqns:  # a ClosedJaxpr or a Jaxpr
        if eqn.primitive.name == "scan":
            found.append((eqn.params["length"], eqn.params["unroll"], eqn.params["reverse"]))
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                if hasattr(getattr(sub, "jaxpr", sub), "eqns"):
                    found += scans_in(sub)
    return found


def scaffolder(unroll: int) -> Agent:
    config = apply_overrides(make_agent_config("scaffolder", "debug"),
                             {**SMALL, "rssm.unroll": unroll, "imag_unroll": unroll})
    return Agent(config, VECTOR_SPEC, ActionSpec(ACTION))


# the tests that read update_run share its cache: one xdist worker (README runs pytest with
# --dist loadgroup), so each update compiles once
SHARES_UPDATE_RUN = pytest.mark.xdist_group("unroll-update_run")


@functools.cache
def update_inputs():
    """The initial state (unrolling changes no parameter), a batch and a key."""
    agent = scaffolder(1)
    return jax.jit(agent.init)(jax.random.PRNGKey(0)), random_batch(agent), jax.random.PRNGKey(1)


@functools.cache
def update_run(unroll: int):
    """(scans of the traced update, metrics of one update) with both unroll fields at
    ``unroll``, from the same initial state, batch and key. Compiling is most of this test file's
    time: each update compiles once."""
    agent = scaffolder(unroll)
    args = (*update_inputs(), 0)
    traced = jax.jit(agent.update).trace(*args)
    compiled = traced.lower().compile(compiler_options={"xla_backend_optimization_level": 0})
    _, metrics = compiled(*args)
    return scans_in(traced.jaxpr), jax.device_get(metrics)


@SHARES_UPDATE_RUN
def test_update_unrolled_equals_rolled():
    _, metrics = update_run(2)
    _, metrics_ref = update_run(1)
    assert set(metrics) == set(metrics_ref)
    losses = sorted(name for name in metrics if name.startswith("loss/"))
    assert {"loss/model", "loss/dyn", "loss/full_embed", "loss/actor", "loss/full_actor",
            "loss/critic", "loss/full_critic"} <= set(losses)
    for name in sorted(metrics):  # every metric, the losses among them
        np.testing.assert_allclose(metrics[name], metrics_ref[name], rtol=RTOL, atol=ATOL,
                                   err_msg=name)


@SHARES_UPDATE_RUN
def test_update_imagination_scans_are_unrolled():
    """Both rollouts over H (pi+'s and NLI; forward and backward) run ``imag_unroll`` steps
    per iteration; both lambda returns (forward and backward) are unrolled whole (H steps per
    iteration: elementwise only, so XLA fuses them). T = 8 and H = 3 tell the scans apart."""
    scans, _ = update_run(2)
    over_h = [scan for scan in scans if scan[0] == H]
    rollouts = [scan for scan in over_h if scan[1] == 2]
    returns = [scan for scan in over_h if scan[1] == H]
    assert len(rollouts) >= 2 and len(returns) >= 2, scans
    assert len(rollouts) + len(returns) == len(over_h), over_h
    assert {length for length, _, _ in scans} <= {T, H}, scans


@SHARES_UPDATE_RUN
def test_update_observe_scan_is_unrolled():
    scans, _ = update_run(2)
    over_t = [scan for scan in scans if scan[0] == T]
    assert over_t and {unroll for _, unroll, _ in over_t} == {2}, over_t


# --------------------------------------------------------------------------------------------
# (c) Validation and command-line overrides
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["rssm.unroll", "imag_unroll"])
@pytest.mark.parametrize("value", [-1, -16, 1.5, True, "2"])
def test_bad_unroll_is_rejected_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"{field} must be an integer >= 1.*got {value!r}"):
        apply_overrides(make_agent_config("scaffolder", "debug"), {field: value})


def test_unroll_defaults_and_good_values():
    config = make_agent_config("dreamerv3", "debug")
    assert (config.rssm.unroll, config.imag_unroll) == (0, 0)  # the backend's choice
    config = apply_overrides(config, {"rssm.unroll": 16, "imag_unroll": 15})
    assert (config.rssm.unroll, config.imag_unroll) == (16, 15)


def test_dotted_overrides_parse_unroll_as_int(capsys):
    base = ["--env=car_flag", "--size=debug", "--method=dreamerv3"]
    experiment = experiment_lib.parse_args(base + ["--agent.rssm.unroll=4", "--agent.imag_unroll=3"])
    assert experiment.agent.rssm.unroll == 4 and experiment.agent.imag_unroll == 3
    assert type(experiment.agent.rssm.unroll) is int
    with pytest.raises(SystemExit):  # not an integer: the override parser refuses it
        experiment_lib.parse_args(base + ["--agent.imag_unroll=1.5"])
    assert "not an integer" in capsys.readouterr().err
    # A negative integer parses, then the config refuses it: a usage error (exit 2) naming the
    # field.
    with pytest.raises(SystemExit) as error:
        experiment_lib.parse_args(base + ["--agent.rssm.unroll=-1"])
    assert error.value.code == 2
    assert "rssm.unroll must be an integer >= 1" in capsys.readouterr().err


def test_the_default_unroll_is_the_backends_choice():
    default = experiment_lib.parse_args(["--env=car_flag", "--size=debug", "--method=dreamerv3"]).agent
    assert default.rssm.unroll == default.imag_unroll == config_lib.AUTO_UNROLL
    assert config_lib.resolve_unroll(0, backend="gpu") == config_lib.GPU_UNROLL == 16
    assert config_lib.resolve_unroll(0, backend="cpu") == 1
    assert config_lib.resolve_unroll(3, backend="gpu") == config_lib.resolve_unroll(3) == 3
    # on this machine (a CPU) the scans run rolled
    assert config_lib.resolve_unroll(default.rssm.unroll) == 1


# --------------------------------------------------------------------------------------------
# benchmarks/rssm_step.py --unroll
# --------------------------------------------------------------------------------------------


def test_rssm_step_scans_take_the_unroll(cells):
    """The timed scans (forward and forward+backward) unroll as asked; traced, not compiled."""
    rssm, params = cells[0]
    for scan, embed, with_params in ((rssm_step.obs_scan, EMBED, True),
                                     (rssm_step.img_scan, None, False)):
        floats, rest = rssm_step.step_inputs(rssm, jax.random.PRNGKey(0), 5, 2, ACTION, embed)
        args = (params, rssm_lib.initial_state(rssm, params, (2,)), floats, rest)
        for fn in (scan(rssm, 4), rssm_step.forward_backward(scan(rssm, 4), with_params)):
            scans = scans_in(jax.make_jaxpr(fn)(*args))
            assert scans and {unroll for _, unroll, _ in scans} == {4}, scans


def test_rssm_step_records_and_table_per_unroll(tmp_path, capsys, monkeypatch):
    """One timing per (size, unroll), one record per method; the timing itself is replaced
    (tests/test_benchmarks_suite.py runs the real one at the default unroll)."""
    timed = []

    def fake_measure(config, action_size, embed_size, repeats, unroll=1):
        timed.append((config.size, unroll))
        return {f"{name}_step_{kind}": 10.0 * unroll
                for name in ("obs", "obs_pair", "img", "img_pair") for kind in ("us", "fwdbwd_us")}

    monkeypatch.setattr(rssm_step, "measure_size", fake_measure)
    records = rssm_step.main(["--sizes=debug,xsmall", "--unroll=1,4", "--repeats=1",
                              "--out", str(tmp_path)])
    assert timed == [("debug", 1), ("debug", 4), ("xsmall", 1), ("xsmall", 4)]
    assert [(r["size"], r["unroll"], r["method"]) for r in records] == [
        (size, unroll, method) for size in ("debug", "xsmall") for unroll in (1, 4)
        for method in ("scaffolder", "dreamerv3")]
    assert records[2]["obs_step_fwdbwd_us"] == 40.0
    assert len(common.results_path(tmp_path).read_text().splitlines()) == len(records)
    assert {r["hoist_weight_grads"] for r in records} == {True}  # as configured
    table = capsys.readouterr().out
    assert "| size | unroll | hoist_weight_grads | method |" in table
    assert "| debug | 4 | True | dreamerv3 |" in table


def test_rssm_step_times_each_weight_gradient_placement(tmp_path, monkeypatch):
    """--hoist_weight_grads=false,true: one timing per choice, with the choice in the config
    that is timed and in every record."""
    timed = []

    def fake_measure(config, action_size, embed_size, repeats, unroll=1):
        timed.append(config.rssm.hoist_weight_grads)
        return {f"{name}_step_{kind}": 10.0 for name in ("obs", "obs_pair", "img", "img_pair")
                for kind in ("us", "fwdbwd_us")}

    monkeypatch.setattr(rssm_step, "measure_size", fake_measure)
    records = rssm_step.main(["--sizes=debug", "--hoist_weight_grads=false,true",
                              "--methods=dreamerv3", "--out", str(tmp_path)])
    assert timed == [False, True]
    assert [r["hoist_weight_grads"] for r in records] == [False, True]


@pytest.mark.parametrize("text", ["yes", "true,true", ""])
def test_rssm_step_rejects_bad_hoist_choices(text, capsys):
    with pytest.raises(SystemExit) as exit_info:
        rssm_step.main(["--sizes=debug", f"--hoist_weight_grads={text}"])
    assert exit_info.value.code == 2 and "--hoist_weight_grads" in capsys.readouterr().err


@pytest.mark.parametrize("value", [1, "true", None])
def test_bad_hoist_weight_grads_is_rejected(value):
    with pytest.raises(ValueError, match=r"rssm.hoist_weight_grads must be true or false"):
        apply_overrides(make_agent_config("scaffolder", "debug"),
                        {"rssm.hoist_weight_grads": value})


@pytest.mark.parametrize("text", ["0", "1,x", "2,2", ""])
def test_rssm_step_rejects_bad_unroll(text, capsys):
    with pytest.raises(SystemExit) as exit_info:
        rssm_step.main(["--sizes=debug", f"--unroll={text}"])
    assert exit_info.value.code == 2 and "--unroll" in capsys.readouterr().err
