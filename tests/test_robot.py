"""A real humanoid's URDF as it comes (the Unitree H1-2 shipped in data/robots): loading, the held body,
the model's limits and anatomy, and a short tracking run on a bundled capture with both methods."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from dsmc_testutil import ROOT, SAMPLES

from pipeline.config import LearnConfig, load_config
from pipeline.sim.character import Character

H1_2 = ROOT / "data" / "robots" / "unitree_h1_2_handless_nomesh.urdf"
PRESET = ROOT / "configs" / "characters" / "unitree_h1_2.yaml"


def _robot_yaml(tmp: Path, **changes) -> Path:
    """The H1-2 preset, with ``changes``, written in ``tmp`` (its model path made absolute)."""
    data = yaml.safe_load(PRESET.read_text())
    data["model"] = str(H1_2)
    data.update(changes)
    p = tmp / "h1_2.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="module")
def robot(tmp_path_factory) -> Character:
    return Character.load(_robot_yaml(tmp_path_factory.mktemp("h1_2")))


def test_the_h1_2_loads_as_it_comes(robot):
    c = robot
    # The floating base (the pelvis, the URDF's root link) welded where it stands: no root DoFs.
    assert c.skeleton.getRootJoint().getType() == "WeldJoint" and c.root_dofs.size == 0
    # 6-DoF legs are held, the torso joint is the waist (tests/test_waist.py); the two 7-DoF arms are the arms.
    held = [c.dof_names[i] for i in c.held_dofs]
    assert len(held) == 12 and "torso_joint" not in held and "left_knee_joint" in held
    assert c.trunk["waist"].dof_names == ("torso_joint",)
    assert np.array_equal(c.body_dofs, np.concatenate([c.trunk["waist"].dofs, c.held_dofs]))
    assert c.arms["left"].n == c.arms["right"].n == 7
    # Limits and efforts from the URDF: left shoulder roll [-0.38, 3.4] rad, 40/40/18/18/19/19/19 N·m; knees 300.
    left = c.arms["left"]
    k = left.dof_names.index("left_shoulder_roll_joint")
    assert (left.lower[k], left.upper[k]) == pytest.approx((-0.38, 3.4))
    assert left.torque_limits.tolist() == [40, 40, 18, 18, 19, 19, 19]
    body = [c.dof_names[i] for i in c.body_dofs]
    assert c.body_torque_limits[body.index("left_knee_joint")] == 300.0 and c.body_torque_limits[0] == 200.0
    knee = c.skeleton.getDof(int(c.held_dofs[held.index("left_knee_joint")]))
    assert (knee.getPositionLowerLimit(), knee.getPositionUpperLimit()) == pytest.approx((-0.12, 2.19))
    # The anatomy from the model: the shoulder centres (nearest the pitch, roll and yaw axes) mirror each other
    # about the sagittal plane, the robot faces +X, the elbow is the elbow joint, the reach is shorter than
    # the chain (the H1-2's elbow does not straighten).
    sl, sr = c.shoulder_point("left"), c.shoulder_point("right")
    np.testing.assert_allclose(sl * [1, -1, 1], sr, atol=1e-9)
    assert sl[1] > 0.15
    for side in c.sides:
        arm = c.arms[side]
        assert arm.joint_names[arm.elbow] == f"{side}_elbow_joint"
        assert 0.6 < arm.length < 0.7
        Q = np.random.default_rng(0).uniform(arm.lower, arm.upper, size=(2000, arm.n))
        assert np.linalg.norm(c.fk_many(side, Q) - c.shoulder_point(side), axis=1).max() <= arm.length + 1e-9
    # The arms mirror each other with the roll and yaw coordinates negated: one learned map serves both.
    assert c.mirror_signs.tolist() == [1, -1, -1, 1, -1, 1, -1]
    assert Character.load("default").mirror_signs.tolist() == [1.0] * 7
    # The upper-body channels it has joints for: a 3-DoF wrist (the hand orientation), an elbow (the swivel) and
    # its torso joint (the torso); no fingers and no neck: those are reported as not applicable.
    from pipeline.run import _not_applicable, applicable_channels

    ap = applicable_channels(c)
    assert ap["left"] == ap["right"] == {"hand_orientation": True, "swivel": True, "fingers": False}
    assert ap["torso"] and not ap["head"]
    found = {"right": {"fingers": {"found": True}, "swivel": {"found": True}}, "torso": {"found": True},
             "head": {"found": True}}
    assert _not_applicable(c, ap, found) == [
        f"right fingers: captured, not applicable to {c.name} (no joints for it)",
        f"head: captured, not applicable to {c.name} (no neck joint)"]


def test_the_body_the_arms_hang_from_is_held(robot):
    """The arms swing fast (as a wave does) and the legs and the torso joint (the waist, with no captured torso
    to follow) stay where they are held, by the same computed torque as the arms, within the model's effort limits."""
    from pipeline.sim.plan import JointPath, PathFollower

    c = robot.clone()
    c.reset()
    t = np.arange(0.0, 1.0, 0.02)
    paths = {}
    for side, arm in c.arms.items():
        swing = 0.8 * np.sin(2 * math.pi * 1.5 * t)[:, None] * np.array([1, 0, 0, 1, 0, 0, 0])
        q = np.clip(arm.neutral + swing - np.array([0.3, 0, 0, -0.8, 0, 0, 0]), arm.lower, arm.upper)
        paths[side] = JointPath(side, t, q, np.zeros(len(t)), 0)
    q0 = c.positions()
    for side in c.sides:
        q0[c.arms[side].dofs] = paths[side].q[0]
    c.set_positions(q0)
    f = PathFollower(c, paths, 0.0, 1000, bandwidth_hz=12.0, max_joint_velocity=100.0)
    torso = c.skeleton.getBodyNode("torso_link")
    worst, tau_ratio = 0.0, 0.0
    limits = np.full(c.n_dofs, np.inf)
    limits[c.body_dofs] = c.body_torque_limits
    for side in c.sides:
        limits[c.arms[side].dofs] = c.arms[side].torque_limits
    for _ in range(1000):
        f.step()
        worst = max(worst, float(np.abs(c.positions()[c.body_dofs] - c.neutral[c.body_dofs]).max()))
        tau_ratio = max(tau_ratio, float((np.abs(f.tau) / limits).max()))
    assert math.degrees(worst) < 1.0, math.degrees(worst)
    assert tau_ratio <= 1.0 + 1e-12
    np.testing.assert_allclose(torso.getWorldTransform().matrix(), c.torso_neutral, atol=0.02)


