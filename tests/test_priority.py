"""The lower-priority arm tasks (hand orientation, elbow swivel): the arm's senses, their Jacobians, the planner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.anatomy import geodesic_deg, hand_frame, swivel, swivel_gradient, wrapped_deg
from pipeline.config import Config
from pipeline.sim.character import Character
from pipeline.sim.control import make_provider
from pipeline.sim.kinematics import HAND_RADIAL_AXIS, arm_sensors
from pipeline.sim.plan import plan_arm


def test_the_swivel_gradient_is_the_swivels_derivative():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pts = list(rng.normal(size=(3, 3)))
        grads = swivel_gradient(*pts)
        for k in range(3):
            num = np.zeros(3)
            for i in range(3):
                d = np.zeros(3)
                d[i] = 1e-6
                hi, lo = list(pts), list(pts)
                hi[k], lo[k] = pts[k] + d, pts[k] - d
                num[i] = (swivel(*hi)[0] - swivel(*lo)[0]) / 2e-6
            np.testing.assert_allclose(grads[k], num, atol=1e-7)
    nan = swivel_gradient(np.zeros(3), np.array([0.0, 0.0, -0.3]), np.array([0.0, 0.0, -0.6]))  # a straight arm
    assert all(np.isnan(g).all() for g in nan)


@pytest.mark.parametrize("name", ["default", "paper6dof"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_the_arm_senses_what_anatomy_defines_and_the_jacobians_are_their_derivatives(name, side):
    ch = Character.load(name)
    arm = ch.arms[side]
    sensors = arm_sensors(ch, side)
    assert sensors is arm_sensors(ch, side) and sensors.has_elbow
    rng = np.random.default_rng(3)
    Q = rng.uniform(arm.lower + 0.1, arm.upper - 0.1, (6, arm.n))
    P, R, SW = sensors.sense_many(Q)
    hand = ch.skeleton.getBodyNode(arm.end_body)
    for i, q in enumerate(Q):
        ch.set_arm_positions(side, q)
        end, Rq, sw = sensors.sense()
        pts = sensors.points()
        np.testing.assert_allclose(end, ch.end_point(side), atol=1e-12)
        np.testing.assert_allclose(pts["hand"], end, atol=1e-12)
        np.testing.assert_allclose(pts["shoulder"], ch.shoulder_point(side), atol=1e-12)
        # The recipe of pipeline/anatomy.py, on the character's own points.
        radial = hand.getWorldTransform().rotation() @ HAND_RADIAL_AXIS
        np.testing.assert_allclose(Rq, hand_frame(pts["wrist"], end, radial)[0], atol=1e-12)
        np.testing.assert_allclose(sw, swivel(pts["shoulder"], pts["elbow"], pts["wrist"])[0], atol=1e-12)
        np.testing.assert_allclose(P[i], end, atol=1e-9)
        np.testing.assert_allclose(R[i], Rq, atol=1e-9)
        np.testing.assert_allclose(SW[i], sw, atol=1e-9)
        J_end, J_rot, J_sw = sensors.jacobians()
        np.testing.assert_allclose(J_end, ch.jacobian(side), atol=1e-12)
        num_rot, num_sw = np.zeros((3, arm.n)), np.zeros(arm.n)
        for k in range(arm.n):
            d = np.zeros(arm.n)
            d[k] = 1e-6
            ch.set_arm_positions(side, q + d)
            _, R1, s1 = sensors.sense()
            ch.set_arm_positions(side, q - d)
            _, R0, s0 = sensors.sense()
            num_rot[:, k] = Rotation.from_matrix(R1 @ R0.T).as_rotvec() / 2e-6
            num_sw[k] = (s1 - s0) / 2e-6
        np.testing.assert_allclose(J_rot, num_rot, atol=1e-6)
        np.testing.assert_allclose(J_sw[0], num_sw, atol=1e-6)
    # A right and a left hand at one posture are mirror images: the frame's axes mirror, z (= x × y) flips.
    if side == "left":
        M = np.diag([1.0, -1.0, 1.0])
        Pr, Rr, SWr = arm_sensors(ch, "right").sense_many(Q)
        np.testing.assert_allclose(P, Pr @ M, atol=1e-9)
        np.testing.assert_allclose(R, M @ Rr @ np.diag([1.0, 1.0, -1.0]), atol=1e-9)
        np.testing.assert_allclose(SW, -SWr, atol=1e-9)


def _reference_posture(arm, side: str) -> np.ndarray:
    """A posture away from the limits: arm raised forward, elbow and wrist bent, forearm turned."""
    q = arm.neutral.copy()
    names = list(arm.dof_names)
    for dof, deg in (("shoulder_elevation", 60), ("shoulder_rotation", 20), ("elbow_flexion", 70),
                     ("forearm_pronation", 40), ("wrist_flexion", 20)):
        if f"{side}_{dof}" in names:
            q[names.index(f"{side}_{dof}")] = np.radians(deg)
    return q


def _task(ch: Character, side: str):
    """A 3 cm circle (0.5 Hz, via-points 50 ms apart) through a known posture's end point, with that
    posture's hand frame and swivel as constant targets: ``(times, points, rotations, swivel, q_start)``."""
    arm = ch.arms[side]
    P, R, SW = arm_sensors(ch, side).sense_many(_reference_posture(arm, side)[None])
    t = np.arange(0.0, 2.0 + 1e-9, 0.05)
    a = 2 * np.pi * 0.5 * t
    pts = P[0] + 0.03 * np.stack([np.zeros_like(a), np.cos(a) - 1.0, np.sin(a)], axis=1)
    K = len(t)
    return t, pts, np.broadcast_to(R[0], (K, 3, 3)).copy(), np.full(K, SW[0]), ch.ik(side, pts[0])


