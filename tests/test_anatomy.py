"""The upper body's shared geometry (pipeline/anatomy.py): frames, swivel and angle errors."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import anatomy


def test_torso_frame_of_an_upright_body_is_the_identity_and_turns_with_it():
    rs, ls, pelvis = np.array([0.0, -0.2, 1.4]), np.array([0.0, 0.2, 1.4]), np.array([0.0, 0.0, 1.0])
    R, ok = anatomy.torso_frame(rs, ls, pelvis)
    assert ok and np.allclose(R, np.eye(3))
    turn = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    R2, ok2 = anatomy.torso_frame(turn @ rs, turn @ ls, turn @ pelvis)
    assert ok2 and np.allclose(R2, turn)
    assert np.isclose(anatomy.geodesic_deg(R, R2), 30.0)


def test_degenerate_frames_are_flagged_not_made_up():
    p = np.array([0.0, 0.0, 1.0])
    R, ok = anatomy.hand_frame(p, p, np.array([0.0, 1.0, 0.0]))
    assert not ok and np.allclose(R, np.eye(3))
    _, ok = anatomy.hand_frame(p, p + [0.1, 0, 0], np.array([0.2, 0.0, 0.0]))
    assert not ok


def test_swivel_zero_at_the_reference_and_signed_about_the_shoulder_wrist_axis():
    sh, wr = np.zeros(3), np.array([0.0, 0.0, -0.5])
    # The reference projected on the plane normal to a downward axis is straight back (-x).
    back = np.array([-0.1, 0.0, -0.25])
    a, ok = anatomy.swivel(sh, back, wr)
    assert ok and np.isclose(a, 0.0)
    side = np.array([0.0, 0.1, -0.25])
    b, _ = anatomy.swivel(sh, side, wr)
    # Right-hand rule about the shoulder -> wrist axis (-z): -x rotates towards +y by +90 degrees.
    assert np.isclose(np.degrees(b), 90.0)
    c, ok_c = anatomy.swivel(sh, np.array([0.0, 0.0, -0.25]), wr)
    assert not ok_c and np.isnan(c)


def test_wrapped_angle_error():
    assert np.isclose(anatomy.wrapped_deg(np.radians(179.0), np.radians(-179.0)), 2.0)
    assert np.allclose(anatomy.wrapped_deg(np.zeros(3), np.radians([10.0, -10.0, 190.0])), [10.0, 10.0, 170.0])
