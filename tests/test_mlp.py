"""Tests of the NumPy MLP, its Adam optimiser, Polyak averaging and save/load (mlp.py)."""
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mlp import MLP, Adam, join, load, polyak, save


# ---- helpers -------------------------------------------------------------------------

def reference_forward(params, x):
    """An independent forward pass: returns the output and every pre-activation."""
    h, pre = np.asarray(x, np.float64), []
    n_layers = len(params) // 2
    for layer in range(n_layers):
        z = h @ params[2 * layer] + params[2 * layer + 1]
        if layer < n_layers - 1:
            pre.append(z)
            h = np.maximum(z, 0.0)
        else:
            h = z
    return h, pre


def objective(net, x, dy):
    return float(np.sum(net(x) * dy))


network_sizes = st.lists(st.integers(1, 8), min_size=3, max_size=5)  # 2-4 linear layers


# ---- forward / backward ----------------------------------------------------------------

@settings(deadline=None, max_examples=100)
@given(sizes=network_sizes, batch=st.integers(1, 5), seed=st.integers(0, 2**32 - 1))
def test_backward_matches_central_differences(sizes, batch, seed):
    rng = np.random.default_rng(seed)
    net = MLP(sizes, rng, dtype=np.float64)
    assert net.dtype == np.float64
    x = rng.normal(size=(batch, sizes[0]))
    dy = rng.normal(size=(batch, sizes[-1]))

    ref, pre = reference_forward(net.params, x)
    # Central differences are meaningless across a ReLU kink.
    assume(all(np.min(np.abs(z)) > 1e-4 for z in pre))

    y, cache = net.forward(x)
    np.testing.assert_allclose(y, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(y, net(x))
    assert y.shape == (batch, sizes[-1])

    grads, dx = net.backward(cache, dy, input_grad=True)
    grads = [g.copy() for g in grads]
    assert len(grads) == len(net.params)
    for g, p in zip(grads, net.params):
        assert g.shape == p.shape

    h = 1e-6
    numeric = np.zeros_like(net.flat)
    for i in range(net.flat.size):
        old = net.flat[i]
        net.flat[i] = old + h  # params are views into flat: this perturbs one weight
        f_plus = objective(net, x, dy)
        net.flat[i] = old - h
        f_minus = objective(net, x, dy)
        net.flat[i] = old
        numeric[i] = (f_plus - f_minus) / (2 * h)
    analytic = np.concatenate([g.ravel() for g in grads])
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-7)

    numeric_dx = np.zeros_like(x)
    for idx in np.ndindex(*x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        numeric_dx[idx] = (objective(net, xp, dy) - objective(net, xm, dy)) / (2 * h)
    assert dx.shape == x.shape
    np.testing.assert_allclose(dx, numeric_dx, rtol=1e-5, atol=1e-7)

    # Without input_grad the parameter gradients are the same, and they live in net.grad.
    grads2 = net.backward(cache, dy)
    for g, g2 in zip(grads, grads2):
        np.testing.assert_allclose(g2, g, rtol=1e-12, atol=1e-14)
        assert np.shares_memory(g2, net.grad)
    np.testing.assert_allclose(net.grad, analytic, rtol=1e-12, atol=1e-14)


def test_forward_float32_and_cache_holds_layer_inputs():
    rng = np.random.default_rng(3)
    net = MLP((3, 7, 6, 2), rng)
    x = rng.normal(size=(4, 3))  # float64 input is cast to the network's dtype
    y, cache = net.forward(x)
    assert y.dtype == np.float32 and net(x).dtype == np.float32
    assert len(cache) == 3
    np.testing.assert_allclose(cache[0], x, rtol=1e-6)
    h1 = np.maximum(cache[0] @ net.params[0] + net.params[1], 0)
    np.testing.assert_allclose(cache[1], h1, rtol=1e-5, atol=1e-6)
    h2 = np.maximum(cache[1] @ net.params[2] + net.params[3], 0)
    np.testing.assert_allclose(cache[2], h2, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y, cache[2] @ net.params[4] + net.params[5], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("sizes", [(3,), (), (2, 0, 1), (0, 3)])
def test_invalid_sizes_rejected(sizes):
    with pytest.raises(ValueError):
        MLP(sizes, np.random.default_rng(0))


# ---- initialisation ----------------------------------------------------------------------

def test_initialisation_bounds_spread_and_dtype():
    sizes = (4, 64, 48, 30)
    net = MLP(sizes, np.random.default_rng(0))
    assert net.flat.dtype == np.float32 and net.grad.dtype == np.float32
    assert net.flat.size == sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))
    assert len(net.params) == 2 * (len(sizes) - 1)
    for layer, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        W, b = net.params[2 * layer], net.params[2 * layer + 1]
        assert W.shape == (fan_in, fan_out) and b.shape == (fan_out,)
        assert W.dtype == np.float32 and b.dtype == np.float32
        bound = 1.0 / np.sqrt(fan_in)
        for p in (W, b):
            assert np.all(np.abs(p.astype(np.float64)) <= bound * (1 + 1e-6))
            # spread over the whole interval, not degenerate
            assert p.max() > 0.5 * bound and p.min() < -0.5 * bound
            assert len(np.unique(p)) == p.size
        # U(-bound, bound) has std bound / sqrt(3)
        assert abs(W.std() / (bound / np.sqrt(3)) - 1) < 0.15
        assert abs(W.mean()) < 0.1 * bound