def _errors(ch: Character, side: str, path, R_t: np.ndarray, sw_t: float) -> tuple[np.ndarray, np.ndarray]:
    sensors = arm_sensors(ch, side)
    _, R, sw = sensors.sense_many(path.q)
    return geodesic_deg(R, R_t), wrapped_deg(sw, sw_t)


@pytest.fixture(scope="module")
def small_map(default, tmp_path_factory):
    from pipeline.config import LearnConfig
    from pipeline.learn import load_or_learn

    model, info = load_or_learn(default, LearnConfig(samples=3000, seed=1), models_dir=tmp_path_factory.mktemp("models"))
    _MAP_FILE["path"] = info["path"]
    return model


_MAP_FILE: dict[str, str] = {}


def test_a_map_without_its_body_schema_is_refused_and_relearned(default, small_map, tmp_path):
    import shutil

    from pipeline import learn
    from pipeline.canonical import load_npz_safe
    from pipeline.config import LearnConfig
    from pipeline.errors import SchemaError

    cfg = LearnConfig(samples=3000, seed=1)
    path = tmp_path / Path(_MAP_FILE["path"]).name
    arrays = {k: np.array(v) for k, v in load_npz_safe(_MAP_FILE["path"]).items() if k != "extra_senses"}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    shutil.copy(Path(_MAP_FILE["path"]).with_suffix(".json"), path.with_suffix(".json"))
    with pytest.raises(SchemaError, match="body schema"):
        learn.load_cached_map(path, default, cfg)
    model, info = learn.load_or_learn(default, cfg, tmp_path)
    assert not info["cached"] and "refused" in info["warnings"][0]
    np.testing.assert_array_equal(model.extra_["senses"], small_map.extra_["senses"])
    again, info = learn.load_or_learn(default, cfg, tmp_path)
    assert info["cached"] and np.array_equal(again.extra_["senses"], small_map.extra_["senses"], equal_nan=True)


def _no_jacobian(*args, **kwargs):
    raise AssertionError("the DSMC took an analytic Jacobian")


@pytest.mark.parametrize("method", ["jacobian", "dsmc"])
@pytest.mark.parametrize("side", ["right", "left"])
def test_both_methods_follow_hand_orientation_and_swivel_below_the_hand_position(default, small_map, method, side,
                                                                                monkeypatch):
    """A 3 cm circle with a constant hand frame and swivel (those of a posture on it): both drop below
    2 deg (median) and 10 deg (after the first 0.2 s) from about 60 and 20 deg, the hand staying on its
    path; the DSMC, learned on the right arm, never takes a Jacobian (and drives the left arm mirrored)."""
    from pipeline.sim.kinematics import ArmSensors

    tc = Config().track
    t, pts, rot, sw, q0 = _task(default, side)
    kin = default.clone()
    provider = make_provider(method, model=small_map, model_side="right")
    if method == "dsmc":
        monkeypatch.setattr(Character, "jacobian", _no_jacobian)
        monkeypatch.setattr(ArmSensors, "jacobians", _no_jacobian)
    plain = plan_arm(kin, provider, side, t, pts, q0, tc.plan, tc.tracking, tc.kin_every)
    path = plan_arm(kin, provider, side, t, pts, q0, tc.plan, tc.tracking, tc.kin_every, rotations=rot, swivel=sw)
    rot_before, sw_before = _errors(default, side, plain, rot[0], sw[0])
    rot_after, sw_after = _errors(default, side, path, rot[0], sw[0])
    np.testing.assert_allclose(path.orientation_error_deg, rot_after, atol=1e-6)
    np.testing.assert_allclose(path.swivel_error_deg, sw_after, atol=1e-6)
    settled = path.times >= t[0] + 0.2
    assert np.median(rot_before) > 20.0 and np.median(sw_before) > 5.0  # the plain path ignores them
    assert rot_after[settled].max() < 10.0 and np.median(rot_after) < 2.0, rot_after
    assert sw_after[settled].max() < 10.0 and np.median(sw_after) < 2.0, sw_after
    # The hand position as well as without the lower tasks.
    L = default.arms[side].length
    assert np.median(path.error_m) < 0.005 * L and path.error_m.max() < 0.02 * L
    assert np.median(path.error_m) <= 2.0 * np.median(plain.error_m) + 1e-4


