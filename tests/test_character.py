"""The DART character: anthropometry, kinematics against DART and numpy, dynamics, YAML checks, BYO models."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.canonical import FINGERS
from pipeline.errors import ConfigError, SimulationDiverged
from pipeline.sim.anthropometry import DE_LEVA
from pipeline.sim.character import Character
from pipeline.sim.fast import check_state
from pipeline.sim.spec import available_characters

H = 1.75  # the shipped characters' height
SCALE = H / DE_LEVA["male"]["stature"]


def _random_postures(arm, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(arm.lower, arm.upper, size=(n, arm.n))


def _body(c: Character, name: str) -> np.ndarray:
    return c.body_transforms()[c.body_names.index(name)]


# -- structure -------------------------------------------------------------------------------


def test_shipped_characters_are_listed():
    assert {"default", "paper6dof"} <= set(available_characters())


def test_dof_counts(default, paper):
    assert default.sides == ("left", "right")
    for side in default.sides:
        assert default.arms[side].n == 7
        assert paper.arms[side].n == 6
    # 5 fingers x 4 DoF per hand.
    assert len(default.finger_dofs) == 40 and len(paper.finger_dofs) == 40
    for c in (default, paper):
        for side in c.sides:
            per_hand = [i for i in c.finger_dofs if c.dof_names[i].startswith(side)]
            assert len(per_hand) == 20
            for finger in FINGERS:
                assert sum(c.dof_names[i].startswith(f"{side}_{finger}_") for i in per_hand) == 4
    # default: 3-DoF waist and neck; the paper's character has neither.
    assert default.n_dofs == 2 * 7 + 40 + 6 and paper.n_dofs == 2 * 6 + 40
    arm_dofs = np.concatenate([default.arms[s].dofs for s in default.sides])
    assert len(set(arm_dofs) | set(default.finger_dofs) | set(default.body_dofs)) == default.n_dofs
    assert paper.body_dofs.size == 0 and not paper.trunk
    assert default.arms["left"].dof_names == (
        "left_shoulder_elevation",
        "left_shoulder_plane",
        "left_shoulder_rotation",
        "left_elbow_flexion",
        "left_forearm_pronation",
        "left_wrist_flexion",
        "left_wrist_deviation",
    )
    assert default.arms["left"].ball_dofs.size == 0
    assert default.root_dofs.size == 0


def test_limits_neutral_and_torque_limits(default, paper):
    for c in (default, paper):
        for arm in c.arms.values():
            assert np.all(arm.lower < arm.upper)
            assert np.all((arm.lower <= arm.neutral) & (arm.neutral <= arm.upper))
            assert np.all(np.abs(arm.lower) < math.pi) and np.all(np.abs(arm.upper) < math.pi)
            # The Euler shoulder's lock (middle angle +-90 deg) lies outside the range.
            k = arm.dof_names.index(f"{arm.side}_shoulder_plane")
            assert -math.pi / 2 < arm.lower[k] and arm.upper[k] < math.pi / 2
            assert not arm.dofs.flags.writeable and not arm.lower.flags.writeable
    t = default.arms["right"].torque_limits
    assert t.tolist() == [80, 80, 80, 50, 10, 10, 10]
    assert paper.arms["right"].torque_limits.tolist() == [80, 80, 80, 50, 10, 10]
    # After load the character stands at its neutral posture, fingers at their springs' rest.
    assert np.allclose(default.neutral[default.arms["left"].dofs], default.arms["left"].neutral)
    lo = default.skeleton.getPositionLowerLimits()
    hi = default.skeleton.getPositionUpperLimits()
    fd = default.finger_dofs
    assert np.all((lo[fd] <= default.neutral[fd]) & (default.neutral[fd] <= hi[fd]))


def test_masses_follow_de_leva(default):
    m = {name: default.skeleton.getBodyNode(name).getMass() for name in default.body_names}
    body = 73.0
    # The trunk split as de Leva's: the pelvis is his lower trunk, the torso his middle and upper trunk.
    assert m["pelvis"] == pytest.approx(0.1117 * body)
    assert m["torso"] == pytest.approx((0.1633 + 0.1596) * body)
    assert m["torso"] + m["pelvis"] == pytest.approx(0.4346 * body)
    assert m["head"] == pytest.approx(0.0694 * body)
    for side in default.sides:
        arm = sum(v for k, v in m.items() if k.startswith(side))
        # upper arm + forearm + hand (palm and fingers) = 4.94% of body mass (+ the 0.1 g elbow link).
        assert arm == pytest.approx((0.0271 + 0.0162 + 0.0061) * body, abs=1e-3)
        fingers = sum(v for k, v in m.items() if k.startswith(side) and k.split("_")[1] in FINGERS)
        assert 0.15 < fingers / (0.0061 * body) < 0.4
    # Head, trunk and both arms: 60.3% of the body; the legs are not modelled.
    assert default.skeleton.getMass() == pytest.approx(0.6028 * body, abs=1e-2)


def test_shapes_are_plain_data(default):
    names = set(default.body_names)
    kinds = {s.kind for s in default.shapes}
    assert kinds <= {"capsule", "box", "sphere"} and "capsule" in kinds
    for s in default.shapes:
        assert s.body in names
        assert s.transform.shape == (4, 4) and not s.transform.flags.writeable
        assert all(v > 0 for v in s.size)
    # Every body except the massless elbow links is drawn.
    drawn = {s.body for s in default.shapes}
    assert names - drawn == {"left_elbow_link", "right_elbow_link"}


# -- kinematics ------------------------------------------------------------------------------


def test_shoulder_heights_and_arm_length(default, paper):
    # de Leva layout: MIDS = H - (VERT-CERV) - (CERV-MIDH) + (MIDS-MIDH) = 0.810 H.
    z = (DE_LEVA["male"]["stature"] - 0.2429 - 0.6033 + 0.5155) * SCALE
    for c in (default, paper):
        assert c.shoulder_point("left") == pytest.approx([0.0, 0.1 * H, z])
        assert c.shoulder_point("right") == pytest.approx([0.0, -0.1 * H, z])
        for side in c.sides:
            arm = c.arms[side]
            # Upper arm + forearm + hand to the 3rd metacarpal head.
            assert arm.length == pytest.approx((0.2817 + 0.2689 + 0.0862) * SCALE)
            straight = np.zeros(arm.n)
            assert np.linalg.norm(c.fk(side, straight) - c.shoulder_point(side)) == pytest.approx(arm.length, rel=1e-12)
            assert c.fk(side, straight) == pytest.approx(c.shoulder_point(side) - [0, 0, arm.length])


def test_height_override_scales_lengths_and_mass():
    c = Character.load("default", height_m=1.60)
    s = 1.60 / DE_LEVA["male"]["stature"]
    assert c.arms["left"].length == pytest.approx((0.2817 + 0.2689 + 0.0862) * s)
    assert c.skeleton.getMass() == pytest.approx(0.6028 * 73.0 * (1.60 / 1.75) ** 2, abs=1e-2)


def test_end_point_matches_dart_body_transforms(default):
    c = default.clone()
    for side in c.sides:
        arm = c.arms[side]
        c.set_arm_positions(side, _random_postures(arm, 1, seed=3)[0])
        T = _body(c, arm.end_body)
        assert c.end_point(side) == pytest.approx(T[:3, :3] @ arm.end_offset + T[:3, 3], abs=1e-12)
        # The shoulder centre is the upper arm's origin; the elbow the forearm's (both built so).
        assert c.shoulder_point(side) == pytest.approx(_body(c, f"{side}_upper_arm")[:3, 3], abs=1e-12)


def _numpy_arm(side: str, q: np.ndarray, layout: str) -> np.ndarray:
    """Independent FK of the built-in arm from the anthropometry and the documented axis conventions."""
    sg = 1.0 if side == "left" else -1.0
    M = np.diag([1.0, sg, 1.0])

    def axis(v):  # mirrored rotation axis (pseudo-vector)
        v = np.asarray(v, float)
        return sg * M @ (v / np.linalg.norm(v))

    def rot(v, a):
        return Rotation.from_rotvec(axis(v) * a).as_matrix()

    z = (DE_LEVA["male"]["stature"] - 0.2429 - 0.6033 + 0.5155) * SCALE
    shoulder = M @ np.array([0.0, 0.1 * H, z])
    e1, e2 = axis((1, -1, 0)), axis((-1, -1, 0))
    Rj = np.column_stack([e1, e2, np.cross(e1, e2)])
    R = Rj @ Rotation.from_euler("XYZ", q[:3]).as_matrix() @ Rj.T
    elbow = shoulder + R @ [0, 0, -0.2817 * SCALE]
    R = R @ rot((0, -1, 0), q[3])
    k = 4
    if layout == "7dof":
        R = R @ rot((0, 0, -1), q[4])
        k = 5
    wrist = elbow + R @ [0, 0, -0.2689 * SCALE]
    R = R @ rot((-1, 0, 0), q[k]) @ rot((0, -1, 0), q[k + 1])
    return wrist + R @ [0, 0, -0.0862 * SCALE]


@pytest.mark.parametrize("which", ["default", "paper"])
def test_fk_matches_independent_numpy_chain(which, default, paper):
    c = default if which == "default" else paper
    layout = "7dof" if which == "default" else "6dof"
    for side in c.sides:
        Q = _random_postures(c.arms[side], 50, seed=1)
        ours = np.array([c.fk(side, q) for q in Q])
        ref = np.array([_numpy_arm(side, q, layout) for q in Q])
        assert np.abs(ours - ref).max() < 1e-12


def test_anatomical_signs(default):
    c, d = default, np.radians
    for side in c.sides:
        lat = 1.0 if side == "left" else -1.0  # +Y is the left side
        arm, sh = c.arms[side], c.shoulder_point(side)

        def direction(arm=arm, side=side, sh=sh, **angles):
            q = np.zeros(arm.n)
            for name, v in angles.items():
                q[arm.dof_names.index(f"{side}_{name}")] = d(v)
            return (c.fk(side, q) - sh) / arm.length

        # Elevation 90 in the scapular plane: horizontal, 45 deg anterior-lateral.
        assert direction(shoulder_elevation=90) == pytest.approx([0.5**0.5, lat * 0.5**0.5, 0], abs=1e-9)
        # Out of that plane towards anterior-medial; elbow flexion brings the hand forward.
        v = direction(shoulder_plane=60)
        assert v[0] > 0 and v[1] * lat < 0
        assert direction(elbow_flexion=90)[0] > 0.5
        # Internal rotation swings a flexed forearm medially.
        assert direction(elbow_flexion=90, shoulder_rotation=45)[1] * lat < 0
        # Wrist flexion towards the palm (medial at the zero posture); radial deviation forward.
        assert direction(wrist_flexion=60)[1] * lat < 0
        assert direction(wrist_deviation=20)[0] > 0


def test_fk_many_equals_fk(default):
    c = default.clone()
    before = c.positions()
    for side in c.sides:
        arm = c.arms[side]
        Q = _random_postures(arm, 300, seed=2)
        many = c.fk_many(side, Q)
        one = np.array([c.fk(side, q) for q in Q])
        assert many.shape == (300, 3)
        assert np.abs(many - one).max() < 1e-12
    assert np.array_equal(c.positions(), before)  # neither disturbs the state


def test_jacobian_matches_finite_differences(default, paper):
    h = 1e-6
    for c in (default.clone(), paper.clone()):
        for side in c.sides:
            arm = c.arms[side]
            for q in _random_postures(arm, 5, seed=5):
                c.set_arm_positions(side, q)
                J = c.jacobian(side)
                assert J.shape == (3, arm.n)
                fd = np.column_stack([(c.fk(side, q + h * e) - c.fk(side, q - h * e)) / (2 * h) for e in np.eye(arm.n)])
                assert np.abs(J - fd).max() < 1e-6
                # Same columns as the skeleton-wide Jacobian (DART's dependent-DoF order mapped right).
                full = np.asarray(c.skeleton.getLinearJacobian(c.skeleton.getBodyNode(arm.end_body), arm.end_offset))
                assert np.abs(J - full[:, arm.dofs]).max() < 1e-12


# -- dynamics --------------------------------------------------------------------------------


def test_gravity_sign_compensation_adds_plus_g(default):
    c = default.clone()
    c.reset()
    g = c.gravity_forces()
    arm = c.arms["left"].dofs
    assert np.abs(g[arm]).max() > 0.5
    for _ in range(100):
        c.step(g)
    assert np.abs(c.velocities()).max() < 1e-9
    c.reset()
    c.step(-g)  # twice the sag of no torque at all: tau = M qdd + c + g
    v_minus = c.velocities()[arm]
    c.reset()
    c.step(np.zeros(c.n_dofs))
    assert np.allclose(v_minus, 2 * c.velocities()[arm], rtol=0.05, atol=1e-5)
    M = c.mass_matrix()
    assert M.shape == (c.n_dofs, c.n_dofs) and np.allclose(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0
    c.reset()
    assert c.coriolis_gravity() == pytest.approx(g, abs=1e-12)  # at rest c = 0


def _check(c: Character, max_velocity: float = 100.0) -> None:
    check_state(c.positions(), c.velocities(), max_velocity, c.dof_names)


def _passive(c: Character, seconds: float) -> None:
    tau = np.zeros(c.n_dofs)
    for _ in range(int(round(seconds / c.dt))):
        c.step(tau)
        _check(c)


def test_passive_second_is_finite_torso_still_fingers_held(default, tmp_path):
    # The default's torso hangs on a passive waist from the pelvis, its root: the pelvis stays still, the
    # trunk within its limits.
    c = default.clone()
    c.reset()
    pelvis0 = _body(c, "pelvis").copy()
    _passive(c, 1.0)
    assert np.array_equal(_body(c, "pelvis"), pelvis0)
    for j in c.trunk.values():
        qj = c.positions()[j.dofs]
        assert np.all(qj > j.lower - 0.05) and np.all(qj < j.upper + 0.05)
    # Without a waist (an empty character file: the built-in tables, no trunk joints) the torso is the root.
    p = tmp_path / "no_trunk.yaml"
    p.write_text("description: no waist, no neck\n")
    c = Character.load(p)
    assert not c.trunk
    c.reset()
    torso0 = _body(c, "torso").copy()
    _passive(c, 1.0)
    assert c.time == pytest.approx(1.0)
    assert np.array_equal(_body(c, "torso"), torso0)
    fd = c.finger_dofs
    assert np.degrees(np.abs(c.positions()[fd] - c.neutral[fd]).max()) < 3.0
    # The arms fell from the neutral posture and swung, within their limits.
    for arm in c.arms.values():
        q = c.positions()[arm.dofs]
        assert np.all(q > arm.lower - 0.05) and np.all(q < arm.upper + 0.05)


def test_free_root_is_held_by_springs(tmp_path):
    p = tmp_path / "free.yaml"
    p.write_text("root: free\n")
    c = Character.load(p)
    assert c.root_dofs.tolist() == [0, 1, 2, 3, 4, 5] and c.n_dofs == 60
    torso0 = _body(c, "torso").copy()
    _passive(c, 1.0)
    T = _body(c, "torso")
    assert np.linalg.norm(T[:3, 3] - torso0[:3, 3]) < 1e-3  # < 1 mm under the character's weight
    assert np.abs(T[:3, :3] - torso0[:3, :3]).max() < 1e-3
    arm = c.arms["left"]
    Q = _random_postures(arm, 20, seed=6)
    assert np.abs(c.fk_many("left", Q) - np.array([c.fk("left", q) for q in Q])).max() < 1e-12


def test_self_collision_option_runs(tmp_path):
    p = tmp_path / "sc.yaml"
    p.write_text("self_collision: true\nhand: {fingers: false}\n")
    c = Character.load(p)
    assert c.finger_dofs.size == 0 and c.n_dofs == 14
    _passive(c, 0.3)


def test_determinism(default):
    a, b = default.clone(), default.clone()
    rng = np.random.default_rng(7)
    taus = rng.normal(0.0, 2.0, size=(300, a.n_dofs))
    for c in (a, b):
        c.reset()
        for tau in taus:
            c.step(tau)
    assert np.array_equal(a.positions(), b.positions())
    assert np.array_equal(a.velocities(), b.velocities())


def test_clone_is_independent(default):
    a = default.clone()
    a.set_arm_positions("left", a.arms["left"].neutral + 0.1)
    b = a.clone()
    assert np.array_equal(a.positions(), b.positions())
    b.step(np.zeros(b.n_dofs))
    assert not np.array_equal(a.positions(), b.positions())
    assert a.world is not b.world and a.skeleton is not b.skeleton


def test_fast_handle_gives_the_facades_state(default):
    """The pre-bound DART calls of Character.fast read and drive the same state as the checked facade."""
    a, b = default.clone(), default.clone()
    taus = np.random.default_rng(11).normal(0.0, 2.0, size=(50, a.n_dofs))
    for tau in taus:
        a.step(tau)
        b.fast.set_forces(tau)
        b.fast.step()
    assert np.array_equal(a.positions(), b.fast.positions())
    assert np.array_equal(a.velocities(), b.fast.velocities())
    assert a.time == b.time
    assert np.array_equal(b.mass_matrix(), b.fast.mass_matrix())
    assert np.array_equal(b.coriolis_gravity(), b.fast.coriolis_gravity())
    assert np.array_equal(b.gravity_forces(), b.fast.gravity_forces())
    for side, arm in b.arms.items():
        q = np.clip(arm.neutral + 0.2, arm.lower, arm.upper)
        expected = b.fk(side, q)
        b.fast.set_arm_positions(side, q)
        a.set_arm_positions(side, q)
        assert np.array_equal(b.positions(), a.positions())
        assert np.array_equal(b.fast.end_point(side), a.end_point(side))
        assert np.array_equal(b.fast.end_point(side), expected)


def test_check_state_raises_on_divergence(default):
    c = default.clone()
    c.reset()
    _check(c)
    qd = np.zeros(c.n_dofs)
    qd[c.arms["left"].dofs[3]] = 150.0
    c.set_velocities(qd)
    with pytest.raises(SimulationDiverged, match="left_elbow_flexion"):
        _check(c)
    _check(c, max_velocity=200.0)
    # A norm above the limit whose largest component is within it is not a divergence.
    qd[c.arms["left"].dofs[:4]] = 90.0
    c.set_velocities(qd)
    _check(c)
    q = c.positions()
    q[0] = np.nan
    c.set_positions(q)
    with pytest.raises(SimulationDiverged, match="non-finite"):
        _check(c)


def test_array_arguments_are_checked(default):
    c = default.clone()
    with pytest.raises(ValueError, match="tau must be"):
        c.step(np.zeros(3))
    with pytest.raises(ValueError, match="q_arm must be"):
        c.fk("left", np.zeros(3))
    with pytest.raises(ValueError, match=r"Q must be \(N, 7\)"):
        c.fk_many("left", np.zeros((4, 6)))
    with pytest.raises(KeyError, match="sides: left, right"):
        c.end_point("middle")


# -- YAML validation ---------------------------------------------------------------------------


def _load_text(tmp_path: Path, text: str) -> Character:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return Character.load(p)


def test_unknown_name_lists_available():
    with pytest.raises(ConfigError, match="available: .*default.*paper6dof"):
        Character.load("nosuchcharacter")


@pytest.mark.parametrize(
    "text, expect",
    [
        ("colour: red\n", r"unknown key character\.colour; valid keys in \[character\]: .*height_m"),
        ("arm:\n  layuot: 6dof\n", r"unknown key arm\.layuot; valid keys in \[arm\]: layout"),
        ("hand:\n  stiffnes: 1\n", r"unknown key hand\.stiffnes; valid keys in \[hand\]: fingers"),
        ("height_m: tall\n", r"height_m: expected float"),
        ("arm:\n  layout: 8dof\n", r"arm\.layout: expected one of '7dof', '6dof'"),
        ("arm:\n  limits_deg: {elbow: [0, 145]}\n", r"arm\.limits_deg: unknown key 'elbow'; valid .*elbow_flexion"),
        ("arm:\n  layout: 6dof\n  limits_deg: {forearm_pronation: [-80, 80]}\n", r"not|unknown key 'forearm_pronation'"),
        ("arm:\n  limits_deg: {shoulder_plane: [-95, 80]}\n", r"shoulder_plane: must stay inside \(-90, 90\)"),
        ("arm:\n  neutral_deg: {elbow_flexion: 170}\n", r"neutral_deg\.elbow_flexion: 170.0 is outside"),
        ("arm:\n  torque_limits: {knee: 10}\n", r"torque_limits: unknown key 'knee'"),
        ("arms:\n  left: {shoulder: torso}\n", r"arms: applies to model files only"),
        ("root: floating\n", r"root: expected one of 'fixed', 'free'"),
        ("- a\n- b\n", r"must be a mapping"),
        ("height_m: [1\n", r"invalid YAML"),
    ],
)
def test_yaml_errors(tmp_path, text, expect):
    with pytest.raises(ConfigError, match=expect) as e:
        _load_text(tmp_path, text)
    assert str(tmp_path / "c.yaml") in str(e.value)


def test_partial_tables_merge_over_defaults(tmp_path):
    c = _load_text(tmp_path, "arm:\n  limits_deg: {elbow_flexion: [5, 120]}\n  neutral_deg: {elbow_flexion: 30}\n")
    arm = c.arms["left"]
    k = arm.dof_names.index("left_elbow_flexion")
    assert np.degrees([arm.lower[k], arm.upper[k], arm.neutral[k]]) == pytest.approx([5, 120, 30])
    j = arm.dof_names.index("left_wrist_flexion")
    assert np.degrees([arm.lower[j], arm.upper[j]]) == pytest.approx([-70, 80])


# -- bring your own model ----------------------------------------------------------------------

URDF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base">
    <inertial><mass value="5.0"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><box size="0.2 0.2 0.2"/></geometry></visual>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 1.0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="60" velocity="10"/>
  </joint>
  <link name="upper">
    <inertial><origin xyz="0 0 -0.15"/><mass value="2.0"/>
      <inertia ixx="0.015" iyy="0.015" izz="0.002" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 -0.15"/><geometry><cylinder radius="0.04" length="0.3"/></geometry></visual>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0 0 -0.3"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="2.5" effort="40" velocity="10"/>
  </joint>
  <link name="fore">
    <inertial><origin xyz="0 0 -0.125"/><mass value="1.2"/>
      <inertia ixx="0.006" iyy="0.006" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 -0.125"/><geometry><cylinder radius="0.03" length="0.25"/></geometry></visual>
  </link>
  <joint name="wrist" type="continuous">
    <parent link="fore"/><child link="hand"/>
    <origin xyz="0 0 -0.25"/><axis xyz="1 0 0"/>
  </joint>
  <link name="hand">
    <inertial><origin xyz="0 0 -0.05"/><mass value="0.4"/>
      <inertia ixx="0.0005" iyy="0.0005" izz="0.0002" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 -0.05"/><geometry><sphere radius="0.04"/></geometry></visual>
  </link>
</robot>
"""