def test_initialisation_depends_on_rng_only():
    a = MLP((3, 5, 2), np.random.default_rng(1))
    b = MLP((3, 5, 2), np.random.default_rng(1))
    c = MLP((3, 5, 2), np.random.default_rng(2))
    np.testing.assert_array_equal(a.flat, b.flat)
    assert not np.allclose(a.flat, c.flat)


# ---- Adam ------------------------------------------------------------------------------------

def hand_adam(p, grads, lr, b1, b2, eps):
    """torch.optim.Adam (no weight decay / amsgrad), written out step by step."""
    p = np.array(p, np.float64)
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    out = []
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1 ** t)
        v_hat = v / (1 - b2 ** t)
        p = p - lr * m_hat / (np.sqrt(v_hat) + eps)
        out.append(p.copy())
    return out


@pytest.mark.parametrize("lr,betas,eps", [(1e-3, (0.9, 0.999), 1e-8), (0.05, (0.7, 0.9), 0.3),
                                          (2.0, (0.0, 0.5), 1e-2)])
def test_adam_matches_hand_derived_steps(lr, betas, eps):
    p0 = np.array([0.5, -1.0, 2.0, 0.0])
    g1 = np.array([0.1, -2.0, 0.0, 3e-9])
    g2 = np.array([-0.4, 1.0, 5.0, 1e-3])
    g3 = np.array([0.2, 0.2, -1.0, 0.0])
    expected = hand_adam(p0, [g1, g2, g3], lr, betas[0], betas[1], eps)

    p = p0.copy()
    q = np.array([[1.0, -1.0]])
    ident_p, ident_q = p, q
    opt = Adam([p, q], lr=lr, betas=betas, eps=eps)
    for k, g in enumerate([g1, g2, g3]):
        opt.step([g, np.array([[1.0, 0.0]])])
        np.testing.assert_allclose(p, expected[k], rtol=1e-12, atol=1e-15)
    assert p is ident_p and q is ident_q  # updated in place
    assert opt.t == 3


def test_adam_first_step_by_formula():
    """First step: m_hat = g, v_hat = g^2, so delta p = -lr g / (|g| + eps)."""
    p = np.array([1.0, 1.0, 1.0, 1.0])
    g = np.array([4.0, -0.25, 1e-8, 0.0])
    Adam([p], lr=0.1, eps=1e-8).step([g])
    np.testing.assert_allclose(p - 1.0, -0.1 * g / (np.abs(g) + 1e-8), rtol=1e-9, atol=1e-15)
    assert abs(p[2] - 0.95) < 1e-7  # |g| = eps: half a step


