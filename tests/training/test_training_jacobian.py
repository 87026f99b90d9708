"""The LM building blocks: analytic Jacobian and the Kronecker-factored J^T J against torch autograd."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from reactive_dmp.torch_nets import MinMaxMLPModule
from reactive_dmp.training._mlp import Layout, forward, gauss_newton, init_theta, jacobian_into
from reactive_dmp.training.lm import LMConfig, train_lm


def _setup(n: int = 64, seed: int = 0):
    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(seed)
    theta = init_theta(layout, rng)
    x = rng.uniform(-1, 1, (n, 17))
    y = rng.uniform(-1, 1, (n, 3))
    return layout, theta, x, y


def test_layout_pack_unpack() -> None:
    layout, theta, _, _ = _setup()
    assert layout.n_params == 603
    ws, bs = layout.unpack(theta)
    assert [w.shape for w in ws] == [(20, 17), (10, 20), (3, 10)]
    assert np.array_equal(layout.pack(ws, bs), theta)


def test_jacobian_matches_torch_autograd() -> None:
    layout, theta, x, _ = _setup(n=16)
    jac = np.empty((16, 3, layout.n_params))
    yhat = jacobian_into(layout, theta, x, jac)
    np.testing.assert_allclose(yhat, forward(layout, theta, x), atol=1e-14)

    ws, bs = layout.unpack(theta)
    names = [f"layers.{i}.{k}" for i in range(3) for k in ("weight", "bias")]
    params = {}
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        params[f"layers.{i}.weight"] = torch.tensor(w)
        params[f"layers.{i}.bias"] = torch.tensor(b)

    module = MinMaxMLPModule([17, 20, 10, 3])
    with torch.no_grad():
        for i, layer in enumerate(module.layers):
            layer.weight.copy_(params[f"layers.{i}.weight"])
            layer.bias.copy_(params[f"layers.{i}.bias"])
        module.x_offset.fill_(-1.0)  # identity scalers: forward(x) == forward_scaled(x)
        module.y_offset.fill_(-1.0)
    xt = torch.from_numpy(x)
    # The torch twin computes the same scaled forward pass.
    np.testing.assert_allclose(module(xt).detach().numpy(), yhat, atol=1e-14)
    jt = torch.func.jacrev(lambda p: torch.func.functional_call(module, p, (xt,)))(params)
    for i, (w, _b) in enumerate(zip(ws, bs, strict=True)):
        blk = jac[:, :, layout.offsets[i][0]:layout.offsets[i][1]].reshape(16, 3, w.shape[0], w.shape[1] + 1)
        np.testing.assert_allclose(blk[..., :-1], jt[names[2 * i]].numpy(), atol=1e-12)
        np.testing.assert_allclose(blk[..., -1], jt[names[2 * i + 1]].numpy(), atol=1e-12)


def test_gauss_newton_matches_explicit_jacobian() -> None:
    layout, theta, x, y = _setup(n=300)
    jac = np.empty((300, 3, layout.n_params))
    r = (jacobian_into(layout, theta, x, jac) - y).reshape(-1)
    j2 = jac.reshape(-1, layout.n_params)
    jtj, jtr, sse = gauss_newton(layout, theta, x, y)
    np.testing.assert_allclose(jtj, j2.T @ j2, atol=1e-10 * np.abs(jtj).max())
    np.testing.assert_allclose(jtr, j2.T @ r, atol=1e-10 * np.abs(jtr).max())
    assert np.isclose(sse, r @ r)
    assert np.array_equal(jtj, jtj.T)
    # float32 products (LMConfig.float32_jtj): J^T J to ~1e-6 relative, J^T r and the SSE exact
    j32, r32, s32 = gauss_newton(layout, theta, x, y, single=True)
    np.testing.assert_allclose(j32, jtj, atol=1e-5 * np.abs(jtj).max())
    np.testing.assert_array_equal(r32, jtr)
    assert s32 == sse


def test_gauss_newton_cache_gives_the_same_numbers_for_new_parameters() -> None:
    """The LM keeps the first layer's input terms of its fixed fit set across epochs: with the cache
    filled at one theta, the system at another theta is bit for bit the uncached one."""
    layout, theta, x, y = _setup(n=300, seed=3)
    theta2 = theta + 0.1 * np.random.default_rng(4).standard_normal(theta.shape)
    for single in (False, True):
        cache: dict = {}
        gauss_newton(layout, theta, x, y, single=single, cache=cache)
        assert cache  # filled on the first call
        cached = gauss_newton(layout, theta2, x, y, single=single, cache=cache)
        plain = gauss_newton(layout, theta2, x, y, single=single)
        for a, b in zip(cached[:2], plain[:2], strict=True):
            np.testing.assert_array_equal(a, b)
        assert cached[2] == plain[2]


def test_lm_kron_and_explicit_agree_and_descend() -> None:
    layout, theta, x, y = _setup(n=400, seed=1)
    y = np.tanh(x[:, :3] * 1.5 - x[:, 3:6] * x[:, 6:9])  # learnable target
    args = (layout, theta, x[:280], y[:280], x[280:340], y[280:340], x[340:], y[340:])
    ta, ha = train_lm(*args, config=LMConfig(max_epochs=5, max_fail=100, float32_jtj=False))
    tb, hb = train_lm(*args, config=LMConfig(max_epochs=5, max_fail=100, jacobian="explicit"))
    np.testing.assert_allclose(ha.train_mse, hb.train_mse, rtol=1e-6)
    np.testing.assert_allclose(ta, tb, atol=1e-6)
    assert ha.train_mse[-1] < 0.5 * ha.train_mse[0] and ha.epochs == 5 and ha.stop_reason == "max_epochs"
    # The default float32 J^T J proposes nearly the same steps.
    tc, hc = train_lm(*args, config=LMConfig(max_epochs=5, max_fail=100))
    np.testing.assert_allclose(hc.train_mse, ha.train_mse, rtol=1e-3)


def test_lm_threads_give_the_same_training_bit_for_bit() -> None:
    """The normal equations of a large fit set are built by several threads, one sample chunk each;
    the chunks and the order of their sum are fixed, so the training is the one-thread training."""
    from reactive_dmp.training.lm import JACOBIAN_CHUNK, _normal_equations

    n_fit = 2 * JACOBIAN_CHUNK + 100  # three chunks
    layout, theta, x, y = _setup(n=n_fit + 400, seed=2)
    y = np.tanh(x[:, :3] * 1.5 - x[:, 3:6] * x[:, 6:9])
    args = (layout, theta, x[:n_fit], y[:n_fit], x[n_fit:n_fit + 200], y[n_fit:n_fit + 200])
    ta, ha = train_lm(*args, config=LMConfig(max_epochs=4, max_fail=100, threads=1))
    tb, hb = train_lm(*args, config=LMConfig(max_epochs=4, max_fail=100, threads=3))
    np.testing.assert_array_equal(ta, tb)
    assert ha.train_mse == hb.train_mse and ha.val_mse == hb.val_mse and hb.epochs == 4
    # and the chunked sum is the whole-set J^T J (to float32 rounding)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(3) as pool:
        jtj, jtr, mse = _normal_equations(layout, theta, x[:n_fit], y[:n_fit], "kron", False, pool)
    whole, whole_r, sse = gauss_newton(layout, theta, x[:n_fit], y[:n_fit])
    np.testing.assert_allclose(jtj, whole, rtol=1e-9, atol=1e-9 * np.abs(whole).max())
    np.testing.assert_allclose(jtr, whole_r, rtol=1e-9, atol=1e-12)
    assert abs(mse - sse / (n_fit * 3)) < 1e-12


@pytest.mark.parametrize("n", [2 * 4096 + 1, 4 * 4096 + 777])
def test_chunked_mse_on_threads_is_the_whole_sets_bit_for_bit(n) -> None:
    """The LM's trial, validation and test MSEs run their forward pass chunk by chunk on the pool's
    threads: every chunk is computed (a skipped one would leave the buffer's garbage in the sum) and the
    MSE is the one-pass forward's exactly, so the pool cannot change a training."""
    from concurrent.futures import ThreadPoolExecutor

    from reactive_dmp.training._mlp import forward
    from reactive_dmp.training.lm import _chunk_bounds, _mse

    layout, theta, x, _ = _setup(n=n, seed=5)
    y = np.tanh(x[:, :3] - x[:, 3:6])
    bounds = _chunk_bounds(n)
    assert len(bounds) >= 3 and bounds[0][0] == 0 and bounds[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    d = forward(layout, theta, x) - y
    with ThreadPoolExecutor(2) as pool:
        assert _mse(layout, theta, x, y, pool) == float(np.mean(d * d)) == _mse(layout, theta, x, y)


def test_training_reuses_freed_memory_instead_of_faulting_it_in_each_epoch() -> None:
    """``train_lm`` keeps glibc from returning the epochs' large temporaries to the kernel
    (``reactive_dmp._memory``): the normal equations of a 12,000-row fit set then page-fault a small
    fraction of what they do with the default malloc, and give the same numbers."""
    from bench.bench_training import normal_equations_in_child

    default, retained = (normal_equations_in_child(mode, 12000, 5) for mode in ("default", "retained"))
    if retained.get("unsupported"):
        pytest.skip("not glibc: mallopt is not available")
    assert default["sha256"] == retained["sha256"]  # J^T J and J^T r bit for bit
    # (measured: ~8,000-17,000 against ~15-900 a call; the threads' malloc arenas may still grow a little
    # after the warm-up on a loaded machine, so the bound leaves room; doing nothing gives about 1.1)
    assert default["faults"] > 1000 and retained["faults"] < 0.25 * default["faults"], (default, retained)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_input_products_are_numpys_bit_for_bit(dtype) -> None:
    """The J^T J blocks' input products (compiled) are the numpy broadcast products they replace, bit
    for bit, so the LM's steps are the same; and the diagonal blocks' cached layout is the 4-D gather's."""
    from reactive_dmp.training._mlp import _outer_products, _tri_products

    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(5)
    a = rng.standard_normal((300, 21)).astype(dtype)
    b = rng.standard_normal((300, 11)).astype(dtype)
    iu, ju, pos = layout.tri_index(21)
    np.testing.assert_array_equal(_tri_products(layout, a), a[:, iu] * a[:, ju])
    np.testing.assert_array_equal(_tri_products(layout, a[:, ::2]), a[:, ::2][:, layout.tri_index(11)[0]]
                                  * a[:, ::2][:, layout.tri_index(11)[1]])  # a strided view too
    out = _outer_products(a, b)
    assert out.dtype == dtype
    np.testing.assert_array_equal(out, (a[:, :, None] * b[:, None, :]).reshape(300, -1))
    r_tri = rng.standard_normal((10 * 11 // 2, 21 * 22 // 2))
    pos_o = layout.tri_index(10)[2]
    expected = r_tri[pos_o[:, :, None, None], pos[None, None, :, :]].transpose(0, 2, 1, 3).reshape(210, 210)
    np.testing.assert_array_equal(r_tri.take(layout.diagonal_block_index(10, 21)), expected)


def test_block_groups_cover_every_block_once_and_rebuild_gauss_newton_bit_for_bit() -> None:
    """The J^T J blocks split into groups for threads (an odd number of chunks on two threads): every
    layer pair in exactly one group, two groups within 10 % of each other's modelled cost and split as
    the blocks' measured times split them, and the blocks built group by group are gauss_newton's, bit
    for bit."""
    from reactive_dmp.training._mlp import gauss_newton_blocks, gauss_newton_terms

    layout, theta, x, y = _setup(n=300, seed=7)
    pairs = sorted((li, mi) for li in range(3) for mi in range(li, 3))
    for workers in (1, 2, 3, 4, 10):
        groups = layout.block_groups(workers)
        assert len(groups) == min(workers, len(pairs))
        assert sorted(p for g in groups for p in g) == pairs
    loads = sorted(sum(layout.block_cost(p) for p in g) for g in layout.block_groups(2))
    assert loads[1] <= 1.1 * loads[0]
    # as the blocks' measured times split them (13.0 / 13.8 ms a 3,500-row chunk); with the cost model
    # before, the first two layers' cross block went alone to one thread (9.6 against 17.2 ms)
    assert sorted(layout.block_groups(2)) == [[(0, 0), (1, 1), (1, 2)], [(0, 1), (0, 2), (2, 2)]]
    for single in (True, False):
        jtj, jtr, sse = gauss_newton(layout, theta, x, y, single=single)
        terms = gauss_newton_terms(layout, theta, x, y, single=single)
        rebuilt = np.full_like(jtj, np.nan)
        for group in reversed(layout.block_groups(3)):  # in any order
            gauss_newton_blocks(layout, terms, group, rebuilt)
        np.testing.assert_array_equal(rebuilt, jtj)
        np.testing.assert_array_equal(terms.jtr, jtr)
        assert terms.sse == sse
