"""A robot's own waist (issue 18): the captured torso's rotation in the pelvis mapped onto the Unitree G1's three
waist joints and the H1-2's torso joint by their own axes (pipeline/sim/trunk.py), followed by the same body
controllers as the built-in trunk within the model's limits; a robot file without ``waist:`` holds it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from dsmc_testutil import ROOT, dsmc
from scipy.spatial.transform import Rotation

from pipeline.canonical import BodyChannels
from pipeline.errors import ConfigError
from pipeline.sim.character import Character
from pipeline.sim.trunk import body_targets, chain_rotation, joint_angles

PRESETS = ROOT / "configs" / "characters"
G1_WAIST = ("waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint")


def _yaml(tmp: Path, preset: str, **changes) -> Path:
    """A shipped preset with ``changes`` (a None value removes the key), written in ``tmp``, its model path absolute."""
    path = PRESETS / f"{preset}.yaml"
    data = yaml.safe_load(path.read_text())
    data["model"] = str((path.parent / data["model"]).resolve())
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    out = tmp / f"{preset}.yaml"
    out.write_text(yaml.safe_dump(data))
    return out


@pytest.fixture(scope="module")
def g1(tmp_path_factory) -> Character:
    """The G1 with its waist mapped (its preset holds it: see the YAML's comment)."""
    return Character.load(_yaml(tmp_path_factory.mktemp("g1"), "unitree_g1", waist=list(G1_WAIST)))


@pytest.fixture(scope="module")
def h1_2() -> Character:
    return Character.load(PRESETS / "unitree_h1_2.yaml")


def _relative(c: Character, Q: np.ndarray, parent: str, child: str) -> np.ndarray:
    """``(N, 3, 3)``: by DART's forward kinematics, the child's rotation in its parent at postures ``Q`` relative to
    the neutral posture, in the world frame there (what a captured torso-in-pelvis rotation is mapped onto)."""
    skel = c.skeleton

    def rel() -> np.ndarray:
        return skel.getBodyNode(parent).getWorldTransform().rotation().T @ skel.getBodyNode(child).getWorldTransform().rotation()

    saved = c.positions()
    skel.setPositions(np.array(c.neutral))
    P0, R0 = skel.getBodyNode(parent).getWorldTransform().rotation(), rel()
    out = []
    for q in Q:
        skel.setPositions(q)
        out.append(P0 @ rel() @ R0.T @ P0.T)
    skel.setPositions(saved)
    return np.array(out)


def test_the_g1_preset_holds_its_waist():
    # Its 35 N·m roll and pitch cannot carry a fast trunk (the YAML's comment): a line to uncomment maps it.
    c = Character.load(PRESETS / "unitree_g1.yaml")
    assert not c.trunk and set(G1_WAIST) <= {c.dof_names[i] for i in c.held_dofs}
    assert "# waist: [waist_yaw_joint, waist_roll_joint, waist_pitch_joint]" in (PRESETS / "unitree_g1.yaml").read_text()


def test_a_named_waist_is_mapped_and_the_legs_held(g1, h1_2):
    w = g1.trunk["waist"]
    assert w.dof_names == G1_WAIST and (w.parent, w.child) == ("pelvis", "torso_link") and not w.euler
    # The axes from the model at its zero posture: the URDF's yaw (z), roll (x) and pitch (y).
    np.testing.assert_allclose(w.axes, np.eye(3)[:, [2, 0, 1]], atol=1e-12)
    assert np.allclose(w.upper, [2.618, 0.52, 0.52]) and w.torque_limits.tolist() == [88, 35, 35]
    assert np.array_equal(g1.body_dofs[:3], w.dofs) and len(g1.held_dofs) == 12
    assert not set(w.dofs) & set(g1.held_dofs)
    t = h1_2.trunk["waist"]
    assert t.dof_names == ("torso_joint",) and t.torque_limits.tolist() == [200.0]
    np.testing.assert_allclose(t.axes[:, 0], [0, 0, 1], atol=1e-12)
    assert [h1_2.dof_names[i] for i in h1_2.held_dofs if "torso" in h1_2.dof_names[i]] == []
    for c in (g1, h1_2):
        assert "neck" not in c.trunk
        assert np.array_equal(c.neutral[c.trunk["waist"].dofs], np.zeros(len(c.trunk["waist"].dofs)))
    # The torso channel applies; the head, without a neck, is reported as not applicable.
    from pipeline.run import _not_applicable, applicable_channels

    ap = applicable_channels(h1_2)
    assert ap["torso"] and not ap["head"]
    found = {"torso": {"found": True}, "head": {"found": True}}
    assert _not_applicable(h1_2, ap, found) == [f"head: captured, not applicable to {h1_2.name} (no neck joint)"]


def test_the_g1_waist_decomposition_reproduces_darts_forward_kinematics(g1):
    """Random in-limit postures of the G1's waist: the joint angles of the torso's rotation (DART's FK) are the
    posture again, and the product of the axes' exponentials is that rotation."""
    w = g1.trunk["waist"]
    rng = np.random.default_rng(7)
    Q = np.broadcast_to(g1.neutral, (300, g1.n_dofs)).copy()
    Q[:, w.dofs] = rng.uniform(w.lower, w.upper, size=(300, 3))
    R = _relative(g1, Q, "pelvis", "torso_link")
    np.testing.assert_allclose(chain_rotation(w.axes, Q[:, w.dofs]), R, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.coordinates(R), Q[:, w.dofs], rtol=0, atol=1e-9)
    # Outside its reach the roll and pitch clip at their limits; an invalid row is the neutral posture.
    bend = Rotation.from_euler("x", 50, degrees=True).as_matrix()[None]
    assert w.coordinates(bend)[0].tolist() == pytest.approx([0.0, 0.52, 0.0])
    assert w.coordinates(bend, np.array([False]))[0].tolist() == [0.0, 0.0, 0.0]


def test_the_general_solver_is_the_builtin_euler_decomposition():
    """The built-in trunk keeps scipy's intrinsic XYZ angles (its results bit for bit); the general solver gives
    the same angles on its axes within the limits, and an exact decomposition of any rotation."""
    c = Character.load("default")
    rng = np.random.default_rng(2)
    for j in c.trunk.values():
        assert j.euler
        q = rng.uniform(j.lower, j.upper, size=(500, 3))
        R = j.rotation(q)
        np.testing.assert_allclose(joint_angles(j.axes, R, j.lower, j.upper), j.coordinates(R), rtol=0, atol=1e-12)
        np.testing.assert_allclose(chain_rotation(j.axes, q), R, rtol=0, atol=1e-12)
    R = Rotation.random(500, random_state=3).as_matrix()
    axes = c.trunk["waist"].axes
    np.testing.assert_allclose(chain_rotation(axes, joint_angles(axes, R)), R, rtol=0, atol=1e-12)


def _geodesic(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0, -1.0, 1.0))


