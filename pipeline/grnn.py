"""The GRNN sensory-motor map (dsmc.md §3): K-NN-truncated Nadaraya–Watson regression over exact k-NN."""

from __future__ import annotations

import inspect
import json
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pipeline.canonical import load_npz_safe, read_caller, read_meta, save_npz_atomic
from pipeline.errors import SchemaError
from pipeline.neighbours import IncrementalKNN, Rows

GRNN_SCHEMA = "dsmc.grnn"
GRNN_SCHEMA_VERSION = 2
"""2: a learner's per-sample arrays (``extra_``) travel with the samples."""

SENSORY_DIM = 3
"""The sensory part of an input is the unit 3-D direction towards the target (the last 3 columns)."""

UNIT_TOL = 1e-6
"""How far from 1 the norm of an input's direction may be before it is refused."""

# Rows per block of a large batched query: bounds the (rows, K, features) temporaries to a few MB.
_QUERY_CHUNK = 2048

PARAM_NAMES = (
    "n_neighbors",
    "taper",
    "sigma_floor",
    "state_scale",
    "sensory_scale",
    "n_state",
    "confidence_min",
    "normalize_output",
)


class NotFittedError(ValueError, AttributeError):
    """The estimator holds no samples yet (the same bases as scikit-learn's, so either catch works)."""


class Prediction(NamedTuple):
    """What :meth:`GRNNRegressor.predict_full` returns for ``M`` queries.

    Attributes:
        y: ``(M, n_out)`` float64, the map's answer: the Nadaraya–Watson average ``y_raw``, scaled to unit
            length if ``normalize_output``; in a fallback row, the nearest sample's output instead (unit
            length too if ``normalize_output``). For the DSMC: the unit joint-space step direction, rad.
        y_raw: ``(M, n_out)`` float64, the Nadaraya–Watson average itself (shorter than 1 for unit outputs).
        confidence: ``(M,)`` float64 in ``[0, 1]``, the resultant length
            ``|sum_i w_i y_i| / sum_i w_i |y_i|`` (``= R-bar`` of dsmc.md §3.6 for unit outputs): 1 when the
            neighbours agree, near 0 when they cancel.
        gain: ``(M,)`` float64, the weighted average of the samples' task-space gains, m/rad (NaN where the
            model was fitted without gains). It is the average even in fallback rows.
        fallback: ``(M,)`` bool, ``confidence < confidence_min``: ``y`` is the nearest sample's output, and
            the caller may prefer its previous step (dsmc.md §3.6) or count a low-confidence tick.
    """

    y: np.ndarray
    y_raw: np.ndarray
    confidence: np.ndarray
    gain: np.ndarray
    fallback: np.ndarray


@dataclass(frozen=True)
class _Resolved:
    """Hyperparameters after validation, with the W scaling resolved for a given input width."""

    k: int
    taper: float
    sigma_floor: float
    n_state: int
    scale: np.ndarray  # (n_features,) sqrt of W's diagonal; the index stores X * scale
    identity: bool  # scale is all ones: the index stores the inputs unscaled
    confidence_min: float
    normalize_output: bool


@dataclass(frozen=True)
class _LeafOutputs:
    """Per-sample arrays in tree point order (row p is tree point p), for :meth:`GRNNRegressor.predict_direction`."""

    index: IncrementalKNN  # the index they were taken from (held, so that identity cannot be reused)
    n_rebuilds: int  # ... at this rebuild of it
    #: ``(n_tree, n_out + 2 [+ 1])``: ``[pi y, pi, pi |y|]`` and, with gains, ``pi g``
    table: np.ndarray


def kernel_weights(d2: np.ndarray, taper: float, sigma_floor: float) -> np.ndarray:
    """The §3.2 kernel's weights of each query's K nearest samples, before their π_i (see :class:`GRNNRegressor`):
    ``exp(taper (d_(1)^2 - d_i^2) / max(d_(K)^2, sigma_floor))``: the nearest weighs 1, the K-th e^-taper or more.

    Args:
        d2: ``(M, K)`` float64 squared W-distances of each row's K nearest, ascending along a row; or one
            row ``(K,)`` (its bandwidth then in Python floats: the same operations, fewer array calls).
        taper: c >= 0. sigma_floor: > 0, a squared W-distance.

    Returns:
        a new float64 array of ``d2``'s shape, in ``(0, 1]``.
    """
    if d2.ndim == 1:
        t = d2[0] - d2
        t *= taper / max(float(d2[-1]), sigma_floor)
        return np.exp(t, out=t)
    return np.exp((d2[:, :1] - d2) * (taper / np.maximum(d2[:, -1:], sigma_floor)))


