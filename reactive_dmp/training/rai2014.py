"""The Rai et al. 2014 baseline coupling model (REFERENCE §7): Hoffmann-style features + ARD.

Features (local frame), for each obstacle point ``o`` with ``d = o - p``:

- ``theta = |acos(d . v / (|d| |v|))|`` (angle between velocity and the direction to the point),
- ``R v`` = ``v`` rotated by pi/2 about ``d x v`` (Rodrigues; since the axis is orthogonal to v this
  is ``(d x v)/|d x v| x v``); where ``|d x v|`` is ~0 (or ``v`` = 0) the point contributes 0,
- ``phi1(beta, k) = tau (R v) (pi - theta) theta exp(-beta theta) exp(-k |d|^2)``,
- ``phi3(k3) = tau (R v) exp(-k3 |d|^2)``, with ``tau = T / 0.5``,

averaged over the obstacle points. Grid: ``beta = linspace(1/pi, 21/pi, 10)`` x ``k = 1/s^2``,
``s = linspace(0.05, 0.75, 10)`` m (100 phi1, index ``10 * i_beta + i_k``) followed by 10 phi3 with
``k3 = 1/s^2`` (index ``100 + i_k``): 110 features, each a 3-vector. The model is
``C_t[:, a] = sum_f w_a[f] * phi_f[:, a]``: one weight set per output axis, no intercept (far from
the obstacle all features, and so C_t, vanish).

Fit per axis (:func:`fit_rai2014`): design ``Phi_a`` (B, 110) = a-th components, columns scaled by
their RMS (uncentred, as the model has no intercept) and the target by its RMS, then pre-pruning

1. columns with near-zero variance or RMS: after scaling, near-constant columns; before it, columns
   whose raw RMS is below ``min_relative_rms`` (1e-3) of the axis's largest. All features have the
   same units (tau x velocity x kernel), and a column that small is all but inactive on the data:
   its weight, fitted to the few rows where it is not ~0, is ill-determined and came out up to 8e8
   in a synthetic near-goal setting, where an unroll that came closer than the demonstrations
   diverged (2 km from the goal). The reference's "low variance" rule does not say which scale; with
   the floor that setting's unroll ends 2.4 cm from the goal, at a training NMSE of 0.60 / 0.03 / 0.42
   (x / y / z) against 0.58 / 0.01 / 0.41.
2. near-duplicate columns (|uncentred correlation| > 0.999, the later one goes),
3. columns the scaled design cannot tell from the others to working precision: a column-pivoted QR
   (:func:`scipy.linalg.qr`) ranks the columns from the most to the least independent, and those
   past the numerical rank (``|R_ii| <=`` :data:`RANK_TOLERANCE` ``|R_00|``) go;
4. while the condition number of the scaled design exceeds 100, the column with the largest
   (uncentred) variance inflation factor, computed from the design's QR factor R,

then scikit-learn's :class:`~sklearn.linear_model.ARDRegression` (no intercept); weights whose
precision exceeds 1e3 (in the scaled units: a weight of ~3% of the target RMS per unit-RMS feature)
are pruned to 0.

Rules 3 and 4 replace a VIF loop on the inverse of the Gram matrix ``Z^T Z``. The kernel columns are
so nearly collinear that the Gram matrix was numerically singular (condition number inf, first VIFs
~1e16), so which column went first was rounding noise: a ~5e-16 change of the features (einsum to
matmul) changed the kept columns in all 42 of 42 synthetic settings checked. On R (condition number
cond(Z), not cond(Z)^2) 7 of the 42 still change: the R diagonal decays smoothly through the rank
cut, with no gap, so near-ties remain there.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from ..coupling import write_json_atomic
from ..metrics import nmse
from .nn import MIN_SAMPLES, split_indices

FORMAT = "reactive_dmp.rai2014/1"
REFERENCE_DURATION = 0.5  # s
N_AXES = 3
DEFAULT_BETAS = np.linspace(1.0 / np.pi, 21.0 / np.pi, 10)
DEFAULT_WIDTHS = np.linspace(0.05, 0.75, 10)  # m
#: Chunk of states for the feature computation (bounds memory at ~chunk * P * 110 floats).
FEATURE_CHUNK = 1024


def _grid(betas: ArrayLike | None, ks: ArrayLike | None, k3s: ArrayLike | None
          ) -> tuple[NDArray, NDArray, NDArray]:
    b = DEFAULT_BETAS if betas is None else np.asarray(betas, dtype=float).reshape(-1)
    k = 1.0 / DEFAULT_WIDTHS**2 if ks is None else np.asarray(ks, dtype=float).reshape(-1)
    k3 = 1.0 / DEFAULT_WIDTHS**2 if k3s is None else np.asarray(k3s, dtype=float).reshape(-1)
    return b, k, k3


def _check_state(p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike, duration: ArrayLike
                 ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    p, v, o = np.asarray(p, dtype=float), np.asarray(v, dtype=float), np.asarray(obstacle_points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"p must have shape (B, 3), got {p.shape}")
    if v.shape != p.shape:
        raise ValueError(f"v must have the shape of p {p.shape}, got {v.shape}")
    if o.ndim == 2:
        o = np.broadcast_to(o, (p.shape[0], *o.shape))
    if o.ndim != 3 or o.shape[0] != p.shape[0] or o.shape[2] != 3 or o.shape[1] == 0:
        raise ValueError(f"obstacle_points must have shape (B, P, 3) or (P, 3) with P >= 1, got {o.shape}")
    t = np.asarray(duration, dtype=float)
    if t.ndim > 1 or (t.ndim == 1 and t.shape[0] != p.shape[0]):
        raise ValueError(f"duration must be a scalar or have shape ({p.shape[0]},), got {t.shape}")
    t = np.broadcast_to(t, (p.shape[0],))
    for name, a in (("p", p), ("v", v), ("obstacle_points", o), ("duration", t)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains non-finite values")
    if np.any(t <= 0):
        raise ValueError("duration must be positive")
    return p, v, o, t


def rai2014_features(
    p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike, duration: ArrayLike, *,
    betas: ArrayLike | None = None, ks: ArrayLike | None = None, k3s: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """The Rai-2014 feature vectors for a batch of states against one obstacle each.

    Args:
        p: (B, 3) end-effector positions, local frame, m.
        v: (B, 3) velocities, local frame, m/s.
        obstacle_points: (B, P, 3) or (P, 3) obstacle points, local frame, m.
        duration: scalar or (B,) movement duration T, s.
        betas, ks, k3s: grid (defaults: module docstring); ks, k3s in 1/m^2.

    Returns:
        (B, len(betas) * len(ks) + len(k3s), 3): feature f's 3-vector (m/s; local frame) per state.
    """
    p, v, o, t = _check_state(p, v, obstacle_points, duration)
    b_grid, k_grid, k3_grid = _grid(betas, ks, k3s)
    n_b, n_k, n_k3 = b_grid.size, k_grid.size, k3_grid.size
    bsz, n_pts = p.shape[0], o.shape[1]
    out = np.empty((bsz, n_b * n_k + n_k3, 3))
    tau = t / REFERENCE_DURATION
    for s in range(0, bsz, FEATURE_CHUNK):
        e = min(bsz, s + FEATURE_CHUNK)
        d = o[s:e] - p[s:e, None, :]  # (C, P, 3)
        vc = np.broadcast_to(v[s:e, None, :], d.shape)
        dist2 = np.einsum("cpk,cpk->cp", d, d)
        speed = np.linalg.norm(v[s:e], axis=1)[:, None]  # (C, 1)
        axis = np.cross(d, vc)
        axis_n = np.linalg.norm(axis, axis=2)
        dn = np.sqrt(dist2)
        scale_ref = dn * speed  # |d| |v|
        valid = axis_n > 1e-12 * np.maximum(scale_ref, 1e-300)
        valid &= scale_ref > 0
        cos = np.where(valid, np.einsum("cpk,cpk->cp", d, vc) / np.where(valid, scale_ref, 1.0), 1.0)
        theta = np.abs(np.arccos(np.clip(cos, -1.0, 1.0)))
        k_unit = axis / np.where(valid, axis_n, 1.0)[:, :, None]
        rv = np.cross(k_unit, vc) * valid[:, :, None]  # R v, (C, P, 3); 0 where undefined
        ang = ((np.pi - theta) * theta)[:, :, None] * np.exp(-theta[:, :, None] * b_grid)  # (C, P, n_b)
        rad = np.exp(-dist2[:, :, None] * k_grid)  # (C, P, n_k)
        rad3 = np.exp(-dist2[:, :, None] * k3_grid)
        w1 = (ang[:, :, :, None] * rad[:, :, None, :]).reshape(e - s, n_pts, n_b * n_k)
        w = np.concatenate([w1, rad3], axis=2)  # (C, P, F)
        # a batched matmul: numpy's einsum runs this contraction unoptimised, ~14x slower (training bench)
        out[s:e] = np.matmul(w.transpose(0, 2, 1), rv) * (tau[s:e] / n_pts)[:, None, None]
    return out


@dataclass
class AxisModel:
    """One output axis: kept feature columns, their scales, weights (scaled units), target scale."""

    kept: NDArray[np.int64]
    col_scale: NDArray[np.float64]
    weights: NDArray[np.float64]
    y_scale: float
    condition_number: float = float("nan")
    n_nonzero: int = 0

    def predict(self, phi_axis: NDArray[np.float64]) -> NDArray[np.float64]:
        """phi_axis (B, F) -> (B,)."""
        if self.kept.size == 0:
            return np.zeros(phi_axis.shape[0])
        return (phi_axis[:, self.kept] / self.col_scale) @ self.weights * self.y_scale


@dataclass
class Rai2014Coupling:
    """The Rai et al. 2014 coupling model; implements ``reactive_dmp.coupling.CouplingModel``.

    ``coupling_term(p (B, 3), v (B, 3), obstacle_points (B, P, 3) or (P, 3), duration)`` -> (B, 3),
    local frame, forcing-term units.
    """

    betas: NDArray[np.float64]
    ks: NDArray[np.float64]
    k3s: NDArray[np.float64]
    axes: list[AxisModel]
    metadata: dict[str, Any] = field(default_factory=dict)
    name: str = "rai2014"

    def __post_init__(self) -> None:
        self.betas, self.ks, self.k3s = (np.asarray(a, dtype=float).reshape(-1) for a in (self.betas, self.ks,
                                                                                        self.k3s))
        if len(self.axes) != N_AXES:
            raise ValueError(f"need {N_AXES} axis models, got {len(self.axes)}")
        n_f = self.n_features
        for i, ax in enumerate(self.axes):
            ax.kept = np.asarray(ax.kept, dtype=np.int64).reshape(-1)
            ax.col_scale = np.asarray(ax.col_scale, dtype=float).reshape(-1)
            ax.weights = np.asarray(ax.weights, dtype=float).reshape(-1)
            if not (ax.kept.shape == ax.col_scale.shape == ax.weights.shape):
                raise ValueError(f"axis {i}: kept, col_scale and weights must have equal lengths")
            if ax.kept.size and (ax.kept.min() < 0 or ax.kept.max() >= n_f):
                raise ValueError(f"axis {i}: kept column index out of range 0..{n_f - 1}")
            if not (np.all(np.isfinite(ax.col_scale)) and np.all(ax.col_scale > 0)
                    and np.all(np.isfinite(ax.weights)) and np.isfinite(ax.y_scale)):
                raise ValueError(f"axis {i}: scales and weights must be finite (scales positive)")

    @property
    def n_features(self) -> int:
        return self.betas.size * self.ks.size + self.k3s.size

    def features(self, p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike, duration: ArrayLike
                 ) -> NDArray[np.float64]:
        """(B, F, 3) features on this model's grid (:func:`rai2014_features`)."""
        return rai2014_features(p, v, obstacle_points, duration, betas=self.betas, ks=self.ks, k3s=self.k3s)

    def predict_features(self, phi: NDArray[np.float64]) -> NDArray[np.float64]:
        """C_t (B, 3) from precomputed features (B, F, 3)."""
        phi = np.asarray(phi, dtype=float)
        if phi.ndim != 3 or phi.shape[1:] != (self.n_features, N_AXES):
            raise ValueError(f"features must have shape (B, {self.n_features}, 3), got {phi.shape}")
        return np.stack([ax.predict(phi[:, :, a]) for a, ax in enumerate(self.axes)], axis=1)

    def coupling_term(self, p, v, obstacle_points, duration) -> NDArray[np.float64]:  # noqa: ANN001
        return self.predict_features(self.features(p, v, obstacle_points, duration))

    # --- JSON --------------------------------------------------------------------------------------

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "grid": {"betas": self.betas.tolist(), "ks": self.ks.tolist(), "k3s": self.k3s.tolist()},
            "axes": [{"kept": ax.kept.tolist(), "col_scale": ax.col_scale.tolist(),
                      "weights": ax.weights.tolist(), "y_scale": float(ax.y_scale),
                      "condition_number": _finite_or_none(ax.condition_number), "n_nonzero": int(ax.n_nonzero)}
                     for ax in self.axes],
            "metadata": self.metadata,
        }

    @classmethod
    def from_json_dict(cls, data: dict[str, Any]) -> Rai2014Coupling:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} model description")
        try:
            g = data["grid"]
            axes = [AxisModel(kept=np.asarray(a["kept"], dtype=np.int64), col_scale=np.asarray(a["col_scale"], float),
                              weights=np.asarray(a["weights"], float), y_scale=float(a["y_scale"]),
                              condition_number=float(a.get("condition_number") or float("nan")),
                              n_nonzero=int(a.get("n_nonzero", 0)))
                    for a in data["axes"]]
            return cls(betas=g["betas"], ks=g["ks"], k3s=g["k3s"], axes=axes, metadata=dict(data.get("metadata", {})))
        except KeyError as exc:
            raise ValueError(f"model description lacks field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid {FORMAT} model description: {exc}") from exc

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, self.to_json_dict())

    @classmethod
    def load(cls, path: str | Path) -> Rai2014Coupling:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read model file {str(path)!r}: {exc}") from exc
        return cls.from_json_dict(data)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


