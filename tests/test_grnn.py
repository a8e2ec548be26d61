"""GRNN map: oracle limits, the §3.2 kernel, exact incremental search, confidence, a toy arm, save/load."""

from __future__ import annotations

import ast
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from pipeline import grnn, neighbours
from pipeline.bench import synthetic_samples
from pipeline.errors import SchemaError
from pipeline.grnn import GRNNRegressor, NotFittedError, kernel_weights
from pipeline.neighbours import IncrementalKNN


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _brute_d2(X: np.ndarray, Xq: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(M, N)`` squared W-distances, W = diag(scale^2)."""
    diff = (Xq[:, None, :] - X[None, :, :]) * scale
    return (diff**2).sum(-1)


def _reference(X, Y, G, w_s, Xq, k, taper, floor, scale):
    """dsmc.md §3.2 written out literally: sigma = max(d_K^2, floor) / c, w = pi exp(-d^2 / sigma), K nearest."""
    d2 = _brute_d2(X, Xq, scale)
    out_y, out_c, out_g = [], [], []
    for row in d2:
        nn = np.argsort(row, kind="stable")[:k]
        sigma = max(row[nn[-1]], floor) / taper
        w = w_s[nn] * np.exp(-row[nn] / sigma)
        y = (w[:, None] * Y[nn]).sum(0) / w.sum()
        out_y.append(y)
        out_c.append(np.linalg.norm((w[:, None] * Y[nn]).sum(0)) / (w * np.linalg.norm(Y[nn], axis=1)).sum())
        out_g.append((w * G[nn]).sum() / w.sum())
    return np.array(out_y), np.array(out_c), np.array(out_g)


@pytest.fixture
def small_buffers(monkeypatch):
    """Tiny insertion buffers, so a few hundred points cross many tree rebuilds."""
    monkeypatch.setattr(neighbours, "BUFFER_MIN", 4)
    monkeypatch.setattr(neighbours, "BUFFER_MAX", 16)
    monkeypatch.setattr(neighbours, "BUFFER_FRACTION", 0.25)


# -- the estimator against its oracles ---------------------------------------------------------
@pytest.mark.parametrize("normalize", [False, True])
def test_tiny_bandwidth_gives_the_nearest_neighbour(normalize):
    X, Y, G = synthetic_samples(800, 4, n_out=3, seed=1)
    Y = Y * np.random.default_rng(2).uniform(0.5, 2.0, (len(Y), 1))  # not unit: the limit must hold anyway
    Q, _, _ = synthetic_samples(50, 4, seed=3)
    nearest = np.argmin(_brute_d2(X, Q, np.ones(7)), axis=1)
    want = _unit(Y[nearest]) if normalize else Y[nearest]
    for params in ({"n_neighbors": 1}, {"n_neighbors": 40, "taper": 1e6}):
        est = GRNNRegressor(normalize_output=normalize, **params).fit(X, Y, G)
        p = est.predict_full(Q)
        assert_allclose(p.y, want, rtol=0, atol=1e-12)
        assert_allclose(p.gain, G[nearest], rtol=1e-12)
        assert_allclose(p.confidence, 1.0)
        assert not p.fallback.any()


def test_huge_bandwidth_gives_the_mean():
    X, Y, G = synthetic_samples(300, 5, seed=4)
    Q, _, _ = synthetic_samples(7, 5, seed=5)
    n = len(X)
    est = GRNNRegressor(n_neighbors=n, taper=0.0).fit(X, Y, G)
    p = est.predict_full(Q)
    assert_allclose(p.y_raw, np.broadcast_to(Y.mean(0), p.y_raw.shape), atol=1e-14)
    assert_allclose(p.gain, G.mean(), rtol=1e-13)
    assert_allclose(p.y, _unit(p.y_raw), atol=1e-14)
    # A finite but huge bandwidth tends to the same mean; per-sample weights give the weighted mean.
    near = GRNNRegressor(n_neighbors=n, taper=1e-9).fit(X, Y, G).predict_full(Q)
    assert_allclose(near.y_raw, p.y_raw, atol=1e-8)
    pi = np.random.default_rng(6).uniform(0.1, 3.0, n)
    wm = GRNNRegressor(n_neighbors=n, taper=0.0).fit(X, Y, G, sample_weight=pi).predict_full(Q)
    assert_allclose(wm.y_raw, np.broadcast_to(pi @ Y / pi.sum(), wm.y_raw.shape), atol=1e-14)
    assert_allclose(wm.gain, pi @ G / pi.sum(), rtol=1e-13)


@pytest.mark.parametrize("k,taper", [(1, 2.0), (40, 2.0), (40, 0.5), (75, 4.0)])
def test_matches_the_written_out_kernel(k, taper):
    X, Y, G = synthetic_samples(1500, 7, seed=7)
    Q, _, _ = synthetic_samples(40, 7, seed=8)
    pi = np.random.default_rng(9).uniform(0.5, 2.0, len(X))
    a_y = (0.5, 1.0, 1.5, 2.0, 1.0, 0.8, 1.2)
    est = GRNNRegressor(n_neighbors=k, taper=taper, state_scale=a_y, sensory_scale=2.0)
    p = est.fit(X, Y, G, sample_weight=pi).predict_full(Q)
    y, c, g = _reference(X, Y, G, pi, Q, k, taper, 1e-6, np.array([*a_y, 2.0, 2.0, 2.0]))
    assert_allclose(p.y_raw, y, atol=1e-12)
    assert_allclose(p.confidence, c, atol=1e-12)
    assert_allclose(p.gain, g, rtol=1e-12)


def test_only_the_k_nearest_contribute():
    X, Y, G = synthetic_samples(500, 4, seed=10)
    q = X[:1].copy()
    q[0, :4] += 0.01
    est = GRNNRegressor(n_neighbors=10).fit(X, Y, G)
    before = est.predict_full(q)
    _, idx = est.kneighbors(q, 10)
    d2 = _brute_d2(X, q, np.ones(7))[0]
    far = int(np.argsort(d2)[200])  # well outside the 10 nearest
    assert far not in idx
    for where in (np.full(4, 5.0), np.full(4, -3.0)):  # anywhere else far away
        X2 = X.copy()
        X2[far, :4] = where
        after = GRNNRegressor(n_neighbors=10).fit(X2, Y, G).predict_full(q)
        for a, b in zip(before, after, strict=True):
            assert_array_equal(a, b)
    # ... whereas moving one of the K nearest does change the answer.
    X3 = X.copy()
    X3[idx[0, 3], :4] = 5.0
    moved = GRNNRegressor(n_neighbors=10).fit(X3, Y, G).predict_full(q)
    assert not np.array_equal(moved.y_raw, before.y_raw)


def test_fewer_samples_than_k_uses_them_all():
    X, Y, G = synthetic_samples(5, 2, seed=11)
    est = GRNNRegressor(n_neighbors=40, taper=0.0).fit(X, Y, G)
    assert_allclose(est.predict_full(X[:2]).y_raw, np.broadcast_to(Y.mean(0), (2, 2)), atol=1e-15)
    dist, idx = est.kneighbors(X[:1])
    assert dist.shape == (1, 5) and sorted(idx[0]) == list(range(5))
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 5\]"):
        est.kneighbors(X[:1], k=6)


# -- the W metric ------------------------------------------------------------------------------
def test_w_weighting_decides_which_neighbour_is_nearest():
    d0 = np.array([1.0, 0.0, 0.0])
    tilt = _unit(np.array([1.0, 0.3, 0.0]))  # chord |tilt - d0| ≈ 0.30
    X = np.array([
        [0.0, 0.0, *tilt],  # A: same posture, other direction
        [0.2, 0.0, *d0],  # B: other posture, same direction
    ])
    Y = np.eye(2)
    q = np.array([[0.0, 0.0, *d0]])
    near = {}
    for a_y, a_s in ((1.0, 1.0), (4.0, 1.0), (1.0, 4.0), (0.5, 1.0)):
        _, idx = GRNNRegressor(n_neighbors=1, state_scale=a_y, sensory_scale=a_s).fit(X, Y).kneighbors(q)
        near[(a_y, a_s)] = int(idx[0, 0])
    # B is 0.2 away in posture, A about 0.30 in direction: weighting the posture more makes A the nearer.
    assert near == {(1.0, 1.0): 1, (4.0, 1.0): 0, (1.0, 4.0): 1, (0.5, 1.0): 1}
    dist, _ = GRNNRegressor(n_neighbors=2, state_scale=4.0).fit(X, Y).kneighbors(q)
    assert_allclose(dist[0], sorted([np.linalg.norm(tilt - d0), 0.8]), rtol=1e-14)


def test_kneighbors_is_exact_under_a_per_joint_w():
    X, Y, _ = synthetic_samples(3000, 6, seed=12)
    Q, _, _ = synthetic_samples(60, 6, seed=13)
    a_y = np.array([2.0, 0.5, 1.0, 3.0, 0.25, 1.0])
    est = GRNNRegressor(state_scale=a_y, sensory_scale=1.5).fit(X, Y)
    assert_array_equal(est.scale_, [*a_y, 1.5, 1.5, 1.5])
    dist, idx = est.kneighbors(Q, 25)
    d2 = _brute_d2(X, Q, est.scale_)
    assert_array_equal(idx, np.argsort(d2, axis=1, kind="stable")[:, :25])
    assert_allclose(dist, np.sqrt(np.sort(d2, axis=1)[:, :25]), rtol=1e-13)


# -- incremental insertion ---------------------------------------------------------------------
def _same_answers(a: GRNNRegressor, b: GRNNRegressor, Q: np.ndarray) -> None:
    for k in (1, 7, 40):
        da, ia = a.kneighbors(Q, min(k, a.n_samples_))
        db, ib = b.kneighbors(Q, min(k, b.n_samples_))
        assert_array_equal(ia, ib)
        assert_array_equal(da, db)
    for x, y in zip(a.predict_full(Q), b.predict_full(Q), strict=True):
        assert_array_equal(x, y)


@pytest.mark.parametrize("n", [1, 3, 17, 40, 41, 130, 333])
def test_insertion_equals_batch_fit_across_rebuilds(small_buffers, n):
    X, Y, G = synthetic_samples(n, 5, seed=20 + n)
    Q, _, _ = synthetic_samples(30, 5, seed=21)
    batch = GRNNRegressor().fit(X, Y, G)
    one = GRNNRegressor()
    for i in range(n):
        assert one.insert(X[i], Y[i], G[i]) == i
    assert one.tree_.n_rebuilds >= n // 16
    _same_answers(batch, one, Q)
    rng = np.random.default_rng(n)
    for sizes in ([n], [1] * min(n, 5) + [n], list(rng.integers(1, 40, size=n))):
        chunked = GRNNRegressor()
        s = 0
        for m in sizes:
            if s >= n:
                break
            chunked.partial_fit(X[s : s + m], Y[s : s + m], G[s : s + m])
            s += m
        _same_answers(batch, chunked, Q)
    d2 = _brute_d2(X, Q, np.ones(8))
    k = min(40, n)
    _, idx = one.kneighbors(Q, k)
    assert_array_equal(idx, np.argsort(d2, axis=1, kind="stable")[:, :k])


def test_insertion_equals_batch_fit_with_the_real_buffers():
    # 1450 points in chunks of 100 rebuild at 300, 600, 900 and 1200 (a buffer of 256 rows), and leave
    # 250 points in the buffer at the end.
    X, Y, G = synthetic_samples(1450, 7, seed=30)
    Q, _, _ = synthetic_samples(50, 7, seed=31)
    inc = GRNNRegressor(state_scale=1.3)
    for s in range(0, 1450, 100):
        inc.partial_fit(X[s : s + 100], Y[s : s + 100], G[s : s + 100])
    assert inc.tree_.n_rebuilds == 4 and inc.tree_.n - inc.tree_.n_tree == 250
    batch = GRNNRegressor(state_scale=1.3).fit(X, Y, G)
    _same_answers(batch, inc, Q)
    inc.compact()
    assert inc.tree_.n_tree == 1450
    _same_answers(batch, inc, Q)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(cuts=st.lists(st.integers(0, 120), max_size=8), k=st.integers(1, 60))
def test_index_is_exact_for_any_chunking(cuts, k):
    rng = np.random.default_rng(len(cuts) * 1000 + k)
    P = rng.normal(size=(120, 4))
    Zq = rng.normal(size=(9, 4))
    index = IncrementalKNN(4, buffer_min=3, buffer_max=10, buffer_fraction=0.3)
    edges = sorted({0, 120, *cuts})
    for a, b in zip(edges, edges[1:], strict=False):
        index.add(P[a:b])
    k = min(k, 120)
    d2, idx = index.query(Zq, k)
    full = ((Zq[:, None, :] - P[None]) ** 2).sum(-1)
    assert_array_equal(idx, np.argsort(full, axis=1, kind="stable")[:, :k])
    assert_allclose(d2, np.sort(full, axis=1)[:, :k], rtol=1e-13)


def test_large_buffer_and_large_batches_stay_exact(monkeypatch):
    # A buffer bigger than K + margin (ranked by the matrix-product formula), split into row blocks,
    # and queries split into blocks by predict_full.
    monkeypatch.setattr(neighbours, "_BRUTE_CELLS", 1000)
    monkeypatch.setattr(grnn, "_QUERY_CHUNK", 64)
    X, Y, G = synthetic_samples(900, 3, seed=40)
    Q, _, _ = synthetic_samples(300, 3, seed=41)
    inc = GRNNRegressor(n_neighbors=20).partial_fit(X[:700], Y[:700], G[:700])
    inc.partial_fit(X[700:], Y[700:], G[700:])
    assert inc.tree_.n - inc.tree_.n_tree == 200
    batch = GRNNRegressor(n_neighbors=20).fit(X, Y, G)
    _same_answers(batch, inc, Q)
    one_by_one = np.vstack([inc.predict(Q[i : i + 1]) for i in range(0, 300, 37)])
    assert_allclose(one_by_one, inc.predict(Q)[::37], rtol=0, atol=1e-15)


def test_duplicates_and_ties_are_handled():
    X, Y, G = synthetic_samples(50, 2, seed=42)
    X = np.vstack([X, X, X])  # every sample three times
    Y = np.vstack([Y, Y, Y])
    est = GRNNRegressor(n_neighbors=6).fit(X, Y)
    dist, idx = est.kneighbors(X[:1], 3)
    assert_array_equal(idx[0], [0, 50, 100])  # equal distances come in index order
    assert_array_equal(dist[0], 0.0)
    p = est.predict_full(X[:1])  # d_K = 0: the floor keeps sigma positive
    assert np.isfinite(p.y).all()


# -- confidence and fallback -------------------------------------------------------------------
def test_identical_outputs_give_full_confidence():
    X, _, _ = synthetic_samples(200, 3, seed=50)
    u = _unit(np.array([1.0, -2.0, 0.5]))
    p = GRNNRegressor().fit(X, np.tile(u, (200, 1))).predict_full(X[:5])
    assert_allclose(p.confidence, 1.0, atol=1e-15)
    assert_allclose(p.y, np.tile(u, (5, 1)), atol=1e-15)
    assert not p.fallback.any()
    assert np.isnan(p.gain).all()  # fitted without gains


def test_opposite_outputs_give_no_confidence_and_the_fallback():
    X, _, _ = synthetic_samples(100, 3, seed=51)
    U = _unit(np.random.default_rng(52).normal(size=(100, 3)))
    # Each posture and direction twice, once with +u and once with -u: the average cancels exactly.
    est = GRNNRegressor(n_neighbors=20).fit(np.vstack([X, X]), np.vstack([U, -U]))
    p = est.predict_full(X[:4] + np.array([0.01, 0, 0, 0, 0, 0]))
    assert_allclose(p.confidence, 0.0, atol=1e-12)
    assert p.fallback.all()
    _, idx = est.kneighbors(X[:4] + np.array([0.01, 0, 0, 0, 0, 0]), 20)
    assert_allclose(p.y, est.Y_[idx[:, 0]], atol=1e-15)  # the nearest sample's (unit) output
    assert_array_equal(idx[:, 0], np.arange(4))  # of the two tied nearest, the lower index
    assert_allclose(np.linalg.norm(p.y_raw, axis=1), 0.0, atol=1e-12)


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("eps", [0.0, 0.5])
def test_the_controllers_query_gives_predict_fulls_answer(normalize, eps):
    X, Y, G = synthetic_samples(3000, 7, seed=71)
    Y = Y * np.random.default_rng(72).uniform(0.5, 2.0, size=(len(Y), 1))  # outputs not of unit length
    w = np.random.default_rng(73).uniform(0.5, 3.0, size=len(X))
    est = GRNNRegressor(n_neighbors=40, state_scale=[1, 2, 1, 1, 0.5, 1, 1], sensory_scale=1.5, normalize_output=normalize)
    est.fit(X, Y, G, sample_weight=w)
    Q, _, _ = synthetic_samples(60, 7, seed=74)
    for rows in (Q[:1], Q[1:2], Q[2:4], Q):
        full = est.predict_full(rows, eps=eps)
        y, fallback, gain = est.predict_direction(rows, eps=eps, gain=True)
        assert y.shape == full.y.shape and fallback.shape == gain.shape == (len(rows),)
        assert_allclose(y, full.y, rtol=1e-12, atol=1e-14)
        assert_array_equal(fallback, full.fallback)
        assert_allclose(gain, full.gain, rtol=1e-12)
        assert est.predict_direction(rows, eps=eps)[2] is None
    # A model still growing (points in the insertion buffer) takes the general path, with the same answer.
    est.partial_fit(X[:50] + np.r_[np.full(7, 1e-3), np.zeros(3)], Y[:50], G[:50])
    assert est.tree_.n_tree < est.n_samples_
    y, fallback, _ = est.predict_direction(Q[:2], eps=eps)
    assert_allclose(y, est.predict_full(Q[:2], eps=eps).y, rtol=1e-12)
    # ... and once the tree is rebuilt, the leaf-ordered copies follow it.
    est.compact()
    assert_allclose(est.predict_direction(Q[:1], eps=eps)[0], est.predict_full(Q[:1], eps=eps).y, rtol=1e-12)


def test_the_controllers_query_falls_back_to_the_nearest_output():
    X, _, _ = synthetic_samples(100, 3, seed=51)
    U = _unit(np.random.default_rng(52).normal(size=(100, 3)))
    est = GRNNRegressor(n_neighbors=20).fit(np.vstack([X, X]), np.vstack([U, -U]))
    for rows in (X[:1] + np.array([0.01, 0, 0, 0, 0, 0]), X[:3] + np.array([0.01, 0, 0, 0, 0, 0])):
        y, fallback, _ = est.predict_direction(rows)
        assert fallback.all()
        # one of the two samples tied nearest (which one is not specified), as a unit vector
        assert_allclose(np.abs(y), np.abs(U[: len(rows)]), atol=1e-15)


def test_the_learners_query_is_predict_full_with_the_kth_radius(monkeypatch):
    # Bit for bit: the learners decide what to store from these answers, and must learn the map that
    # predict_full then answers with. A map still growing, fallback rows, weights and outputs not 1.
    rng = np.random.default_rng(90)
    X, Y, G = synthetic_samples(700, 5, seed=90)
    Y = Y * rng.uniform(0.5, 2.0, (len(Y), 1))
    w = rng.uniform(0.5, 3.0, len(X))
    est = GRNNRegressor(n_neighbors=12, state_scale=[1, 2, 0.5, 1, 1], sensory_scale=1.5, confidence_min=0.3)
    for s in range(0, 700, 100):
        est.partial_fit(X[s : s + 100], Y[s : s + 100], G[s : s + 100], sample_weight=w[s : s + 100])
    assert 0 < est.tree_.n_tree < est.n_samples_
    Q, _, _ = synthetic_samples(80, 5, seed=91)
    Z = Q * est.scale_
    full = est.predict_full(Q)
    assert full.fallback.any() and not full.fallback.all()
    pred, r2 = est.predict_scaled(Z)
    for a, b in zip(full, pred, strict=True):
        assert_array_equal(a, b)
    assert_array_equal(r2, est.tree_.query(Z, 12)[0][:, -1])
    monkeypatch.setattr(grnn, "_QUERY_CHUNK", 16)  # ... and in blocks
    blocked, r2_blocked = est.predict_scaled(Z)
    for a, b in zip(pred, blocked, strict=True):
        assert_array_equal(a, b)
    assert_array_equal(r2, r2_blocked)


def test_kernel_weights_of_one_row_are_those_of_a_batch():
    # The controller's lone row takes the bandwidth in Python floats: the same weights, bit for bit.
    d2 = np.sort(np.random.default_rng(92).uniform(0.0, 2.0, (50, 40)), axis=1)
    d2[:, 0] = 0.0
    d2[1] = 0.0  # every neighbour on the query: the floor keeps the bandwidth positive
    for taper in (0.0, 2.0, 37.0):
        W = kernel_weights(d2, taper, 1e-6)
        assert_array_equal(np.vstack([kernel_weights(row, taper, 1e-6) for row in d2]), W)
        assert_array_equal(W[:, 0], 1.0)  # the nearest weighs 1 ...
        assert_allclose(W[2:, -1], np.exp(-taper), rtol=1e-13)  # ... and the K-th exp(-taper)
        assert_array_equal(W[1], 1.0)


def test_confidence_is_a_resultant_length():
    X, Y, G = synthetic_samples(2000, 4, seed=53)
    Q, _, _ = synthetic_samples(200, 4, seed=54)
    p = GRNNRegressor(confidence_min=0.3).fit(X, Y, G).predict_full(Q)
    assert ((p.confidence >= 0) & (p.confidence <= 1)).all()
    assert_allclose(p.confidence, np.linalg.norm(p.y_raw, axis=1), atol=1e-12)  # unit outputs
    assert_array_equal(p.fallback, p.confidence < 0.3)
    assert_allclose(np.linalg.norm(p.y, axis=1), 1.0)


# -- a toy 2-link planar arm -------------------------------------------------------------------
L1, L2 = 0.30, 0.27


def _jacobian(q: np.ndarray) -> np.ndarray:
    """``(N, 2, 2)`` m/rad, hand velocity per joint velocity of a planar 2-link arm."""
    s1, c1 = np.sin(q[:, 0]), np.cos(q[:, 0])
    s12, c12 = np.sin(q[:, 0] + q[:, 1]), np.cos(q[:, 0] + q[:, 1])
    return np.stack(
        [np.stack([-L1 * s1 - L2 * s12, -L2 * s12], -1), np.stack([L1 * c1 + L2 * c12, L2 * c12], -1)], -2
    )


def _postures(rng: np.random.Generator, n: int) -> np.ndarray:
    # The elbow stays away from the straight and folded singularities.
    return np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(0.3, 2.6, n)])


def _planar(v: np.ndarray) -> np.ndarray:
    """Unit 2-D task directions as the 3-D directions the map takes (z = 0)."""
    v = _unit(v)
    return np.column_stack([v, np.zeros(len(v))])


def test_toy_arm_map_improves_with_more_samples():
    rng = np.random.default_rng(60)
    qt = _postures(rng, 2000)
    dt = _planar(rng.normal(size=(2000, 2)))
    Jt = _jacobian(qt)
    errors, gain_err = {}, {}
    for n in (500, 5000):
        q = _postures(rng, n)
        u = _unit(rng.normal(size=(n, 2)))  # the naive learner's random unit joint step
        ds = np.einsum("nij,nj->ni", _jacobian(q), u)  # the hand's response
        g = np.linalg.norm(ds, axis=1)
        est = GRNNRegressor().fit(np.column_stack([q, _planar(ds)]), u, g)
        p = est.predict_full(np.column_stack([qt, dt]))
        produced = np.einsum("nij,nj->ni", Jt, p.y)
        cos = np.einsum("ni,ni->n", _unit(produced), dt[:, :2])
        errors[n] = np.degrees(np.arccos(np.clip(cos, -1, 1))).mean()
        true_gain = np.linalg.norm(produced, axis=1)  # m/rad along the step the map chose
        gain_err[n] = np.median(np.abs(p.gain - true_gain) / true_gain)
    assert errors[5000] < 0.7 * errors[500], errors
    assert errors[5000] < 15.0, errors
    assert gain_err[5000] < 0.1, gain_err
    print(f"\ntoy arm, mean produced-direction error: {errors}; median gain error: {gain_err}")


# -- hyperparameters ---------------------------------------------------------------------------
def test_params_round_trip_and_repr():
    est = GRNNRegressor(n_neighbors=60, taper=3.0)
    params = est.get_params()
    assert params["n_neighbors"] == 60 and params["taper"] == 3.0 and params["n_state"] is None
    assert list(params) == list(grnn.PARAM_NAMES)
    assert GRNNRegressor(**params).get_params() == params
    assert repr(est) == "GRNNRegressor(n_neighbors=60, taper=3.0)"
    assert repr(GRNNRegressor()) == "GRNNRegressor()"
    assert est.set_params(taper=1.0) is est and est.taper == 1.0
    with pytest.raises(ValueError, match="unknown parameter 'sigma'; valid parameters: n_neighbors"):
        est.set_params(sigma=1.0)
    assert not [k for k in vars(GRNNRegressor()) if k.endswith("_")]  # nothing learned before fit


def test_changing_w_after_fit_rebuilds_the_index():
    X, Y, G = synthetic_samples(1000, 4, seed=70)
    Q, _, _ = synthetic_samples(20, 4, seed=71)
    est = GRNNRegressor().fit(X, Y, G)
    est.set_params(sensory_scale=2.0, taper=1.0)
    _same_answers(est, GRNNRegressor(sensory_scale=2.0, taper=1.0).fit(X, Y, G), Q)
    est.state_scale = [1.0, 2.0, 1.0, 0.5]  # a direct assignment is noticed at the next query
    fresh = GRNNRegressor(sensory_scale=2.0, taper=1.0, state_scale=[1.0, 2.0, 1.0, 0.5]).fit(X, Y, G)
    _same_answers(est, fresh, Q)
    assert_array_equal(est.X_, X)
    est.n_neighbors = 0
    with pytest.raises(ValueError, match="n_neighbors must be an int >= 1"):
        est.predict(Q)


@pytest.mark.parametrize(
    "params,match",
    [
        ({"n_neighbors": 2.5}, "n_neighbors must be an int"),
        ({"taper": -1.0}, "taper must be a finite float >= 0"),
        ({"taper": float("inf")}, "taper must be a finite float"),
        ({"sigma_floor": 0.0}, "sigma_floor must be a finite float > 0"),
        ({"state_scale": [1.0, 2.0]}, "state_scale must be a float or 4 floats"),
        ({"state_scale": -1.0}, "state_scale must be finite and > 0"),
        ({"sensory_scale": 0.0}, "sensory_scale must be a finite float > 0"),
        ({"n_state": 5}, "n_state=5 needs 8 input columns, got 7"),
        ({"confidence_min": 1.5}, r"confidence_min must be a float in \[0, 1\]"),
        ({"normalize_output": "yes"}, "normalize_output must be a bool"),
    ],
)
def test_bad_hyperparameters_are_refused_at_fit(params, match):
    X, Y, _ = synthetic_samples(10, 4, seed=72)
    est = GRNNRegressor(**params)  # stored unchanged, no validation yet
    with pytest.raises(ValueError, match=match):
        est.fit(X, Y)


def test_bad_samples_are_refused():
    X, Y, G = synthetic_samples(10, 4, seed=73)
    est = GRNNRegressor()
    cases = [
        ((X[0], Y), "X must be 2-D"),
        ((X[:, :2], Y), "inputs need at least 3 columns"),
        ((np.where(np.arange(7) == 2, np.nan, X), Y), r"X has a non-finite value at \(0, 2\)"),
        ((np.column_stack([X[:, :4], 2 * X[:, 4:]]), Y), "row 0 has norm 2"),
        ((X, Y[:9]), "Y has 9 rows, X has 10"),
        ((X, Y, -G), "G must be >= 0"),
        ((X, Y, G[:3]), r"G must have shape \(10,\)"),
        ((X[:0], Y[:0]), "fit needs at least one sample"),
        ((X, [["a"] * 4] * 10), "Y must be a numeric array"),
    ]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            est.fit(*args)
    with pytest.raises(ValueError, match="sample_weight must be > 0"):
        est.fit(X, Y, sample_weight=np.zeros(10))
    with pytest.raises(NotFittedError, match="holds no samples"):
        GRNNRegressor().predict(X)
    est.fit(X, Y, G)
    with pytest.raises(ValueError, match="the model holds gains: G is required"):
        est.partial_fit(X, Y)
    with pytest.raises(ValueError, match="Y has 3 columns; the model was fitted with 4"):
        est.partial_fit(X, Y[:, :3], G)
    with pytest.raises(ValueError, match="Xq has 6 columns; the model was fitted with 7"):
        est.predict(X[:, 1:])
    with pytest.raises(ValueError, match="use reshape"):
        est.predict(X[0])
    with pytest.raises(ValueError, match="Xq: the last 3 columns must be a unit direction"):
        est.predict(np.zeros((1, 7)))
    with pytest.raises(ValueError, match="insert takes one sample"):
        est.insert(X[:2], Y[:2], 0.1)
    with pytest.raises(ValueError, match="without gains: G must be None"):
        GRNNRegressor().fit(X, Y).insert(X[0], Y[0], g=0.3)


def test_refused_changes_leave_the_model_as_it_was():
    X, Y, G = synthetic_samples(200, 4, seed=75)
    Q, _, _ = synthetic_samples(10, 4, seed=76)
    est = GRNNRegressor().fit(X, Y, G)
    before = est.predict_full(Q)
    with pytest.raises(ValueError, match="taper must be"):
        est.set_params(n_neighbors=10, taper=-1.0)
    assert est.taper == 2.0 and est.n_neighbors == 40
    X7, Y7, _ = synthetic_samples(20, 7, seed=77)
    X7[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        est.fit(X7, Y7)  # a refit with other sizes that fails half-way
    bad_x = X[0].copy()
    bad_x[0] = np.inf
    with pytest.raises(ValueError, match=r"X has a non-finite value at \(0, 0\)"):
        est.insert(bad_x, Y[0], G[0])
    with pytest.raises(ValueError, match="G must be >= 0"):
        est.insert(X[0], Y[0], g=-1.0)
    with pytest.raises(ValueError, match="sample_weight must be > 0"):
        est.insert(X[0], Y[0], g=0.2, sample_weight=0.0)
    assert est.n_samples_ == 200
    for a, b in zip(before, est.predict_full(Q), strict=True):
        assert_array_equal(a, b)


def test_growing_from_empty_and_readonly_views():
    X, Y, G = synthetic_samples(30, 4, seed=74)
    est = GRNNRegressor().partial_fit(X[:0], Y[:0], G[:0])
    assert est.n_samples_ == 0 and est.n_features_in_ == 7
    with pytest.raises(NotFittedError):
        est.predict(X[:1])
    est.partial_fit(X, Y, G)
    assert est.n_samples_ == 30 and est.n_state_ == 4 and est.n_outputs_ == 4
    for arr in (est.X_, est.Y_, est.G_, est.sample_weight_, est.scale_):
        assert not arr.flags.writeable
    held = est.X_
    for i in range(300):  # reallocations leave handed-out views intact
        est.insert(X[i % 30], Y[i % 30], G[i % 30])
    assert_array_equal(held, X)
    assert est.nbytes_per_sample() > 0


# -- persistence -------------------------------------------------------------------------------
def _model(n=400, seed=80) -> tuple[GRNNRegressor, np.ndarray]:
    X, Y, G = synthetic_samples(n, 7, seed=seed)
    est = GRNNRegressor(n_neighbors=30, state_scale=[1, 2, 1, 1, 0.5, 1, 1], sensory_scale=1.5)
    for s in range(0, n, 37):  # grown incrementally, so the saved index is not one tree
        chunk = slice(s, s + 37)
        est.partial_fit(X[chunk], Y[chunk], G[chunk], sample_weight=np.full(len(X[chunk]), 2.0))
    Q, _, _ = synthetic_samples(25, 7, seed=seed + 1)
    return est, Q


def test_save_load_round_trip_is_exact(tmp_path):
    est, Q = _model()
    meta = {"character": "abc123", "learner": {"variant": "A", "p": 400}}
    path = est.save(tmp_path / "map.npz", meta)
    back = GRNNRegressor.load(path, expect={"character": "abc123"})
    assert back.get_params() == {**est.get_params(), "state_scale": [1.0, 2.0, 1.0, 1.0, 0.5, 1.0, 1.0]}
    assert back.meta_ == meta
    for name in ("X_", "Y_", "G_", "sample_weight_", "scale_"):
        assert_array_equal(getattr(back, name), getattr(est, name))
        assert getattr(back, name).dtype == np.float64 and not getattr(back, name).flags.writeable
    _same_answers(est, back, Q)
    assert [p.name for p in tmp_path.iterdir()] == ["map.npz"]
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == ["G.npy", "X.npy", "Y.npy", "meta.npy", "sample_weight.npy"]
    with np.load(path, allow_pickle=False) as npz:  # no member needs pickle
        assert all(npz[k].dtype != object for k in npz.files)
        header = json.loads(bytes(npz["meta"]).decode("utf-8"))
    assert header["schema"] == "dsmc.grnn" and header["schema_version"] == 2
    assert header["params"]["n_neighbors"] == 30 and header["caller"] == meta
    # Without gains, and still learning after a load.
    X, Y, _ = synthetic_samples(50, 2, seed=81)
    plain = GRNNRegressor.load(GRNNRegressor().fit(X, Y).save(tmp_path / "plain.npz"))
    assert plain.G_ is None and plain.meta_ == {}
    plain.insert(X[0], Y[0])
    assert plain.n_samples_ == 51


def test_load_checks_schema_and_expectations(tmp_path):
    est, _ = _model(n=60)
    path = est.save(tmp_path / "m.npz", {"character": "abc123"})
    with pytest.raises(SchemaError, match="metadata 'character' is 'abc123', expected 'other'"):
        GRNNRegressor.load(path, expect={"character": "other"})
    with pytest.raises(SchemaError, match="metadata has no 'config'"):
        GRNNRegressor.load(path, expect={"config": "x"})
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(bytes(arrays["meta"]).decode())

    def rewrite(name: str, **changes) -> Path:
        h = {**header, **changes.pop("header", {})}
        a = {**arrays, "meta": np.frombuffer(json.dumps(h).encode(), np.uint8), **changes}
        np.savez(tmp_path / name, **a)
        return tmp_path / name

    with pytest.raises(SchemaError, match="schema version 1 is not supported"):  # a map from before extra_
        GRNNRegressor.load(rewrite("v.npz", header={"schema_version": 1}))
    with pytest.raises(SchemaError, match="schema version 3 is not supported"):
        GRNNRegressor.load(rewrite("v3.npz", header={"schema_version": 3}))
    with pytest.raises(SchemaError, match="a row per sample"):
        GRNNRegressor.load(rewrite("e.npz", extra_senses=np.zeros((59, 13))))
    with pytest.raises(SchemaError, match="not a dsmc.grnn artefact"):
        GRNNRegressor.load(rewrite("s.npz", header={"schema": "dsmc.capture"}))
    with pytest.raises(SchemaError, match="Y has 59 rows"):
        GRNNRegressor.load(rewrite("y.npz", Y=arrays["Y"][:59]))
    with pytest.raises(SchemaError, match="do not match the header"):
        GRNNRegressor.load(rewrite("n.npz", header={"n_samples": 61}))
    with pytest.raises(SchemaError, match="taper must be"):
        GRNNRegressor.load(rewrite("p.npz", header={"params": {**header["params"], "taper": -1}}))


def test_corrupt_and_hostile_files_are_refused(tmp_path):
    est, _ = _model(n=200)
    path = est.save(tmp_path / "m.npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte inside the X member: its CRC no longer matches
    (tmp_path / "flip.npz").write_bytes(bytes(data))
    (tmp_path / "cut.npz").write_bytes(bytes(data[: len(data) // 3]))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    np.savez(tmp_path / "obj.npz", meta=np.frombuffer(b"{}", np.uint8), X=np.array([{"a": 1}], dtype=object))
    for name in ("flip.npz", "cut.npz", "junk.npz", "obj.npz", "missing.npz"):
        with pytest.raises(SchemaError):
            GRNNRegressor.load(tmp_path / name)
    with pytest.raises(ValueError, match="meta must be JSON-serialisable"):
        est.save(tmp_path / "bad.npz", {"x": float("nan")})
    with pytest.raises(NotFittedError):
        GRNNRegressor().save(tmp_path / "empty.npz")


# -- layering ----------------------------------------------------------------------------------
def _imports(module) -> set[str]:
    """The modules ``module``'s source imports, outside the standard library."""
    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add(node.module or "")
    stdlib = {"__future__", "json", "inspect", "math", "numbers", "collections", "dataclasses", "pathlib", "typing"}
    return {r for r in roots if r.split(".")[0] not in stdlib}


def test_grnn_imports_only_numpy_scipy_and_the_base_modules():
    assert _imports(grnn) == {"numpy", "pipeline.errors", "pipeline.neighbours", "pipeline.canonical"}
    assert _imports(neighbours) == {"numpy", "scipy.spatial"}
