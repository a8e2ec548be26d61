"""The body's dynamics learned from its own motor babbling (``track.dynamics = learned | pid``), not DART's model.

The character is put, at rest, in sampled postures and *probed*: one physics step with no torque, then one
step with a small torque on each DoF alone. What the joints' velocities did in that millisecond is all it
reads (no mass matrix, no gravity vector, no Newton-Euler pass): the zero-torque step gives the accelerations
gravity causes, ``a0``, and the probes the columns of the inverse inertia, ``(A_j - a0) / delta``. Inverting
that matrix gives the posture's joint-space inertia ``M`` (what a torque buys in acceleration, the rest of the
body free to move); ``-M a0`` is the static torque that holds the posture (gravity, and the finger springs
where they are stretched). The probes identify the posture's own inertia and static torque exactly (to
1e-12 of DART's, ``tests/test_dynamics.py``); what is *learned* is the map from posture to them between the
babbled postures:

* each arm: from its own joint angles (the torso upright, the other arm anywhere), by kernel ridge
  regression (a Gaussian kernel over every babbled posture, its length scale and ridge chosen on held-out
  postures) of its static torque and its block of the inertia. A locally weighted linear regression over
  the 32 nearest postures on the map's kd-tree was tried first: on the default character's arm, with 3000
  postures, its static torque was off by 18% RMS where the kernel regression's is off by 1%
  (data/bench/NOTES.md, "Learned dynamics");
* the trunk (``Character.body_dofs``: waist, neck, a robot's held joints): the same, from its own
  coordinates, with the arms anywhere (it learns their average load);
* each finger DoF: a straight line of static torque against its own angle (its spring) and a constant
  inertia, from postures babbled with the fingers anywhere.

An arm's inertia rows include its coupling with the trunk (the waist carries the arm: leaving it out let
the waist and shoulder torques ring in the planned loop's feedback on the wave). What the learned model
leaves out: the torso's tilt in the arms' static torque and coupling, the arms' postures in the trunk's, and
the velocity (Coriolis) terms; the PID's integral takes out what remains of the first two.

Arrays: postures ``(M, n_dofs)`` rad in DART's DoF order; torques N·m; inertias kg·m^2.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical.files import load_npz_safe, read_caller, read_meta, save_npz_atomic
from pipeline.errors import SchemaError
from pipeline.sim.character import Character

DYNAMICS_SCHEMA = "dsmc.dynamics"
DYNAMICS_SCHEMA_VERSION = 1

ARM_POSTURES = 3000
"""Babbled postures with the trunk upright: they teach the arms (both arms and all fingers drawn anywhere)."""
BODY_POSTURES = 1500
"""Babbled postures with the trunk drawn too: they teach the trunk (none for a character without one)."""
BODY_SPREAD = 0.98
"""The trunk's babbled coordinates: neutral plus a uniform draw within this share of the way to each limit.
Tracking turns the head up to 66 degrees (the wave); with the draw at 0.35 the regression's inertia there,
outside what it had babbled, was no longer positive definite and the planned loop diverged."""
LIMIT_MARGIN = 0.02
"""Share of each joint's range kept clear at both ends: a probe at a limit meets DART's limit constraint."""
PROBE_TORQUE = 1.0
"""N·m of each probe (a wrist of 0.003 kg·m^2 gains 0.3 rad/s in the millisecond: linear, far from any limit)."""
BABBLE_SEED = 0
"""Seed of the babbled postures."""
LENGTH_SCALES = (0.8, 1.2, 1.8)
"""rad: the Gaussian kernel's length scales tried per group; the one that predicts a held-out fifth of the
babbled postures best is kept (with :data:`RIDGES`)."""
RIDGES = (1e-4, 1e-2)
"""Ridges tried (in units of the kernel's diagonal): the trunk's static torque carries the arms' load as noise."""
HOLDOUT = 0.2
"""Share of a group's babbled postures held out to choose its length scale and ridge."""
INERTIA_FLOOR_SHARE = 0.5
"""A regressed inertia diagonal is kept at least this share of the smallest babbled one of its joint (a
regression may undershoot between postures; a PID gain must stay positive)."""


@dataclass(frozen=True)
class _Group:
    """One learned group: its DoFs ``dofs`` ``(n,)``; kernel ridge regression over the babbled postures ``X``
    ``(N, n)`` rad with weights ``alpha`` ``(N, c + n c + e^2)`` on centred outputs (mean ``mu``), Gaussian length
    scale ``ell`` rad. Outputs, row-major: the static torque ``(c,)`` N·m over the DoFs ``cols`` (its own first,
    then those it is coupled to: an arm's, the trunk's, ``e = c - n`` of them), its inertia rows ``(n, c)``
    kg·m^2, and its share of the coupled DoFs' own inertia ``(e, e)`` (:meth:`predict`, :meth:`shares`);
    ``floor`` ``(n,)`` kg·m^2 the least inertia diagonal it answers."""

    name: str
    dofs: np.ndarray
    cols: np.ndarray
    X: np.ndarray
    alpha: np.ndarray
    mu: np.ndarray
    ell: float
    floor: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_x2", (self.X * self.X).sum(axis=1))

    def predict(self, x: np.ndarray, static: bool = True, inertia: bool = True):
        """At postures ``x`` ``(M, n)`` rad: ``(static (M, c) N·m, rows (M, n, c) kg·m^2, coupled (M, e, e) kg·m^2)``
        (None where not asked): the static torque over :attr:`cols` (its own, then its share of the coupled DoFs'),
        its inertia rows, and its share of the coupled DoFs' own inertia block (``e = c - n``; see :meth:`shares`)."""
        n, c = len(self.dofs), len(self.cols)
        e = c - n
        # |x - X|^2 as one product (a rounding of 1e-12 rad^2 is harmless against length scales of a radian).
        d2 = (x * x).sum(axis=1)[:, None] - 2.0 * (x @ self.X.T) + self._x2[None, :]
        k = np.exp(np.maximum(d2, 0.0) * (-0.5 / self.ell**2))
        if static and inertia:
            y = k @ self.alpha + self.mu
            return y[:, :c], y[:, c:c + n * c].reshape(-1, n, c), y[:, c + n * c:].reshape(len(x), e, e)
        if static:
            return k @ self.alpha[:, :c] + self.mu[:c], None, None
        y = k @ self.alpha[:, c:] + self.mu[c:]
        return None, y[:, : n * c].reshape(len(x), n, c), y[:, n * c:].reshape(len(x), e, e)

    def shares(self) -> tuple[np.ndarray, np.ndarray]:
        """The babbled mean of this group's share of the coupled DoFs' static torque ``(e,)`` and inertia ``(e, e)``:
        what the coupled group's own regression (babbled with this group anywhere) already holds on average."""
        n, c = len(self.dofs), len(self.cols)
        e = c - n
        return self.mu[n:c], self.mu[c + n * c:].reshape(e, e)


def _fit(name: str, dofs: np.ndarray, cols: np.ndarray, q: np.ndarray, static: np.ndarray, inertia: np.ndarray,
         coupled: np.ndarray, rng: np.random.Generator) -> tuple[_Group, dict[str, Any]]:
    """Kernel ridge regression of one group's static torque and inertia block on its own coordinates, its
    length scale and ridge chosen on a held-out share (:data:`HOLDOUT`) by the error relative to each output's
    spread, then refitted on every posture. Returns the group and its held-out errors."""
    import scipy.linalg

    n, N = len(dofs), len(q)
    Y = np.concatenate([static, inertia.reshape(N, -1), coupled.reshape(N, -1)], axis=1)
    spread = np.maximum(Y.std(axis=0), 1e-12)
    test = rng.random(N) < HOLDOUT
    if test.sum() < 1 or test.sum() > N - 2:
        test = np.arange(N) % 5 == 4 if N >= 5 else np.zeros(N, dtype=bool)
    if not test.any():
        raise ValueError(f"dynamics group {name}: {N} babbled postures are too few to learn from")
    train = ~test
    q2 = (q * q).sum(axis=1)
    d2 = np.maximum(q2[:, None] + q2[None, :] - 2.0 * (q @ q.T), 0.0)
    best = None
    for ell in LENGTH_SCALES:
        K = np.exp(d2 * (-0.5 / ell**2))
        for lam in RIDGES:
            Kt = K[np.ix_(train, train)]
            Kt.flat[:: len(Kt) + 1] += lam
            mu = Y[train].mean(axis=0)
            try:
                alpha = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Kt), Y[train] - mu)
            except np.linalg.LinAlgError:
                continue
            pred = K[np.ix_(test, train)] @ alpha + mu
            score = float((((pred - Y[test]) / spread) ** 2).mean())
            if best is None or score < best[0]:
                best = (score, ell, lam, pred)
    if best is None:
        raise np.linalg.LinAlgError(f"dynamics group {name}: no kernel fit is positive definite")
    _, ell, lam, pred = best
    K = np.exp(d2 * (-0.5 / ell**2))
    K.flat[:: N + 1] += lam
    mu = Y.mean(axis=0)
    alpha = scipy.linalg.cho_solve(scipy.linalg.cho_factor(K), Y - mu)
    floor = INERTIA_FLOOR_SHARE * np.einsum("nii->ni", inertia[:, :, :n]).min(axis=0)
    g = _Group(name, np.asarray(dofs, dtype=np.int64), np.asarray(cols, dtype=np.int64), np.ascontiguousarray(q),
               alpha, mu, float(ell), floor)
    # The chosen fit's held-out errors, in the units a reader checks: N·m of static torque, share of inertia.
    d_true = np.einsum("nii->ni", inertia[test][:, :, :n])
    c = len(cols)
    d_hat = np.einsum("nii->ni", pred[:, c:c + n * c].reshape(-1, n, c)[:, :, :n])
    stats = {"postures": int(N), "heldout": int(test.sum()), "length_scale_rad": float(ell), "ridge": float(lam),
             "static_rms_error_nm": np.sqrt(((pred[:, :n] - static[test][:, :n]) ** 2).mean(axis=0)).tolist(),
             "static_rms_nm": np.sqrt((static[:, :n] ** 2).mean(axis=0)).tolist(),
             "inertia_rel_error_median": np.median(np.abs(d_hat - d_true) / d_true, axis=0).tolist()}
    return g, stats


