"""Tracking with an internal model (``track.loop = "planned"``): the outer loop runs ahead, the body follows.

In the paper's loop (``track.loop = "sensory"``, :class:`pipeline.sim.control.Controller`) each tick
queries the map at the *measured* posture, so the body's dynamics sit inside the sensory loop. At
captured speeds (a waving hand reaches 5 m/s) the servo's lag lets the reference run into the joint
limits, and the arm falls into postures from which a local step cannot reach the next target (on the
bundled traffic wave the DSMC's right hand reaches only 13% of its targets that way).

Here the same outer loop — the same direction provider (the DSMC's learned map, or the Jacobian
baseline), the same step law — runs first on the character's kinematics, as on an internal model:
it senses the end point of the posture it commands (forward kinematics; no Jacobian for the DSMC), and
iterates on each sample of the target path (the via-points joined by straight lines, at the kinematic
rate) until it is within ``track.plan_tol_rel`` of the arm length. A small pull towards the middle of
the joint ranges before each sample (``track.plan_posture_k``, the H(q) of the baseline's null-space
term, dsmc.md 2.7) keeps the redundant arm away from its limits; the provider's next steps take back
whatever it moves the end point, so what remains of it lies in the null space. The joint path is
smoothed (the zero-phase low-pass of pipeline/signal_filters.py, ``track.plan_cutoff_hz``), because the map's answers carry a little
null-space noise from step to step, and the simulated body follows it with computed torques::

    tau = M(q) (qdd_d + Kd (qd_d - qd) + Kp (q_d - q) + Ki int (q_d - q)) + h(q, qd)

clipped at the torque limits, where M and h are DART's mass matrix (refreshed at the kinematic rate)
and Coriolis and gravity forces (the arm block: the fingers are passive springs): the feed-forward a
motor system gets from its internal model of the body. The gains put a triple pole at ``2 pi track.tracking.bandwidth_hz``
(the PID's law per unit inertia, :func:`pipeline.sim.control.triple_pole_gains`).

Arrays: times ``(T,)`` s on the capture's clock; points ``(T, 3)`` m, world frame; joint paths
``(T, n_arm)`` rad in the arm's DoF order. Ball-joint coordinates (model-file characters) are
planned and followed as rotation vectors, which is accurate while the following error is small.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.config import PlanConfig, TrackingConfig
from pipeline.signal_filters import zero_phase_lowpass
from pipeline.sim.character import Character, check_state
from pipeline.sim.control import triple_pole_gains

PATH_FILTER_ORDER = 2
"""Butterworth order of the planned joint path's zero-phase low-pass (``track.plan.cutoff_hz``)."""