class GRNNRegressor:
    """The DSMC's learned inverse kinematics f(y, ds) -> dy (dsmc.md §3), scikit-learn style.

    For a query ξ = [y, ds] and its K nearest samples under the W-metric ``d_i^2 = (ξ - ξ_i)^T W (ξ - ξ_i)``
    (W = diag(a^2), ``a = [state_scale] * n_state + [sensory_scale] * 3``), the estimate is the
    Nadaraya–Watson average ``sum_i w_i y_i / sum_i w_i`` with the *K-NN-truncated, variable-bandwidth*
    Gaussian of dsmc.md §3.2 (balloon form of ISDA07 eq. 10)::

        sigma(ξ) = max(d_(K)^2, sigma_floor) / taper      (σ has units of squared distance)
        w_i      = pi_i * exp(-d_i^2 / sigma(ξ))          for the K nearest only, 0 beyond

    so the K-th neighbour weighs ``exp(-taper)`` relative to a sample on top of the query, ``taper = 0`` is a
    plain K-NN average and a large taper tends to the nearest neighbour. ``pi_i`` is an optional per-sample
    weight (default 1, dsmc.md §3.5). The weights are computed as ``exp(-taper (d_i^2 - d_(1)^2) / ...)``,
    which leaves their ratios unchanged but cannot underflow to 0/0 at large tapers. With fewer than K
    samples, all of them are used (dsmc.md §3.6).

    Parameters (stored unchanged; validated by ``fit``/``partial_fit``/``set_params`` and by the first
    query after a direct assignment):
        n_neighbors: K, the neighbours summed; the paper asks for at least 40.
        taper: c >= 0, the kernel taper.
        sigma_floor: smallest ``d_(K)^2`` used for σ (squared W-distance); guards duplicated samples.
        state_scale: a_y, rad^-1: one float, or one per state column (e.g. ``2 / range_j``, dsmc.md §3.3).
        sensory_scale: a_s, dimensionless: the weight of the unit direction (chord ≈ angle in rad).
        n_state: state columns at the front of X; None infers ``n_features - 3``.
        confidence_min: rows whose confidence is below this fall back (see :class:`Prediction`).
        normalize_output: scale the answer to unit length (the DSMC steps along a unit direction).

    Attributes (after ``fit``, ``partial_fit`` or ``load``; arrays are read-only views):
        X_: ``(N, n_features)`` float64, the inputs ξ_i = [state (rad), unit direction].
        Y_: ``(N, n_out)`` float64, the outputs (unit joint updates for the DSMC).
        G_: ``(N,)`` float64 task-space gain, m/rad, or None if fitted without gains.
        sample_weight_: ``(N,)`` float64 > 0, the per-sample weights π_i.
        n_samples_, n_features_in_, n_outputs_, n_state_: the sizes.
        scale_: ``(n_features,)`` float64, the coordinate scaling a (W = diag(a^2)) the index was built with.
        tree_: the :class:`IncrementalKNN` over ``X_ * scale_``.
        meta_: the caller metadata saved with the model (``{}`` unless loaded).
        extra_: a learner's per-sample arrays (``name -> (N, ...)``), saved and loaded with the samples.

    Indices returned by :meth:`kneighbors` and :meth:`insert` are insertion order and stay valid as the
    model grows, so a learner can keep extra per-sample data (raw Δs, δy ...) in arrays of its own.
    """

    def __init__(
        self,
        *,
        n_neighbors: int = 40,
        taper: float = 2.0,
        sigma_floor: float = 1e-6,
        state_scale: float | Sequence[float] = 1.0,
        sensory_scale: float = 1.0,
        n_state: int | None = None,
        confidence_min: float = 0.05,
        normalize_output: bool = True,
    ):
        self.n_neighbors = n_neighbors
        self.taper = taper
        self.sigma_floor = sigma_floor
        self.state_scale = state_scale
        self.sensory_scale = sensory_scale
        self.n_state = n_state
        self.confidence_min = confidence_min
        self.normalize_output = normalize_output

    # -- learned state (read-only views of the growing stores; absent before the first fit) ----
    @property
    def X_(self) -> np.ndarray:
        return self._x.view()

    @property
    def Y_(self) -> np.ndarray:
        return self._y.view()

    @property
    def G_(self) -> np.ndarray | None:
        return None if self._g is None else self._g.view()

    @property
    def sample_weight_(self) -> np.ndarray:
        return self._w.view()

    @property
    def n_samples_(self) -> int:
        return self._y.n

    @property
    def tree_(self) -> IncrementalKNN:
        return self._index

    # -- scikit-learn plumbing ---------------------------------------------------------------
    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor's hyperparameters, as stored."""
        return {name: getattr(self, name) for name in PARAM_NAMES}

    def set_params(self, **params: Any) -> GRNNRegressor:
        """Set hyperparameters; a fitted model re-validates them, and rebuilds its index if W changed."""
        for key in params:
            if key not in PARAM_NAMES:
                raise ValueError(f"unknown parameter {key!r}; valid parameters: {', '.join(PARAM_NAMES)}")
        old = {key: getattr(self, key) for key in params}
        for key, value in params.items():
            setattr(self, key, value)
        if self._fitted():
            try:
                self._resolved()
            except ValueError:
                for key, value in old.items():  # a refused value leaves the model as it was
                    setattr(self, key, value)
                raise
        return self

    def __repr__(self) -> str:
        changed = []
        for name in PARAM_NAMES:
            value = getattr(self, name)
            default = _DEFAULTS[name]
            same = type(value) is type(default) and value == default
            if not same:
                changed.append(f"{name}={value!r}")
        return f"{type(self).__name__}({', '.join(changed)})"

    # -- learning ----------------------------------------------------------------------------
    def fit(self, X: Any, Y: Any, G: Any = None, sample_weight: Any = None) -> GRNNRegressor:
        """Replace the memory with these samples; the index is one kd-tree afterwards.

        Args:
            X: ``(N, n_state + 3)`` inputs ξ = [joint state (rad), unit direction towards the target].
            Y: ``(N, n_out)`` outputs: unit joint-space updates (rad, unit length) for the DSMC.
            G: optional ``(N,)`` task-space gain of each sample, m/rad (``|Δs| / |δy|``, dsmc.md §3.5), >= 0.
            sample_weight: optional ``(N,)`` weights π_i > 0 multiplying the kernel (default 1).

        Returns:
            self.
        """
        X = _as_matrix(X, "X")
        if X.shape[0] == 0:
            raise ValueError("X has no rows; fit needs at least one sample")
        raw, r = self._resolve(X.shape[1])
        Y, G, w = self._check_samples(X, Y, G, sample_weight, r, n_outputs=None, has_gain=None)
        self._init_storage(X, Y, G, w, raw, r, compact=True)
        return self

    def partial_fit(self, X: Any, Y: Any, G: Any = None, sample_weight: Any = None) -> GRNNRegressor:
        """Add samples to the memory (the first call on an empty model starts it); same arrays as :meth:`fit`.

        The shapes, and whether gains are given, must match what the model already holds.
        """
        X = _as_matrix(X, "X")
        if not self._fitted():
            raw, r = self._resolve(X.shape[1])
            Y, G, w = self._check_samples(X, Y, G, sample_weight, r, n_outputs=None, has_gain=None)
            self._init_storage(X, Y, G, w, raw, r, compact=False)
            return self
        r = self._resolved()
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {X.shape[1]} columns; the model was fitted with {self.n_features_in_}")
        Y, G, w = self._check_samples(
            X, Y, G, sample_weight, r, n_outputs=self.n_outputs_, has_gain=self.G_ is not None
        )
        self._append(X, Y, G, w, r)
        return self

    def insert(self, x: Any, y: Any, g: float | None = None, sample_weight: float | None = None) -> int:
        """Add one sample while learning; returns its index (insertion order).

        Args:
            x: ``(n_features,)`` input ξ = [joint state (rad), unit direction].
            y: ``(n_out,)`` output (unit joint update).
            g: task-space gain, m/rad (required iff the model holds gains).
            sample_weight: π > 0 (default 1).
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or y.ndim != 1:
            raise ValueError(f"insert takes one sample: x (n_features,), y (n_out,); got {x.shape}, {y.shape}")
        if self._fitted() and self._insert_fast(x, y, g, sample_weight):
            return self.n_samples_ - 1
        i = self.n_samples_ if self._fitted() else 0
        self.partial_fit(
            x[None, :],
            y[None, :],
            None if g is None else np.array([g], dtype=np.float64),
            None if sample_weight is None else np.array([sample_weight], dtype=np.float64),
        )
        return i

    def _insert_fast(self, x: np.ndarray, y: np.ndarray, g: float | None, pi: float | None) -> bool:
        """Append one sample that passes the checks of :meth:`partial_fit`, in a few scalar tests (the
        learners insert one sample at a time); False leaves everything to the general path, which also
        words the error."""
        r = self._resolved()
        if x.shape != (self.n_features_in_,) or y.shape != (self.n_outputs_,) or (g is None) != (self._g is None):
            return False
        s = x[r.n_state :]
        # A sum is finite iff every term is (barring an overflow, which the general path sorts out).
        if not (math.isfinite(x.sum()) and math.isfinite(y.sum()) and abs(float(s @ s) - 1.0) <= 2.0 * UNIT_TOL):
            return False
        if g is not None and not (_is_real(g) and math.isfinite(g) and g >= 0):
            return False
        if pi is not None and not (_is_real(pi) and math.isfinite(pi) and pi > 0):
            return False
        self._x.append(x)
        self._y.append(y)
        if self._g is not None:
            self._g.append(g)
        self._w.append(1.0 if pi is None else pi)
        self._unit_weights = self._unit_weights and (pi is None or pi == 1.0)
        if self._unit_outputs:
            self._unit_outputs = abs(float(y @ y) - 1.0) <= 2.0 * UNIT_TOL
        self._index.add_one(x if r.identity else x * r.scale)
        return True

    def compact(self) -> GRNNRegressor:
        """Merge the insertion buffer into one kd-tree and release spare capacity (e.g. after learning)."""
        self._check_fitted()
        for rows in (self._x, self._y, self._g, self._w):
            if rows is not None:
                rows.trim()
        self._index.compact()
        return self

    # -- queries -----------------------------------------------------------------------------
    def kneighbors(self, Xq: Any, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The exact k nearest samples of each query under the W-metric.

        Args:
            Xq: ``(M, n_features)`` queries ξ = [joint state (rad), unit direction].
            k: neighbours per row, ``1 <= k <= n_samples_``; None gives ``min(n_neighbors, n_samples_)``.

        Returns:
            ``(dist, idx)``, each ``(M, k)``: W-distances ``sqrt((ξ - ξ_i)^T W (ξ - ξ_i))`` ascending (equal
            ones in index order; which of several samples tied exactly at the k-th distance is returned is
            unspecified) and sample indices (int64, insertion order).
        """
        self._check_fitted()
        r = self._resolved()
        Zq = self._check_query(Xq, r)
        n = self.n_samples_
        if k is None:
            k = min(r.k, n)
        elif not isinstance(k, numbers.Integral) or isinstance(k, bool) or not 1 <= k <= n:
            raise ValueError(f"k must be an int in [1, {n}] (the samples held), got {k!r}")
        d2, idx = self._index.query(Zq, int(k))
        return np.sqrt(d2), idx

    def predict(self, Xq: Any) -> np.ndarray:
        """``(M, n_out)``: the map's answer for each query (``Prediction.y``, see :meth:`predict_full`)."""
        return self.predict_full(Xq).y

    def predict_full(self, Xq: Any, eps: float = 0.0) -> Prediction:
        """Answer, raw average, confidence, gain and fallback flag for each query.

        Args:
            Xq: ``(M, n_features)`` queries ξ = [joint state (rad), unit direction]; M = 2 for both arms.
            eps: 0 searches the exact K nearest. ``eps > 0`` lets the kd-tree stop early (scipy's
                approximate search): the k-th neighbour returned is no further than ``(1 + eps)`` times
                the true k-th. In 9-10 D at 60k samples, 0.5 makes a controller's query about twice as
                fast, with the K-th distance (the bandwidth) within 2% of exact (``dsmc bench map``).

        Returns:
            a :class:`Prediction` of ``(M, ...)`` arrays.
        """
        self._check_fitted()
        if not (isinstance(eps, numbers.Real) and math.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        r = self._resolved()
        return self._predict_scaled(self._check_query(Xq, r), r, eps)[0]

    def predict_scaled(self, Z: np.ndarray) -> tuple[Prediction, np.ndarray]:
        """The learners' query: :meth:`predict_full` (exact search) of scaled queries, and each row's K-th radius.

        A learner answers a chunk of candidates in one search, then stores some of them; it needs each
        answer's K-th-neighbour radius to tell which answers a newly stored sample can have changed.

        Args:
            Z: ``(M, n_features)`` float64, C-contiguous, finite (trusted: not checked): queries ξ = [joint
                state (rad), unit direction] times ``scale_`` (the index's coordinates). ``Z = Xq * scale_``
                gives ``predict_full(Xq)`` bit for bit (the same product).

        Returns:
            ``(prediction, r2)``: the :class:`Prediction` of the M rows, and ``(M,)`` float64 squared
            W-distances of each row's K-th nearest sample (K = ``min(n_neighbors, n_samples_)``).
        """
        self._check_fitted()
        return self._predict_scaled(Z, self._resolved(), 0.0)

    def predict_direction(
        self, Xq: np.ndarray, eps: float = 0.0, *, gain: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The controller's query: :meth:`predict_full`'s ``y``, ``fallback`` and (if asked) ``gain``, cheaply.

        A kinematic tick asks one or two rows between physics steps, when the index and the numpy code have
        fallen out of the caches; there every array operation costs several microseconds, and
        :meth:`predict_full` spends more on checks, exact re-ranking and outputs the controller never reads
        than on the search. Here the inputs are trusted (the controller builds them: finite joint angles
        and a unit direction), the tree is searched once, and the outputs are read from copies stored in
        the tree's leaf order. The answer is :meth:`predict_full`'s up to rounding (about 1e-15) and to
        which of several samples tied at the same distance is kept.

        Args:
            Xq: ``(M, n_features)`` float64 queries ξ = [joint state (rad), unit direction]; M = 1 or 2.
            eps: the kd-tree's approximate search, as in :meth:`predict_full`.
            gain: also return the weighted task-space gain (m/rad).

        Returns:
            ``(y (M, n_out), fallback (M,) bool, gain (M,) or None)``.
        """
        index = self._index
        r = self._resolved()
        if index.n_tree != index.n or index.n < r.k or Xq.ndim != 2 or Xq.shape[1] != self.n_features_in_:
            # Not the one-tree state a loaded or compacted map is in (or an odd query): the general path.
            p = self.predict_full(Xq, eps)
            return p.y, p.fallback, (p.gain if gain else None)
        leaf = self._leaf_outputs()
        Z = Xq if r.identity else Xq * r.scale
        d, pos = index.tree.query(Z[0] if Z.shape[0] == 1 else Z, k=r.k, eps=eps)  # type: ignore[union-attr]
        return self._estimate_leaf(d * d, pos, r, leaf, gain)

    def _predict_scaled(self, Zq: np.ndarray, r: _Resolved, eps: float) -> tuple[Prediction, np.ndarray]:
        """Search and estimate scaled queries ``Zq`` ``(M, n_features)``, in blocks of at most _QUERY_CHUNK rows;
        the :class:`Prediction` and ``(M,)`` squared K-th distances."""
        m = Zq.shape[0]
        if m <= _QUERY_CHUNK:
            d2, idx = self._index.query(Zq, min(r.k, self.n_samples_), eps)
            return self._estimate(d2, idx, r), d2[:, -1]
        blocks = [self._predict_scaled(Zq[s : s + _QUERY_CHUNK], r, eps) for s in range(0, m, _QUERY_CHUNK)]
        parts = zip(*(p for p, _ in blocks), strict=True)
        return Prediction(*(np.concatenate(c) for c in parts)), np.concatenate([r2 for _, r2 in blocks])

    # -- the kernel (dsmc.md §3.2) -------------------------------------------------------------
    # One weight function (kernel_weights), summed over the gathered neighbours (predict_full, the learners)
    # or with one product with the leaf-ordered table (the controller). The sums round differently (and one
    # row's norm is an fsum), so the answers agree to about 1e-15, not bit for bit; each form keeps its own
    # arithmetic, so that learned maps and tracked motions stay as they are.
    def _estimate(self, d2: np.ndarray, idx: np.ndarray, r: _Resolved) -> Prediction:
        """The estimate from each row's K nearest samples: ``d2`` (squared W-distances, ascending) and ``idx``
        (sample indices), ``(M, K)`` each."""
        m = d2.shape[0]
        w = kernel_weights(d2, r.taper, r.sigma_floor)
        if not self._unit_weights:
            w *= self._w.buf[idx]
        Yk = self._y.buf[idx]  # (M, k, n_out)
        num = np.einsum("mk,mkn->mn", w, Yk)
        den = w.sum(axis=1)
        y_raw = num / den[:, None]
        # Resultant length |sum w y| / sum w |y|: in [0, 1] by the triangle inequality, and the usual
        # |sum w y| / sum w when the outputs are unit vectors (checked once, at insertion).
        num_norm = np.sqrt(np.einsum("mn,mn->m", num, num))
        if self._unit_outputs:
            den_abs = den
        else:
            den_abs = np.einsum("mk,mk->m", w, np.sqrt(np.einsum("mkn,mkn->mk", Yk, Yk)))
        conf = np.divide(num_norm, den_abs, out=np.zeros(m), where=den_abs > 0)
        np.minimum(conf, 1.0, out=conf)
        if self._g is not None:
            gain = np.einsum("mk,mk->m", w, self._g.buf[idx]) / den
        else:
            gain = np.full(m, np.nan)
        fallback = conf < r.confidence_min
        if r.normalize_output:
            nz = num_norm[:, None]
            y = np.divide(num, nz, out=np.zeros_like(num), where=nz > 0)
        else:
            y = y_raw.copy()
        if fallback.any():
            nearest = self._y.buf[idx[fallback, 0]]
            y[fallback] = unit_rows(nearest) if r.normalize_output else nearest
        return Prediction(y, y_raw, conf, gain, fallback)

    def _estimate_leaf(
        self, d2: np.ndarray, pos: np.ndarray, r: _Resolved, leaf: _LeafOutputs, gain: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`predict_direction`'s answer from the tree's search: ``d2`` and tree points ``pos``, ``(M, K)``;
        or ``(K,)`` for one row, the controller's usual query (the fewest array operations, the rest in floats)."""
        n_out = self.n_outputs_
        w = kernel_weights(d2, r.taper, r.sigma_floor)
        if d2.ndim == 1:
            sums = w @ leaf.table[pos]
            s = sums.tolist()
            norm = math.sqrt(math.fsum(v * v for v in s[:n_out]))
            fallback = norm < r.confidence_min * s[n_out + 1]
            if fallback:
                y = self._nearest_output(int(pos[0]), r)[None]
            else:
                y = sums[None, :n_out] / (norm if r.normalize_output else s[n_out])
            g = np.array([s[n_out + 2] / s[n_out] if self._g is not None else math.nan]) if gain else None
            return y, np.array([fallback]), g
        sums = np.matmul(w[:, None, :], leaf.table[pos])[:, 0]
        num = sums[:, :n_out]
        norm = np.sqrt(np.einsum("mn,mn->m", num, num))
        # conf = norm / den_abs < confidence_min, without dividing (den_abs > 0: the nearest weighs its pi)
        fallback = norm < r.confidence_min * sums[:, n_out + 1]
        if r.normalize_output:
            y = num / np.where(norm > 0, norm, 1.0)[:, None]
        else:
            y = num / sums[:, n_out, None]
        for i in np.flatnonzero(fallback):
            y[i] = self._nearest_output(int(pos[i, 0]), r)
        g = None
        if gain:
            g = sums[:, n_out + 2] / sums[:, n_out] if self._g is not None else np.full(len(y), np.nan)
        return y, fallback, g

    def _nearest_output(self, p: int, r: _Resolved) -> np.ndarray:
        """The output of tree point ``p`` (unit length if ``normalize_output``): a fallback row's answer."""
        y = self._y.buf[self._index.leaf_ids()[p]][None]
        return (unit_rows(y) if r.normalize_output else y.copy())[0]

    def _leaf_outputs(self) -> _LeafOutputs:
        """Outputs, weights and gains in the tree's leaf order (rebuilt after the tree is)."""
        index = self._index
        cached = getattr(self, "_leaf_cache", None)
        if cached is not None and cached.index is index and cached.n_rebuilds == index.n_rebuilds:
            return cached
        ids = index.leaf_ids()
        # One weighted row per sample, [pi y, pi, pi |y|, pi g], so that one product with the kernel
        # weights gives every sum the estimate needs: sum w pi y, sum w pi, sum w pi |y|, sum w pi g.
        Y = self._y.buf[ids]
        pi = self._w.buf[ids]
        cols = [Y * pi[:, None], pi[:, None], (np.sqrt(np.einsum("ij,ij->i", Y, Y)) * pi)[:, None]]
        if self._g is not None:
            cols.append((self._g.buf[ids] * pi)[:, None])
        cached = _LeafOutputs(index=index, n_rebuilds=index.n_rebuilds, table=np.ascontiguousarray(np.hstack(cols)))
        self._leaf_cache = cached
        return cached

    # -- memory ------------------------------------------------------------------------------
    def nbytes(self) -> int:
        """Bytes held by the samples and the index (the used part; spare capacity is not counted)."""
        self._check_fitted()
        b = sum(rows.nbytes for rows in (self._x, self._y, self._g, self._w) if rows is not None)
        return b + self._index.nbytes()

    def nbytes_per_sample(self) -> float:
        """Bytes per stored sample: inputs, outputs, gain and weight, plus the index (a leaf-ordered scaled copy
        of the inputs, two 8-byte index arrays and the tree's nodes).

        For n_features = 10, n_out = 7 and gains: 80 + 56 + 8 + 8 bytes of samples, 80 + 16 of index and
        about 2 of tree nodes, about 250 bytes (50 MB at 200k samples). While growing, the stores may hold up
        to as much again in spare capacity (:meth:`compact` frees it).
        """
        return self.nbytes() / self.n_samples_

    # -- persistence -------------------------------------------------------------------------
    def save(self, path: str | Path, meta: Mapping[str, Any] | None = None) -> Path:
        """Write ``path`` (``.npz``, no pickle) atomically, with a JSON header holding the schema, the
        hyperparameters and the caller's ``meta`` (JSON-serialisable, e.g. ``{"character": <hash>}``), and
        the learner's per-sample arrays ``extra_`` (``name -> (N, ...)`` float64, NaN allowed)."""
        self._check_fitted()
        caller = dict(meta or {})
        header = {
            "schema": GRNN_SCHEMA,
            "schema_version": GRNN_SCHEMA_VERSION,
            "params": _params_json(self.get_params()),
            "n_samples": self.n_samples_,
            "n_features": self.n_features_in_,
            "n_outputs": self.n_outputs_,
            "n_state": self.n_state_,
            "has_gain": self.G_ is not None,
            "caller": caller,
        }
        try:
            blob = json.dumps(header, allow_nan=False).encode("utf-8")
        except (TypeError, ValueError) as exc:
            raise ValueError(f"meta must be JSON-serialisable without NaN ({exc})") from None
        arrays = {
            "meta": np.frombuffer(blob, dtype=np.uint8),
            "X": self.X_,
            "Y": self.Y_,
            "sample_weight": self.sample_weight_,
        }
        if self.G_ is not None:
            arrays["G"] = self.G_
        arrays.update({f"extra_{k}": np.asarray(v, dtype=np.float64) for k, v in self.extra_.items()})
        return save_npz_atomic(path, arrays)

    @classmethod
    def load(cls, path: str | Path, expect: Mapping[str, Any] | None = None) -> GRNNRegressor:
        """Read a model written by :meth:`save`; the schema version is checked.

        Args:
            path: the ``.npz``.
            expect: caller metadata the file must carry, e.g. ``{"character": <hash>}``; a missing or
                different key raises :class:`SchemaError` naming it.
        """
        arrays = load_npz_safe(path)
        header = read_meta(arrays, path, GRNN_SCHEMA, GRNN_SCHEMA_VERSION)
        caller = read_caller(header, path, "GRNN model", expect)
        try:
            params = header["params"]
            if not isinstance(params, dict) or set(params) != set(PARAM_NAMES):
                raise ValueError("the hyperparameters are missing or unknown")
            est = cls(**params)
            X = _as_matrix(arrays["X"], "X")
            raw, r = est._resolve(X.shape[1])
            has_gain = bool(header["has_gain"])
            if has_gain != ("G" in arrays):
                raise ValueError("the gain array does not match the header")
            Y, G, w = est._check_samples(
                X, arrays["Y"], arrays.get("G"), arrays["sample_weight"], r, n_outputs=None, has_gain=has_gain
            )
            sizes = (X.shape[0], X.shape[1], Y.shape[1], r.n_state)
            if sizes != (header["n_samples"], header["n_features"], header["n_outputs"], header["n_state"]):
                raise ValueError(f"array sizes {sizes} do not match the header")
            if X.shape[0] == 0:
                raise ValueError("the model holds no samples")
            extra = {k[6:]: np.asarray(v, dtype=np.float64) for k, v in arrays.items() if k.startswith("extra_")}
            if any(v.ndim < 1 or v.shape[0] != X.shape[0] for v in extra.values()):
                raise ValueError("a per-sample array does not have a row per sample")
        except (KeyError, TypeError, ValueError) as exc:
            raise SchemaError(path, f"not a valid GRNN model ({exc})") from None
        est._init_storage(X, Y, G, w, raw, r, compact=True)
        est.meta_, est.extra_ = caller, extra
        return est

    # -- internals ---------------------------------------------------------------------------
    def _fitted(self) -> bool:
        return getattr(self, "_index", None) is not None

    def _check_fitted(self) -> None:
        if not self._fitted() or self.n_samples_ == 0:
            raise NotFittedError(f"this {type(self).__name__} holds no samples yet; call fit or insert first")

    def _raw_params(self) -> tuple[Any, ...]:
        return tuple(getattr(self, name) for name in PARAM_NAMES)

    def _resolve(self, n_features: int) -> tuple[tuple[Any, ...], _Resolved]:
        """The hyperparameters as stored, and validated for inputs of ``n_features`` columns."""
        raw = self._raw_params()
        return raw, _resolve_params(dict(zip(PARAM_NAMES, raw, strict=True)), n_features)

    def _resolved(self) -> _Resolved:
        """The validated hyperparameters; re-validated (and the index rebuilt if W changed) after any change."""
        cache = self._rcache
        raw = self._raw_params()
        # Identity, not equality: cheap on every query, and it notices any assignment (an equal value just
        # costs one re-validation). The old values stay referenced by the cache, so ids cannot be reused.
        if all(a is b for a, b in zip(raw, cache[0], strict=True)):
            return cache[1]
        old = cache[1]
        raw, r = self._resolve(self.n_features_in_)
        if r.n_state != old.n_state or not np.array_equal(r.scale, old.scale):
            meta = self.meta_
            self._init_storage(self.X_.copy(), self.Y_, self.G_, self.sample_weight_, raw, r, compact=True)
            self.meta_ = meta
        else:
            self._rcache = (raw, r)
        return r

    def _check_samples(
        self,
        X: np.ndarray,
        Y: Any,
        G: Any,
        sample_weight: Any,
        r: _Resolved,
        *,
        n_outputs: int | None,
        has_gain: bool | None,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        n = X.shape[0]
        _check_inputs(X, r.n_state, "X")
        Y = _as_matrix(Y, "Y")
        if Y.shape[0] != n:
            raise ValueError(f"Y has {Y.shape[0]} rows, X has {n}")
        if Y.shape[1] == 0:
            raise ValueError("Y must have at least one column")
        if n_outputs is not None and Y.shape[1] != n_outputs:
            raise ValueError(f"Y has {Y.shape[1]} columns; the model was fitted with {n_outputs}")
        _check_finite(Y, "Y")
        if has_gain is not None and (G is not None) != has_gain:
            if has_gain:
                raise ValueError("the model holds gains: G is required")
            raise ValueError("the model was fitted without gains: G must be None")
        if G is not None:
            G = _as_vector(G, "G", n)
            if np.any(G < 0):
                raise ValueError(f"G must be >= 0 (m/rad); row {int(np.argmax(G < 0))} is {G[G < 0][0]!r}")
        if sample_weight is None:
            w = np.ones(n)
        else:
            w = _as_vector(sample_weight, "sample_weight", n)
            if np.any(w <= 0):
                raise ValueError(f"sample_weight must be > 0; row {int(np.argmax(w <= 0))} is not")
        return Y, G, w

    def _check_query(self, Xq: Any, r: _Resolved) -> np.ndarray:
        """Validated ``(M, n_features)`` queries, scaled by a (C-contiguous; the caller's array when W = I)."""
        Xq = _as_matrix(Xq, "Xq")
        if Xq.shape[1] != self.n_features_in_:
            raise ValueError(f"Xq has {Xq.shape[1]} columns; the model was fitted with {self.n_features_in_}")
        _check_inputs(Xq, r.n_state, "Xq")
        return Xq if r.identity else Xq * r.scale

    def _init_storage(
        self,
        X: np.ndarray,
        Y: np.ndarray,
        G: np.ndarray | None,
        w: np.ndarray,
        raw: tuple[Any, ...],
        r: _Resolved,
        *,
        compact: bool,
    ) -> None:
        """(Re)build every store and the index from validated samples; ``raw``/``r``: the parameters used."""
        n, d = X.shape
        cap = n if compact else 0
        self._index = IncrementalKNN(d, capacity=cap)
        self._x = Rows(d, cap)
        self._y = Rows(Y.shape[1], cap)
        self._g = None if G is None else Rows(None, cap)
        self._w = Rows(None, cap)
        self._unit_weights = True
        self._unit_outputs = True
        self.n_features_in_ = d
        self.n_outputs_ = int(Y.shape[1])
        self.n_state_ = r.n_state
        self.scale_ = r.scale.copy()
        self.scale_.flags.writeable = False
        self.meta_: dict[str, Any] = {}
        self.extra_: dict[str, np.ndarray] = {}
        self._rcache = (raw, r)
        self._append(X, Y, G, w, r)
        if compact:
            self._index.compact()

    def _append(self, X: np.ndarray, Y: np.ndarray, G: np.ndarray | None, w: np.ndarray, r: _Resolved) -> None:
        if X.shape[0] == 0:
            return
        self._x.extend(X)
        self._y.extend(Y)
        if self._g is not None:
            self._g.extend(G)  # type: ignore[arg-type]
        self._w.extend(w)
        self._unit_weights = self._unit_weights and bool(np.all(w == 1.0))
        if self._unit_outputs:
            self._unit_outputs = bool(np.all(np.abs(np.einsum("ij,ij->i", Y, Y) - 1.0) <= 2.0 * UNIT_TOL))
        self._index.add(X if r.identity else X * r.scale)


# The constructor's defaults: __repr__ shows only the parameters that differ from them.
_DEFAULTS: dict[str, Any] = {name: p.default for name, p in inspect.signature(GRNNRegressor).parameters.items()}


# -- validation helpers ----------------------------------------------------------------------
def _as_matrix(A: Any, name: str) -> np.ndarray:
    try:
        A = np.asarray(A, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array ({exc})") from None
    if A.ndim != 2:
        hint = "; use reshape(1, -1) for a single row" if A.ndim == 1 else ""
        raise ValueError(f"{name} must be 2-D (rows, columns), got shape {A.shape}{hint}")
    return np.ascontiguousarray(A)


def _as_vector(a: Any, name: str, n: int) -> np.ndarray:
    try:
        a = np.ascontiguousarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array ({exc})") from None
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    _check_finite(a, name)
    return a


def _check_finite(A: np.ndarray, name: str) -> None:
    if not np.isfinite(A).all():
        bad = np.argwhere(~np.isfinite(A))[0]
        raise ValueError(f"{name} has a non-finite value at {tuple(int(i) for i in bad)}")


def _check_inputs(X: np.ndarray, n_state: int, name: str) -> None:
    """Finite values, and a unit direction in the last 3 columns."""
    if X.shape[1] != n_state + SENSORY_DIM:
        raise ValueError(
            f"{name} has {X.shape[1]} columns; expected n_state + 3 = {n_state + SENSORY_DIM} "
            "(joint state, then the unit direction)"
        )
    _check_finite(X, name)
    s = X[:, n_state:]
    n2 = np.einsum("ij,ij->i", s, s)
    bad = np.abs(n2 - 1.0) > 2.0 * UNIT_TOL  # |s|^2 - 1 ≈ 2 (|s| - 1)
    if bad.any():
        i = int(np.argmax(bad))
        norm = math.sqrt(n2[i])
        raise ValueError(f"{name}: the last 3 columns must be a unit direction; row {i} has norm {norm:.6g}")


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _resolve_params(p: Mapping[str, Any], n_features: int) -> _Resolved:
    """Validate the hyperparameters (one clear ValueError each) and resolve n_state and the scale vector."""
    k = p["n_neighbors"]
    if not isinstance(k, numbers.Integral) or isinstance(k, bool) or k < 1:
        raise ValueError(f"n_neighbors must be an int >= 1, got {k!r}")
    taper = p["taper"]
    if not _is_real(taper) or not math.isfinite(taper) or taper < 0:
        raise ValueError(f"taper must be a finite float >= 0, got {taper!r}")
    floor = p["sigma_floor"]
    if not _is_real(floor) or not math.isfinite(floor) or floor <= 0:
        raise ValueError(f"sigma_floor must be a finite float > 0, got {floor!r}")
    n_state = p["n_state"]
    if n_state is None:
        n_state = n_features - SENSORY_DIM
        if n_state < 0:
            raise ValueError(f"inputs need at least 3 columns (the unit direction), got {n_features}")
    elif not isinstance(n_state, numbers.Integral) or isinstance(n_state, bool) or n_state < 0:
        raise ValueError(f"n_state must be None or an int >= 0, got {n_state!r}")
    elif n_state + SENSORY_DIM != n_features:
        raise ValueError(f"n_state={n_state} needs {n_state + SENSORY_DIM} input columns, got {n_features}")
    n_state = int(n_state)
    a_y = p["state_scale"]
    if _is_real(a_y):
        a_y = np.full(n_state, float(a_y))
    else:
        try:
            a_y = np.array(a_y, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"state_scale must be a float or {n_state} floats, got {a_y!r}") from None
        if a_y.shape != (n_state,):
            raise ValueError(
                f"state_scale must be a float or {n_state} floats (one per state column), got {p['state_scale']!r}"
            )
    if not (np.all(np.isfinite(a_y)) and np.all(a_y > 0)):
        raise ValueError(f"state_scale must be finite and > 0, got {p['state_scale']!r}")
    a_s = p["sensory_scale"]
    if not _is_real(a_s) or not math.isfinite(a_s) or a_s <= 0:
        raise ValueError(f"sensory_scale must be a finite float > 0, got {a_s!r}")
    cmin = p["confidence_min"]
    if not _is_real(cmin) or not 0.0 <= cmin <= 1.0:
        raise ValueError(f"confidence_min must be a float in [0, 1], got {cmin!r}")
    norm = p["normalize_output"]
    if not isinstance(norm, (bool, np.bool_)):
        raise ValueError(f"normalize_output must be a bool, got {norm!r}")
    scale = np.concatenate([a_y, np.full(SENSORY_DIM, float(a_s))])
    return _Resolved(
        k=int(k),
        taper=float(taper),
        sigma_floor=float(floor),
        n_state=n_state,
        scale=scale,
        identity=bool(np.all(scale == 1.0)),
        confidence_min=float(cmin),
        normalize_output=bool(norm),
    )


def _params_json(params: Mapping[str, Any]) -> dict[str, Any]:
    """The hyperparameters as plain JSON values (a per-joint state_scale becomes a list)."""
    out: dict[str, Any] = {}
    for key, v in params.items():
        if isinstance(v, (bool, np.bool_)):
            out[key] = bool(v)
        elif v is None:
            out[key] = None
        elif isinstance(v, numbers.Integral):
            out[key] = int(v)
        elif _is_real(v):
            out[key] = float(v)
        else:
            out[key] = [float(x) for x in np.asarray(v, dtype=np.float64).ravel()]
    return out


def unit_rows(A: np.ndarray) -> np.ndarray:
    """``A`` ``(M, n)`` float64 with its rows scaled to unit length (a new array); all-zero rows stay zero."""
    nrm = np.sqrt(np.einsum("mn,mn->m", A, A))[:, None]
    return np.divide(A, nrm, out=np.zeros_like(A), where=nrm > 0)


