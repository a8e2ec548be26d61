"""The tasks the controllers are set: the reach benchmark (dsmc.md 2.4, 6.1) and via-point tracking (2.5).

A task says what the arm should do and how well it did; the controllers (pipeline/sim/control.py, the
sensory loop; pipeline/sim/plan.py, the planned loop) say how. Reaching drives one arm to one target
from a start posture; tracking pursues a schedule of via-points in time order, switching to the next
when the end point comes within a radius or the target is late, and scores every target by the end
point's closest approach while it was active.

Arrays: points ``(3,)`` or ``(N, 3)`` m, world frame; postures ``(n_arm,)`` rad in the arm's DoF order;
times s (tracking: the capture's clock).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.config import ReachConfig
from pipeline.errors import SimulationDiverged
from pipeline.sim.character import Arm, Character
from pipeline.sim.control import Controller

# ---------------------------------------------------------------------------------------------
# Reaching (the paper's benchmark)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReachResult:
    """One reach: ``success``, first-passage ``time_s``, ``error_m`` at the end, the failure ``reason``
    (``""``, ``"timeout"``, ``"stagnation"``, ``"diverged: ..."``), and how many arm joints ended at a limit."""

    success: bool
    time_s: float
    error_m: float
    reason: str
    joints_at_limit: int
    ticks: int


def reach(
    controller: Controller,
    side: str,
    target: np.ndarray,
    cfg: ReachConfig,
) -> ReachResult:
    """Drive one arm's end point to ``target`` (``(3,)`` m, world) from the controller's current state.

    Success: within ``success_tol * L`` (dsmc.md 2.4). Failure: the time limit, stagnation (less than
    ``stagnation_frac * L`` of progress over ``stagnation_s``), or a diverging simulation.
    """
    ch = controller.ch
    arm = ch.arms[side]
    kin_every = controller.kin_every
    tol = cfg.success_tol * arm.length
    controller.set_target(side, target)
    n_max = int(round(cfg.time_limit_s / ch.dt))
    window = max(1, int(round(cfg.stagnation_s / (kin_every * ch.dt))))
    history: list[float] = []
    reason = "timeout"
    try:
        for _ in range(n_max):
            controller.step()
            if controller.k % kin_every == 1 or kin_every == 1:
                r = controller.loops[side].distance
                if r < tol:
                    return ReachResult(True, controller.k * ch.dt, r, "", joints_at_limits(ch, arm), controller.ticks)
                history.append(r)
                if len(history) > window and history[-window - 1] - r < cfg.stagnation_frac * arm.length:
                    reason = "stagnation"
                    break
    except SimulationDiverged as exc:
        reason = f"diverged: {exc}"
    r = float(np.linalg.norm(target - ch.end_point(side))) if "diverged" not in reason else float("nan")
    return ReachResult(False, controller.k * ch.dt, r, reason, joints_at_limits(ch, arm), controller.ticks)


def joints_at_limits(ch: Character, arm: Arm, margin: float = 0.02) -> int:
    """How many of ``arm``'s joints lie within ``margin`` rad of a limit in ``ch``'s current posture (a failed
    reach's diagnosis: a joint-limit trap)."""
    q = ch.positions()[arm.dofs]
    return int(np.sum((q <= arm.lower + margin) | (q >= arm.upper - margin)))


@dataclass(frozen=True)
class ReachProblems:
    """Seeded reaching problems: ``q0`` ``(N, n_arm)`` rad start postures, ``q_target`` ``(N, n_arm)``
    the postures whose end points are the ``targets`` ``(N, 3)`` m (world)."""

    q0: np.ndarray
    q_target: np.ndarray
    targets: np.ndarray
    protocol: str
    seed: int
    extra: dict = field(default_factory=dict)


def reach_problems(character: Character, side: str, n: int, protocol: str, seed: int) -> ReachProblems:
    """Random reachable targets (FK of random postures) and random starts (dsmc.md 6.1).

    ``central`` draws from the middle half of each joint range, ``full`` from the whole range; pairs
    whose end points lie within 5% of the arm length are redrawn. The draws depend only on the
    character, side, protocol and seed, so every controller gets the same problems.
    """
    arm = character.arms[side]
    lo, hi = arm.lower.copy(), arm.upper.copy()
    if protocol == "central":
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        lo, hi = mid - 0.5 * half, mid + 0.5 * half
    elif protocol != "full":
        raise ValueError(f"unknown protocol {protocol!r}")
    rng = np.random.default_rng(seed)
    q0s, qts, tgs = [], [], []
    have = 0
    while have < n:
        m = max(16, 2 * (n - have))
        q0 = rng.uniform(lo, hi, size=(m, len(lo)))
        qt = rng.uniform(lo, hi, size=(m, len(lo)))
        s0 = character.fk_many(side, q0)
        st = character.fk_many(side, qt)
        keep = np.linalg.norm(st - s0, axis=1) >= 0.05 * arm.length
        q0s.append(q0[keep])
        qts.append(qt[keep])
        tgs.append(st[keep])
        have += int(keep.sum())
    return ReachProblems(
        np.concatenate(q0s)[:n], np.concatenate(qts)[:n], np.concatenate(tgs)[:n], protocol, seed
    )


def wilson_interval(failures: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a failure rate (dsmc.md 6.1)."""
    if n == 0:
        return (0.0, 1.0)
    f = failures / n
    den = 1.0 + z * z / n
    centre = (f + z * z / (2 * n)) / den
    half = z * math.sqrt(f * (1 - f) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


# ---------------------------------------------------------------------------------------------
# Via-point tracking
# ---------------------------------------------------------------------------------------------


@dataclass
class Via:
    """One via-point target: ``time`` (s, capture clock), ``point`` ``(3,)`` m (world), its ``segment`` of
    the path, and its score ``record`` (see :class:`ViaPoints`)."""

    time: float
    point: np.ndarray
    segment: int
    record: dict[str, Any]


class ViaPoints:
    """One arm's via-point tracking task (dsmc.md 2.5): the schedule, the switching rule and the scores.

    The schedule holds every segment's targets in time order; a later segment's first target is where
    the arm goes during the gap before it. Each target's record (a JSON-ready dict) is ``time`` (s),
    ``point`` (m), ``segment``, ``min_distance_m`` while it was active, ``closest_time_s`` and
    ``reached`` (within ``radius_m`` while active).

    Args:
        side: the arm.
        segments: per segment, ``(times (K,) s, points (K, 3) m)``.
        radius_m: a target is reached within this distance (``track.via_radius_rel`` x arm length), m.
        late_s: a target is given up this long after its time, s.
        lead_s: each target is aimed at this much before its time (the loop's own delay), s.
    """

    def __init__(self, side: str, segments: Sequence[tuple[np.ndarray, np.ndarray]], *, radius_m: float,
                 late_s: float, lead_s: float):
        self.side = side
        self.radius_m = radius_m
        self.late_s = late_s
        self.lead_s = lead_s
        self.vias: list[Via] = []
        for j, (times, points) in enumerate(segments):
            for t, p in zip(times, points, strict=True):
                point = np.asarray(p, dtype=np.float64)
                record = {
                    "time": float(t), "point": point.tolist(), "segment": j,
                    "min_distance_m": math.inf, "closest_time_s": None, "reached": False,
                }
                self.vias.append(Via(float(t), point, j, record))
        self.active = 0
        self.t0 = 0.0

    @property
    def records(self) -> list[dict[str, Any]]:
        """Every target's score record, in schedule order."""
        return [v.record for v in self.vias]

    def times(self) -> np.ndarray:
        """``(K,)`` s, the targets' times (capture clock)."""
        return np.array([v.time for v in self.vias])

    def points(self) -> np.ndarray:
        """``(K, 3)`` m, the targets (world)."""
        return np.array([v.point for v in self.vias])

    # -- the sensory loop: the switching rule, run at each kinematic tick -------------------------
    def start(self, ctl: Controller, t0: float) -> None:
        """Aim ``ctl``'s arm at the first target; ``t0`` (s, capture clock) is controller time 0."""
        self.t0 = t0
        self.active = 0
        self._aim(ctl, self.vias[0], keep=False)

    def _aim(self, ctl: Controller, via: Via, keep: bool) -> None:
        # Aimed ahead of the capture's clock by the loop's own delay (track.tracking.lead_s).
        ctl.set_target(self.side, via.point, arrive_at=via.time - self.t0 - self.lead_s, keep_history=keep)

    def tick(self, ctl: Controller, end_point: np.ndarray, t: float) -> None:
        """Score the active target with the end point ``(3,)`` m at time ``t`` (s, capture clock), and aim
        ``ctl`` at the next target when this one is reached or late."""
        i = self.active
        via = self.vias[i]
        e = via.point - end_point
        r = math.sqrt(e @ e)
        rec = via.record
        if r < rec["min_distance_m"]:
            rec["min_distance_m"], rec["closest_time_s"] = r, t
        if r < self.radius_m:
            rec["reached"] = True
        if i + 1 < len(self.vias) and (r < self.radius_m or t > via.time - self.lead_s + self.late_s):
            nxt = self.vias[i + 1]
            # Within a segment the movement goes on; across a gap the next reach starts afresh.
            self._aim(ctl, nxt, keep=nxt.segment == via.segment)
            self.active = i + 1

    # -- the planned loop: scoring the recorded path afterwards --------------------------------------
    def score_windows(self, times: np.ndarray, ends: np.ndarray) -> None:
        """Score every target on the recorded end point ``ends`` ``(S, 3)`` m at ``times`` ``(S,)`` s.

        Target k is active from the previous target's time (the first: from the start) to its own time
        plus ``late_s``, as the outer loop that made the path pursued it; its record gets the end point's
        closest approach in that window.
        """
        start = times[0] if len(times) else 0.0
        for v in self.vias:
            lo, hi = np.searchsorted(times, [start, v.time + self.late_s], side="left")
            hi = min(max(hi, lo + 1), len(times))
            start = v.time
            if lo >= len(times):
                continue
            d = np.linalg.norm(ends[lo:hi] - v.point, axis=1)
            j = int(np.argmin(d))
            rec = v.record
            rec["min_distance_m"], rec["closest_time_s"] = float(d[j]), float(times[lo + j])
            rec["reached"] = bool(d[j] < self.radius_m)
