"""Every method preset end to end (debug size, float32), gradient flow, NLI, vmap, NaN guard.

Compiling a full update on CPU is the expensive part, so each preset compiles its update exactly
once, inside one test, and every check for that preset reuses it. Compiles use XLA's backend
optimisation level 0: same numerics, about half the compile time.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import registry
from envs_mjx.core import ActionSpec, ObsSpec, image, vector
from scaffolder_jax import dists
from scaffolder_jax.dreamer import behavior
from scaffolder_jax.dreamer import imagine as imagine_lib
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.actor_losses import target_actor_loss
from scaffolder_jax.dreamer.agent import Agent
from scaffolder_jax.dreamer.config import METHODS, apply_overrides, make_agent_config

B, T, H = 2, 8, 3
SMALL = {"precision": "float32", "batch_size": B, "batch_length": T, "imag_horizon": H,
         "budget": 1000}
# target vector, privileged vector and privileged 16x16 image (a tiny blind_pick)
IMAGE_SPEC = ObsSpec.from_keys(obs=vector(3, "target"), flag=vector(2, "privileged"),
                               cam=image(16, 16, "privileged"))


def compile_cpu(fn, *args):
    return jax.jit(fn).lower(*args).compile(
        compiler_options={"xla_backend_optimization_level": 0})


def env_specs(name):
    if name == "image":
        return IMAGE_SPEC, ActionSpec(2)
    env = registry.make(name)
    return env.obs_spec, env.action_spec


def make_agent(method, specs="image", **overrides):
    obs_spec, action_spec = env_specs(specs)
    config = apply_overrides(make_agent_config(method, "debug"), {**SMALL, **overrides})
    return Agent(config, obs_spec, action_spec)


def random_obs(spec, shape, rng):
    obs = {}
    for stream, key, ks in spec.items():
        if ks.kind == "image":
            value = rng.integers(0, 256, size=shape + ks.shape).astype(np.uint8)
        else:
            value = (rng.normal(size=shape + ks.shape) * 2.0).astype(np.float32)
        obs.setdefault(stream, {})[key] = jnp.asarray(value)
    for stream in ("target", "privileged"):
        obs.setdefault(stream, {})
    return obs


def random_batch(agent, seed=0):
    rng = np.random.default_rng(seed)
    spec, size = agent.action_spec, agent.action_spec.size
    if spec.discrete:
        action = np.eye(size, dtype=np.float32)[rng.integers(0, size, (B, T))]
    else:
        action = rng.uniform(-1, 1, (B, T, size)).astype(np.float32)
    is_first = np.zeros((B, T), bool)
    is_first[:, 0] = is_first[0, 5] = True
    is_terminal = np.zeros((B, T), bool)
    is_terminal[0, 4] = is_terminal[1, 6] = True
    return {"obs": random_obs(agent.obs_spec, (B, T), rng), "action": jnp.asarray(action),
            "reward": jnp.asarray(rng.normal(size=(B, T)).astype(np.float32)),
            "is_first": jnp.asarray(is_first), "is_last": jnp.asarray(is_terminal),
            "is_terminal": jnp.asarray(is_terminal)}


def zero_privileged(batch):
    obs = dict(batch["obs"])
    obs["privileged"] = jax.tree.map(jnp.zeros_like, obs["privileged"])
    return {**batch, "obs": obs}


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def changed(before, after, names):
    return {n for n in names if not leaves_equal(before[n], after[n])}


def differing(m1, m2, names):
    """The metrics among ``names`` whose values differ between two runs."""
    return {n: (float(m1[n]), float(m2[n])) for n in names
            if not np.isclose(m1[n], m2[n], rtol=1e-6, atol=1e-7)}


# --------------------------------------------------------------------------------------------
# Every preset: build, 3 updates, finite metrics, the NaN guard, and its switches
# --------------------------------------------------------------------------------------------

PRESET_SPECS = {"scaffolder": "image", "dreamerv3": "image", "dreamerv3_privileged": "car_flag",
                "informed_dreamer": "car_flag", "dreamerv3_bc": "bumps_2d",
                "guided_obs": "image", "no_scaff_wm": "car_flag",
                "no_scaff_critic": "bumps_2d", "no_scaff_explore": "car_flag",
                "no_scaff_repr": "car_flag"}
assert set(PRESET_SPECS) == set(METHODS)
# one preset runs at the default precision (bfloat16 compute, float32 params and losses);
# scaffolder's observe keeps its weight gradients in the scan (rssm.hoist_weight_grads off:
# plain autodiff; every other test runs the default, and test_nets checks both give the same
# gradients)
PRESET_OVERRIDES = {"informed_dreamer": {"precision": "bfloat16"},
                    "scaffolder": {"rssm.hoist_weight_grads": False}}


def actor_probe(agent, params, seed=0):
    """π⁻'s actor loss as a function of all params, from fixed random start states."""
    r, n = agent.config.rssm, 4
    rng = np.random.default_rng(seed)

    def state():
        stoch = np.eye(r.classes, dtype=np.float32)[rng.integers(0, r.classes, (n, r.stoch))]
        return {"deter": jnp.asarray(rng.normal(size=(n, r.deter)).astype(np.float32)),
                "stoch": jnp.asarray(stoch), "logit": jnp.zeros((n, r.stoch, r.classes))}

    starts = {"post": state(), "full_post": state()}
    shapes = agent.update_noise_shapes(1, n)
    noise = dists.uniform_noise(jax.random.PRNGKey(seed),
                                {k[5:]: v for k, v in shapes.items() if k.startswith("imag/")})

    def probe(params):
        loss, (_, returns, _, _) = target_actor_loss(
            agent, params["actor"], params, starts, jnp.zeros(n, bool), dists.retnorm_init(), noise)
        return loss, returns

    return compile_cpu(probe, params)