BYO = """model: arm3.urdf
root: fixed
arms:
  right:
    shoulder: base
    joints: [shoulder, elbow, wrist]
    end_effector: hand
    end_offset: [0, 0, -0.1]
"""


@pytest.fixture
def byo_dir(tmp_path: Path) -> Path:
    (tmp_path / "arm3.urdf").write_text(URDF)
    (tmp_path / "arm3.yaml").write_text(BYO)
    return tmp_path


def test_byo_urdf(byo_dir):
    c = Character.load(byo_dir / "arm3.yaml")
    assert c.name == "arm3" and c.sides == ("right",) and c.n_dofs == 3
    arm = c.arms["right"]
    assert arm.joint_names == ("shoulder", "elbow", "wrist") and arm.dofs.tolist() == [0, 1, 2]
    assert arm.shoulder_body == "base" and arm.end_body == "hand"
    assert np.allclose(arm.lower, [-2.0, 0.0, -math.pi]) and np.allclose(arm.upper, [2.0, 2.5, math.pi])
    assert arm.torque_limits[:2].tolist() == [60.0, 40.0] and np.isinf(arm.torque_limits[2])
    assert arm.length == pytest.approx(0.65)
    assert c.shoulder_point("right") == pytest.approx([0, 0, 1.0])
    assert np.linalg.norm(c.fk("right", np.zeros(3)) - c.shoulder_point("right")) == pytest.approx(arm.length)
    # Elbow at 90 deg about +Y: the forearm and hand swing to -X.
    assert c.fk("right", np.array([0.0, math.pi / 2, 0.0])) == pytest.approx([-0.35, 0, 0.7])
    Q = _random_postures(arm, 100, seed=8)
    assert np.abs(c.fk_many("right", Q) - np.array([c.fk("right", q) for q in Q])).max() < 1e-12
    q = Q[0]
    c.set_arm_positions("right", q)
    h = 1e-6
    fd = np.column_stack([(c.fk("right", q + h * e) - c.fk("right", q - h * e)) / (2 * h) for e in np.eye(3)])
    assert np.abs(c.jacobian("right") - fd).max() < 1e-6
    assert {s.kind for s in c.shapes} == {"box", "cylinder", "sphere"}
    _passive(c, 0.5)
    assert np.array_equal(_body(c, "base"), np.eye(4))