def test_a_short_wave_on_the_h1_2_with_both_methods(robot, tmp_path):
    """The bundled traffic wave's first 3 s on the H1-2. The baseline within the targets (hands within 1.5% of
    the arm length, 95% of targets reached) and its joint limits kept (DART enforces them; 0.01 rad of
    constraint slack), the held body within 3 deg of its posture; both methods without diverging, the model's
    effort limits never exceeded.
    The DSMC's map of this size (4000 samples) is not within the targets on the robot: README, Robots."""
    from pipeline import metrics
    from pipeline.learn import load_or_learn
    from pipeline.run import followed_body, prepare
    from pipeline.sim.control import make_provider
    from pipeline.track import track

    path = _robot_yaml(tmp_path)
    cfg = load_config(None, [f"character.name={path}", "run.max_duration_s=3"])
    pr = prepare(SAMPLES / "cmu_13_26_direct_traffic_wave.bvh", cfg, robot)
    model, _ = load_or_learn(robot, LearnConfig(samples=4000, seed=1), models_dir=tmp_path / "models")
    lo = robot.skeleton.getPositionLowerLimits()
    hi = robot.skeleton.getPositionUpperLimits()
    for method in ("jacobian", "dsmc"):
        provider = make_provider(method, model=model if method == "dsmc" else None)
        res = track(robot, provider, pr.plans, cfg, method, body=followed_body(pr.body, cfg.track.follow))
        assert res.status == "ok", res.error
        for side in pr.plans:
            arm = robot.arms[side]
            assert (np.abs(res.tau[:, arm.dofs]) <= arm.torque_limits + 1e-9).all()
            if method != "jacobian":
                continue
            m = metrics.arm_metrics(res.times, res.end_points[side], pr.captured[side], res.arms[side].targets,
                                    arm.length, reached_rel=cfg.track.tracking.via_radius_rel)
            assert m["rmse_lag_rel"] < 0.015, (method, side, m["rmse_lag_rel"])
            assert m["targets_reached"] >= 0.95 * m["targets"], (method, side, m["targets_reached"], m["targets"])
        assert (np.abs(res.tau[:, robot.body_dofs]) <= robot.body_torque_limits + 1e-9).all()
        if method == "jacobian":
            # (The DSMC's jerkier path strikes the wrist pitch's stop, 0.04 rad past it, and turns the torso 10 deg.)
            assert (res.q >= lo - 0.01).all() and (res.q <= hi + 0.01).all()
            held = np.abs(res.q[:, robot.held_dofs] - robot.neutral[robot.held_dofs]).max()
            assert math.degrees(held) < 3.0, (method, math.degrees(held))


