"""The character's anatomical points and frames (pipeline/sim/figure.py) against DART's own, and the posture
metrics on a real simulated run against channels made from the character's own figure."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES
from scipy.spatial.transform import Rotation

from pipeline import anatomy, metrics, run
from pipeline.canonical import ARM_LANDMARKS
from pipeline.config import Config
from pipeline.sim.character import Character
from pipeline.sim.figure import figure, figure_at, figure_spec, select_poses
from pipeline.sim.spec import load_spec, resolve_character_path


def _recorded(ch: Character) -> np.ndarray:
    """``(B, 7)`` the character's body poses as the tracker records them (world [x, y, z, qx, qy, qz, qw])."""
    T = ch.body_transforms()
    return np.concatenate([T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]).as_quat()], axis=1)


def _postures(ch: Character, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Q = np.tile(ch.neutral, (n, 1))
    for side in ch.sides:
        arm = ch.arms[side]
        Q[:, arm.dofs] = rng.uniform(arm.lower, arm.upper, size=(n, arm.n))
    return Q


def _joint_centre(ch: Character, joint: str) -> np.ndarray:
    j = ch.skeleton.getJoint(joint)
    return (j.getChildBodyNode().getWorldTransform().matrix() @ j.getTransformFromChildBodyNode().matrix())[:3, 3]


@pytest.mark.parametrize("name", ["default", "paper6dof"])
def test_points_are_the_characters_own_joint_centres_and_end_point(name):
    ch = Character.load(name)
    spec = figure_spec(ch)
    Q = _postures(ch, 6, seed=1)
    poses, want = [], {s: [] for s in ch.sides}
    saved = ch.positions()
    for q in Q:
        ch.set_positions(q)
        poses.append(select_poses(spec, ch.body_names, _recorded(ch)[None])[0])
        for s in ch.sides:
            arm = ch.arms[s]
            want[s].append([_joint_centre(ch, arm.joint_names[0]), _joint_centre(ch, f"{s}_elbow"),
                            _joint_centre(ch, arm.joint_names[-1]), ch.end_point(s)])
    ch.set_positions(saved)
    arms, body = figure(spec, np.arange(len(Q)) * 0.1, np.array(poses))
    for s in ch.sides:
        assert arms[s].landmarks.shape == (len(Q), 4, 3)
        np.testing.assert_allclose(arms[s].landmarks, np.array(want[s]), rtol=0, atol=1e-9)
        # the swivel is anatomy's, from the same points (the torso frame is the world's axes here)
        sw, ok = anatomy.swivel(*(np.array(want[s])[:, k] for k in range(3)))
        np.testing.assert_array_equal(arms[s].swivel_valid, ok)
        np.testing.assert_allclose(arms[s].swivel[ok], sw[ok], atol=1e-9)
        R = arms[s].hand_rotation
        np.testing.assert_allclose(np.einsum("fji,fjk->fik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        distal = np.array(want[s])[:, 3] - np.array(want[s])[:, 2]
        np.testing.assert_allclose(R[:, :, 0], distal / np.linalg.norm(distal, axis=1)[:, None], atol=1e-12)
    # the torso is welded and the neck rigid: torso rel. pelvis and head rel. torso are the identity
    np.testing.assert_allclose(body.torso, np.broadcast_to(np.eye(3), body.torso.shape), atol=1e-12)
    np.testing.assert_allclose(body.head, np.broadcast_to(np.eye(3), body.head.shape), atol=1e-12)
    assert body.torso_valid.all() and body.head_valid.all()


def test_hand_frame_radial_cues_at_the_zero_posture(default):
    """Arms hanging, thumbs forward: the hand's x points down and the palm-across (``pair``) y forward; the
    thumb's base lies palmar of that, by atan(0.12 / 0.25) of the builder's layout."""
    spec = figure_spec(default)
    ch = default.clone()
    ch.set_positions(np.zeros(ch.n_dofs))
    poses = select_poses(spec, ch.body_names, _recorded(ch)[None])
    pair, _ = figure(spec, np.zeros(1), poses, {"left": "pair", "right": "pair"})
    thumb, _ = figure(spec, np.zeros(1), poses, {"left": "thumb", "right": "thumb"})
    for s in ("left", "right"):
        R = pair[s].hand_rotation[0]
        np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)
        assert pair[s].radial_cue == "pair" and thumb[s].radial_cue == "thumb"
        angle = anatomy.geodesic_deg(R, thumb[s].hand_rotation[0])
        assert angle == pytest.approx(math.degrees(math.atan2(0.12, 0.25)), abs=1e-6)


def test_points_are_in_the_torso_fixed_frame_when_the_torso_moves(default):
    """A free root moved and turned: the arm's points in the torso-fixed frame are those of the welded
    character at the same arm posture (T_torso_neutral @ inv(T_torso(t)))."""
    spec_free = dataclasses.replace(load_spec(resolve_character_path("default")), root="free")
    free = Character(spec_free, name="free")
    spec_f, spec_w = figure_spec(free), figure_spec(default)
    Q = _postures(default, 4, seed=2)
    rng = np.random.default_rng(3)
    Qf = np.tile(free.neutral, (len(Q), 1))
    for side in default.sides:
        Qf[:, free.arms[side].dofs] = Q[:, default.arms[side].dofs]
    Qf[:, free.root_dofs[:3]] = rng.normal(scale=0.4, size=(len(Q), 3))
    Qf[:, free.root_dofs[3:]] = rng.normal(scale=0.3, size=(len(Q), 3))
    t = np.arange(len(Q)) * 0.1
    arms_f, body_f = figure_at(free, spec_f, t, Qf, t)
    arms_w, _ = figure_at(default, spec_w, t, Q, t)
    for s in default.sides:
        np.testing.assert_allclose(arms_f[s].landmarks, arms_w[s].landmarks, atol=1e-9)
        np.testing.assert_allclose(arms_f[s].hand_rotation, arms_w[s].hand_rotation, atol=1e-9)
        np.testing.assert_allclose(arms_f[s].swivel, arms_w[s].swivel, atol=1e-9)
    # the whole body turned with its root: no pelvis, so the torso stays at identity relative to it
    np.testing.assert_allclose(body_f.torso, np.broadcast_to(np.eye(3), body_f.torso.shape), atol=1e-9)


_LINK = ('<link name="{0}"><inertial><origin xyz="0 0 -0.1"/><mass value="1.0"/>'
         '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>')
_JOINT = ('<joint name="{0}" type="revolute"><parent link="{1}"/><child link="{2}"/><origin xyz="{3}"/>'
          '<axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="10"/></joint>')


def test_a_model_files_arm(tmp_path):
    """A one-armed URDF: the landmarks are still its joint centres and end point; no head, no radial cue but
    the hand body's x axis, the torso frame the world's axes."""
    links = "".join(_LINK.format(n) for n in ("base", "upper", "fore", "hand"))
    joints = (_JOINT.format("shoulder", "base", "upper", "0 0 1.0") + _JOINT.format("elbow", "upper", "fore", "0 0 -0.3")
              + _JOINT.format("wrist", "fore", "hand", "0 0 -0.25"))
    (tmp_path / "arm.urdf").write_text(f'<?xml version="1.0"?><robot name="arm">{links}{joints}</robot>')
    (tmp_path / "arm.yaml").write_text("model: arm.urdf\nroot: fixed\narms:\n  right:\n    shoulder: base\n"
                                       "    joints: [shoulder, elbow, wrist]\n    end_effector: hand\n"
                                       "    end_offset: [0, 0, -0.1]\n")
    ch = Character.load(tmp_path / "arm.yaml")
    spec = figure_spec(ch)
    Q = _postures(ch, 3, seed=4)
    t = np.arange(3) * 0.1
    arms, body = figure_at(ch, spec, t, Q, t)
    for f, q in enumerate(Q):
        ch.set_positions(q)
        want = [_joint_centre(ch, j) for j in ("shoulder", "elbow", "wrist")] + [ch.end_point("right")]
        np.testing.assert_allclose(arms["right"].landmarks[f], want, atol=1e-9)
    assert arms["right"].hand_rotation_valid.all() and not body.head_valid.any()
    np.testing.assert_allclose(spec.torso_frame_neutral, np.eye(3))


# ----------------------------------------------------------------------------- on a real simulated run


@pytest.fixture(scope="module")
def walk_run():
    """The walk's first 1.5 s tracked by the baseline on the default character, and its Prepared."""
    from pipeline.sim.control import make_provider
    from pipeline.track import track

    cfg = Config()
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_duration_s=1.5))
    ch = Character.load(cfg.character.name)
    pr = run.prepare(Path(SAMPLES / "cmu_12_01_walk.bvh"), cfg, ch)
    res = track(ch, make_provider("jacobian", jacobian=cfg.track.jacobian), pr.plans, cfg, "jacobian")
    assert res.status == "ok"
    return ch, pr, res


