# Unitree H1-2 (BSD-3), retargeted as it comes: its own URDF, masses, inertias, joint and effort limits.
# The model path is relative to this file: the copy shipped in data/robots, its mesh references removed (a
# description with its meshes/ folder loads the same way; a missing mesh is dropped with a warning).
# World frame: Z up, metres; the robot faces +X with its left on +Y (turned so where a file differs).
description: Unitree H1-2, two 7-DoF arms (shoulder pitch, roll, yaw; elbow; wrist roll, pitch, yaw)
model: ../../data/robots/unitree_h1_2_handless_nomesh.urdf
root: fixed             # the floating base (pelvis) welded to the world where it stands
dt: 0.001
enforce_limits: true    # DART enforces the URDF's joint limits
self_collision: false
# hold_deg: {}          # the legs are held at 0 (the URDF's zero: standing straight)
waist: [torso_joint]    # a yaw: follows the captured torso's twist about the vertical
arms:
  left:
    shoulder: torso_link
    joints: [left_shoulder_pitch_joint, left_shoulder_roll_joint, left_shoulder_yaw_joint, left_elbow_joint,
             left_wrist_roll_joint, left_wrist_pitch_joint, left_wrist_yaw_joint]
    end_effector: left_wrist_yaw_link
    end_offset: [0.1, 0, 0]   # m in the wrist_yaw_link frame: a mounted hand's palm, 10 cm beyond the flange
  right:
    shoulder: torso_link
    joints: [right_shoulder_pitch_joint, right_shoulder_roll_joint, right_shoulder_yaw_joint, right_elbow_joint,
             right_wrist_roll_joint, right_wrist_pitch_joint, right_wrist_yaw_joint]
    end_effector: right_wrist_yaw_link
    end_offset: [0.1, 0, 0]
