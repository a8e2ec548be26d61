"""Exact k-nearest-neighbour search over a growing point set (the GRNN map's index): a kd-tree and a buffer."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

# kd-tree and buffer tuning, measured at N = 60k in 9-10 D with K = 40 (``dsmc bench map``'s synthetic map,
# pipeline.bench.benchmark_query). With the points in leaf order (IncrementalKNN), a leaf of 64 queries about
# 35% faster than scipy's default 16 (and 10-15% faster than 32; 96-192 is no better); sliding-midpoint
# builds are about 30% faster than balanced ones and query as fast or faster. The newest points wait in a
# brute-force buffer of at most BUFFER_MAX rows (about 30 us for a 2-row query at 2048 rows) and the tree is
# rebuilt when the buffer reaches BUFFER_FRACTION of the tree (or BUFFER_MIN rows while the tree is small),
# so each point is rebuilt into a tree about 20 times on its way to 60k: well under a second of builds in all.
LEAF_SIZE = 64
BUFFER_MIN = 256
BUFFER_MAX = 2048
BUFFER_FRACTION = 0.05

# The buffer ranks its points with |b|^2 - 2 q.b + |q|^2 (one matrix product), whose rounding can swap
# near-equal distances; it hands over this many extra candidates, and every candidate's distance is then
# recomputed exactly, so the final K are the exact K nearest.
_BUFFER_MARGIN = 8
# Cells (query rows x buffer points) per block of the buffer's distance matrix: 8 MB.
_BRUTE_CELLS = 1 << 20
# Bytes of one node of scipy's cKDTree (nine 8-byte fields, scipy/spatial/ckdtree/src/ckdtree_decl.h).
_CKDTREE_NODE_BYTES = 72


class Rows:
    """A capacity-doubling float64 array of rows ``(n, width)`` (or scalars ``(n,)`` for ``width=None``):
    amortised O(1) appends, read-only views. ``buf[:n]`` holds the rows; ``buf`` may be longer (spare room)."""

    __slots__ = ("buf", "n")

    def __init__(self, width: int | None, capacity: int = 0):
        shape = (max(capacity, 1),) if width is None else (max(capacity, 1), width)
        self.buf = np.empty(shape, dtype=np.float64)
        self.n = 0

    def extend(self, rows: np.ndarray) -> None:
        m = rows.shape[0]
        if self.n + m > self.buf.shape[0]:
            cap = max(2 * self.buf.shape[0], self.n + m)
            new = np.empty((cap, *self.buf.shape[1:]), dtype=np.float64)
            new[: self.n] = self.buf[: self.n]
            self.buf = new
        self.buf[self.n : self.n + m] = rows
        self.n += m

    def append(self, row: Any) -> None:
        if self.n == self.buf.shape[0]:
            new = np.empty((2 * self.n, *self.buf.shape[1:]), dtype=np.float64)
            new[: self.n] = self.buf
            self.buf = new
        self.buf[self.n] = row
        self.n += 1

    def view(self) -> np.ndarray:
        v = self.buf[: self.n]
        v.flags.writeable = False
        return v

    def trim(self) -> None:
        if self.buf.shape[0] > max(self.n, 1):
            self.buf = self.buf[: max(self.n, 1)].copy()

    @property
    def nbytes(self) -> int:
        return int(self.buf[: self.n].nbytes)


class IncrementalKNN:
    """Exact Euclidean k-nearest-neighbour search over a growing point set.

    One static scipy ``cKDTree`` holds the first ``n_tree`` points; the newest points wait in a small
    brute-force buffer, and the tree is rebuilt over everything when the buffer reaches
    ``clip(buffer_fraction * n_tree, buffer_min, buffer_max)`` rows (dsmc.md §3.8's "rebuild when the memory
    has grown by about 5%"). A query takes the tree's K best and the buffer's K best, recomputes their
    squared distances with one formula, and keeps the K smallest, equal distances in index order, so the
    answer does not depend on where a point happens to sit (except which of several points tied exactly
    at the K-th distance is kept, which is unspecified, as in scipy and scikit-learn).

    This beats a logarithmic forest (nanoflann's dynamic adaptor) for our use: the learners query far more
    often than they insert (about 14 candidate queries per stored sample, dsmc.md §4.2 A), a forest of
    log2(N / buffer) trees costs one tree query each, and rebuilding costs only about 20 builds per point.

    The tree's points are stored in the tree's own leaf order, so a search reads memory that lies together:
    at N = 60k in 10-D that makes a K = 40 query about 25% faster than over points in insertion order.

    Indices (what :meth:`query` returns) are insertion order, stable for the life of the index.
    """

    def __init__(
        self,
        dim: int,
        *,
        leaf_size: int | None = None,
        buffer_min: int | None = None,
        buffer_max: int | None = None,
        buffer_fraction: float | None = None,
        capacity: int = 0,
    ):
        """``dim``: the points' width; the tuning arguments default to the module's constants (read here, at
        construction, so that a test may shrink the buffers by patching them); ``capacity``: rows to reserve."""
        leaf_size = LEAF_SIZE if leaf_size is None else leaf_size
        buffer_min = BUFFER_MIN if buffer_min is None else buffer_min
        buffer_max = BUFFER_MAX if buffer_max is None else buffer_max
        buffer_fraction = BUFFER_FRACTION if buffer_fraction is None else buffer_fraction
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if not 1 <= buffer_min <= buffer_max:
            raise ValueError(f"need 1 <= buffer_min <= buffer_max, got {buffer_min}, {buffer_max}")
        self.dim = int(dim)
        self.leaf_size = int(leaf_size)
        self.buffer_min = int(buffer_min)
        self.buffer_max = int(buffer_max)
        self.buffer_fraction = float(buffer_fraction)
        # Rows [0, n_tree) are the tree's points in leaf order, _ids[p] the insertion index of row p; rows
        # [n_tree, n) are the buffer, in insertion order, so that row p there is point p.
        self._pts = Rows(self.dim, capacity)
        self._ids = np.empty(0, dtype=np.int64)
        self.tree: cKDTree | None = None
        self.n_tree = 0
        self.n_rebuilds = 0
        self._sq_key = (-1, -1)
        self._sq = np.empty(0)

    @property
    def n(self) -> int:
        return self._pts.n

    def add(self, Z: np.ndarray) -> None:
        """Append ``Z`` ``(m, dim)`` float64 (finite: the caller checks); rebuild the tree if the buffer is full."""
        self._pts.extend(Z)
        self._maybe_rebuild()

    def add_one(self, z: np.ndarray) -> None:
        """Append one point ``(dim,)`` (the same as ``add(z[None])``, with less overhead)."""
        self._pts.append(z)
        self._maybe_rebuild()

    def _limit(self, n_tree: int) -> int:
        return min(self.buffer_max, max(self.buffer_min, int(self.buffer_fraction * n_tree)))

    def _maybe_rebuild(self) -> None:
        if self.n - self.n_tree >= self._limit(self.n_tree):
            self.rebuild()

    def rebuild(self, *, spare: bool = True) -> None:
        """Put every point into one tree (after this the buffer is empty and queries are cheapest).

        ``spare`` leaves room for a full buffer, so that no append reallocates before the next rebuild.
        """
        n, nt = self.n, self.n_tree
        if n == 0:
            self.tree, self.n_tree = None, 0
            return
        pts = self._pts.buf[:n]
        ids = np.concatenate([self._ids, np.arange(nt, n, dtype=np.int64)])
        # A first build gives the leaf order; the tree built over the points in that order is the same tree
        # with its points side by side in memory. Two builds cost 30 ms at 60k, a few times per 2048 inserts.
        order = cKDTree(pts, leafsize=self.leaf_size, balanced_tree=False, copy_data=False).indices
        buf = np.empty((n + (self._limit(n) if spare else 0), self.dim), dtype=np.float64)
        np.take(pts, order, axis=0, out=buf[:n])
        self._ids = ids[order]
        # copy_data=False: the tree reads buf in place. Its rows are never written again: appends go beyond
        # them, and a reallocation (a chunk larger than the spare room) leaves buf alive under the tree.
        self.tree = cKDTree(buf[:n], leafsize=self.leaf_size, balanced_tree=False, copy_data=False)
        self._pts.buf = buf
        self.n_tree = n
        self.n_rebuilds += 1

    def compact(self) -> None:
        """Rebuild into one tree, with no spare capacity."""
        self.rebuild(spare=False)

    def query(self, Zq: np.ndarray, k: int, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest points of each query row.

        Args:
            Zq: ``(M, dim)`` float64, C-contiguous, finite.
            k: neighbours per row, ``1 <= k <= n``.
            eps: the tree's approximate search (0: exact; the buffer is always searched exactly).

        Returns:
            ``(d2, idx)``, each ``(M, k)``: squared distances (ascending, equal ones in index order) and
            insertion indices (int64).
        """
        n, nt = self.n, self.n_tree
        if not 1 <= k <= n:
            raise ValueError(f"k must be in [1, {n}], got {k}")
        m = Zq.shape[0]
        rows, ids = [], []
        if nt:
            kt = min(k, nt)
            dt, it = self.tree.query(Zq, k=kt, eps=eps)  # type: ignore[union-attr]
            it = it.reshape(m, kt)
            if eps > 0 and nt == n:
                # Approximate anyway: the tree's own distances and order will do (no exact re-ranking).
                return dt.reshape(m, kt) ** 2, self._ids[it]
            rows.append(it)
            ids.append(self._ids[it])
        nb = n - nt
        if nb:
            kb = min(nb, k + _BUFFER_MARGIN)
            if kb == nb:
                ib = np.broadcast_to(np.arange(nt, n, dtype=np.int64), (m, nb))
            else:
                ib = self._brute(Zq, kb) + nt
            rows.append(ib)
            ids.append(ib)
        if len(rows) == 1:
            pos, idx = rows[0], ids[0]
        else:
            pos, idx = np.concatenate(rows, axis=1), np.concatenate(ids, axis=1)
        diff = self._pts.buf[pos] - Zq[:, None, :]
        d2 = np.einsum("mcd,mcd->mc", diff, diff)
        order = np.lexsort((idx, d2), axis=1)[:, :k]
        return np.take_along_axis(d2, order, axis=1), np.take_along_axis(idx, order, axis=1)

    def _brute(self, Zq: np.ndarray, kb: int) -> np.ndarray:
        """Buffer-relative indices of the ``kb`` nearest buffer points of each row, ``(M, kb)``."""
        nt, n = self.n_tree, self.n
        B = self._pts.buf[nt:n]
        if self._sq_key != (nt, n):
            self._sq = np.einsum("ij,ij->i", B, B)
            self._sq_key = (nt, n)
        rows = max(1, _BRUTE_CELLS // B.shape[0])
        out = np.empty((Zq.shape[0], kb), dtype=np.int64)
        for s in range(0, Zq.shape[0], rows):
            q = Zq[s : s + rows]
            d2 = self._sq[None, :] - 2.0 * (q @ B.T)  # + |q|^2, which does not change the ranking
            out[s : s + rows] = np.argpartition(d2, kb - 1, axis=1)[:, :kb]
        return out

    def leaf_ids(self) -> np.ndarray:
        """``(n_tree,)`` int64: the insertion index of each tree point, in the tree's (leaf) order."""
        return self._ids

    def nbytes(self) -> int:
        """Bytes held: the points, their insertion indices, the tree's permutation and its nodes."""
        b = self._pts.nbytes + int(self._ids.nbytes)
        if self.tree is not None:
            b += int(self.tree.indices.nbytes) + _CKDTREE_NODE_BYTES * int(self.tree.size)
        return b