#: Pre-pruning rule 3: a pivoted-QR diagonal entry at most this share of the first marks a column the
#: design cannot tell from the ones before it (cond(Z) <= ~1e6 after it, so rule 4's VIFs are accurate).
RANK_TOLERANCE = 1e-6


def prune_columns(z: NDArray[np.float64], *, max_condition: float = 100.0, dup_corr: float = 0.999,
                  var_tol: float = 1e-10) -> tuple[NDArray[np.int64], float]:
    """Pre-pruning of a design matrix ``z`` (B, F) whose columns are scaled to unit RMS.

    Returns the kept column indices (ascending) and the condition number (2-norm) of ``z[:, kept]``.
    See the module docstring for the rules (2-4 here; rule 1's raw-RMS floor is :func:`fit_rai2014`'s).
    """
    b, f = z.shape
    rms = np.sqrt(np.mean(z * z, axis=0))
    std = np.std(z, axis=0)
    keep = [j for j in range(f) if rms[j] > var_tol and std[j] > np.sqrt(var_tol)]
    if not keep:
        return np.zeros(0, dtype=np.int64), float("nan")
    zk = z[:, keep]
    gram = zk.T @ zk / b  # uncentred correlation (unit RMS columns)
    kept2: list[int] = []
    for i in range(len(keep)):
        if all(abs(gram[i, j]) <= dup_corr for j in kept2):
            kept2.append(i)
    # rules 3 and 4 on the QR factor R (Z^T Z = R^T R): cond(R) = cond(Z), the Gram matrix's is its square
    cols = [keep[i] for i in kept2]
    r, piv = scipy.linalg.qr(z[:, cols], mode="r", pivoting=True)
    r_abs = np.abs(np.diag(r))
    rank = int(np.count_nonzero(r_abs > RANK_TOLERANCE * r_abs[0]))
    order = np.argsort(piv[:rank])  # the kept columns back in ascending order
    idx = [cols[i] for i in piv[:rank][order]]
    # Z[:, S] = Q R[:, S] with Q orthonormal, so the R factor of any column subset of Z is that of the
    # same columns of the small (rank x rank) R: one pass over the B rows, then only F x F work per drop
    r_kept = r[:rank, :rank][:, order]
    pos = list(range(len(idx)))
    while True:
        r = scipy.linalg.qr(r_kept[:, pos], mode="r")[0][: len(pos)]
        sv = scipy.linalg.svdvals(r)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        if cond <= max_condition or len(pos) <= 1:
            break
        # uncentred VIF_j = b * [(Z^T Z)^-1]_jj = b * |row j of R^-1|^2
        r_inv = scipy.linalg.solve_triangular(r, np.eye(len(pos)))
        vif = b * np.sum(r_inv * r_inv, axis=1)
        worst = int(np.argmax(np.where(np.isfinite(vif), vif, np.inf)))
        del pos[worst]
    return np.asarray([idx[i] for i in pos], dtype=np.int64), cond