def perturb(params, path):
    """Add a fixed pattern (amplitude 0.5, different per element) to every leaf under
    params[path[0]][path[1]]..."""
    params = jax.tree.map(lambda x: x, params)
    node = params
    for name in path[:-1]:
        node[name] = dict(node[name])
        node = node[name]
    pattern = lambda x: 0.5 * jnp.sin(1.7 * jnp.arange(x.size) + 0.3).reshape(x.shape)  # noqa
    node[path[-1]] = jax.tree.map(lambda x: x + pattern(x), node[path[-1]])
    return params


def probe_reacts(probe, params, path):
    base = probe(params)[1]
    return not np.allclose(base, probe(perturb(params, path))[1])


def check_scaffolder(agent, ts, update, batch, metrics):
    # o⁺ changes only the scaffolded WM's inputs and D⁻'s privileged targets.
    _, zeroed = update(ts, zero_privileged(batch), jax.random.PRNGKey(7))
    _, base = update(ts, batch, jax.random.PRNGKey(7))
    assert not differing(base, zeroed, ["loss/dyn", "loss/rep", "loss/dec_obs"])
    assert differing(base, zeroed, ["loss/dec_flag", "loss/full_dyn", "loss/full_embed"])
    # critic v(s⁻, s⁺); NLI uses R⁺ and the embed head, never R⁻ or C⁻
    r = agent.config.rssm
    assert ts.params["critic"]["mlp"]["h0"]["kernel"].shape[0] == 2 * (r.deter + r.stoch * r.classes)
    probe, params = actor_probe(agent, ts.params), ts.params
    assert probe_reacts(probe, params, ("full_wm", "reward"))
    assert probe_reacts(probe, params, ("full_wm", "embed"))
    assert probe_reacts(probe, params, ("critic",))
    assert not probe_reacts(probe, params, ("wm", "reward"))
    assert not probe_reacts(probe, params, ("wm", "cont"))
    assert not probe_reacts(probe, params, ("full_actor",))
    check_acting(agent, ts, batch)


