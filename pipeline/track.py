"""Stage 5, track: a simulated character follows the via-point targets of both arms at 1 kHz.

One controller per method (the DSMC, or the analytic Jacobian baseline) drives both arms at once on
its own copy of the character (dsmc.md 2.5): each arm pursues its targets in time order, switching
to the next when the end point comes within ``track.via_radius_rel`` of the arm length or when the
target's time is ``track.late_s`` past, at a speed that keeps the captured timing. Between two
segments of a path (a long gap) the arm moves to the next segment's first target, unscored; before
its first target, each arm is placed there kinematically (inverse kinematics) at rest.

With ``track.loop = "planned"`` (the default) that outer loop runs first on the character's kinematics
and the body follows the joint path it makes by computed torque (pipeline/sim/plan.py); with
``"sensory"`` it runs through the dynamics, on the measured posture, as in the paper. ``track.dynamics``
says what either loop knows of the body's dynamics: DART's model, or what the character learned by
babbling (pipeline/sim/dynamics.py). Either way each
target is scored the same: the end point's closest approach while the target is active (the via-point
task, pipeline/sim/tasks.py: its schedule, switching rule and scoring).

The trunk (a character with a waist and a neck) follows ``body``, the retargeted torso and head
orientations: converted to the joints' coordinates, smoothed and followed by the same controller as
the arms (pipeline/sim/trunk.py), a robot's own waist (its file's ``waist:``) as the built-in one; a model's other
joints (a robot's legs, a waist its file does not name: ``Character.held_dofs``) are held at their neutral by that
controller too; the arms' targets and measurements are in the character's
torso-fixed frame (:meth:`Character.torso_fixed`), so a turning torso carries the hands' paths with it.

Arrays: times ``(N,)`` s on the capture's clock (the first target of the capture is simulated time
0 plus its capture time); points ``(N, 3)`` m, the character's torso-fixed frame (right-handed, Z up;
the world frame where the torso cannot move); joint arrays ``(S, n_dofs)`` rad, rad/s and N·m in
DART's DoF order.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.canonical import BodyChannels, FingerChannels
from pipeline.config import Config
from pipeline.errors import SimulationDiverged
from pipeline.sim.bodies import world_transforms
from pipeline.sim.character import Character
from pipeline.sim.control import Controller, DirectionProvider
from pipeline.sim.dynamics import LearnedDynamics, for_variant
from pipeline.sim.hands import finger_drive
from pipeline.sim.plan import JointPath, PathFollower, plan_arm
from pipeline.sim.tasks import ViaPoints
from pipeline.sim.trunk import body_targets


@dataclass(frozen=True)
class Plan:
    """One arm's targets, per segment.

    Attributes:
        side: the arm.
        segments: ``(times (K,) s, points (K, 3) m)`` per segment, the hand path's via-points in the
            character's torso-fixed frame.
        rotations: per segment ``(K, 3, 3)``, the hand frame's target at those times in the torso-fixed
            frame (:func:`pipeline.anatomy.hand_frame`), NaN rows where not captured; empty: no such channel.
        swivel: per segment ``(K,)`` rad, the elbow's swivel target (:func:`pipeline.anatomy.swivel`), NaN
            where undefined; empty: no such channel.
    """

    side: str
    segments: Sequence[tuple[np.ndarray, np.ndarray]]
    rotations: Sequence[np.ndarray] = ()
    swivel: Sequence[np.ndarray] = ()


@dataclass
class ArmRecord:
    """What one arm did.

    Attributes:
        targets: ``(K,)`` per scored target (all segments, in order): ``time`` (s), ``point`` ``(3,)``
            m, ``segment``, ``min_distance_m`` while it was active, ``closest_time_s``, ``reached``
            (within ``track.via_radius_rel`` of the arm length while active).
    """

    side: str
    targets: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class TrackResult:
    """One method's simulation of one capture.

    Attributes:
        method: ``dsmc`` or ``jacobian``.
        status: ``ok`` or ``failed``; ``error`` says why (a diverging simulation).
        times: ``(S,)`` s, capture clock, at ``run.record_hz``.
        q, qd, tau: ``(S, n_dofs)`` joint positions (rad), velocities (rad/s), torques (N·m).
        end_points: side -> ``(S, 3)`` m, torso-fixed frame (:meth:`Character.torso_fixed`).
        body_times: ``(F,)`` s at ``run.body_hz``; body_poses ``(F, B, 7)`` world [x, y, z, qx, qy, qz, qw].
        bodies: the B body names; dof_names: the n_dofs DoF names.
        arms: side -> :class:`ArmRecord`.
        seconds: wall time of planning and simulation; steps: physics steps taken.
        loop: ``track.loop``, ``planned`` or ``sensory``.
        plan_seconds: wall time of the planning (0 for the sensory loop).
        plan_error_m: side -> ``(T,)`` m, the planned path's end point from the target path (planned loop).
        penetration_m: ``(S,)`` m, at each recorded time the deepest penetration between two of the
            character's bodies (:meth:`Character.deepest_contact`: DART's contacts' ``penetrationDepth``;
            0 without contact; NaN throughout for a character without self-collision).
        penetration_pair: ``S`` strings, the two bodies of that deepest contact, ``"a|b"`` in the
            character's body order (``""`` without contact).
    """

    method: str
    status: str
    error: str
    times: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    end_points: dict[str, np.ndarray]
    body_times: np.ndarray
    body_poses: np.ndarray
    bodies: list[str]
    dof_names: list[str]
    arms: dict[str, ArmRecord]
    seconds: float
    steps: int
    loop: str = "sensory"
    plan_seconds: float = 0.0
    plan_error_m: dict[str, np.ndarray] = field(default_factory=dict)
    penetration_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    penetration_pair: list[str] = field(default_factory=list)


def track(
    character: Character,
    provider: DirectionProvider,
    plans: Mapping[str, Plan],
    cfg: Config,
    method: str,
    *,
    body: BodyChannels | None = None,
    fingers: Mapping[str, FingerChannels] | None = None,
    progress: Callable[[float], None] | None = None,
    dynamics: LearnedDynamics | None = None,
) -> TrackResult:
    """Simulate ``character`` (a fresh clone is used) following ``plans`` with ``provider``.

    Args:
        character: the character; its state is not changed.
        provider: the outer loop's direction provider (DSMC map or Jacobian).
        plans: side -> :class:`Plan`; an arm without a plan holds its neutral posture.
        cfg: the config (``track`` and ``run`` sections).
        method: the name recorded (``dsmc`` or ``jacobian``).
        body: the torso's and head's target orientations (torso in pelvis, head in torso) on the
            capture's clock; None or invalid rows: the waist and neck hold their neutral posture.
            Smoothed at ``track.trunk_cutoff_hz``. Ignored by a character without a waist or neck.
        fingers: side -> the captured finger angles, followed by that hand's finger joints in the planned
            loop (smoothed at ``track.finger_cutoff_hz``); the other hands' fingers (and every finger in the
            sensory loop) stay passive springs.
        progress: optional callback with the fraction simulated, in [0, 1].
        dynamics: the character's learned dynamics (``pipeline.learn.load_or_learn_dynamics``), which
            ``track.dynamics = learned | pid`` needs (ignored for ``model``).
    """
    tc, rc = cfg.track, cfg.run
    tk = tc.tracking
    body_dynamics = for_variant(dynamics, tc.dynamics)
    ch = character.clone()
    ch.reset()
    dt = ch.dt
    tasks = {
        s: ViaPoints(s, p.segments, radius_m=tk.via_radius_rel * ch.arms[s].length, late_s=tk.late_s, lead_s=tk.lead_s)
        for s, p in plans.items() if p.segments
    }
    if not tasks:
        raise ValueError("nothing to track: no arm has a target")
    t0 = min(task.vias[0].time for task in tasks.values())
    t_end = max(task.vias[-1].time for task in tasks.values()) + tk.late_s + 0.2
    q = ch.positions().copy()
    n_steps = int(math.ceil((t_end - t0) / dt))
    trunk = None
    if ch.body_dofs.size:
        # The trunk's targets at every step; it starts on the first, at rest, like the arms.
        trunk = body_targets(ch.trunk, body, t0 + np.arange(n_steps + 1) * dt, tc.trunk_cutoff_hz,
                             held=ch.neutral[ch.held_dofs])
        q[ch.body_dofs] = trunk[0][0]
    planned = tc.loop == "planned"
    drive = finger_drive(ch, fingers, t0 + np.arange(n_steps + 1) * dt, tc.finger_cutoff_hz) if fingers and planned else None
    if drive is not None:
        q[drive.dofs] = drive.q[0]
    for side, task in tasks.items():
        q[ch.arms[side].dofs] = _start_posture(ch, q, side, task.vias[0].point)
    paths: dict[str, JointPath] = {}
    wall = time.perf_counter()
    if planned:
        # The outer loop runs first, kinematically, on this (private) clone in the starting posture
        # (pipeline/sim/plan.py); the simulation then starts from that posture at rest.
        ch.set_positions(q)
        for side, task in tasks.items():
            q_start = q[ch.arms[side].dofs]
            p = plans[side]
            paths[side] = plan_arm(ch, provider, side, task.times(), task.points(), q_start, tc.plan, tk, tc.kin_every,
                                   rotations=np.concatenate(p.rotations) if len(p.rotations) else None,
                                   swivel=np.concatenate(p.swivel) if len(p.swivel) else None)
            if len(p.rotations) or len(p.swivel):
                # The orientation and swivel tasks turn the arm away from its position-only start: the
                # body starts where its plan does, or its first step would be a jump.
                q[ch.arms[side].dofs] = paths[side].q[0]
        ch.set_positions(q)
        ch.set_velocities(np.zeros(ch.n_dofs))
        ctl: Controller | PathFollower = PathFollower(
            ch, paths, t0, n_steps, bandwidth_hz=tk.bandwidth_hz,
            max_joint_velocity=tc.max_joint_velocity, body=trunk, fingers=drive, dynamics=body_dynamics)
    else:
        ctl = Controller(ch, provider, tk, tc.pid, kin_every=tc.kin_every, max_joint_velocity=tc.max_joint_velocity,
                         dynamics=body_dynamics)
        ctl.reset(q)
        if trunk is not None:
            ctl.set_body_path(trunk[0])
    plan_seconds = time.perf_counter() - wall

    rec_every = max(1, int(round(1.0 / (rc.record_hz * dt))))
    body_every = max(1, int(round(1.0 / (rc.body_hz * dt))))
    n_rec = n_steps // rec_every + 1
    n_body = n_steps // body_every + 1
    n = ch.n_dofs
    times = np.empty(n_rec)
    Q, QD, TAU = np.empty((n_rec, n)), np.empty((n_rec, n)), np.empty((n_rec, n))
    ends = {s: np.empty((n_rec, 3)) for s in ch.sides}
    collide = bool(ch.spec.self_collision)
    pen = np.full(n_rec, np.nan if not collide else 0.0)
    pen_pair = [""] * n_rec
    body_times = np.empty(n_body)
    poses = np.empty((n_body, len(ch.body_names), 7))
    # Only the postures are kept at the body instants; the bodies are posed after the run, batched in numpy
    # (sim.bodies.world_transforms): reading every body's transform from DART took 0.38 ms an instant, 0.3 s
    # of the wave's 25 s under the profiler.
    QB = np.empty((n_body, n))
    arms = {s: ArmRecord(s, task.records) for s, task in tasks.items()}
    if not planned:
        for task in tasks.values():
            task.start(ctl, t0)

    status, error = "ok", ""
    fast = ch.fast
    i_rec = i_body = 0
    k = 0
    try:
        for k in range(n_steps + 1):
            t = t0 + k * dt
            if not planned and k % tc.kin_every == 0:
                for side, task in tasks.items():
                    task.tick(ctl, fast.end_point(side), t)
            if k % rec_every == 0:
                times[i_rec] = t
                Q[i_rec] = fast.positions()
                QD[i_rec] = fast.velocities()
                TAU[i_rec] = ctl.tau
                for s in ch.sides:
                    ends[s][i_rec] = fast.end_point(s)
                if collide:
                    pen[i_rec], pen_pair[i_rec] = ch.deepest_contact()
                i_rec += 1
            if k % body_every == 0:
                body_times[i_body] = t
                QB[i_body] = fast.positions()
                i_body += 1
            if k == n_steps:
                break
            ctl.step()
            if progress is not None and k % 1000 == 0:
                progress(k / n_steps)
    except SimulationDiverged as exc:
        status, error = "failed", f"{method}: simulation diverged at t = {t0 + k * dt:.3f} s: {exc}"
    every_body = range(len(ch.body_names))
    for a in range(0, i_body, POSE_BLOCK):
        b = min(i_body, a + POSE_BLOCK)
        poses[a:b] = _poses(world_transforms(ch, every_body, QB[a:b]))
    if planned:
        for side, task in tasks.items():
            task.score_windows(times[:i_rec], ends[side][:i_rec])
    if progress is not None:
        progress(1.0)
    return TrackResult(
        method=method, status=status, error=error,
        times=times[:i_rec], q=Q[:i_rec], qd=QD[:i_rec], tau=TAU[:i_rec],
        end_points={s: e[:i_rec] for s, e in ends.items()},
        body_times=body_times[:i_body], body_poses=poses[:i_body], bodies=list(ch.body_names),
        dof_names=list(ch.dof_names), arms=arms, seconds=time.perf_counter() - wall, steps=k,
        loop=tc.loop, plan_seconds=plan_seconds,
        plan_error_m={s: p.error_m for s, p in paths.items()},
        penetration_m=pen[:i_rec], penetration_pair=pen_pair[:i_rec],
    )


POSE_BLOCK = 256
"""Recorded instants whose bodies are posed at once (bounds the transforms held: 256 x bodies x 4 x 4)."""


def _poses(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` transforms -> ``(..., 7)`` [x, y, z, qx, qy, qz, qw]."""
    from scipy.spatial.transform import Rotation

    out = np.empty((*T.shape[:-2], 7))
    out[..., :3] = T[..., :3, 3]
    if out.size:
        out[..., 3:] = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(*T.shape[:-2], 4)
    return out


