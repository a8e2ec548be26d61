"""The TF tree: every child frame's transforms on one timeline, composed to the root of its chain."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.formats.mcapfile.tracks import Track


def quat_matrices(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 4)`` quaternions ``(x, y, z, w)`` -> ``(T, 3, 3)`` rotations and ``(T,)`` usable flags.

    A zero-length or non-finite quaternion is unusable (tf2 rejects them too); others are normalised.
    """
    n = np.linalg.norm(q, axis=1)
    ok = np.isfinite(n) & (n > 1e-12)
    qn = np.where(ok[:, None], q / np.where(ok, n, 1.0)[:, None], np.array([0.0, 0.0, 0.0, 1.0]))
    return Rotation.from_quat(qn).as_matrix().reshape(-1, 3, 3), ok


class Cycle(Exception):
    """The named frame's chain of parents leads back to itself: it has no root."""


class Composer:
    """Transforms of every TF child frame on one timeline, composed to each chain's root.

    ``timeline`` is ``(T,)`` int64 ns, sorted; ``frames`` maps each child frame to its finished
    track (parent frame, stamps, ``(n, 7)`` translation in metres and quaternion x, y, z, w).
    ``world(f)`` is ``(R, p, ok)``: ``(T, 3, 3)``, ``(T, 3)`` metres and ``(T,)`` bool, the pose of
    frame ``f`` in its root frame, usable where every link of the chain has a sample at that exact
    stamp (static links: always). None means ``f`` is a root (identity).
    """

    def __init__(self, timeline: np.ndarray, frames: dict[str, Track]):
        self.tl = timeline
        self.frames = frames
        self.parent = {name: tr.frame for name, tr in frames.items()}
        self.memo: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def dense(self, tr: Track, width: int) -> tuple[np.ndarray, np.ndarray]:
        """A track's first ``width`` values on the timeline ``(T, width)`` (NaN where no sample) and ``(T,)`` presence."""
        t = self.tl.shape[0]
        if tr.is_static:
            return np.broadcast_to(tr.vals[-1, :width], (t, width)).copy(), np.ones(t, dtype=bool)
        out = np.full((t, width), np.nan)
        has = np.zeros(t, dtype=bool)
        idx = np.searchsorted(self.tl, tr.stamp_ns)
        hit = idx < t
        hit[hit] = self.tl[idx[hit]] == tr.stamp_ns[hit]
        out[idx[hit]] = tr.vals[hit, :width]
        has[idx[hit]] = True
        return out, has

    def root(self, frame: str) -> str:
        seen = set()
        while frame in self.parent:
            if frame in seen:
                raise Cycle(frame)
            seen.add(frame)
            frame = self.parent[frame]
        return frame

    def world(self, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if frame not in self.parent:
            return None
        path, cur, seen = [], frame, set()
        while cur in self.parent and cur not in self.memo:
            if cur in seen:
                raise Cycle(cur)
            seen.add(cur)
            path.append(cur)
            cur = self.parent[cur]
        base = self.memo.get(cur)
        for f in reversed(path):
            local, has = self.dense(self.frames[f], 7)
            rot, qok = quat_matrices(local[:, 3:])
            if base is None:
                w = (rot, local[:, :3], has & qok)
            else:
                rp, pp, okp = base
                w = (rp @ rot, np.einsum("tij,tj->ti", rp, local[:, :3]) + pp, okp & has & qok)
            self.memo[f] = w
            base = w
        return self.memo[frame]