def test_byo_overrides_and_base_pose(byo_dir):
    text = BYO.replace("root: fixed\n", "root: fixed\nbase_position: [0.5, 0, 0]\n") + (
        "    torque_limits: 30\n    neutral_deg: [10, 20, 0]\n    limits_deg: [[-90, 90], [0, 120], [-45, 45]]\n"
    )
    (byo_dir / "b.yaml").write_text(text)
    c = Character.load(byo_dir / "b.yaml")
    arm = c.arms["right"]
    assert arm.torque_limits.tolist() == [30.0] * 3
    assert np.degrees(arm.neutral) == pytest.approx([10, 20, 0])
    assert np.degrees(arm.upper) == pytest.approx([90, 120, 45])
    assert c.shoulder_point("right") == pytest.approx([0.5, 0, 1.0])


@pytest.mark.parametrize(
    "edit, expect",
    [
        (("joints: [shoulder, elbow, wrist]", "joints: [shoulder, knee]"), r"no joint 'knee'; the model has"),
        (("joints: [shoulder, elbow, wrist]", "joints: [elbow, shoulder]"), r"is not the parent body|shoulder first"),
        (("joints: [shoulder, elbow, wrist]", "joints: [shoulder, wrist, elbow]"), r"list them shoulder first"),
        (("shoulder: base", "shoulder: upper"), r"'upper' is not the parent body of the first joint 'shoulder' \(that is 'base'\)"),
        (("end_effector: hand", "end_effector: palm"), r"no body 'palm'"),
        (("model: arm3.urdf", "model: missing.urdf"), r"no such model file"),
        (("model: arm3.urdf", "model: arm3.obj"), r"unsupported model format"),
        (("root: fixed", "root: fixed\nheight_m: 1.8"), r"height_m: applies to the built-in character only"),
        (("end_offset: [0, 0, -0.1]", "end_offset: [0, 0]"), r"end_offset: expected 3 numbers"),
        (("    end_offset: [0, 0, -0.1]", "    end_offset: [0, 0, -0.1]\n    grip: true"), r"unknown key arms\.right\.grip"),
    ],
)
def test_byo_errors(byo_dir, edit, expect):
    (byo_dir / "bad.yaml").write_text(BYO.replace(*edit))
    with pytest.raises(ConfigError, match=expect):
        Character.load(byo_dir / "bad.yaml")