START_TRIES = 8
"""Inverse-kinematics starts tried for an arm's first posture where the first one puts it into the body."""
START_CLEARANCE_M = 1e-3
"""Deepest contact allowed in an arm's first posture (DART pushes a body out of another at only ~1 mm/s)."""


def _start_posture(ch: Character, q: np.ndarray, side: str, target: np.ndarray) -> np.ndarray:
    """An arm posture ``(n_arm,)`` rad at ``target`` (inverse kinematics) for the start, out of the body.

    With self-collision, an inverse-kinematics solution that puts the arm into the body (the trunk or
    the other arm, as already placed in ``q``) is replaced by one from another start (the middle of the
    joint ranges, then seeded random postures): the one with the shallowest contact, among those that
    reach the target as closely as the first.
    """
    arm = ch.arms[side]
    q_arm = ch.ik(side, target)
    if not ch.spec.self_collision:
        return q_arm
    saved = ch.positions()

    def score(qa: np.ndarray) -> tuple[float, float]:
        qq = q.copy()
        qq[arm.dofs] = qa
        ch.set_positions(qq)
        depth = ch.deepest_contact()[0]
        return depth, float(np.linalg.norm(ch.end_point(side) - target))

    try:
        depth, err = score(q_arm)
        if depth <= START_CLEARANCE_M:
            return q_arm
        rng = np.random.default_rng(0)
        starts = [0.5 * (arm.lower + arm.upper)] + [arm.lower + rng.random(arm.n) * (arm.upper - arm.lower) for _ in range(START_TRIES - 1)]
        best = (depth, q_arm)
        for q0 in starts:
            cand = ch.ik(side, target, q0=q0)
            d, e = score(cand)
            if e <= max(err, 1e-3 * arm.length) + 1e-9 and d < best[0]:
                best = (d, cand)
                if d <= START_CLEARANCE_M:
                    break
        return best[1]
    finally:
        ch.set_positions(saved)
