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
rate, every ``track.plan.every`` ticks) until it is within ``track.plan.tol_rel`` of the arm length. A
small pull towards the middle of the joint ranges before each sample (``track.plan.posture_k``, the H(q)
of the baseline's null-space term, dsmc.md 2.7) keeps the redundant arm away from its limits; the
provider's next steps take back whatever it moves the end point, so what remains of it lies in the null
space (a sample with both a hand orientation and a swivel target gets no pull: those tasks leave no
redundancy to resolve). The joint path is smoothed (the zero-phase low-pass of
pipeline/signal_filters.py, ``track.plan.cutoff_hz``), because the map's answers carry a little
null-space noise from step to step, and the simulated body follows it with computed torques::

    tau = M(q) (qdd_d + Kd (qd_d - qd) + Kp (q_d - q) + Ki int (q_d - q)) + h(q, qd)

within the torque limits (a saturated joint's coupling accounted for, :func:`saturated_torques`), where M and h
are DART's mass matrix and Coriolis and gravity forces, in one recursive Newton-Euler pass per step
(the fingers' accelerations zero: they are passive springs): the feed-forward a
motor system gets from its internal model of the body. The gains put a triple pole at ``2 pi track.tracking.bandwidth_hz``
(the PID's law per unit inertia, :func:`pipeline.sim.control.triple_pole_gains`).

Arrays: times ``(T,)`` s on the capture's clock; points ``(T, 3)`` m, world frame; joint paths
``(T, n_arm)`` rad in the arm's DoF order. Ball-joint coordinates (model-file characters) are
planned and followed as rotation vectors, which is accurate while the following error is small.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import PlanConfig, TrackingConfig
from pipeline.signal_filters import zero_phase_lowpass
from pipeline.sim.character import Character
from pipeline.sim.control import clip, triple_pole_gains
from pipeline.sim.dynamics import LearnedDynamics, path_feedforward
from pipeline.sim.fast import check_state
from pipeline.sim.hands import FingerDrive
from pipeline.sim.kernels import driven_torques, follower_accelerations
from pipeline.sim.kinematics import arm_sensors
from pipeline.sim.priority import PriorityStep, rotation_error, wrap

PATH_FILTER_ORDER = 2
"""Butterworth order of the planned joint path's zero-phase low-pass (``track.plan.cutoff_hz``)."""


JACOBIAN_REFRESH_RAD = 0.4
"""rad: the planner takes the task Jacobians afresh once the posture has moved this far from where they were taken.
The position's own steps take back what a stale null space leaks (:func:`_prioritised`): on the bundled wave
0.4 rad leaves the plan's hand orientation and swivel errors as 0.2 rad does, with half the DSMC's local
regressions."""

POSITION_ONLY_ITERS = 3
"""The last iterations of a sample with lower tasks are the hand position's alone: no lower-task step starts
in them."""

LOWER_TASK_PATIENCE = 2
"""A sample gives up its hand orientation and swivel targets after this many rounds in which they gain under a
tenth of a tolerance (out of reach, or at the limits)."""

SECANT_STEPS = 4
"""The planner's secant correction (:meth:`_Moves.step`) combines the last this many steps' sensed motions (0: none)."""

SECANT_DAMPING = 0.1
"""... with a ridge of this share of their mean squared hand motion (a near-degenerate set stays bounded)."""

FIRST_SAMPLE_ITERS_FACTOR = 10
"""The first sample with lower tasks may take this many times ``track.plan.iters`` iterations."""


@dataclass(frozen=True)
class JointPath:
    """One arm's planned joint path.

    Attributes:
        side: the arm.
        times: ``(T,)`` s, capture clock, every ``track.plan.every`` kinematic ticks from the first target's
            time; the last is the last target's time.
        q: ``(T, n_arm)`` rad, the smoothed path (inside the joint limits).
        error_m: ``(T,)`` m, distance of the path's end point (forward kinematics) from the target path.
        iterations: provider steps taken while planning.
        orientation_error_deg: ``(T,)`` degrees, the path's hand frame from its target (geodesic angle), NaN
            where there is none; empty without a hand orientation target.
        swivel_error_deg: ``(T,)`` degrees, the path's elbow swivel from its target, NaN where there is none
            (or where the arm is straight); empty without a swivel target.
    """

    side: str
    times: np.ndarray
    q: np.ndarray
    error_m: np.ndarray
    iterations: int
    orientation_error_deg: np.ndarray = field(default_factory=lambda: np.empty(0))
    swivel_error_deg: np.ndarray = field(default_factory=lambda: np.empty(0))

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


VELOCITY_SHARE = 0.8
"""A planned sample's step is at most this share of the model's joint velocity limits (``Arm.velocity_limits``)
times the sample's period: the path's low-pass and the follower's lag take some of the rest."""


SENSED_SCALE_RANGE = (0.3, 3.0)
"""The sensed rescaling of a step (:func:`_sensed_rescale`) lengthens or shortens it at most this much."""
SENSED_SCALE_DEADBAND = 0.2
"""... and only where the sensed scale differs from 1 by more than this (a near-right step stays as it was)."""


def _sensed_rescale(fast, side: str, box: tuple[np.ndarray, np.ndarray], e: np.ndarray, moved: np.ndarray,
                    q_from: np.ndarray, step: np.ndarray, q_new: np.ndarray, target: np.ndarray, s_new: np.ndarray):
    """The step law's gain, measured on the step just taken and used at once (dsmc.md 2.2 step 5's online
    estimate, for this one step): where the end point moved ``moved`` ``(3,)`` m for the error ``e`` ``(3,)`` m
    it was asked to correct, the length along it that fits best is ``a = e . moved / |moved|^2`` times
    the step's. The posture ``q_from + a step`` ``(n_arm,)`` rad (clipped to ``box``, the sample's joint
    bounds ``(lower, upper)``) is sensed and kept if its end point is closer to ``target`` than ``s_new``, the
    end point after the step to ``q_new``: then ``(q, end point)``, else None, and the arm is put back at ``q_new``.

    The map's gain (or the online estimate) is that of a neighbourhood of explored postures and is often
    off by half or twice for this posture and direction: the correction takes a sensing instead of the
    one or two map queries that would otherwise take back an over- or undershoot.
    """
    dd = float(moved @ moved)
    if dd < 1e-18:
        return None
    a = float(e @ moved) / dd
    if a <= 0.0 or abs(a - 1.0) < SENSED_SCALE_DEADBAND:
        return None
    q_c = clip(q_from + min(max(a, SENSED_SCALE_RANGE[0]), SENSED_SCALE_RANGE[1]) * step, box[0], box[1])
    fast.set_arm_positions(side, q_c)
    sensed = fast.end_point(side)
    d = target - sensed
    if float(d @ d) < float((target - s_new) @ (target - s_new)):
        return q_c, sensed
    fast.set_arm_positions(side, q_new)
    return None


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
    *,
    rotations: np.ndarray | None = None,
    swivel: np.ndarray | None = None,
) -> JointPath:
    """Run the outer loop on ``character``'s kinematics along one arm's targets.

    Where a sample has a hand orientation or swivel target, the steps follow, by priority, the hand
    position (the provider's direction, as without them), then the orientation, then the swivel, each in
    the null space of those above (the provider's ``task_jacobians``, :mod:`pipeline.sim.priority`); the
    sample is done when all three are within their tolerances (``track.plan``), or when the position is
    and the others stop improving (a target out of the arm's reach or limits) (:func:`_prioritised`). The
    position's steps begin with a secant correction from the last provider steps' sensed motions
    (:meth:`_Moves.step`): with the warm start it leaves most samples one map query from their tolerance.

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
        kin_every: physics steps per kinematic tick; the path is sampled every ``plan.every`` ticks.
        rotations: ``(K, 3, 3)`` the hand frame's targets at ``times`` (world; NaN rows: none), or None;
            between two the target turns at a constant rate (slerp).
        swivel: ``(K,)`` rad, the swivel's targets at ``times`` (NaN: none), or None; linear in between.
    """
    arm = character.arms[side]
    fast = character.fast
    L = arm.length
    rate = 1.0 / (kin_every * plan.every * character.dt)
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

    for name, a, shape in (("rotations", rotations, (len(times), 3, 3)), ("swivel", swivel, (len(times),))):
        if a is not None and np.shape(a) != shape:
            raise ValueError(f"{name} must be {shape}, one per target, got {np.shape(a)}")
    rot_ref = _rotation_targets(grid, times, rotations) if rotations is not None and plan.orientation_gain > 0 else None
    sw_ref = _swivel_targets(grid, times, swivel) if swivel is not None and plan.swivel_gain > 0 else None
    sensors = arm_sensors(character, side) if rot_ref is not None or sw_ref is not None else None
    jac_cache: list = [None, None, {}]
    q = np.clip(np.asarray(q_start, dtype=np.float64), arm.lower, arm.upper)
    # The model's joint speeds bound each sample's step (a robot's URDF velocity limits; DART enforces them, so a
    # faster plan would only be followed late): the sample's box is the limits within reach of the last sample.
    v_step = VELOCITY_SHARE * arm.velocity_limits / rate
    speed_bound = bool(np.isfinite(v_step).any())
    gain = 0.5 * L
    Q = np.empty((n, arm.n))
    steps = 0
    moves = _Moves(arm.n)
    # Only this arm moves while it is planned: the torso-fixed frame the sensors read is read once.
    with sensors.torso_still() if sensors is not None else nullcontext():
        for i in range(n):
            R_t = None if rot_ref is None or np.isnan(rot_ref[i, 0, 0]) else rot_ref[i]
            sw_t = None if sw_ref is None or math.isnan(sw_ref[i]) else float(sw_ref[i])
            box = ((np.maximum(arm.lower, q - v_step), np.minimum(arm.upper, q + v_step)) if speed_bound and i > 0
                   else (arm.lower, arm.upper))
            if plan.posture_k > 0.0 and i > 0 and (R_t is None or sw_t is None):
                # The pull resolves the redundancy that the tasks leave; with both lower tasks the 7-DoF arm
                # has none left, and the pull would only be undone by them.
                grad = -2.0 * (q - mid) * inv_half2
                q = clip(q + plan.posture_k * grad / max(1.0, math.sqrt(grad @ grad)), box[0], box[1])
            s = end_point(q)
            if plan.warm_start > 0.0 and i >= 2:
                # The last sample's step, once more (a share of it): the path's motion goes on from sample to
                # sample, and the first map query then starts from a few millimetres instead of the step.
                q_ws = clip(q + plan.warm_start * (Q[i - 1] - Q[i - 2]), box[0], box[1])
                s_ws = end_point(q_ws)
                if float((ref[i] - s_ws) @ (ref[i] - s_ws)) < float((ref[i] - s) @ (ref[i] - s)):
                    q, s = q_ws, s_ws
                else:
                    fast.set_arm_positions(side, q)
            if R_t is not None or sw_t is not None:
                # The start posture (inverse kinematics of the first target) ignores the lower tasks: the first
                # sample may take longer to meet them, so that the path does not begin with a swing.
                iters = plan.iters * (FIRST_SAMPLE_ITERS_FACTOR if i == 0 else 1)
                q, gain, k = _prioritised(character, provider, sensors, q, s, ref[i], R_t, sw_t, gain, tol, g_floor,
                                          plan, loop, jac_cache, iters, box, moves)
            else:
                q, _, gain, k, _ = _position_steps(character, provider, arm, q, s, ref[i], gain, tol, g_floor, loop,
                                                   box, moves, plan.iters)
            steps += k
            Q[i] = q
        Q, smoothed = zero_phase_lowpass(Q, rate, plan.cutoff_hz, PATH_FILTER_ORDER)
        if smoothed:
            Q = np.clip(Q, arm.lower, arm.upper)
        err = np.array([math.sqrt(float(((end_point(qq) - p) ** 2).sum())) for qq, p in zip(Q, ref, strict=True)])
        if sensors is None:
            return JointPath(side, grid, Q, err, steps)
        rot_err, sw_err = np.full(n, np.nan), np.full(n, np.nan)
        for i, qq in enumerate(Q):
            fast.set_arm_positions(side, qq)
            _, R, sw = sensors.sense()
            if rot_ref is not None and not np.isnan(rot_ref[i, 0, 0]):
                rot_err[i] = math.degrees(float(np.linalg.norm(rotation_error(rot_ref[i], R))))
            if sw_ref is not None:
                sw_err[i] = abs(math.degrees(wrap(sw_ref[i] - sw)))
    return JointPath(side, grid, Q, err, steps, rot_err if rot_ref is not None else np.empty(0),
                     sw_err if sw_ref is not None else np.empty(0))


class _Moves:
    """The provider's last :data:`SECANT_STEPS` steps, their joint motions ``D`` ``(n, m)`` rad and the hand
    motions sensed for them ``S`` ``(3, m)`` m (columns in no particular order): the secant correction's ground."""

    def __init__(self, n: int):
        self.m = SECANT_STEPS
        self.D = np.zeros((n, self.m))
        self.S = np.zeros((3, self.m))
        self.count = 0
        self._eye = np.eye(self.m)

    def add(self, dq: np.ndarray, ds: np.ndarray) -> None:
        if self.m == 0:
            return
        j = self.count % self.m
        self.D[:, j] = dq
        self.S[:, j] = ds
        self.count += 1

    def step(self, e: np.ndarray) -> np.ndarray | None:
        """The joint step ``(n,)`` rad that the last steps' motions suggest for the hand error ``e`` ``(3,)`` m:
        ``D c``, where ``c`` fits ``S c = e`` (ridge: :data:`SECANT_DAMPING`); None until ``m`` steps are known.

        A secant model of the arm learned from its own last movements (Broyden's idea, restricted to what the
        provider chose): the step stays in the span of the provider's recent answers, so it keeps their
        redundancy resolution, and it costs one forward-kinematics reading where a map query costs a search.
        """
        if self.m == 0 or self.count < self.m:
            return None
        S = self.S
        StS = S.T @ S
        ridge = SECANT_DAMPING**2 * float(StS.trace()) / self.m
        return self.D @ np.linalg.solve(StS + ridge * self._eye, S.T @ e)


def _position_steps(character, provider, arm, q, s, target, gain, tol, g_floor, loop, box, moves, budget):
    """The hand position's steps towards ``target`` ``(3,)`` m from the posture ``q`` ``(n,)`` rad, whose end point is
    ``s`` ``(3,)``: ``(q, s, gain, provider steps, iterations)``, within ``budget`` iterations, until the hand is
    within ``tol`` m. ``box`` bounds the postures ``(lower, upper)``; ``gain`` is the step law's online
    estimate (m/rad), carried on; ``moves`` collects the provider's steps for :meth:`_Moves.step`.

    The secant correction is tried first, once: kept where it brings the hand closer (one end-point reading);
    then each iteration is one provider step, rescaled on what it moved (:func:`_sensed_rescale`). Tried again
    after every provider step, it saves a fifth more of the DSMC's map queries on the bundled wave, but its
    steps' null-space share turns the hand away from its orientation target (the pyomeca TRC's DSMC plan 15°
    off instead of 1.6°), and holding the lower tasks against it costs more queries than it saves.
    """
    fast, side = character.fast, arm.side
    steps = its = 0
    first = True
    while its < budget:
        e = target - s
        r = math.sqrt(e @ e)
        if r <= tol:
            break
        if first:
            first = False
            dq = moves.step(e)
            if dq is not None:
                q_c = clip(q + dq, box[0], box[1])
                fast.set_arm_positions(side, q_c)
                s_c = fast.end_point(side)
                if float((target - s_c) @ (target - s_c)) < r * r:
                    q, s = q_c, s_c
                    continue
                fast.set_arm_positions(side, q)
        u, g = provider.direction(character, arm, q, e / r)
        steps += 1
        its += 1
        nu = math.sqrt(u @ u)
        if nu < 1e-12:
            break
        eta = min(loop.eta_max, r / max(g if g is not None else gain, g_floor))
        q_new = clip(q + (eta / nu) * u, box[0], box[1])
        fast.set_arm_positions(side, q_new)
        s_new = fast.end_point(side)
        better = _sensed_rescale(fast, side, box, e, s_new - s, q, q_new - q, q_new, target, s_new)
        if better is not None:
            q_new, s_new = better
        dq = math.sqrt(float((q_new - q) @ (q_new - q)))
        if dq > 1e-9:
            moves.add(q_new - q, s_new - s)
            if g is None:
                # The step law's online gain estimate (dsmc.md 2.2 step 5), from the motion just sensed.
                gain = 0.5 * gain + 0.5 * math.sqrt(float((s_new - s) @ (s_new - s))) / dq
        q, s = q_new, s_new
    return q, s, gain, steps, its


def _prioritised(character, provider, sensors, q, s, target, R_t, sw_t, gain, tol, g_floor, plan, loop, cache, iters,
                 box, moves):
    """One sample of :func:`plan_arm` with a hand orientation target ``R_t`` ``(3, 3)`` and/or a swivel
    target ``sw_t`` rad (None: none): ``(q, gain, provider steps)``. ``cache``: the task Jacobians
    ``[posture, (J_pos, J_rot, J_swivel), {tasks: PriorityStep}]`` carried from sample to sample; ``box`` the
    sample's joint bounds ``(lower, upper)`` (the limits, within the joint speeds of the last sample);
    ``moves`` the provider's recent steps (:meth:`_Moves.step`).

    Rounds of two phases: the lower tasks' step, in the null space of the hand position's Jacobian (at most
    ``track.plan.secondary_max_step``), then the hand position's steps (:func:`_position_steps`), which take
    back what that step leaked into the hand through a stale or learned null space (the DSMC's learned
    position Jacobian is within about 20% of the true one: a 0.05 rad step moves the hand a few
    tolerances). The rounds go on while the lower tasks are out of their tolerances, until
    :data:`LOWER_TASK_PATIENCE` rounds without a tenth of a tolerance's gain, for at most ``iters``
    iterations, no lower-task step in the last :data:`POSITION_ONLY_ITERS`. Stepping both in one iteration,
    as the recursion is usually written, let every iteration's leak undo the position's progress: on the
    bundled wave the DSMC's hand reached its tolerance in 3.6 map queries a sample (a third of them in
    samples that ran out of iterations), 1.2 this way (with :meth:`_Moves.step`).

    The provider's task Jacobians are taken afresh only once the posture has moved
    :data:`JACOBIAN_REFRESH_RAD` from where they were; a task within its tolerance asks for no change.
    """
    arm = character.arms[sensors.arm.side]
    rot_tol, sw_tol = math.radians(plan.orientation_tol_deg), math.radians(plan.swivel_tol_deg)
    zero = np.zeros(arm.n)
    fast = character.fast
    steps = its = 0
    best = math.inf
    stalls = 0
    _, R, sw = sensors.sense()
    while its < iters:
        if cache[0] is None or float((q - cache[0]) @ (q - cache[0])) > JACOBIAN_REFRESH_RAD**2:
            cache[:] = [q, provider.task_jacobians(character, arm, q), {}]
        J1, J_rot, J_sw = cache[1]
        if sw_t is not None and (J_sw is None or not np.isfinite(J_sw).all()):
            sw_t = None  # a straight arm has no swivel
        w = []
        left = 0.0  # the lower tasks' errors, in tolerances
        if R_t is not None:
            er = rotation_error(R_t, R)
            a = math.sqrt(float(er @ er))
            w.append(plan.orientation_gain * er if a > rot_tol else np.zeros(3))
            left = max(left, a / rot_tol) if a > rot_tol else left
        if sw_t is not None:
            d = 0.0 if math.isnan(sw) else wrap(sw_t - sw)
            w.append(np.array([plan.swivel_gain * d if abs(d) > sw_tol else 0.0]))
            left = max(left, abs(d) / sw_tol) if abs(d) > sw_tol else left
        if left < best - 0.1:
            best, stalls = left, 0
        elif left > 0.0:
            stalls += 1
        if left > 0.0 and stalls < LOWER_TASK_PATIENCE and its < iters - POSITION_ONLY_ITERS:
            which = (R_t is not None, sw_t is not None)
            if which not in cache[2]:
                cache[2][which] = PriorityStep(J1, [J for J, on in zip((J_rot, J_sw), which, strict=True) if on],
                                               plan.secondary_lambda)
            q = clip(q + cache[2][which].step(zero, w, plan.secondary_max_step), box[0], box[1])
            fast.set_arm_positions(arm.side, q)
            s = fast.end_point(arm.side)
            its += 1
        elif float((target - s) @ (target - s)) <= tol * tol:
            break  # all within tolerance, or the lower tasks gain under a tenth of a tolerance (out of reach, limits)
        q, s, gain, k, n = _position_steps(character, provider, arm, q, s, target, gain, tol, g_floor, loop, box,
                                           moves, iters - its)
        steps += k
        its += n
        _, R, sw = sensors.sense()  # the hand frame and swivel where the position's steps left them
    return q, gain, steps


def _rotation_targets(grid: np.ndarray, times: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` hand frame targets at ``grid`` ``(T,)`` s from ``rotations`` ``(K, 3, 3)`` at ``times``
    ``(K,)``: slerp between the two around each time, NaN where either is NaN."""
    from scipy.spatial.transform import Rotation

    rot = np.asarray(rotations, dtype=np.float64)
    out = np.full((len(grid), 3, 3), np.nan)
    valid = np.isfinite(rot.reshape(len(rot), -1)).all(axis=1)
    if len(rot) == 1:
        if valid[0]:
            out[:] = rot[0]
        return out
    k = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    frac = np.clip((grid - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    ok = valid[k] & valid[k + 1]
    if ok.any():
        safe = np.where(valid[:, None, None], rot, np.eye(3))
        a, b = Rotation.from_matrix(safe[k[ok]]), Rotation.from_matrix(safe[k[ok] + 1])
        out[ok] = (a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * frac[ok, None])).as_matrix()
    return out


def _swivel_targets(grid: np.ndarray, times: np.ndarray, swivel: np.ndarray) -> np.ndarray:
    """``(T,)`` rad swivel targets at ``grid`` from ``swivel`` ``(K,)`` at ``times``: the short way round
    between the two around each time, NaN where either is NaN."""
    sw = np.asarray(swivel, dtype=np.float64)
    if len(sw) == 1:
        return np.full(len(grid), sw[0])
    k = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    frac = np.clip((grid - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    d = np.angle(np.exp(1j * (sw[k + 1] - sw[k])))
    return np.angle(np.exp(1j * (sw[k] + frac * d)))


SATURATION_PASSES = 4
"""Most passes of :func:`saturated_torques` (each adds the joints that the last one pushed past their limits)."""


def saturated_torques(M: np.ndarray, acc: np.ndarray, h: np.ndarray, tau_max: np.ndarray) -> np.ndarray:
    """Computed torques ``M acc + h`` ``(n,)`` N·m, consistent with the joints that saturate.

    A joint whose torque is clipped at ``tau_max`` does not get its acceleration; the joints it is coupled
    to through ``M`` ``(n, n)`` would otherwise be given torques for a motion that does not happen (the
    waist saturating under a fast trunk while the arms are driven as if it followed). The saturated joints'
    accelerations are those their clipped torques give, ``M_ss^-1 (tau_s - h_s - M_su acc_u)``, and the
    others' torques are recomputed for them; a joint that this pushes past its limit joins the saturated
    set, for at most :data:`SATURATION_PASSES` passes (then plain clipping).
    """
    tau = M @ acc + h
    sat = np.abs(tau) > tau_max
    if not sat.any():
        return tau
    for _ in range(SATURATION_PASSES):
        tau_s = np.clip(tau[sat], -tau_max[sat], tau_max[sat])
        free = ~sat
        acc_s = np.linalg.solve(M[np.ix_(sat, sat)], tau_s - h[sat] - M[np.ix_(sat, free)] @ acc[free])
        tau = np.empty_like(tau)
        tau[sat] = tau_s
        tau[free] = M[np.ix_(free, sat)] @ acc_s + M[np.ix_(free, free)] @ acc[free] + h[free]
        over = free & (np.abs(tau) > tau_max)
        if not over.any():
            return tau
        sat |= over
    return np.clip(tau, -tau_max, tau_max)


class PathFollower:
    """Both arms on their planned paths at the physics rate, by computed torque (see the module doc).

    The desired states are sampled once for every step of the simulation (``t0 + k dt``, k = 0..n_steps);
    an arm without a path holds the posture it starts in. The body's joints (``character.body_dofs``: the
    waist and neck, then a model's held DoFs) follow ``body``, their desired ``(q, qd, qdd)``, each ``(n_steps + 1, len(body_dofs))``
    rad (rad/s, rad/s^2) on the same steps (:func:`pipeline.sim.trunk.body_targets`), by the same law in
    the same block of the mass matrix; with ``body`` None they hold the posture they start in. The finger
    DoFs of ``fingers`` (:func:`pipeline.sim.hands.finger_drive`, on the same steps) follow theirs by the same
    law, their joint springs given back; the other fingers stay passive.

    Attributes:
        tau: ``(n_dofs,)`` N·m, the generalized forces of the last step (zero outside the driven joints).
        k: steps taken.
    """

    def __init__(
        self, character: Character, paths: Mapping[str, JointPath], t0: float, n_steps: int, *,
        bandwidth_hz: float, max_joint_velocity: float,
        body: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        fingers: FingerDrive | None = None,
        dynamics: LearnedDynamics | None = None,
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
            tau_max.append(character.body_torque_limits)
        self._springs = None
        if fingers is not None:
            parts.append((fingers.q, fingers.qd, fingers.qdd))
            at = len(self.dofs) + np.arange(len(fingers.dofs))
            self.dofs = np.concatenate([self.dofs, fingers.dofs])
            tau_max.append(fingers.tau_max)
            # DART's finger springs and dampers pull towards neutral: the servo gives back what they take.
            self._springs = (at, fingers.dofs, fingers.stiffness, fingers.damping, fingers.rest)
        # C-contiguous float64 (int64 for the DoFs), as the compiled kernels take them.
        self._q_d, self._qd_d, self._qdd_d = (np.ascontiguousarray(np.concatenate([p[j] for p in parts], axis=1),
                                                                   dtype=np.float64) for j in range(3))
        self.dofs = np.ascontiguousarray(self.dofs, dtype=np.int64)
        self._tau_max = np.ascontiguousarray(np.concatenate(tau_max), dtype=np.float64)
        w = 2.0 * math.pi * bandwidth_hz
        m = len(self.dofs)
        # Per unit inertia (M(q) scales them), as vectors: numpy multiplies two arrays in half the time it takes
        # to multiply one by a Python float, and these run at every physics step.
        self._kp, self._kd, self._ki = (np.full(m, g) for g in triple_pole_gains(1.0, bandwidth_hz))
        self._dt = np.full(m, character.dt)
        # Anti-windup: the integral (rad·s) may ask for at most w^2 rad/s^2 of acceleration.
        self._i_bound = w * w / self._ki
        self._i_lower = -self._i_bound
        self._integral = np.zeros(m)
        self._e = np.zeros(m)
        # A writable copy: numba types a read-only array apart, and would compile (or load) a second version of
        # the kernel inside the first track instead of the one kernels.py warms.
        self._watched = np.array(character.speed_watched, dtype=np.float64)
        self._max_speed2 = self.max_joint_velocity**2
        self._ix = np.ix_(self.dofs, self.dofs)
        self._acc = np.zeros(character.n_dofs)
        self.tau = np.zeros(character.n_dofs)
        self.k = 0
        self._learned = None
        if dynamics is not None:
            Q = np.broadcast_to(q_now, (len(t), character.n_dofs)).copy()
            QDD = np.zeros_like(Q)
            Q[:, self.dofs], QDD[:, self.dofs] = self._q_d, self._qdd_d
            ff, m, inertia, at, w = path_feedforward(dynamics, Q, QDD)
            where = {int(d): i for i, d in enumerate(self.dofs)}
            # Per step: the feed-forward (N·m) and the identified inertia diagonal (kg·m^2) of every driven DoF;
            # at the feed-forward's own instants (``at``, ``w`` the share of the next one at each step), the learned
            # inertia matrix over the DoFs it covers, the feedback's gain matrix (``pos``: those DoFs in self.dofs).
            pos = np.array([where.get(int(d), -1) for d in dynamics.block_dofs], dtype=np.int64)
            keep = pos >= 0
            self._learned = (ff[:, self.dofs], m[:, self.dofs], inertia[:, keep][:, :, keep], pos[keep], at, w)

    def _errors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The state (checked), then the driven DoFs' position and velocity errors on this step's desired state
        (rad, rad/s), with the integral advanced and bounded: ``(q (n_dofs,), qd (n_dofs,), e, ed)``."""
        ch, k, fast = self.ch, self.k, self._fast
        q_all = fast.positions()
        qd_all = fast.velocities()
        check_state(q_all, qd_all * ch.speed_watched, self.max_joint_velocity, ch.dof_names)
        e = self._q_d[k] - q_all[self.dofs]
        ed = self._qd_d[k] - qd_all[self.dofs]
        self._integral += e * self._dt
        clip(self._integral, self._i_lower, self._i_bound, out=self._integral)
        return q_all, qd_all, e, ed

    def _apply(self, tau_a: np.ndarray) -> None:
        """Apply the driven DoFs' torques ``tau_a`` (N·m; zero on the others) and take DART's step."""
        tau = np.zeros(self.ch.n_dofs)
        tau[self.dofs] = tau_a
        self.tau = tau
        self._fast.set_forces(tau)
        self._fast.step()
        self.k += 1

    def step(self) -> None:
        """One physics step: the computed torques (or the learned variants' PID), clipped, then DART's step."""
        if self._learned is not None:
            self._step_learned()
            return
        fast, dofs = self._fast, self.dofs
        q_all = fast.positions()
        qd_all = fast.velocities()
        # The state's check, the errors, the integral and the law's accelerations in one compiled call
        # (pipeline/sim/kernels.py: numpy's per-call cost in the caches DART leaves was a quarter of a step).
        if not self._accelerations(q_all, qd_all, self._max_speed2):
            ch = self.ch
            check_state(q_all, qd_all * ch.speed_watched, self.max_joint_velocity, ch.dof_names)  # names the culprit
            # Not raised: the compiled sum's rounding at the bound; numpy's check passed, so the law goes on.
            self._accelerations(q_all, qd_all, math.inf)
        # One recursive Newton-Euler pass gives M acc + h for the driven joints (the others' accelerations
        # zero: the fingers are passive springs); the mass matrix is built only where a joint saturates.
        tau, saturated = driven_torques(fast.inverse_dynamics(self._acc), dofs, self._tau_max)
        if self._springs is not None or saturated:
            tau_a = tau[dofs]
            if self._springs is not None:
                at, fd, k_s, d_s, rest = self._springs
                tau_a[at] += k_s * (q_all[fd] - rest) + d_s * qd_all[fd]
            if (np.abs(tau_a) > self._tau_max).any():
                acc = self._acc[dofs]
                m = fast.mass_matrix()[self._ix]
                tau_a = saturated_torques(m, acc, tau_a - m @ acc, self._tau_max)
                # Conditional integration (anti-windup): a joint held at its torque limit does not integrate its
                # error. Without it a weak arm (a robot's 40 N·m shoulder at a capture's start) winds the
                # integral up while it lags, then swings past its path at the limits and never settles.
                sat = np.abs(tau_a) >= self._tau_max
                if sat.any():
                    self._integral[sat] -= self._e[sat] * self._dt[sat]
            tau[dofs] = tau_a
        self.tau = tau
        fast.set_forces(tau)
        fast.step()
        self.k += 1

    def _accelerations(self, q_all: np.ndarray, qd_all: np.ndarray, max_speed2: float) -> bool:
        """:func:`~pipeline.sim.kernels.follower_accelerations` at this step: the law's accelerations into
        ``self._acc``, the errors into ``self._e``, the integral advanced; False (nothing written) where the
        state ``q_all``, ``qd_all`` ``(n_dofs,)`` rad, rad/s is not finite or faster than ``sqrt(max_speed2)``."""
        return follower_accelerations(self.k, q_all, qd_all, self._watched, max_speed2, self._q_d, self._qd_d,
                                      self._qdd_d, self.dofs, self._integral, self._i_lower, self._i_bound, self._kp,
                                      self._kd, self._ki, self._dt, self._acc, self._e)

    def _step_learned(self) -> None:
        """One physics step of ``track.dynamics = learned | pid``: per-joint PID on the identified inertias plus
        the learned feed-forward (see the class doc); no DART dynamics is called."""
        k = self.k
        _, _, e, ed = self._errors()
        ff, m, inertia, pos, at, w = self._learned
        acc = self._kd * ed + self._kp * e + self._ki * self._integral
        tau_a = ff[k] + m[k] * acc
        j, wk = at[k], w[k]
        block = inertia[j] if wk == 0.0 else (1.0 - wk) * inertia[j] + wk * inertia[j + 1]
        tau_a[pos] = ff[k][pos] + block @ acc[pos]
        clip(tau_a, -self._tau_max, self._tau_max, out=tau_a)
        sat = np.abs(tau_a) >= self._tau_max
        if sat.any():
            self._integral[sat] -= e[sat] * self._dt[sat]  # conditional integration, as in step()
        self._apply(tau_a)