def test_adam_updates_network_through_views():
    rng = np.random.default_rng(0)
    net = MLP((2, 3, 1), rng)
    before = net.flat.copy()
    opt = Adam(net.params, lr=0.01)
    y, cache = net.forward(rng.normal(size=(4, 2)))
    opt.step(net.backward(cache, np.ones_like(y)))
    moved = net.flat - before
    assert np.any(moved != 0)
    np.testing.assert_allclose(np.abs(moved[net.grad != 0]), 0.01, rtol=1e-3)
    assert np.all(moved[net.grad == 0] == 0)


def test_regression_learns_sine():
    rng = np.random.default_rng(0)
    net = MLP((1, 32, 32, 1), rng)
    opt = Adam(net.params, lr=1e-2)
    x = np.linspace(-3, 3, 128, dtype=np.float32)[:, None]
    y = np.sin(x)

    def loss():
        return float(np.mean((net(x) - y) ** 2))

    start = loss()
    for _ in range(600):
        out, cache = net.forward(x)
        opt.step(net.backward(cache, 2.0 * (out - y) / len(x)))
    end = loss()
    assert start > 0.05
    assert end < start / 30, (start, end)
    assert end < 5e-3


def test_linear_map_learned():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 2))
    net = MLP((3, 2), rng, dtype=np.float64)  # no hidden layer: a linear model
    opt = Adam(net.params, lr=0.05)
    x = rng.normal(size=(64, 3))
    y = x @ A + 0.5
    for _ in range(800):
        out, cache = net.forward(x)
        opt.step(net.backward(cache, 2.0 * (out - y) / len(x)))
    np.testing.assert_allclose(net.params[0], A, atol=1e-2)
    np.testing.assert_allclose(net.params[1], 0.5, atol=1e-2)


# ---- polyak, copy, save/load ----------------------------------------------------------------

