"""What the character learned of its own arm by exploring it: the postures it tried, what it sensed there, and
the local Jacobians it regresses on them (the DSMC's hand orientation and swivel tasks; no analytic Jacobian).

While exploring (pipeline/learn.py), the arm senses at each stored posture q_i its end point p_i, its hand
frame R_i and its elbow swivel sw_i (pipeline/sim/kinematics.py's :class:`ArmSensors`, the same
forward kinematics that gives the map its hand directions: what the arm perceives of itself). Around a
posture q the planner asks for, the K nearest stored postures in joint space (a kd-tree) give a
weighted local linear regression of ``(p_i - p, log(R_i R^T), wrap(sw_i - sw))`` on ``q_i - q`` (with an
intercept, kernel weights ``exp(-taper d_i^2 / d_K^2)`` as the map's, a small ridge on the slopes): the
slopes are a *learned* Jacobian of the hand position ``(3, n)``, of the hand frame's rotation ``(3, n)``
(world angular velocity per joint) and of the swivel ``(1, n)``.

Arrays: postures ``(N, n)`` rad; points ``(N, 3)`` m and frames ``(N, 3, 3)`` in the torso-fixed frame of
the arm that explored; swivel ``(N,)`` rad (NaN where the arm was straight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

SENSE_WIDTH = 13
"""Columns of a sensed row: end point (3, m), hand frame (9, row-major), swivel (1, rad)."""

MIRROR = np.array([1.0, -1.0, 1.0])
"""The sagittal mirror of points (as :data:`pipeline.sim.dsmc.MIRROR`); rotation vectors mirror as ``-MIRROR``
(axial vectors), a swivel changes sign."""

_RIDGE = 1e-6
"""Ridge on the regression's slopes, relative to the weighted spread of the neighbours' postures."""
_MAX_ANGLE = 2.5
"""rad: a neighbour whose hand frame is turned further than this from the query's is left out of the
orientation fit (the log map is ambiguous near pi)."""


def sensed_rows(P: np.ndarray, R: np.ndarray, SW: np.ndarray) -> np.ndarray:
    """``(N, SENSE_WIDTH)`` rows from end points ``(N, 3)``, hand frames ``(N, 3, 3)`` and swivels ``(N,)``."""
    return np.hstack([P, R.reshape(len(P), 9), np.asarray(SW, float)[:, None]])


def _log(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors ``(k, 3)`` of rotations ``(k, 3, 3)`` and their angles ``(k,)``."""
    c = np.clip((np.einsum("kii->k", M) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
    s = np.sin(th)
    f = np.where(s > 1e-9, th / np.where(s > 1e-9, 2.0 * s, 1.0), 0.5)
    return v * f[:, None], th


@dataclass
class BodySchema:
    """The explored postures and what was sensed there, with the local regression (see the module doc).

    Attributes:
        Q: ``(N, n)`` rad, the postures.
        S: ``(N, SENSE_WIDTH)``, what the arm sensed at each (:func:`sensed_rows`).
        side: the arm that explored (the other reuses the schema mirrored).
        n_neighbors: K, the neighbours of a regression.
        taper: the kernel's taper (the K-th neighbour weighs ``exp(-taper)``).
    """

    Q: np.ndarray
    S: np.ndarray
    side: str = "right"
    n_neighbors: int = 60
    taper: float = 2.0
    _tree: cKDTree | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.Q = np.ascontiguousarray(self.Q, dtype=np.float64)
        self.S = np.ascontiguousarray(self.S, dtype=np.float64)
        if self.S.shape != (self.Q.shape[0], SENSE_WIDTH):
            raise ValueError(f"S must be ({self.Q.shape[0]}, {SENSE_WIDTH}), got {self.S.shape}")
        self._P = self.S[:, :3]
        self._R = self.S[:, 3:12].reshape(-1, 3, 3)
        self._SW = self.S[:, 12]
        self._tree = cKDTree(self.Q, leafsize=32)

    def jacobians(
        self, side: str, q: np.ndarray, R: np.ndarray, sw: float, *, signs: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The learned Jacobians of the ``side`` arm at posture ``q`` ``(n,)`` rad, where it senses its hand
        frame ``R`` ``(3, 3)`` and swivel ``sw`` rad: hand position ``(3, n)`` m/rad, hand rotation ``(3, n)``
        (world angular velocity) and swivel ``(1, n)`` (None where too few neighbours had one).

        The other arm than the schema's is its mirror image with the same joint conventions: its frame
        is queried as ``M R diag(1, 1, -1)`` and its swivel as ``-sw``, and the slopes mirror back; ``signs``
        ``(n,)`` (``Character.mirror_signs``; None: all 1) mirror its posture, ``S q``, and the slopes' columns.
        """
        mirrored = side != self.side
        if mirrored:
            R = (MIRROR[:, None] * R) * np.array([1.0, 1.0, -1.0])
            sw = -sw
            if signs is not None:
                q = q * signs
        idx, w, A = self._neighbourhood(q)
        Y = np.empty((len(idx), 7))
        Y[:, :3] = self._P[idx]
        Y[:, 3:6], th = _log(self._R[idx] @ R.T)
        dsw = self._SW[idx] - sw
        Y[:, 6] = (dsw + math.pi) % (2.0 * math.pi) - math.pi
        near = th < _MAX_ANGLE
        ok = np.isfinite(dsw)
        if near.all() and ok.all():
            J = self._fit(A, w, Y)  # the usual case: one fit for every column
            J_pos, J_rot, J_sw = J[:3], J[3:6], J[6:]
        else:
            J_pos = self._fit(A, w, Y[:, :3])
            # Too few neighbours with a comparable hand frame leave the orientation's slopes undetermined: none.
            J_rot = self._fit(A, w * near, Y[:, 3:6]) if near.sum() > A.shape[1] else np.zeros((3, A.shape[1] - 1))
            J_sw = self._fit(A, w * ok, np.where(ok, Y[:, 6], 0.0)[:, None]) if ok.sum() > A.shape[1] else None
        if math.isnan(sw):
            J_sw = None
        if mirrored:
            J_pos = MIRROR[:, None] * J_pos
            J_rot = -MIRROR[:, None] * J_rot
            J_sw = None if J_sw is None else -J_sw
            if signs is not None:
                J_pos, J_rot = J_pos * signs, J_rot * signs
                J_sw = None if J_sw is None else J_sw * signs
        return J_pos, J_rot, J_sw

    def position_jacobian(self, side: str, q: np.ndarray, *, signs: np.ndarray | None = None) -> np.ndarray:
        """The learned Jacobian of the ``side`` arm's hand position at posture ``q`` ``(n,)`` rad: ``(3, n)``
        m/rad, the slopes of :meth:`jacobians`' position part (the same neighbours, weights and fit), without
        the hand frame and swivel it needs no sensing for; the other arm mirrored as there."""
        mirrored = side != self.side
        if mirrored and signs is not None:
            q = q * signs
        idx, w, A = self._neighbourhood(q)
        J = self._fit(A, w, self._P[idx])
        if mirrored:
            J = MIRROR[:, None] * J
            if signs is not None:
                J = J * signs
        return J

    def _neighbourhood(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The regression's ground around posture ``q`` ``(n,)`` rad (already mirrored for the schema's arm): the
        K nearest stored postures' indices ``(K,)``, their kernel weights ``(K,)`` and the design matrix
        ``(K, n + 1)`` (an intercept column, then ``q_i - q``)."""
        k = min(self.n_neighbors, len(self.Q))
        d, idx = self._tree.query(q, k=k)
        d2 = np.atleast_1d(d) ** 2
        idx = np.atleast_1d(idx)
        w = np.exp(d2 * (-self.taper / max(float(d2[-1]), 1e-12)))
        A = np.empty((k, self.Q.shape[1] + 1))
        A[:, 0] = 1.0
        np.subtract(self.Q[idx], q, out=A[:, 1:])
        return idx, w, A

    @staticmethod
    def _fit(A: np.ndarray, w: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """The slopes ``(m, n)`` of the weighted least squares ``Y ~ A [b; J^T]`` (intercept b)."""
        Aw = A * w[:, None]
        G = Aw.T @ A
        ridge = _RIDGE * (np.trace(G) - G[0, 0] + 1e-12)
        G[1:, 1:] += ridge * np.eye(A.shape[1] - 1)
        beta = np.linalg.solve(G, Aw.T @ Y)
        return beta[1:].T
