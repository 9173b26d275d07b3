"""Network building blocks and the RSSM against known answers (debug sizes, float32)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.core import ObsSpec, image, vector
from scaffolder_jax import nets
from scaffolder_jax.dreamer import rssm as rssm_lib
from scaffolder_jax.dreamer.world_model import KeySet, embed_size, select_keys

RNG = np.random.default_rng(0)


def test_initialisers_match_fan_avg_formulas():
    key = jax.random.PRNGKey(0)
    w = np.asarray(nets.fan_avg_init("normal", 1.0)(key, (400, 600)))
    # truncation on ±2σ with the 0.8796 correction gives std sqrt(scale / fan_avg)
    assert w.std() == pytest.approx(np.sqrt(1.0 / 500.0), rel=0.02)
    sigma = np.sqrt(1.0 / 500.0) / 0.87962566103423978
    assert np.abs(w).max() <= 2 * sigma + 1e-7
    u = np.asarray(nets.fan_avg_init("uniform", 2.0)(key, (400, 600)))
    limit = np.sqrt(3 * 2.0 / 500.0)
    assert np.abs(u).max() <= limit and np.abs(u).max() > 0.99 * limit
    np.testing.assert_array_equal(nets.fan_avg_init("uniform", 0.0)(key, (3, 4)), 0.0)
    # conv fans are multiplied by the kernel area: (4·4·3 + 4·4·8) / 2 = 88
    c = np.asarray(nets.fan_avg_init("uniform", 1.0)(key, (4, 4, 3, 8)))
    assert np.abs(c).max() <= np.sqrt(3 / 88.0)
    with pytest.raises(ValueError, match="initialiser"):
        nets.fan_avg_init("xavier")


def test_dense_has_a_bias_only_without_norm():
    x = jnp.ones((2, 5))
    plain = nets.Dense(3).init(jax.random.PRNGKey(0), x)["params"]
    normed = nets.Dense(3, norm=True, act="silu").init(jax.random.PRNGKey(0), x)["params"]
    assert set(plain) == {"kernel", "bias"}
    assert set(normed) == {"kernel", "norm"} and set(normed["norm"]) == {"scale", "bias"}
    x = RNG.normal(size=(2, 5)).astype(np.float32)
    out = nets.Dense(3, norm=True).apply({"params": normed}, jnp.asarray(x))
    # LayerNorm with epsilon 1e-3, scale 1, offset 0, and no bias before it
    pre = x @ np.asarray(normed["kernel"])
    expected = (pre - pre.mean(-1, keepdims=True)) / np.sqrt(pre.var(-1, keepdims=True) + 1e-3)
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-5)


def test_zero_outscale_heads_start_at_zero():
    head = nets.Head("symlog_disc", 255, 1, 8, outscale=0.0)
    params = head.init(jax.random.PRNGKey(0), jnp.ones((1, 6)))["params"]
    logits = head.apply({"params": params}, jnp.asarray(RNG.normal(size=(4, 6))))["logits"]
    np.testing.assert_array_equal(logits, 0.0)
    with pytest.raises(ValueError, match="head kind"):
        nets.Head("gauss", 1, 1, 8).init(jax.random.PRNGKey(0), jnp.ones((1, 6)))


@pytest.mark.parametrize("resolution,depth,vectors,expected", [
    (64, 32, True, 4096 + 1024),   # 64 px, small
    (64, 64, True, 8192 + 1024),   # 64 px, large
    (32, 32, True, 2048 + 1024),   # 32 px, small
    (None, 32, True, 1024),        # vectors only
])
def test_embedding_sizes_match_the_spec_examples(resolution, depth, vectors, expected):
    images = (("privileged", "cam", (resolution, resolution, 3)),) if resolution else ()
    keys = KeySet(vectors=(("target", "v", (3,)),), images=images)
    assert embed_size(keys, 1024, depth, 4) == expected


def _spec():
    return ObsSpec.from_keys(obs=vector(3, "target"), flag=vector(2, "privileged"),
                             cam=image(16, 16, "privileged"), cam2=image(16, 16, "target", 1))


def _obs(spec, batch):
    obs = {}
    for stream, key, ks in spec.items():
        if ks.kind == "image":
            value = RNG.integers(0, 256, size=batch + ks.shape).astype(np.uint8)
        else:
            value = RNG.normal(size=batch + ks.shape).astype(np.float32) * 3
        obs.setdefault(stream, {})[key] = jnp.asarray(value)
    return obs


def test_encoder_output_size_and_privileged_zero_fill():
    spec = _spec()
    keys = select_keys(spec, "full", (), 4, "test")
    assert {k[1] for k in keys.images} == {"cam", "cam2"} and len(keys.vectors) == 2
    enc = nets.Encoder(keys.vectors, keys.images, 2, 16, 4)
    obs = _obs(spec, (3,))
    params = jax.jit(enc.init)(jax.random.PRNGKey(0), obs)
    apply = jax.jit(enc.apply)
    out = apply(params, obs)
    assert out.shape == (3, embed_size(keys, 16, 4, 4)) == (3, 16 * 4 * 2 + 16)
    # priv_keep = 0 removes every privileged input: the embedding ignores their values.
    other = _obs(spec, (3,))
    other["target"] = obs["target"]
    drop = jnp.array([0.0, 0.0, 1.0])
    a, b = apply(params, obs, drop), apply(params, other, drop)
    np.testing.assert_allclose(a[:2], b[:2], rtol=1e-6)
    assert not np.allclose(a[2], b[2])
    # zero in the normalised space: vector symlog(0) = 0 and image value 127.5 (= 0 after −0.5)
    zero = {"target": obs["target"],
            "privileged": {"flag": jnp.zeros((3, 2)),
                           "cam": jnp.full((3, 16, 16, 3), 127.5, jnp.float32)}}
    np.testing.assert_allclose(a[:2], jax.jit(enc.apply)(params, zero)[:2], rtol=1e-5,
                               atol=1e-6)


def test_decoder_shapes_and_image_offset():
    spec = _spec()
    keys = select_keys(spec, "full", (), 4, "test")
    dec = nets.Decoder(keys.vectors, keys.images, 2, 16, 4)
    feat = jnp.asarray(RNG.normal(size=(2, 5, 24)), jnp.float32)
    params = jax.jit(dec.init)(jax.random.PRNGKey(0), feat)
    apply = jax.jit(dec.apply)
    out = apply(params, feat)
    assert out["privileged"]["cam"].shape == (2, 5, 16, 16, 3)
    assert out["target"]["cam2"].shape == (2, 5, 16, 16, 1)
    assert out["target"]["obs"].shape == (2, 5, 3) and out["privileged"]["flag"].shape == (2, 5, 2)
    # zero input → the image output is exactly the +0.5 offset plus the last conv's bias (0)
    zero = apply(params, jnp.zeros((1, 24)))
    np.testing.assert_allclose(zero["privileged"]["cam"], 0.5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# RSSM
# --------------------------------------------------------------------------------------------

DETER, UNITS, STOCH, CLASSES, ACTION, EMBED = 6, 5, 3, 4, 2, 7


@pytest.fixture(scope="module")
def cell():
    rssm = rssm_lib.RSSM(DETER, UNITS, STOCH, CLASSES)
    params = rssm_lib.init_params(rssm, jax.random.PRNGKey(0), ACTION, EMBED)
    # random (non-zero) values everywhere, including the learned initial state
    leaves, tree = jax.tree.flatten(params)
    leaves = [jnp.asarray(RNG.normal(size=x.shape) * 0.5, jnp.float32) for x in leaves]
    return rssm, jax.tree.unflatten(tree, leaves)


def _layer_norm(x, p):
    mean = x.mean(-1, keepdims=True)
    var = x.var(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + 1e-3) * np.asarray(p["scale"]) + np.asarray(p["bias"])


def _silu(x):
    return x / (1.0 + np.exp(-x))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_sequence_model_matches_numpy_gru(cell):
    rssm, params = cell
    state = {"deter": RNG.normal(size=(2, DETER)).astype(np.float32),
             "stoch": np.eye(CLASSES)[RNG.integers(0, CLASSES, (2, STOCH))].astype(np.float32)}
    action = np.array([[0.5, -3.0], [2.0, 0.1]], np.float32)
    got = rssm.apply({"params": params}, jax.tree.map(jnp.asarray, state), jnp.asarray(action),
                     method=rssm_lib.RSSM.sequence)
    clipped = action / np.maximum(1.0, np.abs(action))           # |a| > 1 divided by |a|
    x = np.concatenate([state["stoch"].reshape(2, -1), clipped], -1)
    p_in, p_gru = params["img_in"], params["gru"]
    x = _silu(_layer_norm(x @ np.asarray(p_in["kernel"]), p_in["norm"]))
    parts = _layer_norm(np.concatenate([state["deter"], x], -1) @ np.asarray(p_gru["kernel"]),
                        p_gru["norm"])
    reset, cand, update = np.split(parts, 3, -1)
    cand = np.tanh(_sigmoid(reset) * cand)
    update = _sigmoid(update - 1.0)
    expected = update * cand + (1 - update) * state["deter"]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)


def test_initial_state_and_reset_on_is_first(cell):
    rssm, params = cell
    init = rssm_lib.initial_state(rssm, params, (2,))
    np.testing.assert_allclose(init["deter"][0], np.tanh(np.asarray(params["initial_deter"])),
                               rtol=1e-6)
    prior = rssm.apply({"params": params}, init["deter"], method=rssm_lib.RSSM.prior)
    np.testing.assert_array_equal(init["stoch"], jax.nn.one_hot(prior.argmax(-1), CLASSES))
    np.testing.assert_array_equal(init["logit"], 0.0)
    junk = {"deter": jnp.ones((2, DETER)), "stoch": jnp.ones((2, STOCH, CLASSES)),
            "logit": jnp.ones((2, STOCH, CLASSES))}
    embed = jnp.asarray(RNG.normal(size=(2, EMBED)), jnp.float32)
    noise = jnp.asarray(RNG.uniform(0.01, 0.99, size=(2, STOCH, CLASSES)), jnp.float32)
    is_first = jnp.array([True, False])
    post, _ = rssm_lib.obs_step(rssm, params, junk, jnp.ones((2, ACTION)), embed, is_first, noise)
    fresh, _ = rssm_lib.obs_step(rssm, params, init, jnp.zeros((2, ACTION)), embed,
                                 jnp.zeros(2, bool), noise)
    np.testing.assert_allclose(post["deter"][0], fresh["deter"][0], rtol=1e-6)
    assert not np.allclose(post["deter"][1], fresh["deter"][1])


def test_joint_observe_equals_separate_stepping(cell):
    rssm, params = cell
    other = jax.tree.map(lambda x: x * 0.7 + 0.1, params)
    batch, steps = 2, 5
    embeds = [jnp.asarray(RNG.normal(size=(batch, steps, EMBED)), jnp.float32) for _ in range(2)]
    actions = jnp.asarray(RNG.uniform(-1, 1, size=(batch, steps, ACTION)), jnp.float32)
    is_first = jnp.array([[True, False, False, True, False], [True] + [False] * 4])
    noises = [jnp.asarray(RNG.uniform(0.01, 0.99, size=(batch, steps, STOCH, CLASSES)),
                          jnp.float32) for _ in range(2)]
    joint = rssm_lib.observe([(rssm, params), (rssm, other)], embeds, actions, is_first, noises)
    for i, p in enumerate([params, other]):
        state = rssm_lib.initial_state(rssm, p, (batch,))
        for t in range(steps):
            state, prior = rssm_lib.obs_step(rssm, p, state, actions[:, t], embeds[i][:, t],
                                             is_first[:, t], noises[i][:, t])
            np.testing.assert_allclose(joint[i][0]["deter"][:, t], state["deter"], rtol=1e-5,
                                       atol=1e-6)
            np.testing.assert_array_equal(joint[i][0]["stoch"][:, t], state["stoch"])
            np.testing.assert_allclose(joint[i][1][:, t], prior, rtol=1e-5, atol=1e-6)


def _observe_inputs(batch, steps):
    embeds = [jnp.asarray(RNG.normal(size=(batch, steps, EMBED)), jnp.float32) for _ in range(2)]
    actions = jnp.asarray(RNG.uniform(-1, 1, size=(batch, steps, ACTION)), jnp.float32)
    is_first = jnp.asarray(RNG.uniform(size=(batch, steps)) < 0.3).at[:, 0].set(True)
    noises = [jnp.asarray(RNG.uniform(0.01, 0.99, size=(batch, steps, STOCH, CLASSES)),
                          jnp.float32) for _ in range(2)]
    return embeds, actions, is_first, noises


def test_hoisted_weight_gradients_equal_plain_autodiff(cell):
    """rssm.hoist_weight_grads changes where the observe scan's kernel gradients are summed
    (one matmul after the loop, not T accumulations inside it), never what they are: every
    gradient (kernels, norms, biases, the learned initial state, embeddings, actions) matches
    plain autodiff, for two jointly scanned cells and vmapped over a seed axis."""
    rssm, params = cell
    other = jax.tree.map(lambda x: x * 0.7 + 0.1, params)
    embeds, actions, is_first, noises = _observe_inputs(3, 6)
    weights = [jnp.asarray(RNG.normal(size=(3, 6) + shape), jnp.float32)
               for shape in ((DETER,), (STOCH, CLASSES))]

    def loss(cell_params, embeds, actions, hoist):
        outs = rssm_lib.observe([(rssm, p) for p in cell_params], embeds, actions, is_first,
                                noises, hoist_weight_grads=hoist)
        # every output the world-model loss reads: deter, stoch (straight-through), logits
        return sum(jnp.sum(post["deter"] * weights[0])
                   + jnp.sum((post["stoch"] + jnp.tanh(post["logit"]) + prior) * weights[1])
                   for post, prior in outs)

    def grads(hoist):
        one_seed = jax.grad(lambda *a: loss(*a, hoist), argnums=(0, 1, 2))
        seeds = jax.tree.map(lambda x, y: jnp.stack([x, y]), [params, other], [other, params])
        return jax.jit(jax.vmap(one_seed, in_axes=(0, None, None)))(seeds, embeds, actions)

    plain, hoisted = grads(False), grads(True)
    kernels = [path for path, _ in jax.tree_util.tree_flatten_with_path(plain)[0]
               if "kernel" in jax.tree_util.keystr(path)]
    assert len(kernels) == 2 * 6  # both cells' six dense layers, prior included
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(plain)[0],
                            jax.tree.leaves(hoisted)):
        assert np.abs(np.asarray(a)).max() > 0, jax.tree_util.keystr(path)
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * np.abs(np.asarray(a)).max(),
                                   err_msg=jax.tree_util.keystr(path))


def test_hoisted_observe_keeps_kernel_gradients_out_of_the_loop(cell):
    """Plain autodiff's backward while loop carries the GRU kernel twice (the kernel itself,
    for the input gradient, and its float32 gradient accumulator); the hoisted scan's loops
    carry it once: its gradient is summed after the loop (the point of the option)."""
    rssm, params = cell
    embeds, actions, is_first, noises = _observe_inputs(2, 4)

    def loop_carries(hoist):
        def loss(p):
            [(post, _)] = rssm_lib.observe([(rssm, p)], embeds[:1], actions, is_first,
                                           noises[:1], hoist_weight_grads=hoist)
            return jnp.sum(post["deter"])
        return jax.jit(jax.grad(loss)).lower(params).as_text()

    gru = params["gru"]["kernel"].shape
    pattern = f"tensor<{gru[0]}x{gru[1]}xf32>"
    def most_carried(hlo):
        return max(line.count(pattern) for line in hlo.splitlines() if "stablehlo.while" in line)

    assert (most_carried(loop_carries(False)), most_carried(loop_carries(True))) == (2, 1)


def _dots_in_scan_bodies(jaxpr) -> int:
    """dot_general equations inside every scan body of ``jaxpr`` (nested calls included)."""
    def dots(jaxpr, in_scan):
        count = 0
        for eqn in jaxpr.eqns:
            inside = in_scan or eqn.primitive.name == "scan"
            count += int(in_scan and eqn.primitive.name == "dot_general")
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    sub = getattr(sub, "jaxpr", sub)
                    if hasattr(sub, "eqns"):
                        count += dots(sub, inside)
        return count
    return dots(jaxpr.jaxpr, False)


def test_alike_cells_step_as_one_batched_cell(cell):
    """Two cells of one size (embedding sizes may differ) run one batched matmul per layer
    in the observe scan, as many as one cell alone; cells of different sizes step apart."""
    rssm, params = cell
    wider = rssm_lib.init_params(rssm, jax.random.PRNGKey(1), ACTION, EMBED + 5)
    smaller = rssm_lib.RSSM(DETER // 2, UNITS, STOCH, CLASSES)
    small_params = rssm_lib.init_params(smaller, jax.random.PRNGKey(2), ACTION, EMBED)
    embeds, actions, is_first, noises = _observe_inputs(2, 3)
    wide_embed = jnp.concatenate([embeds[1], embeds[1][..., :5]], -1)

    def scan_dots(cells, embeds):
        jaxpr = jax.make_jaxpr(lambda: rssm_lib.observe(cells, embeds, actions, is_first,
                                                        noises[:len(cells)]))()
        return _dots_in_scan_bodies(jaxpr)

    one = scan_dots([(rssm, params)], embeds[:1])
    assert one == 4  # img_in, GRU, the posterior's h share, posterior logits
    assert scan_dots([(rssm, params), (rssm, wider)], [embeds[0], wide_embed]) == one
    assert scan_dots([(rssm, params), (smaller, small_params)], embeds) == 2 * one
    # and the batched cells give what each gives alone
    joint = rssm_lib.observe([(rssm, params), (rssm, wider)], [embeds[0], wide_embed], actions,
                             is_first, noises)
    alone = rssm_lib.observe([(rssm, wider)], [wide_embed], actions, is_first, noises[1:])
    np.testing.assert_allclose(joint[1][0]["deter"], alone[0][0]["deter"], rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_array_equal(joint[1][0]["stoch"], alone[0][0]["stoch"])


def test_imagine_scan_equals_img_steps(cell):
    rssm, params = cell
    start = rssm_lib.initial_state(rssm, params, (3,))
    noise = {k: jnp.asarray(RNG.uniform(0.01, 0.99, size=s), jnp.float32)
             for k, s in rssm_lib.imagine_noise_shapes(rssm, 3, ACTION, 4).items()}
    policy = lambda state, u: (jnp.tanh(state["deter"][:, :ACTION]) + u, u.sum(-1))  # noqa: E731
    states, actions, aux = rssm_lib.imagine(rssm, params, start, policy, 4, noise)
    assert states["deter"].shape == (5, 3, DETER) and actions.shape == (5, 3, ACTION)
    state, action = start, policy(start, noise["action"][0])[0]
    for t in range(4):
        state = rssm_lib.img_step(rssm, params, state, action, noise["latent"][t])
        action = policy(state, noise["action"][t + 1])[0]
        np.testing.assert_allclose(states["deter"][t + 1], state["deter"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(actions[t + 1], action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(aux, noise["action"].sum(-1), rtol=1e-6)