def test_byo_cannot_be_rescaled(byo_dir):
    with pytest.raises(ConfigError, match="cannot be rescaled"):
        Character.load(byo_dir / "arm3.yaml", height_m=1.8)


MJCF_BALL = """<mujoco model="ballarm">
  <worldbody>
    <body name="base" pos="0 0 1">
      <geom type="box" size="0.1 0.1 0.1" mass="5"/>
      <body name="upper" pos="0 0.2 0">
        <joint name="shoulder" type="ball"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="2"/>
        <body name="fore" pos="0 0 -0.3">
          <joint name="elbow" type="hinge" axis="0 1 0" range="0 2.5" limited="true"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.03" mass="1.2"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_byo_mjcf_ball_joint(tmp_path):
    (tmp_path / "ball.xml").write_text(MJCF_BALL)
    (tmp_path / "ball.yaml").write_text(
        "model: ball.xml\narms:\n  left: {shoulder: base, joints: [shoulder, elbow], end_effector: fore,"
        " end_offset: [0, 0, -0.25], torque_limits: [80, 80, 80, 50]}\n"
    )
    c = Character.load(tmp_path / "ball.yaml")
    arm = c.arms["left"]
    assert arm.n == 4 and arm.ball_dofs.tolist() == [0, 1, 2]
    assert arm.length == pytest.approx(0.55)
    Q = np.random.default_rng(9).uniform(-1.5, 1.5, size=(40, 4))
    Q[0, :3] = 0.0  # the exp map's small-angle branch
    assert np.abs(c.fk_many("left", Q) - np.array([c.fk("left", q) for q in Q])).max() < 1e-12
    h = 1e-6
    for q in Q[:5]:
        c.set_arm_positions("left", q)
        fd = np.column_stack([(c.fk("left", q + h * e) - c.fk("left", q - h * e)) / (2 * h) for e in np.eye(4)])
        # Rotation-vector coordinates: DART's angular-velocity columns times the SO(3) right Jacobian.
        assert np.abs(c.jacobian("left") - fd).max() < 1e-6


# -- the trunk: waist, neck, the torso-fixed frame, self-collision -----------------------------------


def test_trunk_joints_limits_and_layout(default, paper):
    assert "pelvis" in default.body_names and "pelvis" not in paper.body_names
    assert set(paper.body_names) <= set(default.body_names)  # every body of the paper's character kept
    assert tuple(default.trunk) == ("waist", "neck")
    waist, neck = default.trunk["waist"], default.trunk["neck"]
    assert waist.dof_names == ("waist_flexion", "waist_lateral_bending", "waist_axial_rotation")
    assert neck.dof_names == ("neck_flexion", "neck_lateral_bending", "neck_axial_rotation")
    np.testing.assert_allclose(np.degrees(waist.lower), [-25, -35, -45])
    np.testing.assert_allclose(np.degrees(neck.upper), [50, 45, 80])
    assert waist.torque_limits.tolist() == [200, 200, 200] and neck.torque_limits.tolist() == [40, 40, 40]
    assert np.array_equal(default.neutral[default.body_dofs], np.zeros(6))
    # The pelvis and, at the neutral posture, the torso frame sit at MIDH as the paper's torso does; the
    # waist is at the navel (de Leva's OMPH, 145.7 mm above MIDH at his stature).
    np.testing.assert_array_equal(_body(default, "pelvis"), _body(paper, "torso"))
    np.testing.assert_array_equal(default.torso_neutral, _body(paper, "torso"))
    j = default.skeleton.getJoint("waist")
    assert j.getTransformFromParentBodyNode().translation()[2] == pytest.approx(0.1457 * SCALE)
    assert default.torso_moves and not paper.torso_moves


def test_trunk_coordinates_are_the_bodies_relative_rotations(default):
    """TrunkJoint.coordinates inverts the joint: the simulated torso in the pelvis (head in the torso) turns
    by TrunkJoint.rotation(q), and a rotation's coordinates are q again; outside the limits they clip."""
    c = default.clone()
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = c.neutral.copy()
        for j in c.trunk.values():
            q[j.dofs] = rng.uniform(0.8 * j.lower, 0.8 * j.upper)
        c.set_positions(q)
        for name, parent, child in (("waist", "pelvis", "torso"), ("neck", "torso", "head")):
            j = c.trunk[name]
            R = _body(c, parent)[:3, :3].T @ _body(c, child)[:3, :3]
            np.testing.assert_allclose(j.rotation(q[j.dofs])[0], R, atol=1e-12)
            np.testing.assert_allclose(j.coordinates(R[None])[0], q[j.dofs], atol=1e-10)
    waist = c.trunk["waist"]
    # Flexion is + forward, lateral bending + to the left, axial rotation + to the left (about +z).
    turn = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    np.testing.assert_allclose(np.degrees(waist.coordinates(turn[None])[0]), [0, 0, 20], atol=1e-9)
    bend = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    np.testing.assert_allclose(np.degrees(waist.coordinates(bend[None])[0]), [30, 0, 0], atol=1e-9)
    far = Rotation.from_euler("z", 120, degrees=True).as_matrix()
    assert np.degrees(waist.coordinates(far[None])[0, 2]) == pytest.approx(45.0)
    # Invalid or non-finite rows: the neutral posture.
    nan = np.full((1, 3, 3), np.nan)
    assert np.array_equal(waist.coordinates(np.concatenate([turn[None], nan]), np.array([False, True])), np.zeros((2, 3)))


