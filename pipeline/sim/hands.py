"""The built-in hands' finger DoFs and their joint targets from the retargeted finger angles.

A captured finger angle (:class:`~pipeline.canonical.FingerChannels`, :func:`pipeline.anatomy.finger_angles`)
is the finger DoF's coordinate itself: the character's fingers are built so that their zero posture is
:mod:`pipeline.anatomy`'s straight finger and a positive angle the same motion on both hands
(``tests/test_fingers.py`` checks it on the character's own forward kinematics).

Arrays: finger angles ``(T, 5, 4)`` rad (fingers in :data:`~pipeline.canonical.FINGERS` order, each its
:data:`~pipeline.canonical.FINGER_JOINTS`); joint targets ``(S, k)`` rad (rad/s, rad/s^2) over the k
driven DoFs; times s on the capture's clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.canonical import FINGER_JOINTS, FINGERS, FingerChannels
from pipeline.signal_filters import zero_phase_lowpass
from pipeline.sim.trunk import BODY_FILTER_ORDER, sample_held


def finger_dofs(character, side: str) -> np.ndarray | None:
    """``(5, 4)`` int64 DoF indices of ``side``'s fingers (:data:`FINGER_JOINTS` order), None without fingers."""
    names = {n: i for i, n in enumerate(character.dof_names)}
    keys = [f"{side}_{f}_{j}" for f in FINGERS for j in FINGER_JOINTS[f]]
    if not all(k in names for k in keys):
        return None
    return np.array([names[k] for k in keys], dtype=np.int64).reshape(len(FINGERS), 4)


@dataclass(frozen=True, eq=False)
class FingerDrive:
    """The finger DoFs the tracking drives, their targets at every step and what the servo needs.

    Attributes:
        dofs: ``(k,)`` int64 DoF indices (each driven hand's 20, side by side).
        q, qd, qdd: ``(S, k)`` the targets, rad, rad/s, rad/s^2.
        tau_max: ``(k,)`` N·m (``hand.torque_limit``).
        stiffness, damping: ``(k,)`` the joint springs (N·m/rad) and dampers (N·m·s/rad) DART applies, and
            rest: ``(k,)`` rad their rest positions: the servo adds what they take away.
    """

    dofs: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau_max: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    rest: np.ndarray


def finger_drive(character, fingers: Mapping[str, FingerChannels], times: np.ndarray, cutoff_hz: float) -> FingerDrive | None:
    """The :class:`FingerDrive` of every hand of ``character`` that ``fingers`` has a channel for, at
    ``times`` ``(S,)`` s; None where none is driven.

    Each angle is low-passed (zero phase, ``cutoff_hz`` at the capture's rate) after its invalid frames
    are given the DoF's neutral angle, clipped to the DoF's limits, then sampled by a cubic spline (held at
    rest before the first and after the last frame)."""
    skel = character.skeleton
    hand = character.spec.hand
    dofs, parts = [], []
    for side, fc in fingers.items():
        idx = finger_dofs(character, side)
        if idx is None or not fc.valid.any() or len(fc.time) < 1:
            continue
        flat = idx.reshape(-1)
        lower = np.array([skel.getDof(int(i)).getPositionLowerLimit() for i in flat])
        upper = np.array([skel.getDof(int(i)).getPositionUpperLimit() for i in flat])
        rest = np.array([skel.getDof(int(i)).getRestPosition() for i in flat])
        q = np.where(fc.valid, fc.angles, rest.reshape(len(FINGERS), 4)).reshape(len(fc.time), -1)
        q = np.clip(q, lower, upper)
        tb = np.asarray(fc.time, dtype=np.float64)
        if len(tb) > 1:
            q, smoothed = zero_phase_lowpass(q, 1.0 / float(np.median(np.diff(tb))), cutoff_hz, BODY_FILTER_ORDER)
            if smoothed:
                q = np.clip(q, lower, upper)
        dofs.append(flat)
        parts.append((sample_held(tb, q, np.asarray(times, dtype=np.float64)), rest))
    if not dofs:
        return None
    k = sum(len(d) for d in dofs)
    return FingerDrive(
        np.concatenate(dofs), *(np.concatenate([p[0][j] for p in parts], axis=1) for j in range(3)),
        np.full(k, hand.torque_limit), np.full(k, hand.stiffness), np.full(k, hand.damping),
        np.concatenate([p[1] for p in parts]))