def test_fewer_joints_make_the_nearest_rotation_they_can(h1_2, tmp_path):
    """One joint (the H1-2's torso yaw) takes the twist about its axis; two (the G1 with its waist's yaw and roll
    only, its pitch held) the nearest rotation the pair makes: no angle on a fine grid comes nearer."""
    R = Rotation.random(20, random_state=5).as_matrix()
    t = h1_2.trunk["waist"]
    got = joint_angles(t.axes, R)
    grid = np.radians(np.arange(-180.0, 180.0, 0.25))
    near = _geodesic(chain_rotation(t.axes, grid[:, None])[None], R[:, None]).min(axis=1)
    assert (_geodesic(chain_rotation(t.axes, got), R) <= near + 1e-9).all()
    # A twist of 30 deg about the vertical with a 20 deg side bend: the yaw is the twist.
    turn = Rotation.from_euler("zx", [30, 20], degrees=True).as_matrix()[None]
    assert math.degrees(t.coordinates(turn)[0, 0]) == pytest.approx(30.0, abs=1e-9)

    two = Character.load(_yaml(tmp_path, "unitree_g1", waist=list(G1_WAIST[:2])))
    w = two.trunk["waist"]
    assert w.dof_names == G1_WAIST[:2] and "waist_pitch_joint" in [two.dof_names[i] for i in two.held_dofs]
    q = joint_angles(w.axes, R)
    g = np.radians(np.arange(-180.0, 180.0, 1.0))
    G = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    nearest = np.array([_geodesic(chain_rotation(w.axes, G), r).min() for r in R])
    assert (_geodesic(chain_rotation(w.axes, q), R) <= nearest + 1e-9).all()
    # Postures the pair can make come back exactly (DART's FK).
    Q = np.broadcast_to(two.neutral, (50, two.n_dofs)).copy()
    Q[:, w.dofs] = np.random.default_rng(4).uniform(w.lower, w.upper, size=(50, 2))
    np.testing.assert_allclose(w.coordinates(_relative(two, Q, "pelvis", "waist_roll_link")), Q[:, w.dofs], atol=1e-9)