def test_arm_kinematics_live_in_the_torso_fixed_frame(default, paper):
    """Turning the waist moves the hands in the world, not in the torso-fixed frame: end_point, fk, fk_many,
    the Jacobian and the shoulder stay what they are at the neutral torso, so a map learned there holds."""
    c = default.clone()
    arm = c.arms["left"]
    Q = _random_postures(arm, 10, seed=9)
    before = (c.fk_many("left", Q), [c.fk("left", q) for q in Q], c.shoulder_point("left"))
    c.set_arm_positions("left", Q[0])
    J0, s0 = c.jacobian("left"), c.end_point("left").copy()
    world0 = c._end_world(c.skeleton.getBodyNode(arm.end_body), arm.end_offset)
    q = c.positions()
    q[c.trunk["waist"].dofs] = np.radians([20.0, 10.0, 30.0])
    c.set_positions(q)
    world1 = c._end_world(c.skeleton.getBodyNode(arm.end_body), arm.end_offset)
    assert np.linalg.norm(world1 - world0) > 0.1
    np.testing.assert_allclose(c.torso_fixed(world1), s0, atol=1e-12)
    np.testing.assert_allclose(c.end_point("left"), s0, atol=1e-12)
    np.testing.assert_allclose(c.fast.end_point("left"), s0, atol=1e-12)
    np.testing.assert_allclose(c.jacobian("left"), J0, atol=1e-12)
    np.testing.assert_allclose(c.fk_many("left", Q), before[0], atol=1e-12)
    np.testing.assert_allclose([c.fk("left", qq) for qq in Q], before[1], atol=1e-12)
    np.testing.assert_allclose(c.shoulder_point("left"), before[2], atol=1e-12)
    # The paper's torso cannot move: its torso-fixed frame is the world frame, the points untouched.
    p = np.array([[0.1, 0.2, 0.3]])
    assert paper.torso_fixed(p) is p or np.array_equal(paper.torso_fixed(p), p)


