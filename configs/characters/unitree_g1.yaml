# Unitree G1, 29 DoF, rev 1.0 (BSD-3), retargeted as it comes: its own URDF, masses, inertias, joint and effort limits.
# The model path is relative to this file: the copy shipped in data/robots, its mesh references removed.
# World frame: Z up, metres; the robot faces +X with its left on +Y (turned so where a file differs).
description: Unitree G1 (29 DoF), two 7-DoF arms (shoulder pitch, roll, yaw; elbow; wrist roll, pitch, yaw)
model: ../../data/robots/unitree_g1_29dof_nomesh.urdf
root: fixed             # the floating base (pelvis) welded to the world where it stands
dt: 0.001
enforce_limits: true    # DART enforces the URDF's joint limits
self_collision: false
# hold_deg: {}          # the legs and the waist are held at 0 (the URDF's zero: standing straight)
# The G1's waist can follow the captured torso (pelvis side first), but its roll and pitch (35 N·m, ±30°) cannot
# carry a fast trunk: on the bundled tennis serve the waist sits at its effort limits 84% of the time and shakes the
# arms (the baseline's right hand 0.8% -> 18% of the arm length), and the DSMC's wave diverges. Uncomment to map it:
# waist: [waist_yaw_joint, waist_roll_joint, waist_pitch_joint]
arms:
  left:
    shoulder: torso_link
    joints: [left_shoulder_pitch_joint, left_shoulder_roll_joint, left_shoulder_yaw_joint, left_elbow_joint,
             left_wrist_roll_joint, left_wrist_pitch_joint, left_wrist_yaw_joint]
    end_effector: left_wrist_yaw_link
    end_offset: [0.1, 0, 0]   # m in the wrist_yaw_link frame: the rubber hand's palm (its mount 4 cm out, its centre 5 cm beyond)
  right:
    shoulder: torso_link
    joints: [right_shoulder_pitch_joint, right_shoulder_roll_joint, right_shoulder_yaw_joint, right_elbow_joint,
             right_wrist_roll_joint, right_wrist_pitch_joint, right_wrist_yaw_joint]
    end_effector: right_wrist_yaw_link
    end_offset: [0.1, 0, 0]
