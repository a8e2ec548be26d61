"""Per-joint PID inverse dynamics, the outer reaching loop (dsmc.md section 2) and its Jacobian direction.

The tasks this loop is set (a reach, a via-point schedule) and their scoring live in pipeline/sim/tasks.py.

The loop is shared by every controller: each kinematic tick (``kin_every`` physics steps) senses the
end point, asks a *direction provider* for a unit joint-space direction towards the target, turns
the task-space step law into a joint step, and integrates a joint reference on a leash; between ticks
the reference is interpolated and a per-joint PID (plus optional gravity compensation) turns it into
torques at the physics rate. The analytic baseline's provider is :class:`JacobianDirection`; the DSMC
swaps in its learned map.

Arrays: joint vectors are ``(n,)`` float64 in radians (rad/s, N·m) over the DoFs they name; points
are ``(3,)`` metres in the world frame (Z up).
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import DSMCConfig, JacobianConfig, PIDConfig, ReachConfig, TrackingConfig
from pipeline.sim.character import Arm, Character
from pipeline.sim.dynamics import LearnedDynamics
from pipeline.sim.fast import check_state
from pipeline.sim.kinematics import arm_sensors


def triple_pole_gains(inertia: np.ndarray | float, bandwidth_hz: float) -> tuple[np.ndarray | float, ...]:
    """The gain law of both controllers: a triple real pole at ``-omega``, ``omega = 2 pi bandwidth_hz``.

    ``m s^3 + Kd s^2 + Kp s + Ki = m (s + omega)^3`` gives ``Kp = 3 m omega^2``, ``Kd = 3 m omega``,
    ``Ki = m omega^3``. ``inertia`` ``m``: ``(n,)`` kg·m² per joint (the PID's torques), or 1.0 for
    the gains per unit inertia (the computed-torque law's accelerations). Returns ``(kp, kd, ki)``.
    """
    m = inertia
    w = 2.0 * math.pi * bandwidth_hz
    return 3.0 * m * w**2, 3.0 * m * w, m * w**3


@dataclass(frozen=True)
class PIDGains:
    """Per-joint gains: ``kp`` N·m/rad, ``kd`` N·m·s/rad, ``ki`` N·m/(rad·s), ``tau_max`` N·m, each ``(n,)``."""

    kp: np.ndarray
    kd: np.ndarray
    ki: np.ndarray
    tau_max: np.ndarray

    @classmethod
    def from_inertia(
        cls, inertia: np.ndarray, bandwidth_hz: float, tau_max: np.ndarray, floor: float = 0.002
    ) -> PIDGains:
        """Triple real pole at ``-omega``: ``m s^3 + Kd s^2 + Kp s + Ki = m (s + omega)^3`` (:func:`triple_pole_gains`).

        Args:
            inertia: ``(n,)`` kg·m², each joint's effective inertia (the mass matrix's diagonal).
            bandwidth_hz: ``omega / 2 pi``.
            tau_max: ``(n,)`` N·m torque limits.
            floor: smallest inertia used, so light distal joints keep usable gains.
        """
        m = np.maximum(np.asarray(inertia, dtype=np.float64), floor)
        kp, kd, ki = triple_pole_gains(m, bandwidth_hz)
        return cls(kp=kp, kd=kd, ki=ki, tau_max=np.asarray(tau_max, dtype=np.float64))


IMPLICIT_ABOVE = 2.0
"""``dt * lambda_max(M^-1 Kd)`` above which :class:`Controller` leaves the PID's derivative to DART's implicit joint
damping. An explicit derivative changes a mode's velocity over one step by ``-dt lambda`` of itself, so past 2 the
mode grows with alternating sign: the per-joint gains of a near-singular mass-matrix block (the H1-2's shoulder
gimbal posture, pitch and yaw axes in line: ``dt lambda`` about 10) chatter at the physics rate with the joints
at their velocity limits. Below it the explicit law runs as it always has (the built-in characters' central
reaches stay under 1.1); on the H1-2's reach benchmark (100 targets) bounds of 1, 2 and 4 leave the DSMC 12, 8 and
11 failures (always implicit: 11), the chatter returning at 4."""


_MODEL_DAMPING: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Each driven character's own joint damping, ``(n_dofs,)`` N·m·s/rad, as it was before a :class:`Controller` first
added its derivative to it: a later controller on the same character (the reach benchmark runs the DSMC's, then the
baseline's) must not take the damping an earlier one left as the model's."""


def _model_damping(character: Character) -> np.ndarray:
    """``(n_dofs,)`` N·m·s/rad, ``character``'s joint damping as its model gave it (see :data:`_MODEL_DAMPING`)."""
    d = _MODEL_DAMPING.get(character)
    if d is None:
        skel = character.skeleton
        d = np.array([skel.getDof(i).getDampingCoefficient() for i in range(character.n_dofs)])
        _MODEL_DAMPING[character] = d
    return d


def _find_clip():
    # numpy's clip ufunc, without np.clip's Python wrapper (1.5 us against 0.4 us on 54 values at 1 kHz).
    for mod in ("_core", "core"):
        umath = getattr(getattr(np, mod, None), "umath", None)
        if umath is not None and isinstance(getattr(umath, "clip", None), np.ufunc):
            return umath.clip
    return lambda a, lo, hi, out: np.maximum(np.minimum(a, hi, out=out), lo, out=out)


clip = _find_clip()
"""``clip(a, lo, hi[, out])``: numpy's clip ufunc, for the loops at the physics and planning rates."""


def _inv3(a: np.ndarray) -> np.ndarray:
    """Inverse of a ``(3, 3)`` matrix by cofactors: for 3x3, LAPACK's call overhead dwarfs the work."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a.tolist()
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if abs(det) < 1e-300:
        raise np.linalg.LinAlgError("singular matrix")
    return np.array(
        [
            [c00, a02 * a21 - a01 * a22, a01 * a12 - a02 * a11],
            [c01, a00 * a22 - a02 * a20, a02 * a10 - a00 * a12],
            [c02, a01 * a20 - a00 * a21, a00 * a11 - a01 * a10],
        ]
    ) / det


class PID:
    """Per-joint PID with anti-windup and torque limits (dsmc.md section 2.3).

    ``tau = Kp e + Kd (qd_d - qd) + Ki I``, with ``I`` the integral of the *error* (clamped to
    ``tau_max / (2 Ki)``). Angular errors are wrapped to (-pi, pi]; BallJoint DoF triples take their
    error through the log map of the relative rotation, in the child frame where DART's BallJoint
    velocities live.
    """

    def __init__(
        self,
        gains: PIDGains,
        dt: float,
        ball_groups: Sequence[Sequence[int]] = (),
        wrap: np.ndarray | None = None,
    ):
        """``wrap``: ``(n,)`` bool, joints whose coordinate may cross +-pi (continuous joints); a bounded
        joint's error is the plain difference, since it cannot take the short way through its limit."""
        self.gains = gains
        self.wrap = None if wrap is None or not np.any(wrap) else np.asarray(wrap, dtype=bool)
        self.dt = float(dt)
        self.ball_groups = [np.asarray(g, dtype=np.int64) for g in ball_groups]
        self._ball = np.array(self.ball_groups, dtype=np.int64).reshape(-1, 3)  # (G, 3): one row per ball joint
        n = len(gains.kp)
        self._ki_dt = gains.ki * self.dt
        self._half_tau = gains.tau_max / 2.0
        self._neg_half_tau = -self._half_tau
        self._neg_tau = -gains.tau_max
        self._ki_i = np.zeros(n)
        self._e, self._tmp, self._tau = np.zeros(n), np.zeros(n), np.zeros(n)
        self._ff = np.zeros(n)
        self._s = np.zeros(n)

    @property
    def integral(self) -> np.ndarray:
        """``(n,)`` rad·s, the integral of the error (0 where Ki is 0)."""
        return np.divide(self._ki_i, self.gains.ki, out=np.zeros_like(self._ki_i), where=self.gains.ki > 0)

    def reset(self) -> None:
        self._ki_i[:] = 0.0
        self._s[:] = self._ff

    def error(self, q_d: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``(n,)`` rad: ``q_d - q``, wrapped for continuous joints, with the log map for ball joints."""
        e = q_d - q
        if self.wrap is not None:
            e = np.where(self.wrap, np.arctan2(np.sin(e), np.cos(e)), e)
        if self.ball_groups:
            # All ball joints in one batch (scipy's per-call cost, not the arithmetic, dominates at 1 kHz):
            # log(R(q)^T R(q_d)), with R(q)^T = R(-q).
            b = self._ball
            e[b] = (Rotation.from_rotvec(-q[b]) * Rotation.from_rotvec(q_d[b])).as_rotvec()
        return e

    def torque(self, q_d: np.ndarray, qd_d: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``(n,)`` N·m for desired ``q_d`` (rad), ``qd_d`` (rad/s) and measured ``q``, ``qd``; advances ``I``."""
        return self.torque_with(q_d, qd_d, q, qd, None)

    def torque_with(
        self,
        q_d: np.ndarray,
        qd_d: np.ndarray,
        q: np.ndarray,
        qd: np.ndarray,
        bias: np.ndarray | None,
        clamp_integral: bool = True,
    ) -> np.ndarray:
        """:meth:`torque` plus a feed-forward ``bias`` (``(n,)`` N·m, e.g. gravity) before the limits.

        This runs at 1 kHz, so it works in preallocated buffers; the integral is kept as ``Ki I``
        (N·m), whose anti-windup bound is ``tau_max / 2``. A caller that clamps the integral itself
        (every kinematic tick: :meth:`clamp_integral`) may skip the per-step clamp.
        """
        g = self.gains
        if self.ball_groups or self.wrap is not None:
            e = self.error(q_d, q)
        else:
            e = np.subtract(q_d, q, out=self._e)
        ki_i = self._ki_i
        ki_i += np.multiply(self._ki_dt, e, out=self._tmp)
        if clamp_integral:
            self.clamp_integral()
        tau = np.multiply(g.kp, e, out=self._tau)
        tau += np.multiply(g.kd, np.subtract(qd_d, qd, out=self._tmp), out=self._tmp)
        tau += ki_i
        if bias is not None:
            tau += bias
        np.minimum(tau, g.tau_max, out=tau)
        np.maximum(tau, self._neg_tau, out=tau)
        return tau

    def set_gains(self, kp: np.ndarray, kd: np.ndarray, ki: np.ndarray) -> None:
        """Replace the gains in place (gain scheduling); the torque limits stay. The integral is kept as
        ``Ki I`` (N·m), so a new ``Ki`` leaves the integral's torque, not ``I``, continuous (bumpless)."""
        g = self.gains
        g.kp[:] = kp
        g.kd[:] = kd
        g.ki[:] = ki
        np.multiply(g.ki, self.dt, out=self._ki_dt)

    def set_feedforward(self, ff: np.ndarray) -> None:
        """Start a tick for :meth:`torque_ff`: ``ff`` ``(n,)`` N·m is ``Kd qd_d + bias`` (``qd_d`` is
        constant between ticks). The integral is clamped here, once per tick, and carried inside
        ``Ki I + ff`` until the next tick so the 1 kHz path adds one vector instead of two."""
        self.clamp_integral()
        self._ff = np.asarray(ff, dtype=np.float64)
        self._s = self._ki_i + self._ff

    def torque_ff(self, q_d: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The controller's 1 kHz form: ``tau = Kp e - Kd qd + (Ki I + ff)`` (see :meth:`set_feedforward`)."""
        if self.ball_groups or self.wrap is not None:
            e = self.error(q_d, q)
        else:
            e = np.subtract(q_d, q, out=self._e)
        g = self.gains
        s = self._s
        s += np.multiply(self._ki_dt, e, out=self._tmp)
        tau = np.multiply(g.kp, e, out=self._tau)
        tau -= np.multiply(g.kd, qd, out=self._tmp)
        tau += s
        return clip(tau, self._neg_tau, g.tau_max, out=tau)

    def end_tick(self) -> None:
        """Take the integral back out of ``Ki I + ff`` (before the next :meth:`set_feedforward`)."""
        np.subtract(self._s, self._ff, out=self._ki_i)

    def clamp_integral(self) -> None:
        """Anti-windup: ``|Ki I| <= tau_max / 2``."""
        np.minimum(self._ki_i, self._half_tau, out=self._ki_i)
        np.maximum(self._ki_i, self._neg_half_tau, out=self._ki_i)


class DirectionProvider(Protocol):
    """What the outer loop asks each tick: a unit joint direction towards a unit task direction."""

    name: str

    def direction(
        self, character: Character, arm: Arm, q_arm: np.ndarray, ds: np.ndarray
    ) -> tuple[np.ndarray, float | None]:
        """Return ``(u, gain)``: ``u`` ``(n_arm,)`` unit joint direction; ``gain`` the task-space speed
        of a unit joint step (m/rad) if the provider knows it, else None (the loop estimates it)."""
        ...

    def task_jacobians(
        self, character: Character, arm: Arm, q_arm: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The Jacobians of the planner's prioritised steps (pipeline/sim/priority.py) at posture ``q_arm``,
        the character's current state: hand position ``(3, n_arm)`` m/rad, hand rotation ``(3, n_arm)``
        (world angular velocity per unit joint rate) and elbow swivel ``(1, n_arm)`` (None: no swivel)."""
        ...


@dataclass
class JacobianDirection:
    """Analytic baseline: damped least squares on DART's Jacobian, plus null-space joint-limit avoidance.

    ``u ∝ J# ds + k ||J# ds|| (I - J# J) grad H``, with ``J# = J^T (J J^T + lambda^2 I)^-1`` and
    ``H(q) = -sum(((q - mid) / half)^2)`` pulling joints towards the middle of their range (dsmc.md 2.7).
    """

    dls_lambda: float = 0.03
    nullspace_k: float = 0.5
    name: str = "jacobian"
    _ranges: dict = field(default_factory=dict, repr=False)

    def _range(self, arm: Arm) -> tuple[np.ndarray, np.ndarray]:
        """``(mid, 1 / half^2)`` of the arm's joint ranges, cached per arm."""
        if arm.side not in self._ranges:
            half = np.maximum(0.5 * (arm.upper - arm.lower), 1e-6)
            self._ranges[arm.side] = (0.5 * (arm.lower + arm.upper), 1.0 / half**2)
        return self._ranges[arm.side]

    def direction(
        self, character: Character, arm: Arm, q_arm: np.ndarray, ds: np.ndarray
    ) -> tuple[np.ndarray, float | None]:
        jac = character.jacobian(arm.side)
        a = jac @ jac.T
        a.flat[::4] += self.dls_lambda**2
        if self.nullspace_k > 0.0:
            mid, inv_half2 = self._range(arm)
            grad_h = -2.0 * (q_arm - mid) * inv_half2
            # One solve serves both the task step J# ds and the null-space projection (I - J# J) grad.
            a_inv = _inv3(a)
            v = jac.T @ (a_inv @ ds)
            null = grad_h - jac.T @ (a_inv @ (jac @ grad_h))
            scale = self.nullspace_k * math.sqrt(v @ v) / max(1.0, math.sqrt(grad_h @ grad_h))
            v = v + scale * null
        else:
            v = jac.T @ (_inv3(a) @ ds)
        n = math.sqrt(v @ v)
        if n < 1e-12:
            return np.zeros_like(q_arm), None
        u = v / n
        ju = jac @ u
        return u, math.sqrt(ju @ ju)

    def task_jacobians(
        self, character: Character, arm: Arm, q_arm: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """DART's analytic Jacobians of the hand position, the hand rotation and the swivel at the current
        state (:meth:`pipeline.sim.kinematics.ArmSensors.jacobians`)."""
        return arm_sensors(character, arm.side).jacobians()


@dataclass
class _ArmLoop:
    """One arm's outer-loop state: the integrated reference and its interpolation between ticks."""

    arm: Arm
    q_ref: np.ndarray
    q_prev: np.ndarray
    qd_ref: np.ndarray
    gain: float
    target: np.ndarray | None = None
    #: controller time (s) the target is due at (tracking), or None (reaching)
    arrive_at: float | None = None
    distance: float = float("inf")
    #: the reference was clamped to a limit at the last tick (its outward push must be dropped)
    at_limit: bool = True
    #: last tick's end point (m) and arm posture (rad), for the online gain estimate
    s_last: np.ndarray | None = None
    q_last: np.ndarray | None = None
    s_prev: np.ndarray | None = None
    q_prev_meas: np.ndarray | None = None


LoopSettings = ReachConfig | TrackingConfig
"""The outer loop's step law and PID bandwidth: the reach benchmark's (``track.reach``, which has the
reaching gain ``k_e``) or tracking's (``track.tracking``, whose targets are due at a time)."""


class Controller:
    """Both arms under one PID at the physics rate, each arm with its outer loop at the tick rate.

    An arm with no target holds its reference (so the other arm's reach does not disturb it). The trunk's
    joints (``character.body_dofs``: waist, neck) are servoed by the same PID and gain law: they hold
    the posture of :meth:`reset`, or follow :meth:`set_body_path`'s, through the same prefilter. Where the PID's
    explicit derivative would be unstable it sets the servoed DoFs' DART damping coefficients (the model's plus
    ``Kd``, :meth:`_choose_derivative`; the model's again at each :meth:`reset`): another loop stepping the same
    character afterwards should get a fresh :meth:`Character.clone`, as tracking and the ablation do.

    Args:
        character: the character it drives.
        provider: the outer loop's direction provider.
        loop: the step law and bandwidth (:data:`LoopSettings`); reaching a target with no due time
            (``set_target(..., arrive_at=None)``) takes ``loop.k_e``, so it needs ``track.reach``.
        pid: the PID design.
        kin_every: physics steps per kinematic tick.
        max_joint_velocity: rad/s beyond which the simulation counts as diverged.
        dynamics: None for DART's model (gains from the mass matrix's diagonal, DART's gravity torques), or the
            learned dynamics of ``track.dynamics = learned | pid`` (:func:`pipeline.sim.dynamics.for_variant`):
            gains from the identified inertias, and the learned static torque (``learned``) or none (``pid``)
            in place of DART's gravity.
    """

    def __init__(self, character: Character, provider: DirectionProvider, loop: LoopSettings, pid: PIDConfig,
                 *, kin_every: int, max_joint_velocity: float, dynamics: LearnedDynamics | None = None):
        self.ch = character
        self.dynamics = dynamics
        # Whether a feed-forward torque is added at all: pid has none, whatever track.pid.gravity_compensation says.
        self._compensate = pid.gravity_compensation and (dynamics is None or dynamics.static_torque_on)
        self._fast = character.fast
        self.loop = loop
        self.pid_cfg = pid
        self.max_joint_velocity = float(max_joint_velocity)
        self.provider = provider
        self.sides = tuple(character.sides)
        self.dofs = np.concatenate([character.arms[s].dofs for s in self.sides])
        n = character.n_dofs
        # The PID runs over the whole generalized-coordinate vector, with zero gains and zero torque
        # limits outside the arms: at 1 kHz, whole-vector ufuncs beat gathering and scattering.
        self._ball = [
            [int(character.arms[s].dofs[i]) for i in grp] for s in self.sides for grp in _groups(character.arms[s].ball_dofs)
        ]
        self.loops: dict[str, _ArmLoop] = {}
        self.pid: PID | None = None
        self._grav = np.zeros(n)
        self._q_d = np.zeros(n)
        self._q_step = np.zeros(n)
        self._qd_ref = np.zeros(n)
        self._bias: np.ndarray | None = None
        self.kin_every = self._kin_every = int(kin_every)
        self._actuated = np.zeros(n)
        self._actuated[self.dofs] = 1.0
        self._actuated[character.body_dofs] = 1.0
        self._body_path: np.ndarray | None = None
        # The model's own joint damping (DART integrates it implicitly): _choose_derivative adds the PID's Kd to it
        # where the explicit derivative would not be stable, and gives it back where it is.
        self._dof_handles = [character.skeleton.getDof(i) for i in range(n)]
        self._damping0 = _model_damping(character)
        self._kd_dart: np.ndarray | None = None
        #: gain designs since construction (each reset's and each scheduled one), and how many of them left the
        #: derivative to DART's implicit joint damping (:data:`IMPLICIT_ABOVE`); 0 where the explicit law held
        self.gain_updates = 0
        self.implicit_updates = 0
        # Read-only zeros: an arm that does not move this tick has no reference velocity.
        self._zeros = {s: np.zeros(len(character.arms[s].dofs)) for s in self.sides}
        for z in self._zeros.values():
            z.flags.writeable = False
        self.k = 0
        self.ticks = 0
        #: process CPU time (s) spent in kinematic ticks since :meth:`reset`: end-point reads, the direction
        #: provider (map query or Jacobian), the step law and the gravity update (``dsmc bench step``)
        self.tick_seconds = 0.0
        #: the joint torques of the last step, ``(n_dofs,)`` N·m (generalized forces)
        self.tau = np.zeros(n)
        self.reset()

    # -- set-up ------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> None:
        """Start from posture ``q`` (``(n_dofs,)``, default: the current one) at rest; gains re-derived."""
        ch = self.ch
        if q is not None:
            ch.set_positions(q)
        ch.set_velocities(np.zeros(ch.n_dofs))
        q_all = ch.positions()
        tau_max = np.zeros(ch.n_dofs)
        for s in self.sides:
            tau_max[ch.arms[s].dofs] = ch.arms[s].torque_limits
        tau_max[ch.body_dofs] = ch.body_torque_limits
        self._body_path = None
        gains, mass = self._gains_here(tau_max)
        # From the model's damping: another controller on this character may have left its derivative in DART's.
        for i, dof in enumerate(self._dof_handles):
            if dof.getDampingCoefficient() != self._damping0[i]:
                dof.setDampingCoefficient(float(self._damping0[i]))
        self._kd_dart = None
        self._choose_derivative(gains.kd, mass)
        wrap = np.zeros(ch.n_dofs, dtype=bool)
        for s in self.sides:
            arm = ch.arms[s]
            wrap[arm.dofs] = ~np.isfinite(arm.upper - arm.lower) | (arm.upper - arm.lower >= 2 * math.pi)
        self.pid = PID(gains, ch.dt, self._ball, wrap)
        for s in self.sides:
            arm = ch.arms[s]
            qa = q_all[arm.dofs].copy()
            self.loops[s] = _ArmLoop(arm, qa.copy(), qa.copy(), np.zeros_like(qa), 0.5 * arm.length)
        self._q_d = q_all.copy()
        self._q_step = np.zeros(ch.n_dofs)
        self._qd_ref = np.zeros(ch.n_dofs)
        self._r0, self._r1 = q_all.copy(), q_all.copy()
        self._make_filter()
        self._z = (self._alpha * q_all, np.zeros(ch.n_dofs))  # at rest on the posture
        self.k = 0
        self.ticks = 0
        self.tick_seconds = 0.0
        if hasattr(self.provider, "reset"):
            self.provider.reset()
        self._update_gravity()
        self._pack()

    def _gains_here(self, tau_max: np.ndarray) -> tuple[PIDGains, np.ndarray | None]:
        """PID gains for the current posture: the triple-pole design on the mass matrix's diagonal,
        zero outside the arms (``tau_max == 0``); with DART's mass matrix ``(n_dofs, n_dofs)`` they came from
        (None for the learned dynamics)."""
        if self.dynamics is None:
            mass = self.ch.mass_matrix()
            inertia = np.diag(mass)
        else:
            mass = None
            inertia = self.dynamics.inertia_diagonal(self._fast.positions())
        gains = PIDGains.from_inertia(inertia, self.loop.bandwidth_hz, tau_max, self.pid_cfg.inertia_floor)
        off = tau_max == 0.0
        gains.kp[off] = gains.kd[off] = gains.ki[off] = 0.0
        return gains, mass

    def _derivative_rate(self, kd: np.ndarray, mass: np.ndarray | None) -> float:
        """``lambda_max(M^-1 Kd)``, 1/s, over the servoed DoFs (``kd > 0``): the fastest decay rate the derivative
        asks of any mode of the coupled body. ``M^-1``'s block, not the block's inverse: the unservoed DoFs (a
        hand's passive fingers) move with the servoed ones. With learned dynamics, the learned inertia's block."""
        if mass is None:
            bd = self.dynamics.block_dofs
            at = np.flatnonzero(kd[bd] > 0.0)
            sel = bd[at]
            full = self.dynamics.query(self._fast.positions())[2][0]
            m_inv = np.linalg.inv(full[np.ix_(at, at)])
        else:
            sel = np.flatnonzero(kd > 0.0)
            m_inv = np.linalg.inv(mass)[np.ix_(sel, sel)]
        if sel.size == 0:
            return 0.0
        r = np.sqrt(kd[sel])
        # Kd^1/2 M^-1 Kd^1/2 is symmetric and has M^-1 Kd's eigenvalues.
        return float(np.linalg.eigvalsh(r[:, None] * m_inv * r[None, :])[-1])

    def _choose_derivative(self, kd: np.ndarray, mass: np.ndarray | None) -> None:
        """Where ``dt * lambda_max(M^-1 Kd)`` exceeds :data:`IMPLICIT_ABOVE`, realise the derivative ``-Kd qd`` as DART
        joint damping, which DART's articulated-body pass integrates implicitly (``(M + dt D) qdd = ... - D qd``: the
        damping acts on the step's end velocity, stable at any gain); else leave it explicit in the PID as before.

        ``kd``: ``(n_dofs,)`` N·m·s/rad, the new gains. The desired-velocity part ``Kd qd_d`` stays an explicit force
        either way, and so do the proportional and integral terms, for which ``dt`` is small enough.
        """
        self.gain_updates += 1
        implicit = self.ch.dt * self._derivative_rate(kd, mass) > IMPLICIT_ABOVE
        self.implicit_updates += implicit
        new = np.where(kd > 0.0, kd, 0.0) if implicit else np.zeros_like(kd)
        old = self._kd_dart if self._kd_dart is not None else np.zeros_like(kd)
        # The DoFs whose DART damping holds (or held) a derivative take the model's plus the new one.
        for i in np.flatnonzero((new > 0.0) | (old > 0.0)):
            self._dof_handles[i].setDampingCoefficient(float(self._damping0[i] + new[i]))
        self._kd_dart = new if implicit else None

    def _schedule_gains(self) -> None:
        """Re-derive the PID gains from the current inertia (dsmc.md 2.3: "re-schedule it every step").

        The design places a triple pole at ``-omega`` for the inertia it was given; gains frozen at the
        start posture leave a joint whose inertia has since grown (the arm extended: up to 4x on the
        shoulder across the benchmark's reaches) under-damped, and with the learned map's imperfect
        directions that ends in a sustained oscillation around the target.
        """
        g, mass = self._gains_here(self.pid.gains.tau_max)
        self._choose_derivative(g.kd, mass)
        self.pid.set_gains(g.kp, g.kd, g.ki)

    def set_target(
        self, side: str, target: np.ndarray | None, arrive_at: float | None = None, keep_history: bool = False
    ) -> None:
        """Aim one arm's end point at ``target`` (``(3,)`` m, world), or hold the arm where it is (None).

        Args:
            arrive_at: controller time (s, ``k * dt``) at which the target should be reached: the speed
                is then distance / max(time left, ``min_time_to_go_s``), capped at ``v_max`` (dsmc.md
                2.5), instead of the reaching law ``min(v_max, k_e * distance)``.
            keep_history: a via-point switch along one movement: keep the measured motion that the
                online gain estimate uses (a new reach forgets it).
        """
        loop = self.loops[side]
        loop.target = None if target is None else np.asarray(target, dtype=np.float64).copy()
        loop.arrive_at = arrive_at
        loop.distance = float("inf")
        if not keep_history:
            loop.s_last = loop.q_last = loop.s_prev = loop.q_prev_meas = None

    def set_body_path(self, q_body: np.ndarray) -> None:
        """The trunk joints' reference from now on: ``(S, len(body_dofs))`` rad, row ``k`` at controller
        step ``k`` since :meth:`reset` (held at the last row after it); call after :meth:`reset`."""
        q_body = np.asarray(q_body, dtype=np.float64)
        if q_body.ndim != 2 or q_body.shape[1] != self.ch.body_dofs.size or len(q_body) == 0:
            raise ValueError(f"q_body must be (S, {self.ch.body_dofs.size}), got {q_body.shape}")
        self._body_path = q_body

    @property
    def time(self) -> float:
        """Controller time, s: steps taken since :meth:`reset` times ``dt``."""
        return self.k * self.ch.dt

    def _update_gravity(self) -> None:
        if self._compensate:
            # Only the arms are servoed: the rest of the body gets no compensation either.
            if self.dynamics is None:
                self._grav = self._fast.gravity_forces() * self._actuated
            else:
                self._grav = self.dynamics.static_torque(self._fast.positions()) * self._actuated

    # -- the loop ----------------------------------------------------------------------------------
    def _tick(self, q_all: np.ndarray) -> None:
        t0 = time.process_time()
        ch = self.ch
        dt_k = self._kin_every * ch.dt
        active: list[tuple[_ArmLoop, np.ndarray, np.ndarray, float]] = []
        for loop in self.loops.values():
            arm = loop.arm
            loop.q_prev = loop.q_ref.copy()
            loop.qd_ref = self._zeros[arm.side]
            if loop.target is None:
                continue
            q_arm = q_all[arm.dofs]
            s = self._fast.end_point(arm.side)
            loop.s_prev, loop.q_prev_meas = loop.s_last, loop.q_last
            loop.s_last, loop.q_last = s, q_arm
            e = loop.target - s
            r = math.sqrt(e @ e)
            loop.distance = r
            if r < 1e-9:
                continue
            active.append((loop, q_arm, e / r, r))
        if active:
            batch = getattr(self.provider, "direction_batch", None)
            if batch is not None:
                answers = batch(ch, [a[0].arm for a in active], [a[1] for a in active], [a[2] for a in active])
            else:
                answers = [self.provider.direction(ch, lp.arm, q, d) for lp, q, d, _ in active]
            for (loop, q_arm, _, r), (u, gain) in zip(active, answers, strict=True):
                self._advance(loop, q_arm, u, gain, r, dt_k)
        self._update_gravity()
        self.ticks += 1
        self.tick_seconds += time.process_time() - t0

    def _advance(self, loop: _ArmLoop, q_arm: np.ndarray, u: np.ndarray, gain: float | None, r: float, dt_k: float) -> None:
        """Steps 5-6 of dsmc.md 2.2: the step size from the task-space law, the reference on its leash."""
        cfg, arm = self.loop, loop.arm
        # Joints at a limit: drop the components that push outward, then renormalise.
        if loop.at_limit:
            out = ((loop.q_ref <= arm.lower) & (u < 0)) | ((loop.q_ref >= arm.upper) & (u > 0))
            u = np.where(out, 0.0, u)
        nu = math.sqrt(u @ u)
        if nu < 1e-12:
            return
        u = u / nu
        if gain is None and loop.s_prev is not None:
            # Online task-space gain (dsmc.md 2.2 step 5) from the last tick's measured motion.
            dq = q_arm - loop.q_prev_meas
            nq = math.sqrt(dq @ dq)
            if nq > 1e-6:
                dsm = loop.s_last - loop.s_prev
                loop.gain = 0.8 * loop.gain + 0.2 * math.sqrt(dsm @ dsm) / nq
        g = max(gain if gain is not None else loop.gain, cfg.gain_floor * arm.length)
        if loop.arrive_at is None:
            v_des = min(cfg.v_max, cfg.k_e * r)
        else:
            v_des = min(cfg.v_max, r / max(loop.arrive_at - self.k * self.ch.dt, cfg.min_time_to_go_s))
        eta = min(cfg.eta_max, v_des * dt_k / g)
        q_free = loop.q_ref + eta * u
        q_ref = np.minimum(np.maximum(q_free, arm.lower), arm.upper)
        loop.at_limit = bool((q_ref != q_free).any())
        d = q_ref - q_arm
        nd = math.sqrt(d @ d)
        if nd > cfg.leash:
            q_ref = q_arm + cfg.leash * d / nd
        loop.qd_ref = (q_ref - loop.q_ref) / dt_k
        loop.q_ref = q_ref

    def step(self) -> None:
        """One physics step: a tick when due, interpolated reference, PID torques, DART step.

        Between ticks the reference moves on a straight line from the last tick's to this tick's
        (``q_d`` advances by ``delta / kin_every`` per step), and the PID's integral is clamped at
        each tick, which bounds it to within one tick's growth of its anti-windup limit.
        """
        fast = self._fast
        q_all = fast.positions()
        qd_all = fast.velocities()
        if self.k % self._kin_every == 0:
            self._check(q_all, qd_all)
            self.pid.end_tick()
            self._tick(q_all)
            # After the outer loop, which reads no PID gain: the 54-DoF mass matrix behind the gains would
            # otherwise leave the tick's caches colder still than the physics does. _pack uses the new ones.
            every = self.pid_cfg.gain_schedule_every
            if every and (self.ticks - 1) % every == 0:  # from the first tick on (_tick counted it)
                self._schedule_gains()
            self._pack()
        q_d = self._q_d
        q_d += self._q_step
        tau = self.pid.torque_ff(q_d, q_all, qd_all)
        self.tau = tau
        if self._kd_dart is None:
            fast.set_forces(tau)
        else:
            # The PID's torque took -Kd qd at the velocity now; DART takes it at the step's end (its damping): the
            # first is given back, so an unsaturated joint gets Kp e + Ki I + Kd qd_d - Kd qd(t + dt).
            fast.set_forces(tau + self._kd_dart * qd_all)
        fast.step()
        self.k += 1

    def _check(self, q_all: np.ndarray, qd_all: np.ndarray) -> None:
        check_state(q_all, qd_all * self.ch.speed_watched, self.max_joint_velocity, self.ch.dof_names)

    def _pack(self) -> None:
        """This tick's reference, through the setpoint-weighting prefilter, as whole-skeleton vectors.

        The prefilter ``F = (b Kp s + Ki) / (Kd s^2 + Kp s + Ki)`` makes the reference-to-joint
        response that of a PID with proportional weight ``b`` and derivative on the measurement
        (``(b Kp s + Ki) / (m (s + omega)^3)``), while the derivative still gets the filtered
        reference's slope as velocity feed-forward. It is linear with unit DC gain, so unlike a
        weighted raw setpoint it does not depend on where the joint coordinates have their zero. It
        is discretised exactly for the reference's straight line over the tick (first-order hold),
        and its output is interpolated per step.
        """
        r0, r1 = self._r0, self._r1
        for loop in self.loops.values():
            d = loop.arm.dofs
            r0[d] = loop.q_prev
            r1[d] = loop.q_ref
        if self._body_path is not None:
            path, bd, last = self._body_path, self.ch.body_dofs, len(self._body_path) - 1
            r0[bd] = path[min(self.k, last)]
            r1[bd] = path[min(self.k + self._kin_every, last)]
        dt_k = self._kin_every * self.ch.dt
        phi, g1, g2, c = self._filter
        v = (r1 - r0) / dt_k
        z1, z2 = self._z
        self._z = (
            phi[0, 0] * z1 + phi[0, 1] * z2 + g1[0] * r0 + g2[0] * v,
            phi[1, 0] * z1 + phi[1, 1] * z2 + g1[1] * r0 + g2[1] * v,
        )
        rf1 = c[0] * self._z[0] + c[1] * self._z[1]
        rf0 = self._q_d
        self._q_step = (rf1 - rf0) / self._kin_every
        self._qd_ref = (rf1 - rf0) / dt_k
        self._bias = self._grav if self._compensate else None
        ff = self.pid.gains.kd * self._qd_ref
        if self._bias is not None:
            ff += self._bias
        self.pid.set_feedforward(ff)

    def _make_filter(self) -> None:
        """The prefilter's tick-rate update (see :meth:`_pack`); the same for every joint, since all
        gains scale with the joint's inertia: ``F = (beta s + 1) / (alpha s^2 + gamma s + 1)``."""
        from scipy.linalg import expm

        w = 2.0 * math.pi * self.loop.bandwidth_hz
        alpha, gamma, beta = 3.0 / w**2, 3.0 / w, 3.0 * self.pid_cfg.reference_weight / w
        a = np.array([[0.0, 1.0], [-1.0 / alpha, -gamma / alpha]])
        m = np.zeros((4, 4))
        m[:2, :2] = a
        m[1, 2] = 1.0  # input r enters z2
        m[2, 3] = 1.0  # r grows at its slope over the tick
        e = expm(m * self._kin_every * self.ch.dt)
        self._filter = (e[:2, :2], e[:2, 2], e[:2, 3], (1.0 / alpha, beta / alpha))
        self._alpha = alpha


def _groups(ball_dofs: Sequence[int]) -> list[list[int]]:
    """Consecutive triples of BallJoint DoF indices (within an arm)."""
    b = list(ball_dofs)
    return [b[i : i + 3] for i in range(0, len(b), 3)]


def make_provider(
    method: str, *, jacobian: JacobianConfig | None = None, dsmc: DSMCConfig | None = None, model=None,
    model_side: str = "right", map_gain: bool = False,
) -> DirectionProvider:
    """The direction provider of ``method`` (``jacobian`` or ``dsmc``, with its section's settings);
    ``dsmc`` needs the learned ``model`` (learned on the ``model_side`` arm); ``map_gain`` steps with the
    map's stored gains (``experiment.dsmc_gain = map``)."""
    if method == "jacobian":
        j = jacobian or JacobianConfig()
        return JacobianDirection(j.dls_lambda, j.nullspace_k)
    if method == "dsmc":
        if model is None:
            raise ValueError("the dsmc controller needs a learned map")
        from pipeline.sim.body_schema import BodySchema
        from pipeline.sim.dsmc import DSMCDirection

        d = dsmc or DSMCConfig()
        senses = getattr(model, "extra_", {}).get("senses")
        schema = None if senses is None else BodySchema(np.asarray(model.X_[:, : model.n_state_]), senses, model_side,
                                                         n_neighbors=d.local_neighbors)
        return DSMCDirection(model, side=model_side, use_map_gain=map_gain, search_eps=d.search_eps, schema=schema,
                             refine=d.refine)
    raise ValueError(f"unknown controller {method!r}")