def _own_channels(ch, pr, res):
    """Channels on the capture's clock made from the simulated character's own figure (the whole capture:
    frames past the simulated span are clamped there, and must not count)."""
    t = pr.capture.time
    arms, body = figure_at(ch, figure_spec(ch), res.times, res.q, np.clip(t, res.times[0], res.times[-1]))
    arms = {s: dataclasses.replace(a, time=t) for s, a in arms.items()}
    return arms, dataclasses.replace(body, time=t)


def test_posture_metrics_are_zero_against_the_characters_own_figure(walk_run):
    ch, pr, res = walk_run
    arms, body = _own_channels(ch, pr, res)
    assert pr.capture.time[-1] > res.times[-1]  # some capture frames lie past the simulated span
    own = dataclasses.replace(pr, channels=arms, body=body)
    per_arm, whole = run._posture_metrics(res, own, ch, figure_spec(ch))
    assert set(per_arm) == set(pr.plans) == {"left", "right"}
    for s, m in per_arm.items():
        for key in ("swivel_deg_median", "swivel_deg_rms", "hand_orientation_deg_median", "hand_orientation_deg_rms"):
            assert m[key] == pytest.approx(0.0, abs=1e-5), (s, key)  # arccos resolves ~1e-6 deg near 0
        assert set(m["landmark_error_mm"]) == set(ARM_LANDMARKS)
        assert all(v == pytest.approx(0.0, abs=1e-6) for v in m["landmark_error_mm"].values())
    assert whole["mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
    assert whole["torso_deg_median"] == pytest.approx(0.0, abs=1e-5)
    assert whole["head_deg_median"] == pytest.approx(0.0, abs=1e-5)
    # The default character's self-collision measures penetration, the capture's channels aside.
    assert whole["penetration_frames_frac"] is not None and whole["penetration_max_mm"] >= 0.0

    # a known error: every captured elbow 20 mm forward, the right hand turned 10 degrees about its own
    # axis, the left swivel 0.2 rad off; the other landmarks exact.
    left, right = arms["left"], arms["right"]
    lm = left.landmarks.copy()
    lm[:, 1] += [0.02, 0.0, 0.0]
    turn = Rotation.from_rotvec([0.0, 0.0, math.radians(10.0)]).as_matrix()
    wrong = {"left": dataclasses.replace(left, landmarks=lm, swivel=left.swivel + 0.2),
             "right": dataclasses.replace(right, hand_rotation=right.hand_rotation @ turn)}
    per_arm, whole = run._posture_metrics(res, dataclasses.replace(pr, channels=wrong, body=body), ch, figure_spec(ch))
    assert per_arm["left"]["landmark_error_mm"]["elbow"] == pytest.approx(20.0, abs=1e-6)
    assert per_arm["left"]["landmark_error_mm"]["wrist"] == pytest.approx(0.0, abs=1e-6)
    assert per_arm["left"]["swivel_deg_median"] == pytest.approx(math.degrees(0.2), abs=1e-6)
    assert per_arm["right"]["hand_orientation_deg_median"] == pytest.approx(10.0, abs=1e-6)
    assert per_arm["right"]["hand_orientation_deg_rms"] == pytest.approx(10.0, abs=1e-6)
    assert per_arm["left"]["hand_orientation_deg_median"] == pytest.approx(0.0, abs=1e-5)
    assert whole["mpjpe_mm"] == pytest.approx(20.0 / 8, abs=1e-6)  # one of the two arms' eight landmarks


def test_what_the_capture_lacks_is_null(walk_run):
    ch, pr, res = walk_run
    bare = dataclasses.replace(pr, channels={}, body=None)  # no channels at all
    per_arm, whole = run._posture_metrics(res, bare, ch, figure_spec(ch))
    for m in per_arm.values():
        assert all(m[k] is None for k in ("swivel_deg_median", "swivel_deg_rms", "hand_orientation_deg_median",
                                          "hand_orientation_deg_rms"))
        assert m["landmark_error_mm"] == {k: None for k in ARM_LANDMARKS}
    # Penetration is the simulation's own (self-collision), whatever the capture has.
    assert all(v is None for k, v in whole.items() if not k.startswith("penetration"))
    arms, body = _own_channels(ch, pr, res)
    no_hand = {s: dataclasses.replace(a, hand_rotation_valid=np.zeros_like(a.hand_rotation_valid), radial_cue=None)
               for s, a in arms.items()}
    only_right = {"right": no_hand["right"]}
    per_arm, whole = run._posture_metrics(res, dataclasses.replace(pr, channels=only_right, body=None), ch,
                                          figure_spec(ch))
    assert per_arm["right"]["hand_orientation_deg_median"] is None
    assert per_arm["right"]["swivel_deg_median"] == pytest.approx(0.0, abs=1e-6)
    assert per_arm["left"]["swivel_deg_median"] is None  # the capture lacks that arm's channels
    assert whole["torso_deg_median"] is None and whole["head_deg_median"] is None
    assert whole["mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
    assert metrics.penetration_metrics(np.array([0.0, 0.006, 0.002, 0.011])) == {
        "penetration_frames_frac": 0.5, "penetration_max_mm": pytest.approx(11.0)}


def test_the_sensed_hand_frame_is_a_cues_frame_turned_by_a_constant():
    """The planner senses its hand frame with the palm's radial axis (ArmSensors); a capture's comes from
    its radial cue. Both lie on the hand body, so sensed_from_cue's C maps one onto the other at every
    posture: 0 for pair and rest (the palm's axis), the thumb's 25.6 degrees."""
    from pipeline.sim.figure import body_poses, sensed_from_cue
    from pipeline.sim.kinematics import arm_sensors

    ch = Character.load("default")
    spec = figure_spec(ch)
    rng = np.random.default_rng(1)
    Q = np.tile(np.array(ch.neutral), (5, 1))
    for side in ch.sides:
        arm = ch.arms[side]
        Q[:, arm.dofs] = rng.uniform(arm.lower, arm.upper, (5, arm.n))
    poses = body_poses(ch, spec, Q)
    for side in ch.sides:
        arm = ch.arms[side]
        _, sensed, _ = arm_sensors(ch, side).sense_many(Q[:, arm.dofs])
        for cue in ("pair", "thumb", "rest"):
            C = sensed_from_cue(ch, spec, side, cue)
            arms, _ = figure(spec, np.zeros(5), poses, {side: cue})
            np.testing.assert_allclose(arms[side].hand_rotation @ C, sensed, atol=1e-9)
        assert anatomy.geodesic_deg(sensed_from_cue(ch, spec, side, "thumb"), np.eye(3)) == pytest.approx(25.6, abs=0.1)