URDF_MESH = """<?xml version="1.0"?>
<robot name="meshy">
  <link name="world"/>
  <joint name="floating_base_joint" type="floating"><parent link="world"/><child link="base"/></joint>
  <link name="base">
    <inertial><mass value="5.0"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="meshes/base.stl"/></geometry></visual>
    <visual><geometry><box size="0.2 0.2 0.2"/></geometry></visual>
    <collision><geometry><mesh filename="package://meshy_description/meshes/base.stl"/></geometry></collision>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/><origin xyz="0 0 1.0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="60" velocity="10"/>
  </joint>
  <link name="upper">
    <inertial><origin xyz="0 0 -0.15"/><mass value="2.0"/>
      <inertia ixx="0.015" iyy="0.015" izz="0.002" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="meshes/upper.dae"/></geometry></visual>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/><origin xyz="0 0 -0.3"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="2.5" effort="40" velocity="10"/>
  </joint>
  <link name="fore">
    <inertial><origin xyz="0 0 -0.125"/><mass value="1.2"/>
      <inertia ixx="0.006" iyy="0.006" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="neck" type="revolute">
    <parent link="base"/><child link="head"/><origin xyz="0 0 1.2"/><axis xyz="0 0 1"/>
    <limit lower="-1.0" upper="1.0" effort="5" velocity="10"/>
  </joint>
  <link name="head">
    <inertial><mass value="1.0"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
</robot>
"""


