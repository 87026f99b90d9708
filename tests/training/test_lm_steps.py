"""The LM step solve: a float32 Cholesky factor refined against the float64 system, float64's where
that is not accurate, on one BLAS thread."""

from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.linalg import cho_factor, solve_triangular
from threadpoolctl import ThreadpoolController, threadpool_limits

from reactive_dmp.training._mlp import Layout, gauss_newton, init_theta
from reactive_dmp.training.lm import (
    REFINED_RESIDUAL,
    LMConfig,
    _normal_equations,
    _one_blas_thread,
    _Steps,
    train_lm,
)


def _system(n: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A real Gauss-Newton system of the paper's 603-parameter net."""
    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 17))
    y = np.tanh(x[:, :3] * 1.5 - x[:, 3:6] * x[:, 6:9])
    jtj, jtr, _ = gauss_newton(layout, init_theta(layout, rng), x, y)
    return jtj, jtr


def _float64_step(jtj: np.ndarray, jtr: np.ndarray, mu: float) -> np.ndarray:
    return _Steps(jtj, jtr, False, contextlib.nullcontext)(mu)


def test_float64_step_is_numpys_factor_of_the_damped_system_bit_for_bit() -> None:
    """The float64 path hands numpy the system transposed (contiguous copies for LAPACK) and adds mu in
    place: that gives the factor of ``jtj + mu I`` bit for bit only because the normal equations are
    exactly symmetric, as built (pooled or not, over several chunks)."""
    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(8)
    x = rng.uniform(-1, 1, (9000, 17))
    y = np.tanh(x[:, :3] - x[:, 3:6] * x[:, 6:9])
    theta = init_theta(layout, rng)
    with ThreadPoolExecutor(2) as pool:
        for kwargs in ({}, {"pool": pool, "workers": 2}):
            jtj, jtr, _ = _normal_equations(layout, theta, x, y, "kron", True, **kwargs)
            np.testing.assert_array_equal(jtj, jtj.T)
    for mu in (1e-3, 1e-1, 1.0, 10.0):  # (scipy's LAPACK gives other last bits for some of these)
        chol = np.linalg.cholesky(jtj + mu * np.eye(jtj.shape[0]))
        half = solve_triangular(chol, jtr, lower=True, check_finite=False)
        expected = solve_triangular(chol.T, half, lower=False, check_finite=False)
        np.testing.assert_array_equal(_float64_step(jtj, jtr, mu), expected)


@pytest.mark.parametrize("mu", [1e-1, 1.0, 10.0])
def test_float32_factor_gives_the_float64_step(mu: float) -> None:
    jtj, jtr = _system()
    eye = np.eye(jtj.shape[0])
    step = _Steps(jtj, jtr, True, contextlib.nullcontext)(mu)
    exact = np.linalg.solve(jtj + mu * eye, jtr)
    assert step.dtype == np.float64
    assert np.linalg.norm(step - exact) <= 1e-5 * np.linalg.norm(exact)
    assert np.linalg.norm(jtr - (jtj + mu * eye) @ step) <= REFINED_RESIDUAL * np.linalg.norm(jtr)
    # the float32 factor was used (float64's would give the float64 path's bits)
    assert not np.array_equal(step, _float64_step(jtj, jtr, mu))


def test_ill_conditioned_or_indefinite_float32_systems_fall_back_to_float64() -> None:
    """Rank-deficient J^T J with mu ~ 0 (float32 rounding makes the factor fail) and an ill-conditioned
    one (the float32 factor exists, its refined step is inaccurate): the step is float64's, bit for bit."""
    rng = np.random.default_rng(3)
    j = rng.standard_normal((40, 200))  # rank 40 of 200
    jtj, jtr = j.T @ j, j.T @ rng.standard_normal(40)
    for mu in (1e-9, 1e-6):
        step = _Steps(jtj, jtr, True, contextlib.nullcontext)(mu)
        np.testing.assert_array_equal(step, _float64_step(jtj, jtr, mu))
    # positive definite in float32 too, but cond 1e6: the float32 factor exists, its step is too far off
    q, _ = np.linalg.qr(rng.standard_normal((100, 100)))
    a = (q * np.logspace(0, -6, 100)) @ q.T
    a = (a + a.T) / 2
    b = rng.standard_normal(100)
    cho_factor(a.astype(np.float32), lower=True)  # does not raise
    step = _Steps(a, b, True, contextlib.nullcontext)(0.0)
    np.testing.assert_array_equal(step, _float64_step(a, b, 0.0))
    with pytest.raises(np.linalg.LinAlgError):  # not positive definite in float64 either: LM raises mu
        _Steps(-np.eye(5), np.ones(5), True, contextlib.nullcontext)(0.0)


def test_factorisations_run_on_one_blas_thread_and_restore_the_callers() -> None:
    blas = ThreadpoolController().select(user_api="blas")
    with threadpool_limits(limits=1, user_api="blas"):
        assert _one_blas_thread() is contextlib.nullcontext  # nothing to switch
    with threadpool_limits(limits=2, user_api="blas"):
        if all(lib.num_threads < 2 for lib in blas.lib_controllers):
            pytest.skip("this machine's BLAS runs one thread")
        one = _one_blas_thread()
        with one():
            assert all(lib.num_threads == 1 for lib in ThreadpoolController().select(user_api="blas").lib_controllers)
        assert max(lib.num_threads for lib in ThreadpoolController().select(user_api="blas").lib_controllers) == 2


def test_float32_steps_train_as_well_as_float64_steps() -> None:
    layout = Layout((17, 20, 10, 3))
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (700, 17))
    y = np.tanh(x[:, :3] * 1.5 - x[:, 3:6] * x[:, 6:9])
    args = (layout, init_theta(layout, rng), x[:500], y[:500], x[500:600], y[500:600], x[600:], y[600:])
    _, h32 = train_lm(*args, config=LMConfig(max_epochs=30, max_fail=100, float32_cholesky=True))
    _, h64 = train_lm(*args, config=LMConfig(max_epochs=30, max_fail=100))  # the default: float64 factors
    # the same first steps (to float32 rounding of the proposals), then the same descent
    np.testing.assert_allclose(h32.train_mse[:4], h64.train_mse[:4], rtol=1e-4)
    assert h32.train_mse[-1] < 0.1 * h32.train_mse[0]
    assert h32.train_mse[-1] <= 1.5 * h64.train_mse[-1] and h64.train_mse[-1] <= 1.5 * h32.train_mse[-1]


def test_lm_config_as_json_options_and_its_unknown_fields_refused() -> None:
    from reactive_dmp.training import train_coupling_network

    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (300, 17))
    y = np.tanh(x[:, :3])
    kw = {"seed": 0, "restarts": 1, "max_epochs": 8}
    as_dict = train_coupling_network(x, y, lm_config={"float32_cholesky": True}, **kw)
    as_config = train_coupling_network(x, y, lm_config=LMConfig(float32_cholesky=True), **kw)
    default = train_coupling_network(x, y, **kw)
    np.testing.assert_array_equal(as_dict.params.weights[0], as_config.params.weights[0])
    assert not np.array_equal(as_dict.params.weights[0], default.params.weights[0])  # float32 steps differ
    with pytest.raises(ValueError, match="no option 'float32_cholsky'.*float32_cholesky"):
        train_coupling_network(x, y, lm_config={"float32_cholsky": True}, **kw)
    with pytest.raises(ValueError, match="LMConfig or a dict"):
        train_coupling_network(x, y, lm_config=[("mu", 1.0)], **kw)