@settings(deadline=None, max_examples=30)
@given(tau=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1))
def test_polyak_formula(tau, seed):
    rng = np.random.default_rng(seed)
    target = MLP((3, 4, 2), rng, dtype=np.float64)
    source = MLP((3, 4, 2), rng, dtype=np.float64)
    t0, s0 = target.flat.copy(), source.flat.copy()
    polyak(target.flat, source.flat, tau)
    np.testing.assert_allclose(target.flat, tau * s0 + (1 - tau) * t0, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(source.flat, s0)
    # the params views follow
    np.testing.assert_array_equal(np.concatenate([p.ravel() for p in target.params]), target.flat)


def test_polyak_extremes_and_float32():
    rng = np.random.default_rng(0)
    a, b = MLP((2, 5, 3), rng), MLP((2, 5, 3), rng)
    a0 = a.flat.copy()
    polyak(a.flat, b.flat, 0.0)
    np.testing.assert_array_equal(a.flat, a0)
    polyak(a.flat, b.flat, 1.0)
    np.testing.assert_array_equal(a.flat, b.flat)
    c = MLP((2, 5, 3), rng)
    c0 = c.flat.astype(np.float64)
    polyak(c.flat, b.flat, 5e-3)
    assert c.flat.dtype == np.float32
    np.testing.assert_allclose(c.flat, 5e-3 * b.flat.astype(np.float64) + (1 - 5e-3) * c0,
                               rtol=1e-6, atol=1e-7)


def test_copy_is_independent_deep_copy():
    rng = np.random.default_rng(0)
    net = MLP((3, 6, 2), rng, dtype=np.float64)
    twin = net.copy()
    x = rng.normal(size=(5, 3))
    assert twin.sizes == net.sizes and twin.dtype == np.float64
    np.testing.assert_array_equal(twin(x), net(x))
    assert not np.shares_memory(twin.flat, net.flat)
    assert not np.shares_memory(twin.grad, net.grad)
    for p in twin.params:
        assert np.shares_memory(p, twin.flat)
    for g in twin.grads:
        assert np.shares_memory(g, twin.grad)
    before = net(x)
    twin.params[0][...] += 1.0
    np.testing.assert_array_equal(net(x), before)
    assert not np.allclose(twin(x), before)
    net.flat[:] = 0.0
    assert np.all(twin.flat != 0)
    # gradients are separate too
    y, cache = twin.forward(x)
    twin.backward(cache, np.ones_like(y))
    assert np.all(net.grad == 0) and np.any(twin.grad != 0)


def test_params_are_views_into_flat():
    net = MLP((2, 3, 4), np.random.default_rng(0))
    offset = 0
    for p, g in zip(net.params, net.grads):
        assert np.shares_memory(p, net.flat) and np.shares_memory(g, net.grad)
        n = p.size
        np.testing.assert_array_equal(p.ravel(), net.flat[offset:offset + n])
        offset += n
    assert offset == net.flat.size
    net.flat[0] = 123.0
    assert net.params[0][0, 0] == 123.0
    net.params[-1][-1] = -7.0
    assert net.flat[-1] == -7.0


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    nets = {"q": MLP((4, 8, 3), rng), "q_target": MLP((4, 8, 3), rng),
            "r": MLP((2, 5, 7, 1), rng, dtype=np.float64), "tiny": MLP((1, 1), rng)}
    path = tmp_path / "nets.npz"
    save(path, **nets)
    loaded = load(path)
    assert set(loaded) == set(nets)
    for name, net in nets.items():
        other = loaded[name]
        assert other.sizes == net.sizes
        assert other.dtype == net.dtype
        np.testing.assert_array_equal(other.flat, net.flat)
        x = rng.normal(size=(6, net.sizes[0]))
        np.testing.assert_array_equal(other(x), net(x))
        # the loaded network is a working network: params are views of its flat array
        for p in other.params:
            assert np.shares_memory(p, other.flat)
        other.flat[:] = 0.0
        assert np.all(other(x) == 0) and not np.all(net(x) == 0)


def test_adam_flush_of_subnormal_moments_changes_no_result():
    """Gradients that stop (a dead ReLU unit) let Adam's moments decay into float32
    subnormals; flushing them to zero must leave the parameters as they are to float32
    resolution, while the run without the flush really does hold subnormals."""
    p0 = np.random.default_rng(0).standard_normal(500).astype(np.float32)
    runs = {}
    for flush_every in (0, 1, 100):
        rng = np.random.default_rng(1)  # the same gradients for every run
        p = p0.copy()
        opt = Adam([p], flush_every=flush_every)
        g = np.zeros_like(p)
        for t in range(2000):
            g[:] = rng.standard_normal(500) * 1e-3 if t < 50 else 0.0
            g[:250] = 0.0 if t >= 20 else g[:250]
            opt.step([g])
        runs[flush_every] = (p, opt.m[0], opt.v[0])
    tiny = np.finfo(np.float32).tiny
    _, m0, _ = runs[0]
    assert np.any((m0 != 0) & (np.abs(m0) < tiny)), "the unflushed run should hold subnormals"
    for flush_every in (1, 100):
        p, m, v = runs[flush_every]
        for moment in (m, v):
            assert not np.any((moment != 0) & (np.abs(moment) < tiny))
        np.testing.assert_allclose(p, runs[0][0], rtol=np.finfo(np.float32).eps, atol=0)


def test_join_keeps_values_and_one_adam_step_equals_one_per_network():
    """join rebinds several networks into one flat array (and one gradient array) without
    changing a value; Adam and Polyak are elementwise, so one step on the joined arrays is
    bit for bit the step each network's own Adam would take."""
    rng = np.random.default_rng(4)
    nets = [MLP((3, 5, 2), rng), MLP((3, 4, 4, 2), rng)]
    alone = [net.copy() for net in nets]
    flat, grad = join(nets)
    np.testing.assert_array_equal(flat, np.concatenate([a.flat for a in alone]))
    x = rng.normal(size=(6, 3)).astype(np.float32)
    opts = [Adam([a.flat]) for a in alone]
    joined = Adam([flat])
    for _ in range(3):
        for net, a, opt in zip(nets, alone, opts):
            dy = rng.normal(size=(6, 2)).astype(np.float32)
            net.backward(net.forward(x)[1], dy)
            a.backward(a.forward(x)[1], dy)
            opt.step([a.grad])
        joined.step([grad])
    for net, a in zip(nets, alone):
        np.testing.assert_array_equal(net.flat, a.flat)
        np.testing.assert_array_equal(net(x), a(x))
        assert np.shares_memory(net.flat, flat) and np.shares_memory(net.params[0], flat)