class LearnedDynamics:
    """Static torque and inertia of a posture, regressed from babbled probes (see the module doc).

    Attributes:
        n_dofs: the character's DoF count.
        dofs: ``(k,)`` every DoF it covers (the arms, the trunk, the fingers).
        meta: JSON-ready provenance (the cache key, the character, the babbling's stats).
        static_torque_on: False for the ``pid`` variant's view (:meth:`without_static`): no feed-forward.
    """

    def __init__(self, n_dofs: int, groups: Sequence[_Group], fingers: tuple[np.ndarray, np.ndarray, np.ndarray],
                 meta: dict[str, Any] | None = None, static_torque_on: bool = True):
        self.n_dofs = int(n_dofs)
        self.groups = list(groups)
        self.finger_dofs, self.finger_line, self.finger_inertia = fingers
        self.meta = dict(meta or {})
        self.static_torque_on = static_torque_on
        self.dofs = np.concatenate([g.dofs for g in self.groups] + [self.finger_dofs]).astype(np.int64)
        #: ``(k,)`` the DoFs of the learned inertia matrix (:meth:`query`): every group's, in group order
        self.block_dofs = np.concatenate([g.dofs for g in self.groups]).astype(np.int64) if self.groups else np.zeros(0, np.int64)
        self._eig_floor = float(min(g.floor.min() for g in self.groups)) if self.groups else 0.0
        where = {int(d): i for i, d in enumerate(self.block_dofs)}
        self._at = {g.name: (np.array([where[int(d)] for d in g.dofs], dtype=np.int64),
                             np.array([where[int(d)] for d in g.cols], dtype=np.int64)) for g in self.groups}

    def without_static(self) -> LearnedDynamics:
        """The same inertias with no feed-forward: the ``pid`` variant (gains from the identified inertias only)."""
        other = object.__new__(LearnedDynamics)
        other.__dict__.update(self.__dict__)
        other.static_torque_on = False
        return other

    # -- queries -----------------------------------------------------------------------------------
    def query(self, Q: np.ndarray, qdd: np.ndarray | None = None, *, chunk: int = 2048
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The feed-forward torque and the inertia at postures ``Q`` ``(M, n_dofs)`` rad.

        Args:
            qdd: ``(M, n_dofs)`` rad/s^2 desired accelerations, or None (the static torque alone).
            chunk: rows per batched kernel evaluation (memory only).

        Returns:
            ``(tau, m, inertia)``: ``tau`` ``(M, n_dofs)`` N·m the static torque plus the learned inertia times
            ``qdd`` (zero outside :attr:`dofs`, and everywhere for :meth:`without_static`); ``m`` ``(M, n_dofs)``
            kg·m^2 the inertia diagonal (zero outside :attr:`dofs`); ``inertia`` ``(M, k, k)`` kg·m^2 the learned
            joint-space inertia over :attr:`block_dofs` (the arms' rows, their coupling with the trunk, the
            trunk's rows; zero between the two arms, which hang from the trunk on separate branches).
        """
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        M = Q.shape[0]
        tau = np.zeros((M, self.n_dofs))
        diag = np.zeros((M, self.n_dofs))
        full = np.zeros((M, len(self.block_dofs), len(self.block_dofs)))
        on = self.static_torque_on
        for a in range(0, M, chunk):
            sl = slice(a, min(M, a + chunk))
            for g in self.groups:
                s, rows, shared = g.predict(np.ascontiguousarray(Q[sl][:, g.dofs]), static=on)
                r, c = self._at[g.name]
                n = len(g.dofs)
                full[sl, r[:, None], c[None, :]] += rows
                if len(c) > n:
                    # The coupled group's rows: the transpose of this one's coupling (the inertia is symmetric),
                    # and what this group's posture adds to or takes from the average it was babbled with.
                    cc = c[n:]
                    full[sl, cc[:, None], r[None, :]] = rows[:, :, n:].transpose(0, 2, 1)
                    s_mean, m_mean = g.shares()
                    full[sl, cc[:, None], cc[None, :]] += shared - m_mean
                    if on:
                        tau[sl, g.cols[n:]] += s[:, n:] - s_mean
                if on:
                    tau[sl, g.dofs] += s[:, :n]
        if len(self.block_dofs):
            # A regression of a positive definite matrix need not be one between its samples: its eigenvalues are
            # kept at least the smallest joint's floor, so that the feedback through it never pushes the wrong way.
            lam, vec = np.linalg.eigh(0.5 * (full + full.transpose(0, 2, 1)))
            low = lam < self._eig_floor
            if low.any():
                full = np.einsum("mij,mj,mkj->mik", vec, np.maximum(lam, self._eig_floor), vec)
            for g in self.groups:
                r = self._at[g.name][0]
                diag[:, g.dofs] = np.maximum(np.einsum("mii->mi", full[:, r[:, None], r[None, :]]), g.floor)
        if on and qdd is not None:
            tau[:, self.block_dofs] += np.einsum("mij,mj->mi", full, qdd[:, self.block_dofs])
        if self.finger_dofs.size:
            f = self.finger_dofs
            diag[:, f] = self.finger_inertia
            if on:
                tau[:, f] = self.finger_line[:, 0] + self.finger_line[:, 1] * Q[:, f]
                if qdd is not None:
                    tau[:, f] += self.finger_inertia * qdd[:, f]
        return tau, diag, full

    def static_torque(self, q: np.ndarray) -> np.ndarray:
        """``(n_dofs,)`` N·m that hold posture ``q`` ``(n_dofs,)`` rad (the sensory loop's gravity compensation
        each tick): the static torque alone, zero outside :attr:`dofs` and everywhere for :meth:`without_static`."""
        tau = np.zeros(self.n_dofs)
        if not self.static_torque_on:
            return tau
        for g in self.groups:
            st = g.predict(q[g.dofs][None, :], inertia=False)[0][0]
            n = len(g.dofs)
            tau[g.dofs] += st[:n]
            if len(g.cols) > n:
                tau[g.cols[n:]] += st[n:] - g.shares()[0]
        f = self.finger_dofs
        if f.size:
            tau[f] = self.finger_line[:, 0] + self.finger_line[:, 1] * q[f]
        return tau

    def inertia_diagonal(self, q: np.ndarray) -> np.ndarray:
        """``(n_dofs,)`` kg·m^2, each joint's identified inertia at posture ``q`` ``(n_dofs,)`` rad (the PID's gain
        design), zero outside :attr:`dofs`."""
        m = np.zeros(self.n_dofs)
        for g in self.groups:
            _, rows, shared = g.predict(q[g.dofs][None, :], static=False)
            n = len(g.dofs)
            m[g.dofs] += np.diagonal(rows[0][:, :n])
            if len(g.cols) > n:
                m[g.cols[n:]] += np.diagonal(shared[0] - g.shares()[1])
        for g in self.groups:
            m[g.dofs] = np.maximum(m[g.dofs], g.floor)
        m[self.finger_dofs] = self.finger_inertia
        return m

    # -- size ----------------------------------------------------------------------------------------
    def nbytes(self) -> int:
        """Bytes of the regressions' arrays in memory."""
        return int(sum(g.X.nbytes + g.alpha.nbytes + g.mu.nbytes + g.floor.nbytes for g in self.groups)
                   + self.finger_line.nbytes + self.finger_inertia.nbytes)

    @property
    def n_postures(self) -> int:
        return int(sum(len(g.X) for g in self.groups))

    # -- persistence -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write ``path`` (``.npz``, no pickle) atomically, with a JSON header (schema, groups, :attr:`meta`)."""
        header = {"schema": DYNAMICS_SCHEMA, "schema_version": DYNAMICS_SCHEMA_VERSION, "n_dofs": self.n_dofs,
                  "groups": [{"name": g.name, "dofs": [int(i) for i in g.dofs], "cols": [int(i) for i in g.cols],
                              "postures": len(g.X), "ell": g.ell}
                             for g in self.groups],
                  "finger_dofs": [int(i) for i in self.finger_dofs], "caller": self.meta}
        arrays: dict[str, np.ndarray] = {"meta": np.frombuffer(json.dumps(header, allow_nan=False).encode(), np.uint8)}
        for g in self.groups:
            for k in ("X", "alpha", "mu", "floor"):
                arrays[f"{g.name}_{k}"] = getattr(g, k)
        arrays["finger_line"], arrays["finger_inertia"] = self.finger_line, self.finger_inertia
        return save_npz_atomic(path, arrays)

    @classmethod
    def load(cls, path: str | Path, expect: dict[str, Any] | None = None) -> LearnedDynamics:
        """Read a model written by :meth:`save` (SchemaError if it is not one, of another schema version, or
        its caller metadata differs from ``expect``)."""
        arrays = load_npz_safe(path)
        header = read_meta(arrays, path, DYNAMICS_SCHEMA, DYNAMICS_SCHEMA_VERSION)
        caller = read_caller(header, path, "learned dynamics model", expect)
        try:
            n_dofs = int(header["n_dofs"])
            groups = []
            for gh in header["groups"]:
                name, dofs = str(gh["name"]), np.asarray(gh["dofs"], dtype=np.int64)
                cols = np.asarray(gh["cols"], dtype=np.int64)
                X, alpha, mu, floor = (np.asarray(arrays[f"{name}_{k}"], dtype=np.float64)
                                       for k in ("X", "alpha", "mu", "floor"))
                n, c, N, ell = len(dofs), len(cols), int(gh["postures"]), float(gh["ell"])
                if not np.array_equal(cols[:n], dofs):
                    raise ValueError(f"group {name}: its inertia's columns do not start with its own DoFs")
                width = c + n * c + (c - n) ** 2
                if X.shape != (N, n) or alpha.shape != (N, width) or mu.shape != (width,) or floor.shape != (n,):
                    raise ValueError(f"group {name}: arrays {X.shape}, {alpha.shape}, {mu.shape} for {N} postures of {n} DoFs")
                if N < 1 or not (ell > 0 and all(np.isfinite(v).all() for v in (X, alpha, mu)) and (floor > 0).all()):
                    raise ValueError(f"group {name}: non-finite or non-positive values")
                if cols.size and (cols.min() < 0 or cols.max() >= n_dofs):
                    raise ValueError(f"group {name}: DoF indices outside the {n_dofs} DoFs")
                groups.append(_Group(name, dofs, cols, np.ascontiguousarray(X), alpha, mu, ell, floor))
            fd = np.asarray(header["finger_dofs"], dtype=np.int64)
            line = np.asarray(arrays["finger_line"], dtype=np.float64)
            fi = np.asarray(arrays["finger_inertia"], dtype=np.float64)
            if line.shape != (len(fd), 2) or fi.shape != (len(fd),) or not (np.isfinite(line).all() and (fi > 0).all()):
                raise ValueError("the finger arrays do not match the finger DoFs")
        except (KeyError, TypeError, ValueError) as exc:
            raise SchemaError(path, f"not a valid learned dynamics model ({exc})") from None
        return cls(n_dofs, groups, (fd, line, fi), caller)


# ---------------------------------------------------------------------------------------------
# Babbling
# ---------------------------------------------------------------------------------------------


def babbling_settings() -> dict[str, Any]:
    """The numbers that shape a learned model (part of its cache key)."""
    return {"arm_postures": ARM_POSTURES, "body_postures": BODY_POSTURES, "body_spread": BODY_SPREAD,
            "limit_margin": LIMIT_MARGIN, "probe_torque": PROBE_TORQUE, "seed": BABBLE_SEED,
            "length_scales": list(LENGTH_SCALES), "ridges": list(RIDGES), "holdout": HOLDOUT,
            "inertia_floor_share": INERTIA_FLOOR_SHARE}


def probe(character: Character, q: np.ndarray, dofs: np.ndarray, delta: float = PROBE_TORQUE) -> tuple[np.ndarray, np.ndarray]:
    """Hold ``character`` at rest in posture ``q`` ``(n_dofs,)`` and probe the DoFs ``dofs`` ``(k,)``.

    ``k + 1`` physics steps from rest: no torque, then ``delta`` N·m on each DoF alone; only the velocities
    after each step are read. Returns ``(inertia (k, k) kg·m^2, static (k,) N·m)``: the inverse of the measured
    velocity responses per N·m·s, and the torque that cancels the zero-torque step's accelerations (that holds
    the posture). The character's state is left at ``q`` at rest.
    """
    fast, ch = character.fast, character
    n, dt = ch.n_dofs, ch.dt
    zero = np.zeros(n)
    acc = np.empty((len(dofs) + 1, len(dofs)))
    tau = np.zeros(n)
    for i in range(len(dofs) + 1):
        ch.skeleton.setPositions(q)
        ch.skeleton.setVelocities(zero)
        tau[:] = 0.0
        if i:
            tau[dofs[i - 1]] = delta
        fast.set_forces(tau)
        fast.step()
        acc[i] = fast.velocities()[dofs] / dt
    inv = (acc[1:] - acc[0]).T / delta
    inertia = np.linalg.inv(0.5 * (inv + inv.T))
    ch.skeleton.setPositions(q)
    ch.skeleton.setVelocities(zero)
    fast.set_forces(zero)
    return inertia, -inertia @ acc[0]


def babble(character: Character, *, arm_postures: int | None = None, body_postures: int | None = None,
           seed: int | None = None, progress=None) -> tuple[LearnedDynamics, dict[str, Any]]:
    """Learn the character's dynamics from probes at babbled postures (see the module doc).

    Postures are drawn uniform within each arm's and finger's limits (less :data:`LIMIT_MARGIN`), the trunk
    upright for the first ``arm_postures`` and drawn near neutral (:data:`BODY_SPREAD`) for the next
    ``body_postures``; a posture in which two of the character's bodies touch is redrawn (contact forces would
    enter its probes). A reset clone is babbled; ``progress(done, total)`` is called every 100 postures.
    The counts and seed default to the module's :data:`ARM_POSTURES`, :data:`BODY_POSTURES`, :data:`BABBLE_SEED`
    as they are at the call (what :func:`babbling_settings` reports into the cache key).

    Returns ``(model, stats)``: stats ``postures``, ``rejected`` (in contact), ``probes`` (physics steps),
    ``seconds`` (process CPU time), ``cpu_seconds_per_posture``.
    """
    arm_postures = ARM_POSTURES if arm_postures is None else arm_postures
    body_postures = BODY_POSTURES if body_postures is None else body_postures
    seed = BABBLE_SEED if seed is None else seed
    ch = character.clone()
    ch.reset()
    D = np.setdiff1d(np.arange(ch.n_dofs), ch.root_dofs)  # a free root floats: its DoFs are left unprobed
    pos = {int(d): i for i, d in enumerate(D)}
    lo, hi = np.full(ch.n_dofs, np.nan), np.full(ch.n_dofs, np.nan)
    for s in ch.sides:
        arm = ch.arms[s]
        lo[arm.dofs], hi[arm.dofs] = arm.lower, arm.upper
    for i in ch.finger_dofs:
        dof = ch.skeleton.getDof(int(i))
        lo[i], hi[i] = dof.getPositionLowerLimit(), dof.getPositionUpperLimit()
    moving = np.isfinite(lo) & np.isfinite(hi)
    span = np.where(moving, hi - lo, 0.0)
    lo_m, hi_m = np.where(moving, lo + LIMIT_MARGIN * span, 0.0), np.where(moving, hi - LIMIT_MARGIN * span, 0.0)
    bd = ch.body_dofs
    b_lo = np.array([ch.skeleton.getDof(int(i)).getPositionLowerLimit() for i in bd])
    b_hi = np.array([ch.skeleton.getDof(int(i)).getPositionUpperLimit() for i in bd])
    b_lo, b_hi = np.where(np.isfinite(b_lo), b_lo, -math.pi), np.where(np.isfinite(b_hi), b_hi, math.pi)
    b_mid = ch.neutral[bd]
    rng = np.random.default_rng(seed)
    total = arm_postures + (body_postures if bd.size else 0)
    rows: dict[str, list] = {"q": [], "M": [], "g": [], "body": []}
    rejected = 0
    c0 = time.process_time()
    while len(rows["q"]) < total:
        with_body = len(rows["q"]) >= arm_postures
        q = ch.neutral.copy()
        q[moving] = rng.uniform(lo_m[moving], hi_m[moving])
        if with_body:
            u = rng.uniform(-BODY_SPREAD, BODY_SPREAD, bd.size)
            q[bd] = np.clip(b_mid + u * np.where(u > 0, b_hi - b_mid, b_mid - b_lo), b_lo, b_hi)
        if ch.spec.self_collision:
            ch.skeleton.setPositions(q)
            if ch.deepest_contact()[0] > 0.0:
                rejected += 1
                continue
        M, g = probe(ch, q, D)
        rows["q"].append(q)
        rows["M"].append(M)
        rows["g"].append(g)
        rows["body"].append(with_body)
        if progress is not None and len(rows["q"]) % 100 == 0:
            progress(len(rows["q"]), total)
    babble_seconds = time.process_time() - c0
    Q, Ms, G, body = np.array(rows["q"]), np.array(rows["M"]), np.array(rows["g"]), np.array(rows["body"], dtype=bool)
    groups, fits = [], {}
    split = np.random.default_rng(seed + 1)

    def group(name: str, dofs: np.ndarray, cols: np.ndarray, sel: np.ndarray) -> None:
        at = np.array([pos[int(d)] for d in dofs], dtype=np.int64)
        ac = np.array([pos[int(d)] for d in cols], dtype=np.int64)
        ae = ac[len(at):]
        g, fits[name] = _fit(name, dofs, cols, Q[sel][:, dofs], G[sel][:, ac], Ms[sel][:, at[:, None], ac[None, :]],
                             Ms[sel][:, ae[:, None], ae[None, :]], split)
        groups.append(g)

    for s in ch.sides:
        # An arm's rows of the inertia reach into the trunk's columns: the waist carries it.
        group(s, ch.arms[s].dofs, np.concatenate([ch.arms[s].dofs, bd]), ~body)
    if bd.size:
        group("body", bd, bd, body)
    fd = ch.finger_dofs
    line = np.zeros((fd.size, 2))
    f_inertia = np.zeros(fd.size)
    for j, d in enumerate(fd):
        # A finger's static torque is its spring's (and a little gravity): a line in its own angle.
        A = np.stack([np.ones(len(Q)), Q[:, d]], axis=1)
        line[j] = np.linalg.lstsq(A, G[:, pos[int(d)]], rcond=None)[0]
        f_inertia[j] = float(np.median(Ms[:, pos[int(d)], pos[int(d)]]))
    model = LearnedDynamics(ch.n_dofs, groups, (np.asarray(fd, dtype=np.int64), line, f_inertia))
    seconds = time.process_time() - c0
    stats = {"postures": int(len(Q)), "rejected": rejected, "probes": int(len(Q) * (len(D) + 1)),
             "probed_dofs": int(len(D)), "babble_seconds": babble_seconds, "fit_seconds": seconds - babble_seconds,
             "seconds": seconds, "groups": fits}
    return model, stats


def for_variant(model: LearnedDynamics | None, dynamics: str) -> LearnedDynamics | None:
    """What a controller is given for ``track.dynamics``: None for ``model`` (DART's), the learned model for
    ``learned``, its inertias alone for ``pid``; ValueError where a learned variant has no model."""
    if dynamics == "model":
        return None
    if model is None:
        raise ValueError(f"track.dynamics = {dynamics} needs the learned dynamics (pipeline.learn.load_or_learn_dynamics)")
    return model if dynamics == "learned" else model.without_static()


FEEDFORWARD_EVERY = 5
"""Physics steps between the planned loop's feed-forward evaluations along its path (linear in between): the
path is a cubic spline through 50 Hz samples, so its accelerations are linear over each 20 ms anyway."""


def path_feedforward(model: LearnedDynamics, Q: np.ndarray, QDD: np.ndarray):
    """The feed-forward and inertias along a desired path ``Q``, ``QDD`` ``(T, n_dofs)`` (rad, rad/s^2):
    :meth:`LearnedDynamics.query` at every :data:`FEEDFORWARD_EVERY`-th row and the last.

    Returns ``(tau, m, inertia, at, w)``: ``tau``, ``m`` ``(T, n_dofs)`` linear in between; ``inertia`` ``(A, k, k)``
    at the ``A`` rows queried only (``at``, ``(T,)`` int: the query at or before each row; ``w`` ``(T,)`` the next
    one's share at that row, for the caller to interpolate the matrix where it needs it)."""
    T = len(Q)
    rows = np.unique(np.append(np.arange(0, T, FEEDFORWARD_EVERY), T - 1))
    # A held posture (after a reach's path, between a capture's segments) is queried once.
    same = np.zeros(len(rows), dtype=bool)
    same[1:] = (Q[rows[1:]] == Q[rows[:-1]]).all(axis=1) & (QDD[rows[1:]] == QDD[rows[:-1]]).all(axis=1)
    new = np.flatnonzero(~same)
    first = np.maximum.accumulate(np.where(same, 0, np.arange(len(rows))))
    tau_u, m_u, inertia_u = model.query(Q[rows[new]], QDD[rows[new]])
    back = np.searchsorted(new, first)
    tau_s, m_s, inertia = tau_u[back], m_u[back], inertia_u[back]
    if len(rows) == 1:
        return np.repeat(tau_s, T, axis=0), np.repeat(m_s, T, axis=0), inertia, np.zeros(T, np.int64), np.zeros(T)
    j = np.clip(np.searchsorted(rows, np.arange(T), side="right") - 1, 0, len(rows) - 2)
    w = (np.arange(T) - rows[j]) / (rows[j + 1] - rows[j])
    # The last row is a query of its own: point at it with no share of a next one.
    j[-1], w[-1] = len(rows) - 1, 0.0
    ww = w[:, None]
    tau = tau_s[np.minimum(j, len(rows) - 1)] * (1.0 - ww)
    tau[:-1] += tau_s[j[:-1] + 1] * ww[:-1]
    m = m_s[j] * (1.0 - ww)
    m[:-1] += m_s[j[:-1] + 1] * ww[:-1]
    return tau, m, inertia, j, w
