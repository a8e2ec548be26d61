"""The DSMC's direction provider: the learned sensory-motor map in the Jacobian's place (dsmc.md §2.2, step 4).

The map answers ξ = [q_arm (rad), ds (unit 3-vector, world frame)] with a unit joint direction and
the task-space gain of a unit joint step (m/rad). It is learned on one arm; the other arm, a mirror
image about the sagittal x-z plane, reuses it by mirroring the query direction (``y -> -y``) and its
posture by the character's per-DoF mirror signs (``Character.mirror_signs``: all +1 for the built-in
arms, whose joint-angle conventions are mirrored; -1 on a robot's roll and yaw joints, whose axes are
not), the answer's joint direction mirrored back by the same signs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.canonical import SIDES
from pipeline.errors import ConfigError
from pipeline.grnn import GRNNRegressor
from pipeline.sim.body_schema import BodySchema
from pipeline.sim.character import Arm, Character
from pipeline.sim.kinematics import arm_sensors

REFINE_DAMPING = 0.075
"""Damping of :meth:`DSMCDirection.refined`'s correction, m/rad per metre of arm length: on the H1-2's reach
benchmark (100 targets) 0.03, 0.075 and none at all fail alike (17, 14, 15 of 100; 42 without the correction)."""

MIRROR = np.array([1.0, -1.0, 1.0])
"""The sagittal (x-z plane) mirror, diagonal: a direction seen by one arm is ``MIRROR * d`` for the other."""


def mirror_direction(side_from: str, side_to: str, d: np.ndarray) -> np.ndarray:
    """A world direction seen by the ``side_from`` arm, as the mirror-image ``side_to`` arm sees it.

    The arms are mirror images about the sagittal x-z plane with the same joint-angle conventions
    (a positive angle is the same anatomical motion on both sides), so the left arm at posture q moves
    its hand along ``d`` exactly when the right arm at the same q moves its hand along
    ``diag(1, -1, 1) d``: a map learned on one arm answers the other's query ``[q, mirror(d)]``, and its
    joint direction applies unchanged. (World frame = torso frame: a fixed, unrotated torso.)

    Args:
        side_from, side_to: ``"left"`` or ``"right"``.
        d: ``(3,)`` or ``(N, 3)`` directions (any length; unit for map queries).

    Returns:
        a new array of ``d``'s shape: ``d`` with y negated if the sides differ, else a copy.
    """
    for s in (side_from, side_to):
        if s not in SIDES:
            raise ValueError(f"side must be one of {', '.join(SIDES)}, got {s!r}")
    d = np.array(d, dtype=np.float64)
    if d.shape[-1:] != (3,) or d.ndim > 2:
        raise ValueError(f"d must be (3,) or (N, 3), got {d.shape}")
    return d * MIRROR if side_from != side_to else d


def mirror_coordinates(character: Character, side_from: str, side_to: str) -> np.ndarray:
    """``(n_arm,)`` of +-1: the ``side_from`` arm at posture q is the mirror image of the ``side_to`` arm at
    ``S q`` (and a joint step mirrors the same way); all 1 where the sides are equal.

    Raises:
        ConfigError: the character's arms are no mirror images (``Character.mirror_signs`` is None), so a
            map learned on one cannot serve the other (naming the character file).
    """
    n = character.arm(side_from).n
    if side_from == side_to:
        return np.ones(n)
    if character.mirror_signs is None:
        raise ConfigError(character.source or character.name,
                          f"its arms are not mirror images (their joint axes or end points differ), so a map learned on "
                          f"the {side_to} arm cannot serve the {side_from} arm; track the {side_to} arm alone")
    return np.asarray(character.mirror_signs, dtype=np.float64)



@dataclass
class DSMCDirection:
    """Direction provider backed by a fitted :class:`GRNNRegressor` (dsmc.md §2.2 and §3.6).

    Attributes:
        model: the map, inputs ``(n_arm + 3)``, outputs ``(n_arm,)``.
        side: the arm the map was learned on.
        low_confidence: ticks whose neighbours disagreed (confidence below the model's threshold).
            On those the previous tick's direction is kept (the nearest neighbour's on the first).
        queries: how many map queries were made (one per tick, both arms in one batch).
        use_map_gain: step with the map's predicted task-space gain; otherwise the loop's online
            estimate from the measured motion. The stored gains are |ds|/|dq| of *random* joint
            steps, whose null-space part the map's direction lacks, so they underestimate the gain
            along the map's answer (about 0.2 against 0.55 m/rad on paper6dof): steps come out too
            large and the hand oscillates around the target.
        search_eps: approximate neighbour search (see :meth:`GRNNRegressor.predict_full`); 0 is exact.
        refine: correct each answer's hand motion with the body schema's learned position Jacobian
            (:meth:`refined`, ``track.dsmc.refine``); off, the map's answer is used as it is.
    """

    model: GRNNRegressor
    side: str = "right"
    name: str = "dsmc"
    low_confidence: int = 0
    queries: int = 0
    use_map_gain: bool = False
    search_eps: float = 0.0
    schema: BodySchema | None = None
    refine: bool = False
    _previous: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.refine and self.schema is None:
            raise ValueError("track.dsmc.refine needs the map's body schema (a map learned with its senses)")

    def reset(self) -> None:
        self._previous.clear()

    def task_jacobians(
        self, character: Character, arm: Arm, q_arm: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The Jacobians the arm regresses on what it sensed while exploring
        (:meth:`pipeline.sim.body_schema.BodySchema.jacobians`) around ``q_arm``, where it senses its hand
        frame and swivel now (forward kinematics, no derivative of it): hand position ``(3, n)``, hand
        rotation ``(3, n)``, swivel ``(1, n)`` or None."""
        if self.schema is None:
            raise ValueError("this DSMC map carries no body schema: it cannot follow a hand orientation or swivel")
        _, R, sw = arm_sensors(character, arm.side).sense()
        signs = None if arm.side == self.schema.side else mirror_coordinates(character, arm.side, self.schema.side)
        return self.schema.jacobians(arm.side, q_arm, R, sw, signs=signs)


    def direction(
        self, character: Character, arm: Arm, q_arm: np.ndarray, ds: np.ndarray
    ) -> tuple[np.ndarray, float | None]:
        return self.direction_batch(character, [arm], [q_arm], [ds])[0]

    def direction_batch(
        self,
        character: Character,
        arms: Sequence[Arm],
        q_arms: Sequence[np.ndarray],
        dss: Sequence[np.ndarray],
    ) -> list[tuple[np.ndarray, float | None]]:
        """One map query for every arm at once: ``(u (n_arm,), gain m/rad or None)`` per arm."""
        # mirror_direction's and mirror_coordinates' arithmetic, unchecked: this runs every kinematic tick.
        signs = [None if arm.side == self.side else mirror_coordinates(character, arm.side, self.side) for arm in arms]
        rows = [
            np.concatenate((q, d) if S is None else (q * S, d * MIRROR))
            for S, q, d in zip(signs, q_arms, dss, strict=True)
        ]
        X = rows[0][None] if len(rows) == 1 else np.vstack(rows)
        y, fallback, gain = self.model.predict_direction(X, eps=self.search_eps, gain=self.use_map_gain)
        self.queries += 1
        out = []
        for i, arm in enumerate(arms):
            u = y[i] if signs[i] is None else y[i] * signs[i]
            if fallback[i]:
                self.low_confidence += 1
                u = self._previous.get(arm.side, u)
            self._previous[arm.side] = u
            if self.refine:
                u = self.refined(character, arm, q_arms[i], dss[i], u)
            g = None if gain is None else float(gain[i])
            out.append((u, g if g is not None and np.isfinite(g) and g > 0 else None))
        return out

    def refined(self, character: Character, arm: Arm, q_arm: np.ndarray, ds: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The map's answer ``u`` ``(n,)`` with its hand motion turned onto ``ds`` (unit, world) by the body schema.

        The map's answer averages the unit joint steps of its K neighbours, whose postures and hand
        directions spread around the query; where the arm's gain differs much between directions (the H1-2
        is within 0.06 m/rad of a singular posture in half of its central postures) that average moves the
        hand tens of degrees off ``ds``. The body schema's learned Jacobian ``J`` (a local regression on the
        end points sensed at the explored postures nearest ``q_arm``, :meth:`BodySchema.position_jacobian`;
        no analytic Jacobian) predicts the motion ``v = J u``; the least change of ``u`` that turns it onto
        ``ds`` at the same speed, weighted by each joint's distance from its limits as the active learner's
        exploration is (``H = diag(h)``), ``H J^T (J H J^T + lambda^2 I)^-1 (|v| ds - v)`` with ``lambda`` =
        :data:`REFINE_DAMPING` times the arm length, is added. What the map's answer does in ``J``'s null
        space (the active learner's keeping away from the limits) stays.
        """
        signs = None if arm.side == self.schema.side else mirror_coordinates(character, arm.side, self.schema.side)
        J = self.schema.position_jacobian(arm.side, q_arm, signs=signs)
        v = J @ u
        lam = REFINE_DAMPING * arm.length
        # Joint-limit-aware, as the active learner's exploration (dsmc.md 4.2): a joint near a limit takes less
        # of the correction (an unlimited one its full share). Without it the serve's right arm ends 47.7% off.
        span = arm.upper - arm.lower
        h = np.where(np.isfinite(span), np.minimum(q_arm - arm.lower, arm.upper - q_arm) / (0.5 * span), 1.0) + 0.05
        JW = J * h
        return u + JW.T @ np.linalg.solve(JW @ J.T + lam * lam * np.eye(3), math.sqrt(float(v @ v)) * ds - v)
