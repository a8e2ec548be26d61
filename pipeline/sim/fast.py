"""The loops at the physics rate: DART's own calls bound once (:class:`FastHandle`, ``Character.fast``), the
state check they make at every step (:func:`check_state`).

Arrays are in DART's DoF order, world frame: ``(n_dofs,)`` rad (m for a free root's translation), rad/s, N·m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.errors import SimulationDiverged

__all__ = ["FastHandle", "check_state"]


class FastHandle:
    """DART's own calls, bound once, for the loops at the physics rate: the facade without its checks.

    Why it exists: the 1 kHz budget. A physics step of the built-in character (54 DoF) takes about
    70 us, and the controllers wrap 5-10 DART calls around every one of them, for every millisecond of
    a capture. A validated facade call adds up to about a microsecond to DART's own 1-2 us (an
    ``np.asarray`` and a shape check per array, the side's lookup with its error that names the sides,
    dartpy's method lookup on the skeleton), so the controllers
    (:class:`~pipeline.sim.control.Controller`, :class:`~pipeline.sim.plan.PathFollower`), the
    planner, the recording loop of ``pipeline/track.py`` and ``dsmc bench step`` call these instead.

    What it does not check (the caller guarantees it): the length and dtype of what it is given
    (DART raises on a wrong length; other dtypes are converted by dartpy), finiteness, joint or
    torque limits (DART enforces the joint limits inside ``step``, as for ``Character.step``),
    and the side's name (a plain KeyError). What it returns is dartpy's fresh, writable float64 array;
    nothing is copied or made read-only. Units and frames as the facade's namesakes.

    Attributes (callables, DART's DoF order, world frame):
        positions: ``() -> (n_dofs,)`` generalized coordinates, rad (m for a free root's translation).
        velocities: ``() -> (n_dofs,)`` generalized velocities, rad/s (m/s).
        set_forces: ``(tau (n_dofs,) N·m) -> None``, the generalized forces of the next step.
        step: ``() -> None``, one physics step of ``dt``.
        mass_matrix: ``() -> (n_dofs, n_dofs)`` M(q), kg·m^2 (kg for translations).
        coriolis_gravity: ``() -> (n_dofs,)`` c(q, qd) + g(q), N·m, DART's sign (tau = M qdd + c + g).
        gravity_forces: ``() -> (n_dofs,)`` g(q), N·m, the same sign.
    """

    __slots__ = ("positions", "velocities", "set_forces", "step", "mass_matrix", "coriolis_gravity",
                 "gravity_forces", "_set_positions", "_set_accelerations", "_inverse_dynamics", "_forces", "_arm_dofs", "_end_frames", "_torso", "_torso_R", "_torso_t")

    def __init__(self, skeleton: Any, world: Any, arm_dofs: dict[str, list[int]], end_frames: dict[str, Any],
                 torso: Any = None, torso_neutral: np.ndarray | None = None):
        self.positions = skeleton.getPositions
        self.velocities = skeleton.getVelocities
        self.set_forces = skeleton.setForces
        self.step = world.step
        self.mass_matrix = skeleton.getMassMatrix
        self.coriolis_gravity = skeleton.getCoriolisAndGravityForces
        self.gravity_forces = skeleton.getGravityForces
        self._set_positions = skeleton.setPositions
        self._set_accelerations = skeleton.setAccelerations
        self._inverse_dynamics = skeleton.computeInverseDynamics
        self._forces = skeleton.getForces
        self._arm_dofs = arm_dofs
        self._end_frames = end_frames
        # A torso that can move (a waist, a free root): end points are read in the torso-fixed frame, as
        # the torso's neutral pose applied to the end point in the torso's frame (one DART call).
        self._torso = torso
        Tn = np.eye(4) if torso_neutral is None else np.asarray(torso_neutral, dtype=np.float64)
        self._torso_R = None if np.array_equal(Tn[:3, :3], np.eye(3)) else Tn[:3, :3].copy()
        self._torso_t = Tn[:3, 3].copy()

    def inverse_dynamics(self, acc: np.ndarray) -> np.ndarray:
        """``(n_dofs,)`` N·m, ``M(q) acc + c(q, qd) + g(q)`` for accelerations ``acc`` ``(n_dofs,)`` rad/s^2 at the
        current state: DART's recursive Newton-Euler pass (springs, damping and external forces left out).

        Why not ``mass_matrix() @ acc + coriolis_gravity()``: after a step DART rebuilds the whole mass
        matrix (about 0.25 ms at 60 DoF, three times the step) and the Coriolis terms (27 us), where one
        recursive pass takes 10 us where the kinematics are current and about 20 us right after a step (it
        brings them up to date, and the next step is the cheaper for it). It sets the skeleton's
        accelerations and joint forces (the next ``set_forces`` and ``step`` replace both)."""
        self._set_accelerations(acc)
        self._inverse_dynamics(False, False, False)
        return self._forces()

    def set_arm_positions(self, side: str, q_arm: np.ndarray) -> None:
        """Set one arm's ``(n_arm,)`` coordinates, rad, in the arm's DoF order; the other DoFs keep theirs."""
        self._set_positions(self._arm_dofs[side], q_arm)

    def end_point(self, side: str) -> np.ndarray:
        """``(3,)`` position of the arm's end point in the torso-fixed frame, m (see :meth:`Character.torso_fixed`;
        the world frame where the torso cannot move). DART keeps the frame's transform current."""
        if self._torso is None:
            return self._end_frames[side].getWorldTransform().translation()
        p = self._end_frames[side].getTransform(self._torso).translation()
        if self._torso_R is not None:
            p = self._torso_R @ p
        p += self._torso_t
        return p


def check_state(q: np.ndarray, qd: np.ndarray, max_velocity: float, dof_names: Sequence[str] = ()) -> None:
    """Raise :class:`SimulationDiverged` on a non-finite state or a joint faster than ``max_velocity`` rad/s.

    Args:
        q, qd: ``(n_dofs,)`` float64 positions (rad) and velocities (rad/s), e.g. ``fast.positions()``.
        max_velocity: rad/s (m/s for a free root's translation).
        dof_names: the DoFs' names (``Character.dof_names``), to name the offending one in the message.

    The controllers call this at the physics rate, so the common case costs one sum and one dot
    product: they tell finiteness and bound the speed (max |qd| <= ||qd||); the culprit is looked
    for only when the bound is exceeded.
    """
    speed2 = float(qd @ qd)
    if math.isfinite(float(q.sum())) and speed2 <= max_velocity * max_velocity:
        return
    bad = np.flatnonzero(~(np.isfinite(q) & np.isfinite(qd)))
    if bad.size:
        raise SimulationDiverged(f"non-finite joint state{_dof(dof_names, int(bad[0]))}")
    k = int(np.argmax(np.abs(qd)))
    if abs(qd[k]) > max_velocity:
        raise SimulationDiverged(f"joint speed {abs(qd[k]):.0f} rad/s{_dof(dof_names, k)} exceeds {max_velocity:g} rad/s")


def _dof(names: Sequence[str], i: int) -> str:
    return f" at {names[i]}" if i < len(names) else ""