def check_acting(agent, ts, batch):
    act = compile_cpu(agent.act, ts, agent.initial_carry(B), jax.tree.map(
        lambda x: x[:, 0], batch["obs"]), jnp.ones(B, bool), jax.random.PRNGKey(0),
        jnp.zeros(B, bool))
    obs = jax.tree.map(lambda x: x[:, 0], batch["obs"])
    carry, key, first = agent.initial_carry(B), jax.random.PRNGKey(3), jnp.ones(B, bool)
    c_target, a_target = act(ts, carry, obs, first, key, jnp.zeros(B, bool))
    c_explore, a_explore = act(ts, carry, obs, first, key, jnp.ones(B, bool))
    _, a_mixed = act(ts, carry, obs, first, key, jnp.array([True, False]))
    assert a_target.shape == (B, agent.action_spec.size) and a_target.dtype == jnp.float32
    assert not np.allclose(a_target, a_explore)
    np.testing.assert_array_equal(a_mixed[0], a_explore[0])
    np.testing.assert_array_equal(a_mixed[1], a_target[1])
    np.testing.assert_array_equal(c_explore["action"], a_explore)
    # both RSSMs are stepped whichever actor acts; is_first resets to the learned initial state
    np.testing.assert_array_equal(c_target["state"]["deter"], c_explore["state"]["deter"])
    np.testing.assert_array_equal(c_target["full_state"]["deter"],
                                  c_explore["full_state"]["deter"])
    junk = jax.tree.map(lambda x: x + 3.0, c_target)
    c_reset, _ = act(ts, junk, obs, first, key, jnp.zeros(B, bool))
    np.testing.assert_allclose(c_reset["state"]["deter"], c_target["state"]["deter"], rtol=1e-6)
    c_next, _ = act(ts, c_target, obs, jnp.zeros(B, bool), key, jnp.zeros(B, bool))
    assert not np.allclose(c_next["state"]["deter"], c_target["state"]["deter"])


def check_dreamerv3(agent, ts, update, batch, metrics):
    # never reads privileged keys: zeroing them changes no metric and no parameter
    ts1, m1 = update(ts, batch, jax.random.PRNGKey(7))
    ts2, m2 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7))
    assert not differing(m1, m2, m1) and leaves_equal(ts1.params, ts2.params)
    assert set(ts.params) == {"wm", "actor", "critic"}
    assert not any(k.startswith("loss/full_") for k in metrics)


def check_privileged(agent, ts, update, batch, metrics):
    _, m1 = update(ts, batch, jax.random.PRNGKey(7))
    _, m2 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7))
    # o⁺ in and out: the privileged values shape the posterior and are reconstructed
    assert set(differing(m1, m2, ["loss/dyn", "loss/dec_flag_side"])) == {
        "loss/dyn", "loss/dec_flag_side"}
    assert agent.method.eval_obs == "full"


def check_informed(agent, ts, update, batch, metrics):
    # o⁻ in, o⁺ out: privileged values change only their own reconstruction term
    _, m1 = update(ts, batch, jax.random.PRNGKey(7))
    _, m2 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7))
    assert not differing(m1, m2, ["loss/dyn", "loss/rep", "loss/reward", "loss/cont",
                                     "loss/dec_obs"])
    assert differing(m1, m2, ["loss/dec_flag_side"])


def check_bc(agent, ts, update, batch, metrics):
    assert "loss/bc" in metrics and "full_model" in ts.opt and "embed" not in ts.params["full_wm"]
    assert set(k for k in metrics if k.startswith("loss/dec_")) == {"loss/dec_obs"}
    probe, params = actor_probe(agent, ts.params), ts.params
    assert probe_reacts(probe, params, ("wm", "reward"))         # imagined in the target WM
    assert not probe_reacts(probe, params, ("full_wm", "reward"))
    loss = probe(params)[0]                                      # the BC term reads π⁺
    assert not np.isclose(loss, probe(perturb(params, ("full_actor",)))[0])


