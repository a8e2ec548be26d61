"""Stage 5, track: a simulated character follows the via-point targets of both arms at 1 kHz.

One controller per method (the DSMC, or the analytic Jacobian baseline) drives both arms at once on
its own copy of the character (dsmc.md 2.5): each arm pursues its targets in time order, switching
to the next when the end point comes within ``track.via_radius_rel`` of the arm length or when the
target's time is ``track.late_s`` past, at a speed that keeps the captured timing. Between two
segments of a path (a long gap) the arm moves to the next segment's first target, unscored; before
its first target, each arm is placed there kinematically (inverse kinematics) at rest.

With ``track.loop = "planned"`` (the default) that outer loop runs first on the character's kinematics
and the body follows the joint path it makes by computed torque (pipeline/sim/plan.py); with
``"sensory"`` it runs through the dynamics, on the measured posture, as in the paper. Either way each
target is scored the same: the end point's closest approach while the target is active (the via-point
task, pipeline/sim/tasks.py: its schedule, switching rule and scoring).

Arrays: times ``(N,)`` s on the capture's clock (the first target of the capture is simulated time
0 plus its capture time); points ``(N, 3)`` m, world frame of the character (right-handed, Z up);
joint arrays ``(S, n_dofs)`` rad, rad/s and N·m in DART's DoF order.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.config import Config
from pipeline.errors import SimulationDiverged
from pipeline.sim.character import Character
from pipeline.sim.control import Controller, DirectionProvider
from pipeline.sim.plan import JointPath, PathFollower, plan_arm
from pipeline.sim.tasks import ViaPoints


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
        end_points: side -> ``(S, 3)`` m.
        body_times: ``(F,)`` s at ``run.body_hz``; body_poses ``(F, B, 7)`` world [x, y, z, qx, qy, qz, qw].
        bodies: the B body names; dof_names: the n_dofs DoF names.
        arms: side -> :class:`ArmRecord`.
        seconds: wall time of planning and simulation; steps: physics steps taken.
        loop: ``track.loop``, ``planned`` or ``sensory``.
        plan_seconds: wall time of the planning (0 for the sensory loop).
        plan_error_m: side -> ``(T,)`` m, the planned path's end point from the target path (planned loop).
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


def track(
    character: Character,
    provider: DirectionProvider,
    plans: Mapping[str, Plan],
    cfg: Config,
    method: str,
    *,
    progress: Callable[[float], None] | None = None,
) -> TrackResult:
    """Simulate ``character`` (a fresh clone is used) following ``plans`` with ``provider``.

    Args:
        character: the character; its state is not changed.
        provider: the outer loop's direction provider (DSMC map or Jacobian).
        plans: side -> :class:`Plan`; an arm without a plan holds its neutral posture.
        cfg: the config (``track`` and ``run`` sections).
        method: the name recorded (``dsmc`` or ``jacobian``).
        progress: optional callback with the fraction simulated, in [0, 1].
    """
    tc, rc = cfg.track, cfg.run
    tk = tc.tracking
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
    for side, task in tasks.items():
        arm = ch.arms[side]
        q[arm.dofs] = ch.ik(side, task.vias[0].point)
    n_steps = int(math.ceil((t_end - t0) / dt))
    planned = tc.loop == "planned"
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
        ch.set_positions(q)
        ch.set_velocities(np.zeros(ch.n_dofs))
        ctl: Controller | PathFollower = PathFollower(
            ch, paths, t0, n_steps, bandwidth_hz=tk.bandwidth_hz, kin_every=tc.kin_every,
            max_joint_velocity=tc.max_joint_velocity)
    else:
        ctl = Controller(ch, provider, tk, tc.pid, kin_every=tc.kin_every, max_joint_velocity=tc.max_joint_velocity)
        ctl.reset(q)
    plan_seconds = time.perf_counter() - wall

    rec_every = max(1, int(round(1.0 / (rc.record_hz * dt))))
    body_every = max(1, int(round(1.0 / (rc.body_hz * dt))))
    n_rec = n_steps // rec_every + 1
    n_body = n_steps // body_every + 1
    n = ch.n_dofs
    times = np.empty(n_rec)
    Q, QD, TAU = np.empty((n_rec, n)), np.empty((n_rec, n)), np.empty((n_rec, n))
    ends = {s: np.empty((n_rec, 3)) for s in ch.sides}
    body_times = np.empty(n_body)
    poses = np.empty((n_body, len(ch.body_names), 7))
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
                i_rec += 1
            if k % body_every == 0:
                body_times[i_body] = t
                poses[i_body] = _poses(ch.body_transforms())
                i_body += 1
            if k == n_steps:
                break
            ctl.step()
            if progress is not None and k % 1000 == 0:
                progress(k / n_steps)
    except SimulationDiverged as exc:
        status, error = "failed", f"{method}: simulation diverged at t = {t0 + k * dt:.3f} s: {exc}"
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
    )


def _poses(T: np.ndarray) -> np.ndarray:
    """``(B, 4, 4)`` transforms -> ``(B, 7)`` [x, y, z, qx, qy, qz, qw]."""
    from scipy.spatial.transform import Rotation

    out = np.empty((T.shape[0], 7))
    out[:, :3] = T[:, :3, 3]
    out[:, 3:] = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    return out