def fit_rai2014(
    p: ArrayLike, v: ArrayLike, obstacle_points: ArrayLike, duration: ArrayLike, Ct_target: ArrayLike, *,
    test_fraction: float = 0.0, seed: int = 0, max_condition: float = 100.0, threshold_lambda: float = 1e3,
    betas: ArrayLike | None = None, ks: ArrayLike | None = None, k3s: ArrayLike | None = None,
    min_relative_rms: float = 1e-3,
) -> Rai2014Coupling:
    """Fit the Rai-2014 model to coupling-term targets.

    Args:
        p, v, obstacle_points, duration: the states, as :func:`rai2014_features` (local frame, SI).
        Ct_target: (B, 3) target coupling terms, local frame.
        test_fraction: if > 0, a seeded share of the samples is held out and its NMSE recorded.
        seed: seeds the hold-out split.
        max_condition: pre-pruning stops once the scaled design's condition number is at most this.
        threshold_lambda: ARD precision above which a weight is pruned (scaled units).
        min_relative_rms: columns whose raw RMS is below this share of the axis's largest are
            dropped before pre-pruning (module docstring, rule 1); 0 keeps them.

    Returns:
        The model; ``model.metadata`` holds ``nmse_train`` (3,) and, with a hold-out, ``nmse_test``,
        plus per-axis kept / non-zero counts and condition numbers.

    Raises:
        ValueError: bad shapes, non-finite values or fewer than 10 samples.
    """
    p_, v_, o_, t_ = _check_state(p, v, obstacle_points, duration)
    b_grid, k_grid, k3_grid = _grid(betas, ks, k3s)
    phi = rai2014_features(p_, v_, o_, t_, betas=b_grid, ks=k_grid, k3s=k3_grid)
    return fit_rai2014_features(phi, Ct_target, betas=b_grid, ks=k_grid, k3s=k3_grid, test_fraction=test_fraction,
                                seed=seed, max_condition=max_condition, threshold_lambda=threshold_lambda,
                                min_relative_rms=min_relative_rms)