@dataclass(frozen=True)
class JointPath:
    """One arm's planned joint path.

    Attributes:
        side: the arm.
        times: ``(T,)`` s, capture clock, at the kinematic rate from the first target's time; the last is
            the last target's time.
        q: ``(T, n_arm)`` rad, the smoothed path (inside the joint limits).
        error_m: ``(T,)`` m, distance of the path's end point (forward kinematics) from the target path.
        iterations: provider steps taken while planning.
    """

    side: str
    times: np.ndarray
    q: np.ndarray
    error_m: np.ndarray
    iterations: int

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration, each ``(len(t), n_arm)``, at times ``t`` ``(S,)`` s.

        A clamped cubic spline (at rest at both ends); before the first time and after the last the
        path holds its end posture at rest.
        """
        from scipy.interpolate import CubicSpline

        t = np.asarray(t, dtype=np.float64)
        if len(self.times) < 2:
            q = np.broadcast_to(self.q[0], (len(t), self.q.shape[1])).copy()
            return q, np.zeros_like(q), np.zeros_like(q)
        sp = CubicSpline(self.times, self.q, axis=0, bc_type="clamped")
        held = np.clip(t, self.times[0], self.times[-1])
        inside = ((t >= self.times[0]) & (t <= self.times[-1]))[:, None]
        return sp(held), np.where(inside, sp(held, 1), 0.0), np.where(inside, sp(held, 2), 0.0)


def plan_arm(
    character: Character,
    provider,
    side: str,
    times: np.ndarray,
    points: np.ndarray,
    q_start: np.ndarray,
    plan: PlanConfig,
    loop: TrackingConfig,
    kin_every: int,
) -> JointPath:
    """Run the outer loop on ``character``'s kinematics along one arm's targets.

    Args:
        character: a character whose arm posture this may change (pass a clone); its other DoFs are the
            posture the arm is planned in.
        provider: the direction provider (``direction(character, arm, q_arm, ds)``).
        side: the arm.
        times: ``(K,)`` s, increasing: the via-points' times (all segments of the arm, in order).
        points: ``(K, 3)`` m, world: the via-points; between two the path is a straight line.
        q_start: ``(n_arm,)`` rad, the posture at the first target.
        plan: the planned loop's settings (``track.plan``).
        loop: the tracking loop's step law: ``eta_max`` the largest step, ``gain_floor`` its floor.
        kin_every: the path is sampled every ``kin_every`` physics steps (the kinematic rate).
    """
    arm = character.arms[side]
    fast = character.fast
    L = arm.length
    rate = 1.0 / (kin_every * character.dt)
    n = max(1, int(math.floor((times[-1] - times[0]) * rate + 1e-9)) + 1)
    grid = times[0] + np.arange(n) / rate
    # The path ends on the last target: its time is the last sample (a sliver of a step is merged into it).
    if times[-1] - grid[-1] > 0.1 / rate:
        grid = np.append(grid, times[-1])
    else:
        grid[-1] = times[-1]
    n = len(grid)
    ref = np.stack([np.interp(grid, times, points[:, j]) for j in range(3)], axis=1)
    mid = 0.5 * (arm.lower + arm.upper)
    inv_half2 = 1.0 / np.maximum(0.5 * (arm.upper - arm.lower), 1e-6) ** 2
    tol = plan.tol_rel * L
    g_floor = loop.gain_floor * L
    if hasattr(provider, "reset"):
        provider.reset()

    def end_point(q: np.ndarray) -> np.ndarray:
        fast.set_arm_positions(side, q)
        return fast.end_point(side)

    q = np.clip(np.asarray(q_start, dtype=np.float64), arm.lower, arm.upper)
    gain = 0.5 * L
    Q = np.empty((n, arm.n))
    steps = 0
    for i in range(n):
        if plan.posture_k > 0.0 and i > 0:
            grad = -2.0 * (q - mid) * inv_half2
            q = np.clip(q + plan.posture_k * grad / max(1.0, math.sqrt(grad @ grad)), arm.lower, arm.upper)
        s = end_point(q)
        for _ in range(plan.iters):
            e = ref[i] - s
            r = math.sqrt(e @ e)
            if r <= tol:
                break
            u, g = provider.direction(character, arm, q, e / r)
            steps += 1
            nu = math.sqrt(u @ u)
            if nu < 1e-12:
                break
            eta = min(loop.eta_max, r / max(g if g is not None else gain, g_floor))
            q_new = np.clip(q + (eta / nu) * u, arm.lower, arm.upper)
            s_new = end_point(q_new)
            dq = math.sqrt(float((q_new - q) @ (q_new - q)))
            if g is None and dq > 1e-9:
                # The step law's online gain estimate (dsmc.md 2.2 step 5), from the motion just sensed.
                gain = 0.5 * gain + 0.5 * math.sqrt(float((s_new - s) @ (s_new - s))) / dq
            q, s = q_new, s_new
        Q[i] = q
    Q, smoothed = zero_phase_lowpass(Q, rate, plan.cutoff_hz, PATH_FILTER_ORDER)
    if smoothed:
        Q = np.clip(Q, arm.lower, arm.upper)
    err = np.array([math.sqrt(float(((end_point(qq) - p) ** 2).sum())) for qq, p in zip(Q, ref, strict=True)])
    return JointPath(side, grid, Q, err, steps)


class PathFollower:
    """Both arms on their planned paths at the physics rate, by computed torque (see the module doc).

    The desired states are sampled once for every step of the simulation (``t0 + k dt``, k = 0..n_steps);
    an arm without a path holds the posture it starts in. The trunk's joints (``character.body_dofs``:
    waist, neck) follow ``body``, their desired ``(q, qd, qdd)``, each ``(n_steps + 1, len(body_dofs))``
    rad (rad/s, rad/s^2) on the same steps (:func:`pipeline.sim.trunk.body_targets`), by the same law in
    the same block of the mass matrix; with ``body`` None they hold the posture they start in.

    Attributes:
        tau: ``(n_dofs,)`` N·m, the generalized forces of the last step (zero outside the arms and the trunk).
        k: steps taken.
    """

    def __init__(
        self, character: Character, paths: Mapping[str, JointPath], t0: float, n_steps: int, *,
        bandwidth_hz: float, kin_every: int, max_joint_velocity: float,
        body: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ):
        self.ch = character
        self._fast = character.fast
        self.max_joint_velocity = float(max_joint_velocity)
        q_now = character.positions()
        t = t0 + np.arange(n_steps + 1) * character.dt
        self.dofs = np.concatenate([character.arms[s].dofs for s in character.sides])
        parts = []
        for s in character.sides:
            dofs = character.arms[s].dofs
            if s in paths:
                parts.append(paths[s].sample(t))
            else:
                hold = np.broadcast_to(q_now[dofs], (len(t), len(dofs))).copy()
                parts.append((hold, np.zeros_like(hold), np.zeros_like(hold)))
        tau_max = [character.arms[s].torque_limits for s in character.sides]
        if character.body_dofs.size:
            bd = character.body_dofs
            if body is None:
                hold = np.broadcast_to(q_now[bd], (len(t), len(bd))).copy()
                body = (hold, np.zeros_like(hold), np.zeros_like(hold))
            parts.append(body)
            self.dofs = np.concatenate([self.dofs, bd])
            tau_max += [j.torque_limits for j in character.trunk.values()]
        self._q_d, self._qd_d, self._qdd_d = (np.concatenate([p[j] for p in parts], axis=1) for j in range(3))
        self._tau_max = np.concatenate(tau_max)
        w = 2.0 * math.pi * bandwidth_hz
        self._kp, self._kd, self._ki = triple_pole_gains(1.0, bandwidth_hz)  # per unit inertia: M(q) scales them
        # Anti-windup: the integral may ask for at most this much acceleration (rad/s^2).
        self._i_max = w * w
        self._integral = np.zeros(len(self.dofs))
        self._ix = np.ix_(self.dofs, self.dofs)
        self._m_every = max(1, int(kin_every))
        self._m = np.zeros((len(self.dofs), len(self.dofs)))
        self.tau = np.zeros(character.n_dofs)
        self.k = 0

    def step(self) -> None:
        """One physics step: the computed torques, clipped, then DART's step."""
        ch, k, fast = self.ch, self.k, self._fast
        q_all = fast.positions()
        qd_all = fast.velocities()
        check_state(q_all, qd_all, self.max_joint_velocity, ch.dof_names)
        dofs = self.dofs
        e = self._q_d[k] - q_all[dofs]
        ed = self._qd_d[k] - qd_all[dofs]
        self._integral += e * ch.dt
        np.clip(self._integral, -self._i_max / self._ki, self._i_max / self._ki, out=self._integral)
        acc = self._qdd_d[k] + self._kd * ed + self._kp * e + self._ki * self._integral
        if k % self._m_every == 0:
            # DART rebuilds the whole body's mass matrix after every step (0.13 ms at 54 DoF, three times
            # the step itself); the arm block changes little in one kinematic tick, so it is refreshed per tick.
            self._m = fast.mass_matrix()[self._ix]
        tau_a = self._m @ acc + fast.coriolis_gravity()[dofs]
        np.clip(tau_a, -self._tau_max, self._tau_max, out=tau_a)
        tau = np.zeros(ch.n_dofs)
        tau[dofs] = tau_a
        self.tau = tau
        fast.set_forces(tau)
        fast.step()
        self.k += 1