def check_guided(agent, ts, update, batch, metrics):
    assert float(metrics[0]["guided/p_keep"]) == 1.0
    # by 50% of the budget the privileged inputs are gone: zeroing them changes nothing
    late = agent.config.budget // 2
    _, m1 = update(ts, batch, jax.random.PRNGKey(7), late)
    _, m2 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7), late)
    assert float(m1["guided/p_keep"]) == 0.0 and not differing(m1, m2, m1)
    # early on they are read and reconstructed
    _, m3 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7), 0)
    _, m4 = update(ts, batch, jax.random.PRNGKey(7), 0)
    assert differing(m3, m4, ["loss/dyn", "loss/dec_flag"])
    assert float(m1["loss/dec_flag"]) == 0.0 and float(m1["loss/dec_cam"]) == 0.0
    assert float(agent.keep_probability(agent.config.budget // 4)) == pytest.approx(0.5)
    obs = jax.tree.map(lambda x: x[:, 0], batch["obs"])
    for policy, expected in (("target", True), ("eval", False)):
        act = jax.jit(functools.partial(agent.act, policy=policy))
        carry, _ = act(ts, agent.initial_carry(B), obs, jnp.ones(B, bool), jax.random.PRNGKey(0))
        np.testing.assert_array_equal(carry["keep"], expected)


def check_no_scaff_wm(agent, ts, update, batch, metrics):
    probe, params = actor_probe(agent, ts.params), ts.params
    assert probe_reacts(probe, params, ("wm", "reward"))
    assert not probe_reacts(probe, params, ("full_wm",))
    assert "loss/full_actor" in metrics and "embed" in ts.params["full_wm"]


def check_no_scaff_critic(agent, ts, update, batch, metrics):
    r = agent.config.rssm
    assert ts.params["critic"]["mlp"]["h0"]["kernel"].shape[0] == r.deter + r.stoch * r.classes
    probe, params = actor_probe(agent, ts.params), ts.params
    assert probe_reacts(probe, params, ("full_wm", "reward"))    # NLI, R⁺ and C⁺ are kept
    assert not probe_reacts(probe, params, ("wm", "reward"))


def check_no_scaff_explore(agent, ts, update, batch, metrics):
    assert "full_actor" not in ts.params and "full_critic" not in ts.params
    assert "loss/full_actor" not in metrics and "loss/full_embed" in metrics
    assert not agent.has_explore_policy


def check_no_scaff_repr(agent, ts, update, batch, metrics):
    assert {k for k in metrics if k.startswith("loss/dec_")} == {"loss/dec_obs"}
    assert "loss/full_dec_flag_side" in metrics
    _, m1 = update(ts, batch, jax.random.PRNGKey(7))
    _, m2 = update(ts, zero_privileged(batch), jax.random.PRNGKey(7))
    assert not differing(m1, m2, ["loss/dyn", "loss/dec_obs", "loss/reward"])
    assert differing(m1, m2, ["loss/full_dyn"])


CHECKS = {"scaffolder": check_scaffolder, "dreamerv3": check_dreamerv3,
          "dreamerv3_privileged": check_privileged, "informed_dreamer": check_informed,
          "dreamerv3_bc": check_bc, "guided_obs": check_guided, "no_scaff_wm": check_no_scaff_wm,
          "no_scaff_critic": check_no_scaff_critic, "no_scaff_explore": check_no_scaff_explore,
          "no_scaff_repr": check_no_scaff_repr}


def _shares_preset_run(method):
    """The tests that read ``preset_run(method)`` share its cache: one xdist worker (README
    runs pytest with --dist loadgroup), so the preset compiles once."""
    return pytest.mark.xdist_group(f"preset-{method}")


@functools.cache
def preset_run(method):
    """(agent, compiled init, initial state, update, batch, state after 3 updates, metrics)."""
    agent = make_agent(method, PRESET_SPECS[method], **PRESET_OVERRIDES.get(method, {}))
    init = compile_cpu(agent.init, jax.random.PRNGKey(0))
    ts0 = init(jax.random.PRNGKey(0))
    batch = random_batch(agent)
    compiled = compile_cpu(agent.update, ts0, batch, jax.random.PRNGKey(0), 0)

    def update(ts, batch, key, env_step=0):
        return compiled(ts, batch, key, env_step)

    update.hlo_text = compiled.as_text

    ts, all_metrics = ts0, []
    for i in range(3):
        ts, metrics = update(ts, random_batch(agent, seed=i), jax.random.PRNGKey(i), 0)
        all_metrics.append(metrics)
    return agent, init, ts0, update, batch, ts, all_metrics


@pytest.mark.parametrize("method", [pytest.param(method, marks=_shares_preset_run(method))
                                    for method in METHODS])
def test_preset(method):
    agent, _, ts0, update, batch, ts, all_metrics = preset_run(method)
    for metrics in all_metrics:
        bad = {k: float(v) for k, v in metrics.items() if not np.isfinite(v)}
        assert not bad, bad
        assert float(metrics["nonfinite"]) == 0.0
    metrics = all_metrics[-1]
    for term in ("dyn", "rep", "reward", "cont", "model", "actor", "critic"):
        assert f"loss/{term}" in metrics
    assert int(ts.updates) == 3 and int(ts.skipped) == 0
    assert changed(ts0.params, ts.params, ts.params) == set(ts.params)
    assert {x.dtype for x in jax.tree.leaves(ts.params)} == {jnp.dtype(jnp.float32)}
    assert "actor/return_mean" in metrics and "actor/entropy" in metrics
    assert "actor/adv_std" in metrics and "grad_norm/model" in metrics
    # NaN in a loss is flagged and the update is discarded
    nan_batch = {**batch, "reward": batch["reward"].at[0, 3].set(jnp.nan)}
    bad_ts, bad_metrics = update(ts, nan_batch, jax.random.PRNGKey(9), 0)
    assert float(bad_metrics["nonfinite"]) == 1.0
    assert leaves_equal(bad_ts.params, ts.params) and leaves_equal(bad_ts.opt, ts.opt)
    assert int(bad_ts.updates) == 3 and int(bad_ts.skipped) == 1
    # one is_finite per checked loss and gradient norm: XLA has not copied the check into the
    # fusions that select each parameter (agent._commit's barrier)
    checked = sum(name.startswith(("loss/", "grad_norm/")) for name in metrics)
    assert update.hlo_text().count(" is-finite(") <= checked
    CHECKS[method](agent, ts, update, batch, all_metrics if method == "guided_obs" else metrics)


@_shares_preset_run("scaffolder")
def test_one_rollout_scan_for_both_actors_equals_two_actor_steps():
    """π⁺ and π⁻ (NLI) imagined in one scan (config imag_fused, the default) update every
    parameter as the two actor steps one after the other do, with two fewer while loops (one
    rollout forward, one backward)."""
    agent, _, ts0, update, batch, _, _ = preset_run("scaffolder")
    separate = make_agent("scaffolder", PRESET_SPECS["scaffolder"],
                          **PRESET_OVERRIDES["scaffolder"], imag_fused=False)
    assert agent.fuses_actor_steps and not separate.fuses_actor_steps
    key = jax.random.PRNGKey(3)
    separate_update = compile_cpu(separate.update, ts0, batch, key, 0)
    fused_ts, fused_metrics = update(ts0, batch, key, 0)
    ts, metrics = separate_update(ts0, batch, key, 0)
    assert set(fused_metrics) == set(metrics)
    for name in metrics:
        np.testing.assert_allclose(fused_metrics[name], metrics[name], rtol=1e-5, atol=1e-6,
                                   err_msg=name)
    for a, b in zip(jax.tree.leaves(fused_ts), jax.tree.leaves(ts)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert not leaves_equal(ts.params["full_actor"], ts0.params["full_actor"])
    loops = lambda text: text.count(" while(")  # noqa: E731
    assert loops(update.hlo_text()) == loops(separate_update.as_text()) - 2


@_shares_preset_run("no_scaff_explore")
def test_vmap_over_seeds_equals_separate_runs():
    agent, init, _, update, _, _, _ = preset_run("no_scaff_explore")
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    states = [init(k) for k in keys]
    batches = [random_batch(agent, seed=10 + i) for i in range(2)]
    stack = lambda *xs: jnp.stack(xs)  # noqa: E731
    vmapped = compile_cpu(jax.vmap(agent.update), jax.tree.map(stack, *states),
                          jax.tree.map(stack, *batches), keys, jnp.zeros(2, jnp.int32))
    vts, vmetrics = vmapped(jax.tree.map(stack, *states), jax.tree.map(stack, *batches), keys,
                            jnp.zeros(2, jnp.int32))
    for i in range(2):
        ts, metrics = update(states[i], batches[i], keys[i], 0)
        for name in metrics:
            np.testing.assert_allclose(vmetrics[name][i], metrics[name], rtol=2e-4, atol=1e-5,
                                       err_msg=name)
        for a, b in zip(jax.tree.leaves(vts.params), jax.tree.leaves(ts.params)):
            np.testing.assert_allclose(a[i], b, rtol=2e-4, atol=1e-6)
    # the two seeds really are different runs
    assert not np.allclose(vmetrics["loss/model"][0], vmetrics["loss/model"][1])
    # init and act vmap the same way
    vstates = compile_cpu(jax.vmap(agent.init), keys)(keys)
    assert leaves_equal(vstates, jax.tree.map(stack, *states))
    obs = jax.tree.map(lambda x: x[:, :, 0], jax.tree.map(stack, *batches)["obs"])
    carry = jax.tree.map(stack, *[agent.initial_carry(B)] * 2)
    first, policy = jnp.ones((2, B), bool), jnp.zeros((2, B), bool)
    args = (vstates, carry, obs, first, keys, policy)
    vcarry, vaction = compile_cpu(jax.vmap(agent.act), *args)(*args)
    act = jax.jit(agent.act)
    for i in range(2):
        _, action = act(*jax.tree.map(lambda x: x[i], args))
        np.testing.assert_allclose(vaction[i], action, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Gradient flow
# --------------------------------------------------------------------------------------------


def nonzero_paths(grads):
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    return {jax.tree_util.keystr(path[:2]) for path, g in flat if np.abs(np.asarray(g)).max() > 0}


def test_embed_head_trains_only_itself():
    zero = {f"loss_scales.{k}": 0.0 for k in ("dyn", "rep", "image", "vector", "reward", "cont")}
    agent = make_agent("scaffolder", "image", **zero)
    ts = compile_cpu(agent.init, jax.random.PRNGKey(0))(jax.random.PRNGKey(0))
    data = agent.preprocess(random_batch(agent))
    noise = dists.uniform_noise(jax.random.PRNGKey(1), agent.update_noise_shapes(B, T))
    model = {"wm": ts.params["wm"], "full_wm": ts.params["full_wm"]}
    grad_fn = jax.grad(lambda p: agent.model_loss(p, data, None,
                                                  [noise["post"], noise["full_post"]])[0])
    grads = compile_cpu(grad_fn, model)(model)
    # only the embed head receives gradient: neither encoder, RSSM nor any other head
    assert nonzero_paths(grads) == {"['full_wm']['embed']"}


def test_reinforce_actor_loss_reaches_only_the_actor():
    agent = make_agent("scaffolder", "bumps_2d")
    assert agent.actor.grad == "reinforce"
    grads, updated = _actor_grads_and_step(agent)
    assert nonzero_paths(grads) == {"['actor']['mlp']", "['actor']['out']"}
    assert updated == {"actor"}


def test_backprop_actor_loss_flows_through_nli_but_updates_only_the_actor():
    agent = make_agent("scaffolder", "car_flag")
    assert agent.actor.grad == "backprop"
    grads, updated = _actor_grads_and_step(agent)
    reached = nonzero_paths(grads)
    # the return is differentiated through both GRUs, the scaffolded prior, the embed head,
    # the target posterior, R⁺ and v (docs/algorithm.md §4.2) ...
    for path in ("['full_wm']['rssm']", "['full_wm']['embed']", "['full_wm']['reward']",
                 "['wm']['rssm']", "['critic']['mlp']", "['actor']['mlp']"):
        assert path in reached, (path, reached)
    # ... but never through R⁻, C⁻, C⁺ (hard mode) or the encoders (starts are replay states)
    for path in ("['wm']['reward']", "['wm']['cont']", "['full_wm']['cont']",
                 "['wm']['encoder']", "['full_wm']['encoder']", "['full_actor']['mlp']"):
        assert path not in reached, path
    # and the actor's optimiser step changes the actor only
    assert updated == {"actor"}


def _rollout_state_tangent(agent):
    """Largest tangent of NLI's imagined states w.r.t. π⁻'s params (a random direction)."""
    ts = compile_cpu(agent.init, jax.random.PRNGKey(0))(jax.random.PRNGKey(0))
    params, n = ts.params, 4
    start = rssm_lib.initial_state(agent.wm.rssm, params["wm"]["rssm"], (n,))
    shapes = agent.update_noise_shapes(1, n)
    noise = dists.uniform_noise(jax.random.PRNGKey(2), {k[5:]: v for k, v in shapes.items()
                                                        if k.startswith("imag/")})

    def states(actor_params):
        traj, _, _ = imagine_lib.imagine_nested(
            agent.wm, params["wm"], agent.full_wm, params["full_wm"], agent.actor, actor_params,
            start, jax.tree.map(jnp.copy, start), jnp.zeros(n, bool), H, noise, 0.99)
        return traj["deter"], traj["full_deter"]

    direction = jax.tree.map(jnp.ones_like, params["actor"])
    tangents = jax.jit(lambda p: jax.jvp(states, (p,), (direction,))[1])(params["actor"])
    return max(float(np.abs(np.asarray(t)).max()) for t in tangents)


def test_reinforce_rollout_states_carry_no_actor_tangent():
    """A REINFORCE actor's loss never differentiates the imagined states, so they must not
    depend differentiably on its params (else autodiff runs a backward pass through every
    imagined RSSM step for nothing); a backprop actor's gradient needs exactly that path."""
    assert _rollout_state_tangent(make_agent("scaffolder", "bumps_2d")) == 0.0
    assert _rollout_state_tangent(make_agent("scaffolder", "car_flag")) > 0.0


def _actor_grads_and_step(agent):
    """Gradient of π⁻'s loss w.r.t. every param, and which params π⁻'s update step changes."""
    ts = compile_cpu(agent.init, jax.random.PRNGKey(0))(jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: x + 0.05 * jnp.sign(x + 0.1), ts.params)  # non-zero heads
    n = 4
    start = rssm_lib.initial_state(agent.wm.rssm, params["wm"]["rssm"], (n,))
    starts = {"post": start, "full_post": jax.tree.map(jnp.copy, start)}
    shapes = agent.update_noise_shapes(1, n)
    noise = dists.uniform_noise(jax.random.PRNGKey(2), {k[5:]: v for k, v in shapes.items()
                                                        if k.startswith("imag/")})

    def grads_and_step(params):
        def loss(actor_params, params):
            return target_actor_loss(agent, actor_params, params, starts, jnp.zeros(n, bool),
                                     dists.retnorm_init(), noise)

        grads = jax.grad(lambda p: loss(p["actor"], p)[0])(params)
        step, _, _ = agent._actor_step("actor", lambda a: loss(a, params), params, dict(ts.opt))
        return grads, {**params, **step.params}

    grads, stepped = compile_cpu(grads_and_step, params)(params)
    return grads, changed(params, stepped, params)


def test_critic_targets_and_states_carry_no_gradient():
    agent = make_agent("dreamerv3", "car_flag")
    params = agent.init(jax.random.PRNGKey(0)).params
    rng = np.random.default_rng(0)
    r = agent.config.rssm
    traj = {"deter": jnp.asarray(rng.normal(size=(H + 1, 5, r.deter)), jnp.float32),
            "stoch": jnp.asarray(rng.uniform(size=(H + 1, 5, r.stoch, r.classes)), jnp.float32),
            "weight": jnp.asarray(rng.uniform(size=(H + 1, 5)), jnp.float32)}
    returns = jnp.asarray(rng.normal(size=(H, 5)), jnp.float32)

    def loss(critic_params, traj, returns):
        return behavior.critic_loss(agent.critic, agent.config, critic_params, params["critic"],
                                    traj, returns)[0]

    g_params, g_traj, g_returns = jax.jit(jax.grad(loss, (0, 1, 2)))(params["critic"], traj,
                                                                      returns)
    assert max(np.abs(np.asarray(g)).max() for g in jax.tree.leaves(g_params)) > 0
    for g in jax.tree.leaves((g_traj, g_returns)):
        np.testing.assert_array_equal(g, 0.0)


# --------------------------------------------------------------------------------------------
# NLI consistency
# --------------------------------------------------------------------------------------------


def test_nli_with_real_embeddings_equals_target_observe():
    agent = make_agent("scaffolder", "image")
    ts = compile_cpu(agent.init, jax.random.PRNGKey(0))(jax.random.PRNGKey(0))
    params = ts.params
    n, rng = 3, np.random.default_rng(4)
    obs = random_obs(agent.obs_spec, (n, H), rng)
    start = rssm_lib.initial_state(agent.wm.rssm, params["wm"]["rssm"], (n,))
    start = {**start, "deter": start["deter"] + jnp.asarray(rng.normal(size=(n, 32)), jnp.float32)}
    noise = dists.uniform_noise(jax.random.PRNGKey(3),
                                imagine_lib.nested_noise_shapes(agent.wm, n, H))

    def both(params, obs, start, noise):
        real = agent.wm.encode(params["wm"], obs)                         # (n, H, E)
        traj, _, _ = imagine_lib.imagine_nested(
            agent.wm, params["wm"], agent.full_wm, params["full_wm"], agent.actor,
            params["actor"], start, start, jnp.zeros(n, bool), H, noise, 0.99,
            embed_override=jnp.swapaxes(real, 0, 1))
        actions = jnp.swapaxes(traj["action"][:-1], 0, 1)                # a_0 … a_{H−1}
        [(posts, _)] = rssm_lib.observe([agent.wm.cell(params["wm"])], [real], actions,
                                        jnp.zeros((n, H), bool),
                                        [jnp.swapaxes(noise["post_latent"], 0, 1)], [start])
        predicted, _, _ = imagine_lib.imagine_nested(
            agent.wm, params["wm"], agent.full_wm, params["full_wm"], agent.actor,
            params["actor"], start, start, jnp.zeros(n, bool), H, noise, 0.99)
        return traj, posts, predicted

    traj, posts, predicted = jax.jit(both)(params, obs, start, noise)
    for part in ("deter", "stoch"):
        np.testing.assert_allclose(jnp.swapaxes(traj[part][1:], 0, 1), posts[part], rtol=1e-5,
                                   atol=1e-6)
    np.testing.assert_array_equal(traj["deter"][0], start["deter"])
    # the scaffolded chain does not depend on the target embeddings; the target chain does
    np.testing.assert_allclose(traj["full_deter"][1], predicted["full_deter"][1], rtol=1e-6)
    assert not np.allclose(traj["deter"][1:], predicted["deter"][1:])
    assert traj["weight"].shape == (H + 1, n) and traj["cont"].shape == (H + 1, n)
