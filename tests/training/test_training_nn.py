"""Training the coupling network (LM / Adam) on the authors' 823 real samples."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from reactive_dmp.coupling import MinMaxMLP, NeuralCoupling, load_authors_network
from reactive_dmp.metrics import nmse
from reactive_dmp.torch_nets import MinMaxMLPModule
from reactive_dmp.training import LMConfig, TrainingCancelled, train_coupling_network


@pytest.fixture(scope="module")
def lm_result(real_xy):
    X, Y = real_xy
    return train_coupling_network(X, Y, seed=0, restarts=2)


def test_lm_fits_real_data(lm_result, real_xy) -> None:
    r = lm_result
    print(f"\nLM on 823 samples: NMSE train {np.round(r.nmse_train, 3)}, test {np.round(r.nmse_test, 3)}, "
          f"{r.restarts_used} restarts, {r.epochs} epochs ({r.stop_reason}), {r.elapsed_s:.2f} s")
    assert r.algorithm == "lm" and r.params.layer_sizes == [17, 20, 10, 3]
    assert np.all(r.nmse_train[1:] < 0.6) and np.all(r.nmse_test[1:] < 0.9)
    assert r.train_index.size + r.test_index.size == 823 and r.test_index.size == round(0.2 * 823)
    assert np.intersect1d(r.train_index, r.test_index).size == 0
    # The reported NMSE is that of the returned network.
    X, Y = real_xy
    np.testing.assert_allclose(nmse(r.params.forward(X[r.test_index]), Y[r.test_index]), r.nmse_test)
    meta = r.params.metadata
    assert meta["algorithm"] == "lm" and meta["seed"] == 0 and meta["restarts_used"] == r.restarts_used
    assert len(r.train_mse) == len(r.val_mse) == r.epochs + 1
    assert r.train_mse[-1] < r.train_mse[0]
    json.dumps(r.summary())


def test_same_seed_same_weights_different_seed_differs(real_xy) -> None:
    X, Y = real_xy
    kw = dict(restarts=1, max_epochs=8)
    a = train_coupling_network(X, Y, seed=3, **kw).params
    b = train_coupling_network(X, Y, seed=3, **kw).params
    c = train_coupling_network(X, Y, seed=4, **kw).params
    for wa, wb in zip(a.weights + a.biases, b.weights + b.biases, strict=True):
        assert np.array_equal(wa, wb)
    assert not all(np.array_equal(wa, wc) for wa, wc in zip(a.weights, c.weights, strict=True))


def test_numpy_forward_matches_torch_module(lm_result, real_xy) -> None:
    X, _ = real_xy
    params = lm_result.params
    module = MinMaxMLPModule.from_params(params)
    with torch.no_grad():
        yt = module(torch.from_numpy(X)).numpy()
    np.testing.assert_allclose(params.forward(X), yt, atol=1e-9, rtol=0)
    np.testing.assert_allclose(NeuralCoupling(params).predict(X), yt, atol=1e-9, rtol=0)


def test_params_json_round_trip(lm_result, real_xy, tmp_path) -> None:
    X, _ = real_xy
    params = lm_result.params
    back = MinMaxMLP.from_json_dict(json.loads(json.dumps(params.to_json_dict())))
    assert np.array_equal(back.forward(X), params.forward(X))
    assert back.metadata == params.metadata
    path = tmp_path / "net.json"
    lm_result.coupling().save(path)
    assert np.array_equal(NeuralCoupling.load(path).predict(X), params.forward(X))


def test_cancel_raises(real_xy) -> None:
    X, Y = real_xy
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 3

    with pytest.raises(TrainingCancelled):
        train_coupling_network(X, Y, restarts=2, cancel=cancel)
    assert len(calls) == 4
    with pytest.raises(TrainingCancelled):
        train_coupling_network(X, Y, algorithm="adam", cancel=lambda: True)


def test_progress_callback_fractions_increase(real_xy) -> None:
    X, Y = real_xy
    seen: list[tuple[float, dict]] = []
    r = train_coupling_network(X, Y, restarts=2, max_epochs=5, nmse_threshold=0.0,
                               progress=lambda f, info: seen.append((f, info)))
    fr = [f for f, _ in seen]
    assert len(fr) >= 3 and fr[-1] == 1.0 and seen[-1][1]["done"]
    assert all(b >= a for a, b in zip(fr, fr[1:], strict=False)) and 0.0 < fr[0] < 1.0
    per_epoch = [info for _, info in seen[:-1]]
    assert {"restart", "epoch", "train_mse", "val_mse", "mu"} <= per_epoch[0].keys()
    assert r.restarts_used == 2 and not r.accepted  # threshold 0: no net accepted, best on test kept


def test_progress_bar(real_xy, capsys) -> None:
    X, Y = real_xy
    train_coupling_network(X, Y, restarts=1, max_epochs=3, progress=True)


def test_acceptance_stops_at_first_good_net(real_xy) -> None:
    X, Y = real_xy
    r = train_coupling_network(X, Y, restarts=3, max_epochs=5, nmse_threshold=1e6)
    assert r.accepted and r.restarts_used == 1 and r.kept_restart == 0


def test_adam_trains_and_is_repeatable(real_xy) -> None:
    X, Y = real_xy
    kw = dict(algorithm="adam", restarts=1, max_epochs=150, seed=1)
    a = train_coupling_network(X, Y, **kw)
    b = train_coupling_network(X, Y, **kw)
    print(f"\nAdam (150 epochs): NMSE train {np.round(a.nmse_train, 3)}, test {np.round(a.nmse_test, 3)}")
    assert np.all(a.nmse_train[1:] < 0.9)
    assert all(np.array_equal(w1, w2) for w1, w2 in zip(a.params.weights, b.params.weights, strict=True))


def test_authors_network_nmse_on_real_samples(real_xy, authors_net_dir) -> None:
    X, Y = real_xy
    net = load_authors_network(authors_net_dir)
    nm = nmse(net.forward(X), Y)
    print(f"\nauthors' cyl_multi_settings net on the 823 samples: NMSE {np.round(nm, 3)}")
    assert nm.shape == (3,) and np.all(np.isfinite(nm))


def test_nmse_guards_constant_target() -> None:
    t = np.column_stack([np.ones(5), np.arange(5.0)])
    nm = nmse(t, t)
    assert np.all(nm == 0)
    assert np.isfinite(nmse(t + 1.0, t)).all()


@pytest.mark.parametrize(
    ("xmod", "ymod", "match"),
    [
        (lambda X: np.where(np.arange(X.size).reshape(X.shape) == 40, np.nan, X), None, "X has 1 non-finite"),
        (None, lambda Y: np.where(np.arange(Y.size).reshape(Y.shape) == 7, np.inf, Y), "Y has 1 non-finite"),
        (lambda X: X[:-1], None, "same number of rows"),
        (lambda X: X[:, 0], None, "X must have shape"),
        (None, lambda Y: Y[:, 0], "Y must have shape"),
        (lambda X: X[:9], lambda Y: Y[:9], "at least 10 samples"),
    ],
)
def test_bad_inputs_raise(real_xy, xmod, ymod, match) -> None:
    X, Y = real_xy
    X = xmod(X) if xmod else X
    Y = ymod(Y) if ymod else Y
    with pytest.raises(ValueError, match=match):
        train_coupling_network(X, Y, restarts=1, max_epochs=2)


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"algorithm": "sgd"}, "algorithm"), ({"restarts": 0}, "restarts"), ({"test_fraction": 1.0}, "test_fraction"),
     ({"hidden": ()}, "hidden"), ({"init": "zeros"}, "init"), ({"progress": 3}, "progress"),
     ({"lm_config": LMConfig(jacobian="dense")}, "jacobian")],
)
def test_bad_options_raise(real_xy, kw, match) -> None:
    X, Y = real_xy
    with pytest.raises(ValueError, match=match):
        train_coupling_network(X[:50], Y[:50], max_epochs=2, **kw)


def test_small_dataset_trains(real_xy) -> None:
    X, Y = real_xy
    r = train_coupling_network(X[:10], Y[:10], restarts=1, max_epochs=5)
    assert np.all(np.isfinite(r.nmse_train))


def test_lm_training_does_not_import_torch() -> None:
    """torch is Adam's alone: a fresh process that trains with LM (the service's retraining worker, a CLI
    run) imports the training and learning modules without it (it took ~1.5 s of every such start)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np; from reactive_dmp.training import train_coupling_network; "
            "import reactive_dmp.learning, reactive_dmp.training.unroll_tuning; "
            "r = np.random.default_rng(0); x = r.uniform(-1, 1, (60, 17)); "
            "train_coupling_network(x, np.tanh(x[:, :3]), restarts=1, max_epochs=3); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