def test_missing_meshes_are_warnings_and_a_floating_base_is_welded(tmp_path):
    (tmp_path / "meshy.urdf").write_text(URDF_MESH)
    arm = "arms:\n  right: {shoulder: base, joints: [shoulder, elbow], end_effector: fore, end_offset: [0, 0, -0.25]}\n"
    (tmp_path / "fixed.yaml").write_text("model: meshy.urdf\nroot: fixed\nhold_deg: {neck: 20}\n" + arm)
    c = Character.load(tmp_path / "fixed.yaml")
    assert c.skeleton.getRootJoint().getType() == "WeldJoint" and c.root_dofs.size == 0
    assert any("3 shape(s) dropped" in w and "meshes/base.stl" in w for w in c.warnings), c.warnings
    assert any("welded" in w for w in c.warnings)
    # The primitive kept, the missing meshes dropped; the shapeless bodies drawn as capsules between their joints.
    assert [(s.body, s.kind) for s in c.shapes if s.kind != "capsule"] == [("base", "box")]
    capsules = {s.body: s.size[1] for s in c.shapes if s.kind == "capsule"}
    assert capsules == pytest.approx({"upper": 0.3})
    # The neck is held where hold_deg puts it, within the model's limits; the arm's limits are the URDF's.
    assert [c.dof_names[i] for i in c.held_dofs] == ["neck"]
    assert math.degrees(c.neutral[c.held_dofs[0]]) == pytest.approx(20.0)
    assert c.body_torque_limits.tolist() == [5.0]
    assert np.allclose(c.arms["right"].upper, [2.0, 2.5])
    (tmp_path / "bad.yaml").write_text("model: meshy.urdf\nhold_deg: {neck: 80}\n" + arm)
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="hold_deg.neck: 80.0 is outside the model's limits"):
        Character.load(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_text("model: meshy.urdf\nhold_deg: {shoulder: 10}\n" + arm)
    with pytest.raises(ConfigError, match="'shoulder' is not a DoF outside the arms"):
        Character.load(tmp_path / "bad.yaml")
    # root: free keeps the floating base, held by the root springs.
    (tmp_path / "free.yaml").write_text("model: meshy.urdf\nroot: free\n" + arm)
    free = Character.load(tmp_path / "free.yaml")
    assert free.root_dofs.size == 6 and free.skeleton.getRootJoint().getType() == "FreeJoint"


def test_arms_that_are_no_mirror_images_cannot_share_a_map(tmp_path):
    from pipeline.errors import ConfigError
    from pipeline.sim.dsmc import mirror_coordinates

    data = yaml.safe_load(PRESET.read_text())
    data["arms"]["left"]["end_offset"] = [0.2, 0, 0]  # a longer left hand: its end points do not mirror the right's
    c = Character.load(_robot_yaml(tmp_path, arms=data["arms"]))
    assert c.mirror_signs is None
    with pytest.raises(ConfigError, match="not mirror images"):
        mirror_coordinates(c, "left", "right")
    assert mirror_coordinates(c, "right", "right").tolist() == [1.0] * 7


def test_a_model_turned_away_is_turned_back_to_face_x(robot, tmp_path):
    c = Character.load(_robot_yaml(tmp_path, base_rpy_deg=[0, 0, 90]))
    assert any("turned -90.0 deg about the vertical" in w for w in c.warnings), c.warnings
    for side in c.sides:
        np.testing.assert_allclose(c.shoulder_point(side), robot.shoulder_point(side), atol=1e-9)
    assert c.mirror_signs is not None
    kept = Character.load(_robot_yaml(tmp_path, base_rpy_deg=[0, 0, 90], face_forward=False))
    assert kept.shoulder_point("left")[0] < -0.15  # its left now towards -X


def test_a_second_robot_loads_from_its_preset_with_nothing_changed_for_it():
    """The Unitree G1 (data/robots, BSD-3) from its preset: another robot's URDF, its legs and 3-DoF waist held
    (tests/test_waist.py maps it), its arms' anatomy, limits and mirror from the model, a reachable end point within
    its measured reach."""
    c = Character.load(ROOT / "configs" / "characters" / "unitree_g1.yaml")
    held = [c.dof_names[i] for i in c.held_dofs]
    assert len(held) == 15 and {"waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint"} <= set(held)
    assert not c.trunk
    assert c.skeleton.getRootJoint().getType() == "WeldJoint"
    # The URDF's 25 N·m shoulders and elbows, 5 N·m wrist pitch and yaw; 37 and 22 rad/s.
    for side in c.sides:
        arm = c.arms[side]
        assert arm.torque_limits.tolist() == [25, 25, 25, 25, 25, 5, 5]
        assert arm.velocity_limits.tolist() == [37, 37, 37, 37, 37, 22, 22]
        assert 0.45 < arm.length < 0.55
        Q = np.random.default_rng(0).uniform(arm.lower, arm.upper, size=(2000, arm.n))
        assert np.linalg.norm(c.fk_many(side, Q) - c.shoulder_point(side), axis=1).max() <= arm.length + 1e-9
    # The URDF places the left shoulder 0.01 mm further out than the right (y 0.10022 against -0.10021 m).
    np.testing.assert_allclose(c.shoulder_point("left") * [1, -1, 1], c.shoulder_point("right"), atol=2e-5)
    assert c.mirror_signs.tolist() == [1, -1, -1, 1, -1, 1, -1]


def _hold_at_the_gimbal(c: Character, steps: int = 300):
    """The reach benchmark's controller holding the H1-2's right arm raised sideways (shoulder roll -1.87 rad: the
    shoulder's pitch and yaw axes nearly in line), from rest. Returns the controller and the shoulder's pitch, roll
    and yaw velocities ``(steps, 3)`` rad/s."""
    from pipeline.config import TrackConfig
    from pipeline.sim.control import Controller, JacobianDirection

    tc = TrackConfig()
    ctl = Controller(c, JacobianDirection(), tc.reach, tc.pid, kin_every=tc.kin_every,
                     max_joint_velocity=tc.max_joint_velocity)
    arm = c.arms["right"]
    q = c.neutral.copy()
    q[arm.dofs] = [0.05, -1.87, -0.84, 0.4, 0.62, 0.01, 0.05]
    ctl.reset(q)
    qd = []
    for _ in range(steps):
        ctl.step()
        qd.append(c.velocities()[arm.dofs[:3]])
    return ctl, np.array(qd)


def test_the_gimbal_posture_does_not_chatter(robot, monkeypatch):
    """Near the shoulder's gimbal posture the mass matrix's pitch-yaw block is nearly singular and the per-joint
    derivative gains ask dt * lambda_max(M^-1 Kd) of about 7 there: explicit, that mode reverses and grows each step
    and the shoulder chatters at 1 kHz between its 9 rad/s velocity limits; left to DART's implicit joint damping,
    the arm holds still. The damping is the model's again at a posture where the explicit law is stable."""
    from pipeline.sim import control

    c = robot.clone()
    ctl, qd = _hold_at_the_gimbal(c)
    assert ctl.implicit_updates >= 1
    assert np.abs(qd).max() < 0.01, np.abs(qd).max()
    shoulder_yaw = c.skeleton.getDof(int(c.arms["right"].dofs[2]))
    assert shoulder_yaw.getDampingCoefficient() > 1.0  # the PID's Kd, realised by DART
    ctl.reset(c.neutral.copy())  # arms hanging: the explicit derivative is stable (dt lambda well under 2)
    assert ctl._kd_dart is None and shoulder_yaw.getDampingCoefficient() == 0.0  # the URDF's own: none
    monkeypatch.setattr(control, "IMPLICIT_ABOVE", math.inf)
    c = robot.clone()
    ctl, qd = _hold_at_the_gimbal(c)
    assert ctl.implicit_updates == 0
    last = qd[-100:]
    assert np.abs(last[:, 0]).min() > 8.0  # the shoulder pitch at its velocity limit ...
    assert (np.sign(last[1:, [0, 2]]) != np.sign(last[:-1, [0, 2]])).all()  # ... pitch and yaw reversing every step


def test_a_reach_that_chattered_now_arrives(robot):
    """The baseline's reach benchmark problem 32 of 100 (central, seed 0), which stagnated in the chatter 3-7% of the
    arm length away, ends within the 1% tolerance."""
    from pipeline.config import TrackConfig
    from pipeline.sim.control import Controller, JacobianDirection
    from pipeline.sim.tasks import reach, reach_problems

    c = robot.clone()
    tc = TrackConfig()
    problems = reach_problems(c, "right", 100, "central", 0)  # the draws depend on the count: the benchmark's 100
    ctl = Controller(c, JacobianDirection(), tc.reach, tc.pid, kin_every=tc.kin_every,
                     max_joint_velocity=tc.max_joint_velocity)
    q = c.neutral.copy()
    q[c.arms["right"].dofs] = problems.q0[32]
    ctl.reset(q)
    r = reach(ctl, "right", problems.targets[32], tc.reach)
    assert r.success, r
    assert ctl.implicit_updates >= 1
