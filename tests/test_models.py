"""Tests for pixorjax.nets.pixornet (PixOrNet + OpNet in flax NNX)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from pixorjax.nets.params import param_count
from pixorjax.nets.pixornet import (
    ModelConfig,
    OpNet,
    PixOrNet,
    PixOrOpNet,
    create_model,
    sinusoidal_encoding,
)

M, N = 3, 16
CFG = ModelConfig(groups=M, samples=N, widths=(8, 8, 16), opnet_widths=(16, 16))
L = CFG.widths[-1]


def _inputs(key, batch=(5,)):
    kp, ka = jax.random.split(key)
    pattern = jax.random.randint(kp, (*batch, N), 0, M + 1, dtype=jnp.int32)
    alphas = jax.random.uniform(ka, (*batch, N), dtype=jnp.float32)
    return pattern, alphas


def _params(model):
    return jax.tree_util.tree_leaves(nnx.state(model, nnx.Param))


@pytest.fixture(scope="module")
def model():
    return create_model(CFG, jax.random.key(0))


# ----------------------------------------------------------------------------- config


def test_config_defaults():
    cfg = ModelConfig(groups=4, samples=32)
    assert cfg.embed == 8 and cfg.pos_features == 8
    assert cfg.widths == (64, 64, 64) and cfg.latent == 64
    assert cfg.opnet_widths == (256, 256, 256)


def test_config_list_coerced_to_tuple():
    cfg = ModelConfig(groups=2, samples=4, widths=[4, 5], opnet_widths=[6])
    assert cfg.widths == (4, 5) and cfg.opnet_widths == (6,)
    hash(cfg)


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("groups", dict(groups=0, samples=4)),
        ("groups", dict(groups=2.0, samples=4)),
        ("groups", dict(groups=True, samples=4)),
        ("samples", dict(groups=2, samples=-1)),
        ("embed", dict(groups=2, samples=4, embed=0)),
        ("pos_features", dict(groups=2, samples=4, pos_features=0)),
        ("widths", dict(groups=2, samples=4, widths=())),
        ("widths", dict(groups=2, samples=4, widths=(8, 0))),
        ("widths", dict(groups=2, samples=4, widths=8)),
        ("opnet_widths", dict(groups=2, samples=4, opnet_widths=())),
        ("opnet_widths", dict(groups=2, samples=4, opnet_widths=(4, 2.5))),
    ],
)
def test_config_validation(field, kwargs):
    with pytest.raises(ValueError, match=field):
        ModelConfig(**kwargs)


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("batch", [(5,), (2, 3)])
def test_shapes_ranges_finite(model, batch):
    pattern, alphas = _inputs(jax.random.key(1), batch)
    latent = model.encode(pattern)
    out = model(pattern, alphas)
    assert latent.shape == (*batch, L) and latent.dtype == jnp.float32
    assert out.shape == (*batch, M + 1) and out.dtype == jnp.float32
    for x in (latent, out):
        x = np.asarray(x)
        assert np.all(np.isfinite(x))
        assert np.all((x > 0) & (x < 1))


def test_submodules_and_broadcast(model):
    assert isinstance(model, PixOrOpNet)
    assert isinstance(model.pixornet, PixOrNet) and isinstance(model.opnet, OpNet)
    pattern, alphas = _inputs(jax.random.key(2), (4,))
    latent = model.encode(pattern)
    np.testing.assert_allclose(model.opnet(alphas, latent), model(pattern, alphas), rtol=1e-6)
    # a single latent broadcasts against a batch of alpha vectors
    out = model.opnet(alphas, latent[0])
    ref = model.opnet(alphas, jnp.broadcast_to(latent[0], latent.shape))
    np.testing.assert_allclose(out, ref, rtol=1e-6)


def test_wrong_length_raises(model):
    with pytest.raises(ValueError, match="pattern"):
        model.encode(jnp.zeros((2, N + 1), jnp.int32))
    with pytest.raises(ValueError, match="pattern"):
        model.encode(jnp.zeros((2, 0), jnp.int32))
    with pytest.raises(ValueError, match="alphas"):
        model(jnp.zeros((2, N), jnp.int32), jnp.zeros((2, N + 1)))


def _dense_reference(model, pattern, alphas):
    """PixOrNet+OpNet applied literally (per sample, then concat), in numpy float64."""
    p = {k: np.asarray(v, np.float64) for k, v in nnx.to_flat_state(
        nnx.state(model, nnx.Param))}
    p = {"/".join(map(str, k)): v for k, v in p.items()}
    pat, a = np.asarray(pattern), np.asarray(alphas, np.float64)
    x = np.concatenate([p["pixornet/embed/embedding"][pat],
                        np.broadcast_to(np.asarray(sinusoidal_encoding(N, CFG.pos_features)),
                                        (*pat.shape, CFG.pos_features))], -1)
    nl = len(CFG.widths)
    for i in range(nl):
        x = x @ p[f"pixornet/layers/{i}/kernel"] + p[f"pixornet/layers/{i}/bias"]
        if i < nl - 1:
            x = np.maximum(x, 0)
    latent = 1 / (1 + np.exp(-x.max(-2)))
    h = np.concatenate([a, latent], -1)
    for i in range(len(CFG.opnet_widths)):
        h = np.maximum(h @ p[f"opnet/hidden/{i}/kernel"] + p[f"opnet/hidden/{i}/bias"], 0)
    return 1 / (1 + np.exp(-(h @ p["opnet/out/kernel"] + p["opnet/out/bias"])))


def test_matches_dense_per_sample_reference(model):
    pattern, alphas = _inputs(jax.random.key(11), (7,))
    got = jax.jit(lambda p, a: model(p, a))(pattern, alphas)
    np.testing.assert_allclose(np.asarray(got), _dense_reference(model, pattern, alphas),
                               rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("k", [1, 5, N - 1])
def test_cut_inputs_equal_zero_padded(model, k):
    pattern, alphas = _inputs(jax.random.key(12), (6,))
    pattern = pattern.at[:, k:].set(0)
    alphas = alphas.at[:, k:].set(0.0)
    full = model(pattern, alphas)
    cut = model(pattern[:, :k], alphas[:, :k])
    np.testing.assert_allclose(np.asarray(cut), np.asarray(full), rtol=1e-6, atol=1e-7)


def test_gradients_match_dense_formulation(model):
    """Gradients of the table+gather max-pool equal those of jnp.max on dense features."""
    pattern, alphas = _inputs(jax.random.key(13), (9,))
    graphdef, state = nnx.split(model)

    def loss_table(st):
        return jnp.sum(nnx.merge(graphdef, st)(pattern, alphas) ** 2)

    def loss_dense(st):
        net = nnx.merge(graphdef, st)
        x = jnp.concatenate([net.pixornet.embed(pattern), jnp.broadcast_to(
            sinusoidal_encoding(N, CFG.pos_features), (*pattern.shape, CFG.pos_features))], -1)
        for i, layer in enumerate(net.pixornet.layers):
            x = layer(x)
            x = jax.nn.relu(x) if i < len(net.pixornet.layers) - 1 else x
        return jnp.sum(net.opnet(alphas, jax.nn.sigmoid(x.max(-2))) ** 2)

    ga = jax.tree.leaves(jax.jit(jax.grad(loss_table))(state))
    gb = jax.tree.leaves(jax.jit(jax.grad(loss_dense))(state))
    for x, y in zip(ga, gb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


def test_sinusoidal_encoding():
    pe = np.asarray(sinusoidal_encoding(N, 7))
    assert pe.shape == (N, 7)
    np.testing.assert_allclose(pe[0], [0, 0, 0, 0, 1, 1, 1], atol=1e-7)
    assert len({tuple(np.round(r, 5)) for r in pe}) == N  # distinct per position


# ----------------------------------------------------------------------------- jit


def test_nnx_jit_matches_eager(model):
    pattern, alphas = _inputs(jax.random.key(3))
    f = nnx.jit(lambda m, p, a: m(p, a))
    np.testing.assert_allclose(f(model, pattern, alphas), model(pattern, alphas), rtol=1e-5)


def test_jax_jit_functional_matches_eager(model):
    pattern, alphas = _inputs(jax.random.key(4), (2, 3))
    graphdef, state = nnx.split(model)
    f = jax.jit(lambda state, p, a: nnx.merge(graphdef, state)(p, a))
    np.testing.assert_allclose(f(state, pattern, alphas), model(pattern, alphas), rtol=1e-5)
    g = jax.jit(lambda state, p: nnx.merge(graphdef, state).encode(p))
    np.testing.assert_allclose(g(state, pattern), model.encode(pattern), rtol=1e-5)


# ----------------------------------------------------------------------------- determinism


def test_same_key_identical_different_key_differs():
    pattern, alphas = _inputs(jax.random.key(5))
    a = create_model(CFG, jax.random.key(7))
    b = create_model(CFG, jax.random.key(7))
    c = create_model(CFG, jax.random.key(8))
    for x, y in zip(_params(a), _params(b), strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a(pattern, alphas), b(pattern, alphas))
    assert any(
        not np.array_equal(x, y) for x, y in zip(_params(a), _params(c), strict=True)
    )
    assert not np.allclose(a(pattern, alphas), c(pattern, alphas))


# ----------------------------------------------------------------------------- dependence


def test_latent_depends_on_pattern(model):
    p1 = jnp.zeros((N,), jnp.int32)
    p2 = jnp.arange(N, dtype=jnp.int32) % (M + 1)
    assert not np.allclose(model.encode(p1), model.encode(p2), atol=1e-6)


def test_output_depends_on_alphas(model):
    pattern, alphas = _inputs(jax.random.key(6), (4,))
    out1 = model(pattern, alphas)
    out2 = model(pattern, 1.0 - alphas)
    assert not np.allclose(out1, out2, atol=1e-6)


def test_order_matters(model):
    pattern = jnp.array([1, 2, 3, 0, 1, 1, 2, 0, 3, 3, 2, 1, 0, 0, 2, 3], jnp.int32)
    assert pattern.shape == (N,)
    rev = pattern[::-1]
    assert not np.allclose(model.encode(pattern), model.encode(rev), atol=1e-6)


def test_padding_kept_in_pool(model):
    # an all-padding pattern still yields a proper latent (id 0 is a token like any other)
    lat = np.asarray(model.encode(jnp.zeros((N,), jnp.int32)))
    assert lat.shape == (L,) and np.all(np.isfinite(lat)) and np.all((lat > 0) & (lat < 1))


# ----------------------------------------------------------------------------- training


def _mse(model, pattern, alphas, target):
    return jnp.mean((model(pattern, alphas) - target) ** 2)


def test_gradients_finite_nonzero_both_subnets():
    model = create_model(CFG, jax.random.key(9))
    pattern, alphas = _inputs(jax.random.key(10), (32,))
    target = jax.random.uniform(jax.random.key(11), (32, M + 1))
    grads = nnx.grad(_mse)(model, pattern, alphas, target)
    for name in ("pixornet", "opnet"):
        leaves = jax.tree_util.tree_leaves(grads[name])
        assert leaves
        assert all(np.all(np.isfinite(g)) for g in leaves)
        assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0
    # embedding of PixOrNet receives gradient
    assert float(jnp.sum(jnp.abs(grads["pixornet"]["embed"]["embedding"][...]))) > 0

    # functional style: jax.grad on the split state gives the same gradients
    graphdef, state = nnx.split(model)
    fgrads = jax.grad(
        lambda s: _mse(nnx.merge(graphdef, s), pattern, alphas, target)
    )(state)
    for x, y in zip(
        jax.tree_util.tree_leaves(fgrads), jax.tree_util.tree_leaves(grads), strict=True
    ):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-8)


def test_adam_lowers_loss():
    model = create_model(CFG, jax.random.key(12))
    pattern, alphas = _inputs(jax.random.key(13), (64,))
    target = jax.random.uniform(jax.random.key(14), (64, M + 1))
    optimizer = nnx.Optimizer(model, optax.adam(1e-2), wrt=nnx.Param)

    @nnx.jit
    def step(model, optimizer, pattern, alphas, target):
        loss, grads = nnx.value_and_grad(_mse)(model, pattern, alphas, target)
        optimizer.update(model, grads)
        return loss

    loss0 = float(_mse(model, pattern, alphas, target))
    for _ in range(30):
        step(model, optimizer, pattern, alphas, target)
    loss1 = float(_mse(model, pattern, alphas, target))
    assert np.isfinite(loss1)
    assert loss1 < 0.8 * loss0


# ----------------------------------------------------------------------------- param count


def test_param_count_closed_form(model):
    def linear(i, o):
        return i * o + o

    emb = (M + 1) * CFG.embed
    sizes = (CFG.embed + CFG.pos_features, *CFG.widths)
    pix = emb + sum(linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    osz = (N + L, *CFG.opnet_widths)
    op = sum(linear(a, b) for a, b in zip(osz[:-1], osz[1:], strict=True))
    op += linear(osz[-1], M + 1)
    assert param_count(model) == pix + op
    # hand-computed: 32 + 136 + 72 + 144 + 528 + 272 + 68
    assert param_count(model) == 1252