def _torso_channel(seconds: float, rate: float = 100.0) -> BodyChannels:
    """A captured torso turning 40 deg to the left about the vertical and bending 15 deg sideways over the first
    half, then (G1) bending on to 45 deg, past its waist's 30 deg roll limit; the head not captured."""
    t = np.arange(0.0, seconds, 1.0 / rate)
    ramp = np.clip(t / (0.5 * seconds), 0.0, 1.0)
    s = ramp * ramp * (3 - 2 * ramp)
    late = np.clip((t - 0.75 * seconds) / (0.2 * seconds), 0.0, 1.0)
    yaw, bend = 40.0 * s, 15.0 * s + 30.0 * late * late * (3 - 2 * late)
    R = Rotation.from_euler("zx", np.column_stack([yaw, bend]), degrees=True).as_matrix()
    n = len(t)
    return BodyChannels(time=t, torso=R, torso_valid=np.ones(n, bool), head=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                        head_valid=np.zeros(n, bool), sources={"torso": "points", "head": None})


@pytest.mark.parametrize("preset", ["unitree_g1", "unitree_h1_2"])
def test_the_waist_follows_a_captured_torso_within_its_limits(preset, g1, h1_2):
    """The body controllers (``PathFollower``, the arms holding) drive the waist to a captured torso rotation: at
    mid-way the torso's rotation in the pelvis (DART) is within 1 deg of what the joints can make of it (the G1:
    the capture's rotation itself; the H1-2: its twist, the side bend left out), then the G1's roll stops at its
    limit; the waist's positions within the model's limits (DART's 0.005 rad slack) and efforts at most its own."""
    from pipeline.config import TrackConfig
    from pipeline.sim.plan import PathFollower

    c = (g1 if preset == "unitree_g1" else h1_2).clone()
    c.reset()
    w = c.trunk["waist"]
    body = _torso_channel(2.4)
    n = int(round(2.3 / c.dt))
    tr = body_targets(c.trunk, body, np.arange(n + 1) * c.dt, TrackConfig().trunk_cutoff_hz, held=c.neutral[c.held_dofs])
    f = PathFollower(c, {}, 0.0, n, bandwidth_hz=TrackConfig().tracking.bandwidth_hz, max_joint_velocity=100.0, body=tr)
    mid = int(round(1.5 / c.dt))
    q_w, tau_w = [], []
    for k in range(n):
        f.step()
        q_w.append(c.positions()[w.dofs])
        tau_w.append(f.tau[w.dofs])
        if k + 1 == mid:
            R_sim = _relative(c, c.positions()[None], w.parent, c.arms["left"].shoulder_body)[0]
    q_w, tau_w = np.array(q_w), np.array(tau_w)
    R_cap = body.torso[int(round(1.5 * 100))]
    made = w.rotation(w.coordinates(R_cap[None]))[0]
    assert math.degrees(_geodesic(R_sim, made)) < 1.0
    if preset == "unitree_g1":
        assert math.degrees(_geodesic(R_sim, R_cap)) < 1.0
        roll = w.dof_names.index("waist_roll_joint")
        assert abs(q_w[-1, roll]) == pytest.approx(0.52, abs=0.006)  # at its limit, the capture bent on to 45 deg
    else:
        assert math.degrees(_geodesic(R_sim, R_cap)) == pytest.approx(15.0, abs=1.0)  # the bend it cannot make
        assert math.degrees(q_w[mid - 1, 0]) == pytest.approx(40.0, abs=1.0)
    assert (q_w >= w.lower - 0.005).all() and (q_w <= w.upper + 0.005).all()
    assert (np.abs(tau_w) <= w.torque_limits + 1e-9).all()
    # The legs stay held.
    assert np.abs(c.positions()[c.held_dofs] - c.neutral[c.held_dofs]).max() < math.radians(0.5)