def test_arm_self_collision(default, paper):
    """self_collision: arms (the default's): nothing touches at the neutral posture; a forearm set into the
    torso is detected and counted, the fingers and the bodies of one arm never are."""
    from pipeline.sim.builder import arm_collision_pair

    assert default.spec.self_collision == "arms" and paper.spec.self_collision is False
    assert math.isnan(paper.deepest_contact()[0])
    c = default.clone()
    assert c.deepest_contact() == (0.0, "")
    assert arm_collision_pair("left_hand", "torso") and arm_collision_pair("right_forearm", "left_upper_arm")
    assert arm_collision_pair("left_upper_arm", "right_upper_arm")
    assert not arm_collision_pair("left_hand", "left_upper_arm") and not arm_collision_pair("torso", "left_upper_arm")
    assert not arm_collision_pair("left_index_distal", "torso") and not arm_collision_pair("head", "torso")
    assert not arm_collision_pair("left_hand", "pelvis")
    # The left forearm across the chest (the arm adducted and the elbow flexed) goes into the torso.
    arm = c.arms["left"]
    q = arm.neutral.copy()
    q[arm.dof_names.index("left_shoulder_elevation")] = math.radians(-30)
    q[arm.dof_names.index("left_elbow_flexion")] = math.radians(100)
    c.set_arm_positions("left", q)
    depth, pair = c.deepest_contact()
    assert depth > 0.005 and pair in ("torso|left_forearm", "torso|left_hand"), (depth, pair)
    # The two arms' bodies: the left hand pushed into the right forearm.
    c.set_arm_positions("left", arm.neutral)
    assert c.deepest_contact() == (0.0, "")


def test_self_collision_key_is_checked(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("self_collision: fingers\n")
    with pytest.raises(ConfigError, match="self_collision"):
        Character.load(p)
    p.write_text("trunk: {waist: true, limits_deg: {waist_twist: [0, 1]}}\n")
    with pytest.raises(ConfigError, match="waist_twist"):
        Character.load(p)
    p.write_text("trunk: {waist: true, limits_deg: {waist_lateral_bending: [-95, 30]}}\n")
    with pytest.raises(ConfigError, match="locks"):
        Character.load(p)