def test_the_learned_jacobians_approach_the_analytic_ones_on_both_arms_mirrored(default, small_map):
    """The body schema learned on the right arm gives the left arm's Jacobians through the mirror; read
    unmirrored (as if it were the left arm's own) it is far off."""
    from pipeline.sim.body_schema import BodySchema

    ch = default.clone()
    schema = BodySchema(np.asarray(small_map.X_[:, :7]), small_map.extra_["senses"], "right")
    wrong = BodySchema(schema.Q, schema.S, "left")
    rng = np.random.default_rng(9)
    for side in ("right", "left"):
        arm, sensors = ch.arms[side], arm_sensors(ch, side)
        rel, rel_wrong = [], []
        for q in rng.uniform(arm.lower + 0.2, arm.upper - 0.2, (40, arm.n)):
            ch.set_arm_positions(side, q)
            _, R, sw = sensors.sense()
            exact = sensors.jacobians()
            for learned, out in ((schema.jacobians(side, q, R, sw), rel), (wrong.jacobians(side, q, R, sw), rel_wrong)):
                out.append([np.linalg.norm(a - b) / np.linalg.norm(b) for a, b in zip(learned[:2], exact[:2], strict=True)])
        assert np.median(rel, axis=0).max() < 0.4, (side, np.median(rel, axis=0))
        if side == "left":
            assert np.median(rel_wrong, axis=0).min() > 1.0, np.median(rel_wrong, axis=0)


def test_refined_answers_move_the_hand_closer_to_the_asked_direction_on_both_arms(default, small_map, monkeypatch):
    """``track.dsmc.refine``: the body schema's position Jacobian is :meth:`BodySchema.jacobians`' position part;
    the refined answers move the hand (exact kinematics, the check's only Jacobian) closer to the asked
    direction than the map's own on both arms (the left one mirrored), without the DSMC taking a Jacobian."""
    from pipeline.config import DSMCConfig
    from pipeline.sim.kinematics import ArmSensors

    ch = default.clone()
    raw = make_provider("dsmc", model=small_map, model_side="right")
    refined = make_provider("dsmc", model=small_map, model_side="right", dsmc=DSMCConfig(refine=True))
    assert refined.refine and not raw.refine
    rng = np.random.default_rng(4)
    for side in ("right", "left"):
        arm, sensors = ch.arms[side], arm_sensors(ch, side)
        signs = None if side == "right" else np.asarray(ch.mirror_signs, float)
        before, after = [], []
        for q in rng.uniform(arm.lower + 0.2, arm.upper - 0.2, (60, arm.n)):
            d = rng.standard_normal(3)
            d /= np.linalg.norm(d)
            ch.set_arm_positions(side, q)
            _, R, sw = sensors.sense()
            np.testing.assert_allclose(refined.schema.position_jacobian(side, q, signs=signs),
                                       refined.schema.jacobians(side, q, R, sw, signs=signs)[0], atol=1e-9)
            J = ch.jacobian(side)
            with monkeypatch.context() as m:
                m.setattr(Character, "jacobian", _no_jacobian)
                m.setattr(ArmSensors, "jacobians", _no_jacobian)
                u0 = raw.direction(ch, arm, q, d)[0]
                u1 = refined.direction(ch, arm, q, d)[0]
            for u, out in ((u0, before), (u1, after)):
                v = J @ u
                out.append(np.degrees(np.arccos(np.clip(v @ d / np.linalg.norm(v), -1.0, 1.0))))
        # 3000 samples of the default character: 21.5 -> 9.5 deg (right), 26.0 -> 10.2 (left)
        assert np.median(after) < 0.6 * np.median(before), (side, np.median(before), np.median(after))
    with pytest.raises(ValueError, match="body schema"):
        type(refined)(small_map, refine=True)


def test_empty_secondary_targets_change_nothing(paper):
    tc = Config().track
    t, pts, rot, sw, q0 = _task(paper, "right")
    kin = paper.clone()
    provider = make_provider("jacobian")
    plain = plan_arm(kin, provider, "right", t, pts, q0, tc.plan, tc.tracking, tc.kin_every)
    nan = plan_arm(kin, provider, "right", t, pts, q0, tc.plan, tc.tracking, tc.kin_every,
                   rotations=np.full_like(rot, np.nan), swivel=np.full_like(sw, np.nan))
    np.testing.assert_array_equal(plain.q, nan.q)
    assert plain.iterations == nan.iterations and plain.orientation_error_deg.size == 0