def test_a_robot_file_without_a_waist_holds_it(tmp_path):
    from pipeline.run import _not_applicable, applicable_channels

    c = Character.load(_yaml(tmp_path, "unitree_h1_2", waist=None))
    assert not c.trunk and "torso_joint" in [c.dof_names[i] for i in c.held_dofs]
    assert np.array_equal(c.body_dofs, c.held_dofs)
    ap = applicable_channels(c)
    assert not ap["torso"]
    assert _not_applicable(c, ap, {"torso": {"found": True}}) == [f"torso: captured, not applicable to {c.name} (no waist joint)"]
    g = Character.load(_yaml(tmp_path, "unitree_g1", waist=None))
    assert not g.trunk and set(G1_WAIST) <= {g.dof_names[i] for i in g.held_dofs}


@pytest.mark.parametrize(
    "waist, expect",
    [
        (["waist_yaw_joint", "nope"], r"waist: no joint 'nope'; the model has"),
        (["waist_roll_joint", "waist_yaw_joint"], r"pelvis side first along one chain: 'waist_yaw_joint' does not hang"),
        (["left_shoulder_pitch_joint"], r"'left_shoulder_pitch_joint' is already an arm's"),
        (["left_hip_pitch_joint"], r"must carry the arms, but their 'torso_link' does not hang from 'left_hip_pitch_joint'"),
        (["head_joint"], r"'head_joint' is a WeldJoint; a waist is 1-3 revolute joints"),
        (["waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint", "left_hip_pitch_joint"], r"1 to 3 distinct joints"),
        ("waist_yaw_joint", r"waist: expected"),
    ],
)
def test_bad_waist_entries_are_errors_naming_the_file(tmp_path, waist, expect):
    path = _yaml(tmp_path, "unitree_g1", waist=waist)
    with pytest.raises(ConfigError, match=expect) as info:
        Character.load(path)
    assert str(info.value).startswith(str(path))


def test_a_bad_waist_is_one_line_and_exit_2_from_the_cli(tmp_path):
    path = _yaml(tmp_path, "unitree_h1_2", waist=["torso_jiont"])
    proc = dsmc("learn", "--character", str(path), "--samples", "10", "--models", str(tmp_path / "models"))
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: {path}: waist: no joint 'torso_jiont'")
    # The built-in character has its own trunk: the key is for model files.
    builtin = tmp_path / "builtin.yaml"
    builtin.write_text("waist: [waist]\n")
    with pytest.raises(ConfigError, match="waist: applies to model files only"):
        Character.load(builtin)


def test_a_model_neck_follows_the_head_channel(tmp_path):
    """A model's ``neck:`` (the small URDF of tests/test_robot.py: a base, one arm, a yaw-jointed head) is the head
    channel's joint: applicable, its twist the head's turn in the torso, its child the figure's head body."""
    from test_robot import URDF_MESH

    from pipeline.run import applicable_channels
    from pipeline.sim.figure import figure_spec

    (tmp_path / "meshy.urdf").write_text(URDF_MESH)
    arm = "arms:\n  right: {shoulder: base, joints: [shoulder, elbow], end_effector: fore, end_offset: [0, 0, -0.25]}\n"
    (tmp_path / "neck.yaml").write_text("model: meshy.urdf\nroot: fixed\nneck: [neck]\n" + arm)
    c = Character.load(tmp_path / "neck.yaml")
    neck = c.trunk["neck"]
    assert tuple(c.trunk) == ("neck",) and (neck.parent, neck.child) == ("base", "head") and c.held_dofs.size == 0
    assert applicable_channels(c)["head"] and not applicable_channels(c)["torso"]
    turn = Rotation.from_euler("zy", [30, 10], degrees=True).as_matrix()[None]
    assert math.degrees(neck.coordinates(turn)[0, 0]) == pytest.approx(30.0, abs=1e-9)
    far = Rotation.from_euler("z", 80, degrees=True).as_matrix()[None]
    assert neck.coordinates(far)[0, 0] == pytest.approx(1.0)  # the URDF's limit
    spec = figure_spec(c)
    assert spec.bodies[spec.head] == "head"
    body = BodyChannels(time=np.array([0.0, 0.1]), torso=np.broadcast_to(np.eye(3), (2, 3, 3)).copy(),
                        torso_valid=np.zeros(2, bool), head=np.concatenate([turn, turn]), head_valid=np.ones(2, bool))
    q, _, _ = body_targets(c.trunk, body, np.array([0.05]), 2.0)
    assert math.degrees(q[0, 0]) == pytest.approx(30.0, abs=1e-6)