def fit_rai2014_features(
    phi: ArrayLike, Ct_target: ArrayLike, *, betas: ArrayLike | None = None, ks: ArrayLike | None = None,
    k3s: ArrayLike | None = None, test_fraction: float = 0.0, seed: int = 0, max_condition: float = 100.0,
    threshold_lambda: float = 1e3, min_relative_rms: float = 1e-3,
) -> Rai2014Coupling:
    """:func:`fit_rai2014` on features already computed by :func:`rai2014_features` with the grid
    ``betas``, ``ks``, ``k3s`` (e.g. per obstacle, when the obstacles have different numbers of points)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import ARDRegression

    phi = np.asarray(phi, dtype=float)
    b_grid, k_grid, k3_grid = _grid(betas, ks, k3s)
    n_features = b_grid.size * k_grid.size + k3_grid.size
    if phi.ndim != 3 or phi.shape[1:] != (n_features, N_AXES):
        raise ValueError(f"features must have shape (B, {n_features}, 3) for this grid, got {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("features contain non-finite values")
    y = np.asarray(Ct_target, dtype=float)
    if y.shape != (phi.shape[0], N_AXES):
        raise ValueError(f"Ct_target must have shape ({phi.shape[0]}, 3), got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("Ct_target contains non-finite values")
    if phi.shape[0] < MIN_SAMPLES:
        raise ValueError(f"need at least {MIN_SAMPLES} samples to fit, got {phi.shape[0]}")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in [0, 1), got {test_fraction}")
    if not 0.0 <= min_relative_rms < 1.0:
        raise ValueError(f"min_relative_rms must lie in [0, 1), got {min_relative_rms}")
    n = phi.shape[0]
    if test_fraction > 0:
        tr, te = split_indices(n, (1.0 - test_fraction, test_fraction), np.random.default_rng([seed, 2014]))
    else:
        tr, te = np.arange(n), np.zeros(0, dtype=np.int64)
    axes: list[AxisModel] = []
    for a in range(N_AXES):
        pa = phi[tr, :, a]
        ya = y[tr, a]
        col_rms = np.sqrt(np.mean(pa * pa, axis=0))
        # all-zero columns pass this floor when every column is zero; prune_columns' own rule drops them
        active = np.flatnonzero(col_rms >= min_relative_rms * col_rms.max())
        safe = np.where(col_rms > 0, col_rms, 1.0)
        z = pa / safe
        kept_active, cond = prune_columns(z[:, active], max_condition=max_condition)
        kept = active[kept_active]
        y_scale = float(np.sqrt(np.mean(ya * ya)))
        if kept.size == 0 or y_scale == 0.0:
            axes.append(AxisModel(kept=np.zeros(0, np.int64), col_scale=np.zeros(0), weights=np.zeros(0),
                                  y_scale=y_scale if y_scale > 0 else 1.0, condition_number=cond))
            continue
        ard = ARDRegression(fit_intercept=False, threshold_lambda=threshold_lambda, max_iter=500)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            ard.fit(z[:, kept], ya / y_scale)
        w = np.array(ard.coef_, dtype=float)
        w[np.asarray(ard.lambda_) > threshold_lambda] = 0.0
        axes.append(AxisModel(kept=kept, col_scale=col_rms[kept], weights=w, y_scale=y_scale,
                              condition_number=cond, n_nonzero=int(np.count_nonzero(w))))
    model = Rai2014Coupling(betas=b_grid, ks=k_grid, k3s=k3_grid, axes=axes)
    meta: dict[str, Any] = {
        "n_train": int(tr.size), "n_test": int(te.size), "seed": int(seed),
        "nmse_train": nmse(model.predict_features(phi[tr]), y[tr]).tolist(),
        "kept": [int(ax.kept.size) for ax in axes], "nonzero": [ax.n_nonzero for ax in axes],
        "condition_number": [_finite_or_none(ax.condition_number) for ax in axes],
        "max_condition": float(max_condition), "threshold_lambda": float(threshold_lambda),
        "min_relative_rms": float(min_relative_rms),
    }
    if te.size:
        meta["nmse_test"] = nmse(model.predict_features(phi[te]), y[te]).tolist()
    model.metadata = meta
    return model
